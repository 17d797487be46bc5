"""glTF 2.0 export: the environment as an ``EXT_lights_image_based`` light, the extracted lights as
``KHR_lights_punctual`` directional lights, and the take's scene camera.

Writes ``lightrig.gltf`` (JSON; no buffers: nothing here needs a .bin) beside its images, one PNG
per cube face and mip level, ``ibl_m<k>_<face>.png`` with face in ``px nx py ny pz nz``.

Conventions (docs/interop.md has the same text for users):

* Frames. lightrig's world axes are glTF's axes unchanged (both right-handed, +Y up, metres):
  an asset's front (glTF +Z) faces lightrig's +Z, opposite lightrig's forward (-Z). No root transform.
* Image-based light (EXT_lights_image_based, KhronosGroup/glTF extensions/2.0/Vendor; its one
  reader is Babylon.js's glTF loader, whose behaviour fixes what the text leaves open):

  - the environment is the products' residual (``radiance_residual.exr``: the map without the
    extracted lights) wherever the products have lights and a residual, prefiltered here with
    lightrig's own GGX prefilter (``processing.bake.specular``) and projected onto SH9; the
    punctual lights then add the rest, so the sun is counted once. Products without a residual
    (older ones, median-cut lights) export their own levels and ``sh.json``, which hold the whole
    map: their punctual lights go to a second, non-default scene, so a viewer lights with them once.
  - ``specularImages[k]``: mip k is roughness k / (n - 1) (the spec: mips "evenly map to roughness
    values from 0 to 1"), faces N0 >> k, N0 = ``specularImageSize``, a power of two.
  - faces in the spec's order +X, -X, +Y, -Y, +Z, -Z. Face f's texel (PNG row r from the top,
    column c from the left, size N) has the OpenGL cube coordinates s = (2c + 1) / N - 1 and
    t = 1 - (2r + 1) / N (each image "flipped" from OpenGL's row order, as the spec says and
    Babylon.js loads them: image rows bottom-up), addressing the cube direction c of the OpenGL
    major-axis table (``processing.sphere.cubemap``). Cube maps are addressed left-handed: a
    right-handed glTF scene looks up direction d = (x, y, z) at c = (x, y, -z) (Babylon.js with a
    right-handed scene). Texel c therefore holds the radiance arriving from world direction
    (c_x, c_y, -c_z): the mirror is in the images, and ``rotation`` stays [0, 0, 0, 1]. (Babylon.js's
    default left-handed scene turns the glTF nodes half a turn about +Y, by its loader's root node,
    but not the environment: there the environment appears turned by 180 degrees about +Y.)
  - pixels are RGBD-encoded 8-bit RGBA PNGs, as the spec defines for 4-channel PNGs and
    Babylon.js implements them (``toRGBD``/``fromRGBD``): D = clamp(floor(max(255 / m, 1)) / 255,
    0, 1) with m = max(R, G, B, 1e-7); rgb = clamp((v D)^(1 / 2.2), 0, 1); stored rounded to
    8 bits, alpha = D. Decoded value = rgb^2.2 / alpha: scene-linear radiance divided by
    ``intensity``.
  - ``intensity`` k = (largest radiance over every face and mip) / 255, so nothing clips; the
    radiance is stored divided by k and the reader multiplies back (the spec's "brightness
    multiplier"; Babylon.js scales both the cube and the SH by it).
  - ``irradianceCoefficients`` (9 x [r, g, b], order l00 l1-1 l10 l11 l2-2 l2-1 l20 l21 l22) are
    SH coefficients of the irradiance E, not E / pi (Babylon.js divides by pi on loading: its
    ``convertIrradianceToLambertianRadiance``), in the real basis with the Condon-Shortley phase
    (Y1-1 = -0.488603 y, Y11 = -0.488603 x, Y2-1 = -1.092548 yz, Y21 = -1.092548 xz) evaluated
    on the cube direction c. From lightrig's E / pi coefficients a (no phase, world axes):
    coefficient = pi * a * s / k with s = (+1, -1, -1, -1, +1, +1, +1, +1, +1): band 1 changes
    sign (the phase on y and x, the mirror on z), band 2 does not (phase and mirror cancel on yz
    and xz).
* Directional lights (KHR_lights_punctual): one node per light whose rotation turns the node's -Z
  onto the direction the light travels (minus lights.json's ``direction``, which points to the
  light). ``color`` = irradiance / its largest component, ``intensity`` = that largest component,
  so color x intensity is the light's RGB irradiance and its Rec. 709 luminance (0.2126, 0.7152,
  0.0722) the illuminance in lux. Units: the products' radiance already includes the take's
  absolute calibration (``radiance_per_unit``, applied in the HDR merge); one scene radiance unit
  is taken as 1 cd/m^2, so one unit of irradiance luminance is 1 lux.
* Camera: maps.json's ``scene_camera`` (OpenCV axes: x right, y down, z forward) as a perspective
  camera node: glTF cameras look along local -Z with +Y up, so the node's rotation is the
  camera-to-world rotation times diag(1, -1, -1); yfov = 2 atan(height / (2 fy)), aspectRatio =
  (width / fx) / (height / fy) (width / height for square pixels), znear 0.01 m, zfar 1000 m. An
  off-centre principal point cannot be expressed in glTF: it is noted in the camera's extras.
"""
from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from processing.errors import InputError
from processing.export.camera import KEYS, scene_camera
from processing.sphere.colour import LUMA  # Rec. 709

log = logging.getLogger(__name__)

GLTF_NAME = "lightrig.gltf"
FACE_NAMES = ("px", "nx", "py", "ny", "pz", "nz")
RGBD_RANGE = 255.0  # Babylon.js's rgbdMaxRange: the largest value a pixel can encode
RGBD_GAMMA = 2.2  # Babylon.js's toGammaSpace / toLinearSpace exponent
RGBD_EPSILON = 1e-7  # Babylon.js's maxEps floor
LOWEST_MIP = 16  # the spec's suggested size of the roughest mip
MAX_FACE = 2048
ZNEAR, ZFAR = 0.01, 1000.0
# Lightrig's E/pi SH (no phase, world axes) -> the extension's (Condon-Shortley phase, cube axes c = (x, y, -z)).
SH_SIGN = np.array([1.0, -1.0, -1.0, -1.0, 1.0, 1.0, 1.0, 1.0, 1.0])


@dataclass
class Environment:
    """The image-based light's content: equirect levels at the mips' roughness values and SH9 of E/pi."""

    levels: list[tuple[float, np.ndarray]]  # (roughness of mip k, float32 equirect), k = 0 .. n-1
    sh_over_pi: np.ndarray  # (9, 3) lightrig's basis, world axes
    is_residual: bool  # without the extracted lights (else the whole map, lights included)
    source: str  # what it was made from, for the file's extras


# ------------------------------------------------------------------------------ the environment
def mip_roughness(n: int) -> list[float]:
    """The roughness of each of n mips: evenly from 0 to 1 (EXT_lights_image_based)."""
    return [k / (n - 1) for k in range(n)]


def environment(products) -> Environment:
    """The residual environment where the products have lights and a residual, else the products' own maps."""
    residual = getattr(products, "residual_path", None)
    if residual is not None and products.lights:
        return _residual_environment(products, Path(residual), max(len(products.specular), 2))
    return _products_environment(products)


def _residual_environment(products, path: Path, n: int) -> Environment:
    """Prefilter and project the residual map (the products' levels and SH contain the lights)."""
    from processing.bake import lights as lights_mod
    from processing.bake import specular
    from processing.formats.image_files import read_exr
    from processing.sphere import envmap, sh

    env = envmap.from_array(read_exr(path, require_finite=True), str(path))
    ex = lights_mod.no_lights(env, "the residual: the lights were taken out already")
    meta = products.meta or {}
    method = meta.get("specular_method", "ggx")
    max_h = max(int(img.shape[0]) for _, img in products.specular)
    levels = [(r, specular.capped_level(env, ex, r, max_h, method)) for r in mip_roughness(n)]
    coeffs = sh.project(env.radiance)
    win = meta.get("sh_window") if isinstance(meta.get("sh_window"), dict) else {}
    kind = win.get("kind", "none")
    if kind == "auto":  # the weakest window the residual's own coefficients need
        window = sh.auto_window(coeffs)[0]
    elif kind in ("none", "hanning"):  # the products' window
        window = sh.window(kind, float(win.get("strength") or 1.0))
    else:
        raise InputError(f"maps.json: unknown sh_window kind {kind!r}")
    return Environment(levels, sh.irradiance_over_pi(coeffs, window), True, path.name)


def _products_environment(products) -> Environment:
    """The products' specular levels (interpolated to evenly spaced roughness) and sh.json."""
    from processing.sphere import sh

    levels = sorted(products.specular, key=lambda t: t[0])
    if levels[0][0] > 0.0:
        # The mirror (roughness 0) is the radiance map itself.
        if products.radiance_path is None:
            raise InputError("the products have neither a roughness-0 level nor a radiance map: no mirror mip can be made")
        from processing.formats.image_files import read_exr

        levels.insert(0, (0.0, read_exr(products.radiance_path, require_finite=True)))
    if levels[-1][0] < 1.0:
        levels.append((1.0, products.irradiance))  # the roughness-1 GGX level is E/pi exactly
    chosen = [_bracket(levels, r) for r in mip_roughness(len(levels))]
    a = products.sh_irradiance_over_pi
    if a is None:
        a = sh.project(products.irradiance)  # E/pi projected directly: its SH is the E/pi coefficients
    return Environment(chosen, np.asarray(a, dtype=np.float64), False, "the products' specular levels and sh.json")


def _bracket(levels: list[tuple[float, np.ndarray]], r: float):
    """The level at roughness r: an existing one, or the two around it with their weights."""
    rs = np.array([lv[0] for lv in levels])
    i = int(np.argmin(np.abs(rs - r)))
    if abs(rs[i] - r) < 1e-6:
        return (r, levels[i][1])
    hi = int(np.searchsorted(rs, r))
    w = (r - rs[hi - 1]) / (rs[hi] - rs[hi - 1])
    return (r, (levels[hi - 1][1], levels[hi][1], float(w)))


# ------------------------------------------------------------------------------ cube faces
def face_size(mirror_height: int, n_mips: int) -> int:
    """specularImageSize: a power of two, about the mirror level's resolution, and large enough
    that the roughest mip keeps ``LOWEST_MIP`` texels a side (at most ``MAX_FACE``)."""
    size = 1 << max(int(math.ceil(math.log2(max(mirror_height / 2.0, 1.0)))), 0)
    size = min(max(size, LOWEST_MIP << (n_mips - 1)), MAX_FACE)
    if size >> (n_mips - 1) < 1:
        raise InputError(f"{n_mips} specular levels need faces over {MAX_FACE} texels; export fewer levels")
    return size


def supersample(h: int, n: int) -> int:
    """Sub-samples a side per texel: two per source pixel across (a texel spans h / 2n pixels), 1 to 8."""
    return int(np.clip(math.ceil(h / n), 1, 8))


def cube_faces(img: np.ndarray, n: int) -> np.ndarray:
    """Faces (6, n, n, 3) of an equirect map in the extension's layout (module docstring).

    Each texel is the solid-angle weighted mean of ``supersample(h, n)``^2 bilinear sub-samples
    (``cubemap.from_equirect``), which gives the OpenGL table on world directions with row 0 at t = -1; the
    extension's texel (r, c) of face f holds world direction mirror_z(table(f, s_c, -t_r)), which
    is a permutation of those texels: +-X turned by 180 degrees in place, +-Y unchanged, +Z and -Z
    exchanged and turned by 180 degrees.
    """
    from processing.sphere import cubemap

    gl = cubemap.from_equirect(img, n, supersample(img.shape[0], n))
    turn = (slice(None, None, -1), slice(None, None, -1))
    return np.stack([gl[0][turn], gl[1][turn], gl[2], gl[3], gl[5][turn], gl[4][turn]]).astype(np.float32)


def _mip_faces(level, n: int) -> np.ndarray:
    if isinstance(level, tuple):  # two levels and the weight of the second
        a, b, w = level
        return ((1.0 - w) * cube_faces(a, n) + w * cube_faces(b, n)).astype(np.float32)
    return cube_faces(level, n)


# ------------------------------------------------------------------------------ RGBD
def rgbd_encode(rgb: np.ndarray) -> np.ndarray:
    """8-bit RGBA (..., 4) of linear RGB (..., 3): Babylon.js's toRGBD, rounded to 8 bits."""
    v = np.maximum(np.asarray(rgb, dtype=np.float64), 0.0)
    m = np.maximum(v.max(axis=-1, keepdims=True), RGBD_EPSILON)
    d = np.clip(np.floor(np.maximum(RGBD_RANGE / m, 1.0)) / 255.0, 0.0, 1.0)
    g = np.clip((v * d) ** (1.0 / RGBD_GAMMA), 0.0, 1.0)
    return np.rint(np.concatenate([g, d], axis=-1) * 255.0).astype(np.uint8)


def _write_png(path: Path, rgba: np.ndarray) -> None:
    import cv2

    ok, data = cv2.imencode(".png", np.ascontiguousarray(rgba[..., [2, 1, 0, 3]]))  # OpenCV writes BGRA
    if not ok:
        raise InputError(f"{path}: PNG encoding failed")
    path.write_bytes(data.tobytes())


# ------------------------------------------------------------------------------ SH
def irradiance_coefficients(sh_over_pi: np.ndarray) -> np.ndarray:
    """The extension's coefficients (9, 3) of E in its basis, from lightrig's E/pi coefficients."""
    return np.pi * np.asarray(sh_over_pi, dtype=np.float64) * SH_SIGN[:, None]


# ------------------------------------------------------------------------------ nodes
def quaternion(r: np.ndarray) -> list[float]:
    """Unit quaternion [x, y, z, w] (glTF's order, w >= 0) of a rotation matrix (Shepperd's method)."""
    m = np.asarray(r, dtype=np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] >= m[1, 1] and m[0, 0] >= m[2, 2]:
        s = 2.0 * math.sqrt(max(1.0 + m[0, 0] - m[1, 1] - m[2, 2], 0.0))
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] >= m[2, 2]:
        s = 2.0 * math.sqrt(max(1.0 + m[1, 1] - m[0, 0] - m[2, 2], 0.0))
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(max(1.0 + m[2, 2] - m[0, 0] - m[1, 1], 0.0))
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.array(q) / np.linalg.norm(q)
    return (q if q[3] >= 0 else -q).tolist()


def light_rotation(direction) -> list[float]:
    """The shortest rotation taking the node's -Z onto the light's travel, minus ``direction``."""
    t = -np.asarray(direction, dtype=np.float64)
    t /= np.linalg.norm(t)
    # q = [a x t, 1 + a . t] normalised, a = (0, 0, -1)
    w = 1.0 - t[2]
    if w < 1e-12:  # travelling along +Z: half a turn about Y
        return [0.0, 1.0, 0.0, 0.0]
    q = np.array([t[1], -t[0], 0.0, w])
    return (q / np.linalg.norm(q)).tolist()


def _light(light, index: int) -> dict:
    e = np.asarray(light.irradiance, dtype=np.float64)
    peak = float(e.max())
    colour = (e / peak).tolist() if peak > 0 else [1.0, 1.0, 1.0]
    return {
        "name": f"light_{index:02d}",
        "type": "directional",
        "color": colour,
        "intensity": max(peak, 0.0),
        "extras": {"illuminance_lux": float(e @ LUMA), "irradiance_rgb": e.tolist(),
                   "solid_angle_sr": float(light.solid_angle), "angular_radius_deg": float(light.angular_radius_deg)},
    }


def _scene_camera(meta: dict):
    """(camera, node) dicts from maps.json's scene_camera, or None where there is none."""
    found = scene_camera(meta)
    if found is None:
        return None
    vals, m = found
    fx, fy, cx, cy, w, h = (vals[k] for k in KEYS)
    r = m[:3, :3]
    u, _, vt = np.linalg.svd(r)
    r_gl = (u @ vt) @ np.diag([1.0, -1.0, -1.0])  # OpenCV (y down, z forward) -> glTF (y up, looking -z)
    extras = {"opencv_intrinsics": dict(vals)}
    off = (cx - (w - 1) / 2.0, cy - (h - 1) / 2.0)
    if max(abs(off[0]), abs(off[1])) > 0.5:
        extras["principal_point_offset_px"] = list(off)
        extras["note"] = "glTF cameras have no principal point: the image centre is assumed; crop or shift to match"
        log.info("scene camera: principal point %.1f, %.1f px off centre; glTF cannot express it", *off)
    camera = {"name": "scene_camera", "type": "perspective", "extras": extras,
              "perspective": {"yfov": 2.0 * math.atan(h / (2.0 * fy)), "aspectRatio": (w / fx) / (h / fy),
                              "znear": ZNEAR, "zfar": ZFAR}}
    node = {"name": "scene_camera", "camera": 0, "rotation": quaternion(r_gl), "translation": m[:3, 3].tolist()}
    return camera, node


# ------------------------------------------------------------------------------ the file
def _version() -> str:
    from importlib import metadata

    try:
        return metadata.version("lightrig")
    except metadata.PackageNotFoundError:  # run from a source tree that was never installed
        return "(source tree)"


def _ibl(env: Environment, out_dir: Path) -> tuple[dict, list[dict], list[Path]]:
    """The EXT_lights_image_based light, its images and the PNGs written."""
    n_mips = len(env.levels)
    n0 = face_size(int(env.levels[0][1].shape[0]), n_mips)  # mip 0 is a map, never a blend (roughness 0 exists)
    faces = [_mip_faces(level, n0 >> k) for k, (_, level) in enumerate(env.levels)]
    peak = max(float(f.max()) for f in faces)
    k_scale = peak * (1.0 + 1e-6) / RGBD_RANGE if peak > 0 else 1.0  # a hair over: float rounding never clips
    images, paths, mips = [], [], []
    for k, f in enumerate(faces):
        rgba = rgbd_encode(f / k_scale)
        row = []
        for i, name in enumerate(FACE_NAMES):
            path = out_dir / f"ibl_m{k}_{name}.png"
            _write_png(path, rgba[i])
            row.append(len(images))
            images.append({"uri": path.name, "mimeType": "image/png", "name": path.stem})
            paths.append(path)
        mips.append(row)
    light = {
        "name": "environment",
        "intensity": k_scale,
        "rotation": [0.0, 0.0, 0.0, 1.0],
        "irradianceCoefficients": (irradiance_coefficients(env.sh_over_pi) / k_scale).tolist(),
        "specularImageSize": n0,
        "specularImages": mips,
        "extras": {"source": env.source, "contains_extracted_lights": not env.is_residual,
                   "mip_roughness": [r for r, _ in env.levels], "encoding": "RGBD (Babylon.js toRGBD, gamma 2.2, range 255)"},
    }
    return light, images, paths


def export(products, out_dir: Path) -> list[Path]:
    """Write ``lightrig.gltf`` and its cube-face PNGs into ``out_dir``; return the paths written.

    Parameters
    ----------
    products : processing.bake.baker.Products
        Loaded products (``load_products``): the specular levels, sh.json, lights, the residual map
        where there is one, and maps.json (``scene_camera``).
    out_dir : pathlib.Path
        An existing, empty directory.

    Raises
    ------
    InputError
        The scene camera is malformed, or the levels cannot make a mip chain.
    """
    out_dir = Path(out_dir)
    env = environment(products)
    ibl, images, paths = _ibl(env, out_dir)
    nodes, cameras = [], []
    cam = _scene_camera(products.meta or {})
    if cam is not None:
        cameras.append(cam[0])
        nodes.append(cam[1])
    main_nodes = list(range(len(nodes)))
    light_nodes = []
    for i, light in enumerate(products.lights):
        light_nodes.append(len(nodes))
        nodes.append({"name": f"light_{i:02d}", "rotation": light_rotation(light.direction),
                      "extensions": {"KHR_lights_punctual": {"light": i}}})
    scenes = [{"name": "lightrig", "extensions": {"EXT_lights_image_based": {"light": 0}}}]
    if main_nodes or (light_nodes and env.is_residual):  # glTF forbids an empty list
        scenes[0]["nodes"] = main_nodes + (light_nodes if env.is_residual else [])
    if light_nodes and not env.is_residual:
        # The image-based light already holds these lights: in the default scene they would count twice.
        log.warning("%s: no residual map; the %d directional lights go to a second scene (the IBL already has them)",
                    products.root, len(light_nodes))
        scenes.append({"name": "extracted lights (already in the image-based light)", "nodes": light_nodes})
    doc = {
        "asset": {"version": "2.0", "generator": f"lightrig {_version()} (processing.export.gltf)"},
        "extensionsUsed": ["EXT_lights_image_based"] + (["KHR_lights_punctual"] if light_nodes else []),
        "extensions": {"EXT_lights_image_based": {"lights": [ibl]}},
        "scene": 0,
        "scenes": scenes,
        "images": images,
        "extras": {"lightrig": {"world": "glTF axes = lightrig world axes (right-handed, +Y up, metres; lightrig forward = -Z)",
                                "units": "1 scene radiance unit = 1 cd/m^2; light intensities in lux",
                                "docs": "docs/interop.md (glTF)"}},
    }
    if nodes:
        doc["nodes"] = nodes
    if cameras:
        doc["cameras"] = cameras
    if light_nodes:
        doc["extensions"]["KHR_lights_punctual"] = {"lights": [_light(L, i) for i, L in enumerate(products.lights)]}
    path = out_dir / GLTF_NAME
    path.write_text(json.dumps(doc, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    return [path, *paths]
