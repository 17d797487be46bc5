"""Diffuse products: the irradiance map (stores E/pi) and SH9.

Irradiance E(n) = integral L(l) max(0, n . l) dl. The map is computed as the extracted lights'
exact pixel sums plus the residual's exact cosine integral on a coarser grid (the residual is smooth
once the hot spots are out, and the cosine kernel is wide), so it matches a brute-force integral of
the full-resolution map to well under 1% at a small fraction of its cost.
"""
from __future__ import annotations

import numpy as np

from processing.bake.lights import Extraction, irradiance_from_pixels
from processing.sphere import equirect, zonal


def irradiance_map(ex: Extraction, out_h: int = 64, work_h: int = 32, max_light_pixels: int = 1024) -> np.ndarray:
    """E/pi on an out_h x 2 out_h equirect grid (float32, RGB)."""
    src_h = ex.residual.shape[0]
    wh = work_h
    if src_h >= work_h:
        res = equirect.resample_area(ex.residual, wh)
    else:
        # A map coarser than the work grid: its pixels are point samples, deposited on the grid.
        d = equirect.directions(src_h).reshape(-1, 3)
        flux = ex.residual.reshape(-1, 3).astype(np.float64) * equirect.solid_angle(src_h).reshape(-1, 1)
        res = equirect.splat(d, flux, wh)
    spec, _ = zonal.kernel_spectrum(("cos",), wh, wh, 2 * wh, zonal.cosine_kernel)
    e_res = zonal.convolve(res, spec, wh)
    e = equirect.upsample(np.maximum(e_res, 0.0).astype(np.float32), out_h).astype(np.float64)
    d = equirect.directions(out_h).reshape(-1, 3)
    e += irradiance_from_pixels(ex.pixels.compact(max_light_pixels), d).reshape(out_h, 2 * out_h, 3)
    return (np.maximum(e, 0.0) / np.pi).astype(np.float32)
