"""Fixture generator for the render tests: small products directories and CPU reference maths.

Independent of the bake stage and of processing.render (only the shared equirect convention).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import OpenEXR

SH_ORDER = ["Y00", "Y1-1", "Y10", "Y11", "Y2-2", "Y2-1", "Y20", "Y21", "Y22"]


def dirs(h: int) -> np.ndarray:
    w = 2 * h
    th = (np.arange(h) + 0.5) / h * np.pi
    ph = ((np.arange(w) + 0.5) / w - 0.5) * 2 * np.pi
    st, ct = np.sin(th)[:, None], np.cos(th)[:, None]
    return np.stack([st * np.sin(ph)[None], np.broadcast_to(ct, (h, w)), -st * np.cos(ph)[None]], axis=-1)


def sh_basis(n: np.ndarray) -> np.ndarray:
    x, y, z = n[..., 0], n[..., 1], n[..., 2]
    return np.stack([np.full_like(x, 0.282095), 0.488603 * y, 0.488603 * z, 0.488603 * x, 1.092548 * x * y,
                     1.092548 * y * z, 0.315392 * (3 * z * z - 1), 1.092548 * x * z, 0.546274 * (x * x - y * y)], -1)


def save_exr(path: Path, img: np.ndarray) -> None:
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(hdr, {"RGB": np.ascontiguousarray(img, dtype=np.float32)}) as f:
        f.write(str(path))


def write_products(root: Path, *, irradiance: np.ndarray, specular: list[tuple[float, np.ndarray]],
                   radiance: np.ndarray | None = None, lights: list[dict] | None = None,
                   sh: np.ndarray | None = None, scene_exposure: dict | None = None) -> Path:
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    radiance = specular[0][1] if radiance is None else radiance
    save_exr(root / "radiance.exr", radiance)
    save_exr(root / "irradiance.exr", irradiance)
    levels = []
    for i, (r, img) in enumerate(specular):
        save_exr(root / f"specular_{i:03d}.exr", img)
        levels.append({"roughness": r, "file": f"specular_{i:03d}.exr"})
    maps = {"format": "lightrig-products", "version": 1, "radiance": "radiance.exr",
            "irradiance": "irradiance.exr", "specular": levels}
    if sh is not None:
        (root / "sh.json").write_text(json.dumps({"order": SH_ORDER, "radiance": (sh * 0).tolist(),
                                                  "irradiance_over_pi": sh.tolist()}))
        maps["sh"] = "sh.json"
    if lights is not None:
        (root / "lights.json").write_text(json.dumps({"lights": lights}))
        maps["lights"] = "lights.json"
    if scene_exposure is not None:
        maps["scene_exposure"] = scene_exposure
    (root / "maps.json").write_text(json.dumps(maps))
    return root


UNIT_EXPOSURE = {"exposure_us": 1_000_000, "gain": 1.0, "radiance_per_unit": 1.0}


def constant_products(root: Path, value: float = 0.5, h: int = 16, **kw) -> Path:
    img = np.full((h, 2 * h, 3), value, dtype=np.float32)
    return write_products(root, irradiance=img, specular=[(0.0, img), (1.0, img)], **kw)


def sun_products(root: Path, direction, sun_e: float = 10.0, radius_deg: float = 1.0, sky: float = 0.2,
                 h: int = 32, **kw) -> Path:
    """A constant sky plus one small disc light: the irradiance map is exact for that radiance
    (sky: E/pi = sky; the disc adds E_sun max(0, n.l) / pi, its small-disc approximation)."""
    d = dirs(h)
    l = np.asarray(direction, float)
    l /= np.linalg.norm(l)
    irr = sky + sun_e * np.clip(d @ l, 0, None)[..., None] / np.pi * np.ones(3)
    sa = 2 * np.pi * (1 - math.cos(math.radians(radius_deg)))
    rad = np.full((h, 2 * h, 3), sky)
    lights = [{"direction": l.tolist(), "irradiance": [sun_e] * 3, "solid_angle": sa,
               "angular_radius_deg": radius_deg, "clipped": False}]
    return write_products(root, irradiance=irr, specular=[(0.0, rad), (1.0, rad)], lights=lights, **kw)


def camera_rays(c2w: np.ndarray, w: int, h: int, fov_y_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """World ray origin and unit directions per pixel (OpenCV pinhole, pixel centres at integers)."""
    f = (h / 2) / math.tan(math.radians(fov_y_deg) / 2)
    x, y = np.meshgrid(np.arange(w) - (w - 1) / 2, np.arange(h) - (h - 1) / 2)
    dc = np.stack([x / f, y / f, np.ones_like(x)], axis=-1)
    dw = dc @ c2w[:3, :3].T
    dw /= np.linalg.norm(dw, axis=-1, keepdims=True)
    return c2w[:3, 3], dw


def ray_sphere(o: np.ndarray, d: np.ndarray, c, r: float) -> np.ndarray:
    """Distance to the first hit of rays o + t d (d unit) with a sphere; inf where missed."""
    oc = o - np.asarray(c, float)
    b = (d * oc).sum(-1)
    disc = b * b - ((oc * oc).sum(-1) - r * r)
    t = -b - np.sqrt(np.maximum(disc, 0))
    return np.where((disc > 0) & (t > 0), t, np.inf)
