"""Radiance ``.hdr`` (RGBE) copies of the maps, for tools that take no OpenEXR.

``radiance.hdr``, ``radiance_residual.hdr`` (the environment without the extracted lights, to pair
with lights.json's lights) and ``irradiance.hdr`` (E/pi), each the same equirect grid and values as
its EXR. RGBE keeps about 1% precision per channel (an 8-bit mantissa with a shared exponent) and
cannot hold negative values (the maps have none).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from processing.errors import InputError
from processing.formats.image_files import read_exr


def encode_hdr(img: np.ndarray) -> bytes:
    """A float RGB (H, W, 3) map as the bytes of a Radiance RGBE file (run-length encoded)."""
    import cv2

    a = np.asarray(img, dtype=np.float32)
    if a.ndim != 3 or a.shape[2] != 3 or not np.isfinite(a).all():
        raise InputError("a Radiance .hdr needs a finite RGB map")
    ok, buf = cv2.imencode(".hdr", np.ascontiguousarray(np.maximum(a, 0.0)[..., ::-1]))  # OpenCV's BGR order
    if not ok:
        raise InputError("OpenCV could not encode the map as Radiance .hdr")
    return buf.tobytes()


def export(products, out_dir: Path) -> list[Path]:
    """Write ``radiance.hdr``, ``radiance_residual.hdr`` (where the products have a residual) and
    ``irradiance.hdr`` into ``out_dir``; returns their paths."""
    maps = [("radiance.hdr", products.radiance_path), ("radiance_residual.hdr", products.residual_path)]
    written = []
    for name, src in maps:
        if src is not None:
            (out_dir / name).write_bytes(encode_hdr(read_exr(src)))
            written.append(out_dir / name)
    (out_dir / "irradiance.hdr").write_bytes(encode_hdr(products.irradiance))
    written.append(out_dir / "irradiance.hdr")
    return written
