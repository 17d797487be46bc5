"""Reading a bake products directory (maps.json and the files it names)."""
from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from processing.errors import InputError
from processing.render.imageio import Response, read_exr

log = logging.getLogger(__name__)

SH_ORDER = ["Y00", "Y1-1", "Y10", "Y11", "Y2-2", "Y2-1", "Y20", "Y21", "Y22"]


@dataclass
class Light:
    direction: np.ndarray      # unit, towards the light (world)
    irradiance: np.ndarray     # RGB at normal incidence
    angular_radius_deg: float
    solid_angle: float = 0.0
    clipped: bool = False


@dataclass
class Products:
    root: Path
    irradiance: np.ndarray                      # equirect RGB float32, E / pi
    specular: list[tuple[float, np.ndarray]]    # (roughness, equirect), sorted by roughness
    dfg: np.ndarray | None                      # (H, W, 2) scale, bias; x = NdotV, y = roughness
    sh_irradiance_over_pi: np.ndarray | None    # (9, 3)
    lights: list[Light]
    exposure_scale: float | None                # display-linear value per unit scene radiance
    response: Response | None                   # camera response from scene_exposure
    radiance_path: Path | None = None
    meta: dict = field(default_factory=dict)


def _file(root: Path, maps: dict, key: str, required: bool = True) -> Path | None:
    name = maps.get(key)
    if name is None:
        if required:
            raise InputError(f"{root / 'maps.json'}: missing key {key!r}")
        return None
    if not isinstance(name, str) or not name:
        raise InputError(f"{root / 'maps.json'}: {key!r} must be a file name")
    p = root / name
    if not p.is_file():
        raise InputError(f"{root / 'maps.json'}: the {key} map {p} is missing")
    return p


def _equirect(path: Path) -> np.ndarray:
    img = read_exr(path)
    h, w = img.shape[:2]
    if h < 2 or w != 2 * h:
        raise InputError(f"{path}: an equirect map must be H x 2H, got {h} x {w}")
    if (img < 0).any():
        log.warning("%s: clamping negative values to 0", path)
        img = np.maximum(img, 0.0)
    return img


def _read_json(path: Path) -> dict:
    try:
        obj = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read {path}: {exc}") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: invalid JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(obj, dict):
        raise InputError(f"{path}: expected a JSON object")
    return obj


def _vec3(v, what: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64) if isinstance(v, (list, tuple)) else None
    if a is None or a.shape != (3,) or not np.isfinite(a).all():
        raise InputError(f"{what}: expected 3 finite numbers")
    return a


def _load_sh(path: Path) -> np.ndarray:
    sh = _read_json(path)
    order = sh.get("order", SH_ORDER)
    if list(order) != SH_ORDER:
        raise InputError(f"{path}: unsupported SH order {order}")
    c = sh.get("irradiance_over_pi")
    try:
        arr = np.asarray(c, dtype=np.float64)
    except (TypeError, ValueError):
        arr = np.zeros(0)
    if arr.shape != (9, 3) or not np.isfinite(arr).all():
        raise InputError(f"{path}: 'irradiance_over_pi' must be 9 x [r, g, b]")
    return arr


def _load_lights(path: Path) -> list[Light]:
    obj = _read_json(path)
    items = obj.get("lights")
    if not isinstance(items, list):
        raise InputError(f"{path}: 'lights' must be a list")
    out = []
    for i, it in enumerate(items):
        if not isinstance(it, dict):
            raise InputError(f"{path}: light {i} must be an object")
        try:
            d = _vec3(it["direction"], f"{path}: light {i} direction")
            e = _vec3(it["irradiance"], f"{path}: light {i} irradiance")
            sa = float(it.get("solid_angle", 0.0))
            if "angular_radius_deg" in it:
                r = float(it["angular_radius_deg"])
            else:  # a disc of solid angle sa: 2 pi (1 - cos r)
                r = math.degrees(math.acos(max(-1.0, 1.0 - sa / (2 * math.pi))))
        except KeyError as exc:
            raise InputError(f"{path}: light {i} is missing {exc.args[0]!r}") from None
        except (TypeError, ValueError):
            raise InputError(f"{path}: light {i} has a non-numeric field") from None
        n = np.linalg.norm(d)
        if n == 0 or not math.isfinite(r) or r < 0 or (e < 0).any():
            raise InputError(f"{path}: light {i} has a zero direction, negative irradiance or bad radius")
        out.append(Light(d / n, e, r, sa, bool(it.get("clipped", False))))
    lum = [float(l.irradiance @ [0.2126, 0.7152, 0.0722]) for l in out]
    return [out[i] for i in np.argsort(lum, kind="stable")[::-1]]


def _exposure(obj) -> tuple[float, Response]:
    if not isinstance(obj, dict):
        raise InputError("maps.json: scene_exposure must be an object")
    try:
        t = float(obj["exposure_us"]) * 1e-6
        g = float(obj.get("gain", 1.0))
        rpu = float(obj["radiance_per_unit"])
    except KeyError as exc:
        raise InputError(f"maps.json: scene_exposure is missing {exc.args[0]!r}") from None
    except (TypeError, ValueError):
        raise InputError("maps.json: scene_exposure has a non-numeric field") from None
    if not (t > 0 and g > 0 and rpu > 0 and math.isfinite(t * g / rpu)):
        raise InputError("maps.json: scene_exposure values must be positive")
    return t * g / rpu, Response.from_json(obj.get("response"))


def load_products(products_dir: str | Path) -> Products:
    """Load and validate a products directory; raise InputError (one line) for anything wrong."""
    root = Path(products_dir)
    if not root.is_dir():
        raise InputError(f"products directory not found: {root}")
    mpath = root / "maps.json"
    if not mpath.is_file():
        raise InputError(f"missing maps.json in {root}")
    maps = _read_json(mpath)
    if maps.get("format") != "lightrig-products":
        raise InputError(f"{mpath}: format is {maps.get('format')!r}, expected 'lightrig-products'")
    if maps.get("version") != 1:
        raise InputError(f"{mpath}: unsupported version {maps.get('version')!r}")
    radiance = _file(root, maps, "radiance", required=False)
    irr = _equirect(_file(root, maps, "irradiance"))
    spec_list = maps.get("specular")
    if not isinstance(spec_list, list):
        raise InputError(f"{mpath}: 'specular' must be a list of levels")
    levels = []
    if not spec_list:
        # A diffuse-only product set: the roughness-1 GGX level (D = 1/pi, a cosine lobe) is exactly
        # E/pi, the irradiance map, so glossy materials fall back to it (blurred highlights).
        log.info("%s: no specular levels; using the irradiance map as the roughness-1 level", mpath)
        levels.append((1.0, irr))
    for i, lv in enumerate(spec_list):
        if not isinstance(lv, dict) or "file" not in lv or "roughness" not in lv:
            raise InputError(f"{mpath}: specular level {i} needs 'roughness' and 'file'")
        try:
            r = float(lv["roughness"])
        except (TypeError, ValueError):
            raise InputError(f"{mpath}: specular level {i} roughness is not a number") from None
        if not 0.0 <= r <= 1.0:
            raise InputError(f"{mpath}: specular level {i} roughness {r} outside [0, 1]")
        p = _file(root, {"file": lv["file"]}, "file")
        levels.append((r, _equirect(p)))
    levels.sort(key=lambda t: t[0])
    if len({r for r, _ in levels}) != len(levels):
        raise InputError(f"{mpath}: duplicate specular roughness values")
    dfg = None
    dpath = _file(root, maps, "dfg", required=False)
    if dpath is not None:
        dfg = read_exr(dpath)[..., :2].copy()
    sh = None
    spath = _file(root, maps, "sh", required=False)
    if spath is not None:
        sh = _load_sh(spath)
    lpath = _file(root, maps, "lights", required=False)
    lights = _load_lights(lpath) if lpath is not None else []
    exposure, response = (None, None)
    if maps.get("scene_exposure") is not None:
        exposure, response = _exposure(maps["scene_exposure"])
    return Products(root, irr, levels, dfg, sh, lights, exposure, response, radiance, maps)


def specular_bracket(levels: list[tuple[float, np.ndarray]], roughness: float) -> tuple[int, int, float]:
    """Indices (a, b) and weight t of the two levels whose roughness brackets ``roughness``
    (result = (1 - t) * level_a + t * level_b); clamped outside the baked range."""
    rs = [r for r, _ in levels]
    if roughness <= rs[0]:
        return 0, 0, 0.0
    if roughness >= rs[-1]:
        n = len(rs) - 1
        return n, n, 0.0
    b = int(np.searchsorted(rs, roughness, side="right"))
    a = b - 1
    return a, b, float((roughness - rs[a]) / (rs[b] - rs[a]))
