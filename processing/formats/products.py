"""The products directory on disk (see docs/products.md): ``maps.json`` and the files it names.

Both edges of a ``processing.bake.baker.Products`` value are here. ``ProductsWriter`` writes a
baked value into a temporary directory as its pieces become ready and publishes it whole by one
rename; ``write_products`` is the one-shot form. ``load_products`` reads a directory back (for the
renderer), validating it: anything wrong is a one-line InputError.
"""
from __future__ import annotations

import json
import logging
import math
import os
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from processing.bake.baker import Products
from processing.bake.lights import Light
from processing.errors import InputError
from processing.formats.atomic import publish_dir, temp_dir_beside
from processing.formats.image_files import HALF_MAX, read_exr, write_exr, write_jpeg, write_png
from processing.formats.jsonio import write_json
from processing.sphere import sh

if TYPE_CHECKING:
    from processing.render.imageio import Response

log = logging.getLogger(__name__)

PRODUCTS_FORMAT = "lightrig-products"
PRODUCTS_VERSION = 1


def _level_name(r: float) -> str:
    return f"specular_r{int(round(r * 1000)):04d}.exr"


RESIDUAL = "radiance_residual.exr"
MASKS = "masks.png"  # 8-bit, the radiance map's size: bit 0 filled (unobserved), bit 1 clipped


def masks_image(p: Products) -> np.ndarray | None:
    """The environment's marks as ``masks.png`` stores them, or None when nothing is marked."""
    filled = ~np.asarray(p.env.valid, bool)
    clipped = np.asarray(p.env.clipped, bool)
    if not (filled.any() or clipped.any()):
        return None
    return filled.astype(np.uint8) | (clipped.astype(np.uint8) << 1)


def has_residual(p: Products) -> bool:
    """Whether the products carry a residual map: the environment without the extracted lights,
    the map to pair with lights.json's lights (not with median-cut lights, which stand for the
    whole map)."""
    return p.extraction is not None and p.meta.get("lights_method", "threshold") != "median_cut"


def products_manifest(p: Products) -> dict:
    ex = p.extraction
    return {
        "format": PRODUCTS_FORMAT,
        "version": PRODUCTS_VERSION,
        "conventions": {
            "world": "right-handed, +Y up, -Z forward",
            "equirect": "u = 0.5 + atan2(x, -z) / 2pi, v = acos(y) / pi, v = 0 top row, pixel centres at (i + 0.5) / N",
            "radiance": "scene-linear",
            "irradiance": "E / pi (outgoing radiance of a white Lambertian)",
            "specular": "GGX split-sum prefilter, alpha = roughness^2, N = V = R",
            "sh": "real orthonormal basis on world x, y, z; order Y00 Y1-1 Y10 Y11 Y2-2 Y2-1 Y20 Y21 Y22",
        },
        "radiance": "radiance.exr",
        **({"radiance_residual": RESIDUAL} if has_residual(p) else {}),
        "irradiance": "irradiance.exr",
        "specular": [{"roughness": r, "file": _level_name(r), "height": int(img.shape[0])} for r, img in p.specular],
        **({"dfg": "dfg.exr"} if p.dfg is not None else {}),
        "sh": "sh.json",
        "lights": "lights.json",
        "preview": "preview.jpg",
        **({"masks": MASKS} if masks_image(p) is not None else {}),
        "skipped": p.skipped,
        "repairs": list(p.env.repairs),
        "unobserved_solid_angle_sr": float(4 * np.pi - p.env.observed_solid_angle()),
        "clipped_pixels": np.count_nonzero(p.env.clipped),
        "light_threshold": float(ex.threshold),
        "timings_s": {k: round(v, 6) for k, v in p.timings_s.items()},
        **p.meta,
    }


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:  # a filesystem without hard links
        shutil.copyfile(src, dst)


def _io_pool():
    """Two threads for the writer's background work (maps, preview): numpy, OpenCV and OpenEXR
    release the GIL for their large work, so it overlaps the computation on the caller's thread."""
    from processing.threads import pool

    return pool("write", 2)


class ProductsWriter:
    """A products directory written as its pieces become ready, published whole (renamed) at the end.

    ``write_map`` and ``start_preview`` hand work to background threads at once (the daemon writes
    the radiance map and composes the preview's first row while the other maps are baked);
    ``finish`` writes the rest, waits for everything, and publishes (or, failing, removes the
    temporary directory); ``abort`` removes it without publishing. An existing ``out`` is refused
    unless ``overwrite``; even then it is replaced only once the new directory is complete.
    """

    def __init__(self, out: str | os.PathLike, overwrite: bool = False):
        out = Path(out)
        if out.exists() and not overwrite:
            raise InputError(f"{out} already exists (choose another --out, or pass --overwrite)")
        if out.exists() and not (out / "maps.json").is_file():
            raise InputError(f"{out} exists and is not a lightrig products directory; refusing to replace it")
        out.parent.mkdir(parents=True, exist_ok=True)
        self.out = out
        self.overwrite = bool(overwrite and out.exists())  # only what was a products directory at the start
        self.tmp = temp_dir_beside(out)
        self._maps: dict[str, tuple[int, object]] = {}  # file name -> (id of the array, future)
        self._row = None
        self._env = None  # (id of the radiance map, future of its preview tile)

    def write_map(self, name: str, img: np.ndarray, half: bool = False, compression: str = "zip") -> None:
        """Start writing ``img`` as ``name`` (EXR) in the background."""
        fut = _io_pool().submit(write_exr, self.tmp / name, img, half=half, compression=compression)
        self._maps[name] = (id(img), fut)

    def start_preview(self, preview_inputs: dict, radiance: np.ndarray | None = None) -> None:
        """Start composing the preview's bracket row (and, given the final radiance map, its
        environment tile) in the background."""
        from processing.formats.preview import bracket_row, env_tile

        self._row = _io_pool().submit(bracket_row, preview_inputs)
        if radiance is not None:
            self._env = (id(radiance), _io_pool().submit(env_tile, radiance))

    def finish(self, p: Products) -> Path:
        from processing.formats.preview import contact_sheet

        tmp = self.tmp
        t0 = time.perf_counter()
        try:
            row = self._row.result() if self._row is not None else None
            env = self._env[1].result() if self._env is not None and self._env[0] == id(p.env.radiance) else None
            # The preview is composed here (many small steps, all needing the GIL: on another thread
            # they would queue behind this one's) and encoded on another thread (OpenCV lets go of
            # the GIL there) while the rest is written.
            sheet = contact_sheet(p, first_row=row, env=env)
            preview = _io_pool().submit(write_jpeg, tmp / "preview.jpg", sheet)
            masks = masks_image(p)
            if masks is not None:
                write_png(tmp / MASKS, masks)
            half = bool(p.meta.get("half_float"))
            try:
                # Without lights the residual is the map itself: the same file twice, as the mirror level.
                residual = [(RESIDUAL, p.extraction.residual if p.extraction.lights else p.env.radiance)] \
                    if has_residual(p) else []
                for name, img in [("radiance.exr", p.env.radiance), ("irradiance.exr", p.irradiance)] + residual + \
                        [(_level_name(r), img) for r, img in p.specular]:
                    if half:
                        over = int(np.count_nonzero(np.asarray(img) > HALF_MAX))
                        if over:
                            p.env.repairs.append(f"{name}: {over} values above float16's 65504 clamped (half-float output)")
                    if img is p.env.radiance and name != "radiance.exr":  # the mirror level: the same map
                        self._wait("radiance.exr")
                        _link_or_copy(tmp / "radiance.exr", tmp / name)
                        continue
                    started = self._maps.get(name)
                    if started is not None and started[0] == id(img):
                        continue  # already being written
                    write_exr(tmp / name, img, half=half, compression=p.meta.get("exr_compression", "zip"))
                if p.dfg is not None:
                    write_exr(tmp / "dfg.exr", p.dfg)
                self._write_json(p)
                p.timings_s["write"] = time.perf_counter() - t0
                write_json(tmp / "maps.json", products_manifest(p))  # inside the temporary: not visible yet
            finally:
                preview_error = preview.exception()  # waits: the directory is complete before it is published
            if preview_error is not None:
                raise preview_error
            for name in list(self._maps):
                self._wait(name)
            publish_dir(tmp, self.out, replace=self.overwrite)
        except BaseException:
            self.abort()
            raise
        return self.out

    def _wait(self, name: str) -> None:
        started = self._maps.get(name)
        if started is not None:
            started[1].result()  # re-raises the background write's error

    def _write_json(self, p: Products) -> None:
        write_json(self.tmp / "sh.json", {
            "order": sh.ORDER,
            "radiance": p.sh_radiance.tolist(),
            "irradiance_over_pi": p.sh_irradiance_over_pi.tolist(),
            "webxr": sh.webxr(p.sh_radiance),
            "webxr_convention": "radiance coefficients, RGB interleaved; multiply band l by A_l (pi, 2pi/3, pi/4) for irradiance",
            "window": p.meta.get("sh_window", {"kind": "none"}),
        })
        write_json(self.tmp / "lights.json", {
            "method": p.meta.get("lights_method", "threshold"),
            "lights": [L.to_json() for L in p.lights],
            "threshold_luminance": float(p.extraction.threshold),
            "notes": p.extraction.notes,
        })

    def abort(self) -> None:
        """Drop the unpublished directory (after the background work on it has stopped)."""
        for _, fut in self._maps.values():
            fut.exception()
        for job in (self._row, self._env[1] if self._env is not None else None):
            if job is not None:
                job.exception()
        shutil.rmtree(self.tmp, ignore_errors=True)


def write_products(p: Products, out: str | os.PathLike, overwrite: bool = False) -> Path:
    """Write every product into ``out`` atomically (a temporary sibling directory, then rename).

    An existing ``out`` is refused unless ``overwrite``; even then it is replaced only after the
    new directory is complete.
    """
    return ProductsWriter(out, overwrite).finish(p)


# ---------------------------------------------------------------- reading
def _file(root: Path, maps: dict, key: str, required: bool = True) -> Path | None:
    """The existing file that maps.json's ``key`` names (None if absent and not ``required``)."""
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


def read_equirect(path: Path, what: str = "equirect") -> np.ndarray:
    """A products map file: finite, H x 2H, negative values clamped to 0 (with a warning)."""
    img = read_exr(path, require_finite=True)
    h, w = img.shape[:2]
    if h < 2 or w != 2 * h:
        raise InputError(f"{path}: the {what} map must be H x 2H, got {h} x {w}")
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


def _load_sh(path: Path) -> np.ndarray:
    """sh.json's ``irradiance_over_pi``: (9, 3) in ``sh.ORDER``."""
    doc = _read_json(path)
    order = doc.get("order", sh.ORDER)
    if list(order) != sh.ORDER:
        raise InputError(f"{path}: unsupported SH order {order}")
    try:
        arr = np.asarray(doc.get("irradiance_over_pi"), dtype=np.float64)
    except (TypeError, ValueError):
        arr = np.zeros(0)
    if arr.shape != (9, 3) or not np.isfinite(arr).all():
        raise InputError(f"{path}: 'irradiance_over_pi' must be 9 x [r, g, b]")
    return arr


def _load_lights(path: Path) -> list[Light]:
    """lights.json's lights, brightest first (equal ones in reverse file order)."""
    items = _read_json(path).get("lights")
    if not isinstance(items, list):
        raise InputError(f"{path}: 'lights' must be a list")
    out = [Light.from_json(it, f"{path}: light {i}") for i, it in enumerate(items)]
    lum = [L.luminance for L in out]
    return [out[i] for i in np.argsort(lum, kind="stable")[::-1]]


def _exposure(obj) -> tuple[float, Response]:
    """maps.json's ``scene_exposure``: (display-linear value per unit scene radiance, camera response)."""
    # imported here, not above: processing.render imports this module
    from processing.render.imageio import Response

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


def _load_specular(root: Path, mpath: Path, spec_list, irr: np.ndarray) -> list[tuple[float, np.ndarray]]:
    """The specular levels, sorted by roughness."""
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
        levels.append((r, read_equirect(_file(root, {"file": lv["file"]}, "file"))))
    levels.sort(key=lambda t: t[0])
    if len({r for r, _ in levels}) != len(levels):
        raise InputError(f"{mpath}: duplicate specular roughness values")
    return levels


def load_products(products_dir: str | os.PathLike) -> Products:
    """Load and validate a products directory; raise InputError (one line) for anything wrong.

    Returns a ``Products`` with the fields that are set when loaded (see its docstring): the maps,
    the lights (brightest first), ``meta`` = maps.json, and the scene exposure where recorded.
    """
    root = Path(products_dir)
    if not root.is_dir():
        raise InputError(f"products directory not found: {root}")
    mpath = root / "maps.json"
    if not mpath.is_file():
        raise InputError(f"missing maps.json in {root}")
    maps = _read_json(mpath)
    if maps.get("format") != PRODUCTS_FORMAT:
        raise InputError(f"{mpath}: format is {maps.get('format')!r}, expected {PRODUCTS_FORMAT!r}")
    if maps.get("version") != PRODUCTS_VERSION:
        raise InputError(f"{mpath}: unsupported version {maps.get('version')!r}")
    radiance = _file(root, maps, "radiance", required=False)
    residual = _file(root, maps, "radiance_residual", required=False)
    irr = read_equirect(_file(root, maps, "irradiance"))
    levels = _load_specular(root, mpath, maps.get("specular"), irr)
    dpath = _file(root, maps, "dfg", required=False)
    dfg = read_exr(dpath, require_finite=True)[..., :2].copy() if dpath is not None else None
    spath = _file(root, maps, "sh", required=False)
    sh_irr = _load_sh(spath) if spath is not None else None
    lpath = _file(root, maps, "lights", required=False)
    lights = _load_lights(lpath) if lpath is not None else []
    exposure, response = (None, None)
    if maps.get("scene_exposure") is not None:
        exposure, response = _exposure(maps["scene_exposure"])
    return Products(irradiance=irr, specular=levels, dfg=dfg, sh_irradiance_over_pi=sh_irr, lights=lights, meta=maps,
                    root=root, radiance_path=radiance, residual_path=residual, exposure_scale=exposure,
                    response=response)
