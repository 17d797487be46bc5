"""HDR merge of an exposure bracket with a known camera response (maximum likelihood).

For a shot-noise-limited sensor the maximum-likelihood radiance from samples x_i (linearised
through the inverse response) at exposures t_i and gains g_i is

    L = sum_i x_i / g_i / sum_i t_i          over the unsaturated, non-black samples

(Granados et al. 2010; Hasinoff et al. 2010), which weights long exposures by their larger photon
counts instead of a hat function. A pixel saturated in every frame gets the physical lower bound
(saturation over the shortest exposure) and is flagged in the clipped mask, never darkened; a pixel
black in every frame gets half the detection threshold of the longest exposure.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from processing.errors import InputError


@dataclass
class Merged:
    radiance: np.ndarray  # (H, W, 3) float32, scene-linear (radiance_per_unit units)
    clipped: np.ndarray  # (H, W) bool: saturated in every frame in some channel
    black: np.ndarray  # (H, W) bool: below the first code in every frame in some channel


def _check(images: list[np.ndarray], exposures_s: np.ndarray, gains: np.ndarray) -> int:
    if len(images) == 0:
        raise InputError("no frames to merge")
    if len(exposures_s) != len(images) or len(gains) != len(images):
        raise InputError("need one exposure time and gain per frame")
    shapes = {im.shape for im in images}
    if len(shapes) != 1:
        raise InputError(f"frames differ in size: {sorted(shapes)}")
    if not (np.isfinite(exposures_s).all() and (exposures_s > 0).all()):
        raise InputError("exposure times must be positive")
    if not (np.isfinite(gains).all() and (gains > 0).all()):
        raise InputError("gains must be positive")
    dt = images[0].dtype
    if dt == np.uint8:
        return 8
    if dt == np.uint16:
        return 16
    raise InputError(f"frames must be 8- or 16-bit integers, got {dt}")


def merge(
    images: list[np.ndarray],
    exposures_s,
    gains=None,
    inverse: np.ndarray | None = None,
    radiance_per_unit: float = 1.0,
    saturation_margin: int = 3,
) -> Merged:
    """Merge frames (each H x W x 3, uint8 or uint16) into radiance.

    Parameters
    ----------
    exposures_s : exposure time of each frame in seconds.
    gains : analogue gain multiplier of each frame (default 1).
    inverse : (3, 2**bits) inverse response table (``processing.response.inverse_table``).
    radiance_per_unit : absolute calibration: radiance of a normalised value of 1 at 1 s, gain 1.
    saturation_margin : codes within this margin of the top are treated as saturated.
    """
    t = np.asarray(exposures_s, dtype=np.float64).reshape(-1)
    g = np.ones_like(t) if gains is None else np.asarray(gains, dtype=np.float64).reshape(-1)
    bits = _check(images, t, g)
    top = (1 << bits) - 1
    if inverse is None:
        from processing.response import inverse_table

        inverse = inverse_table(None, bits)
    inverse = np.asarray(inverse, dtype=np.float64)
    if inverse.shape != (3, top + 1):
        raise InputError(f"inverse response must be 3 x {top + 1}")
    hi = top - saturation_margin
    shape = images[0].shape
    num = np.zeros(shape, dtype=np.float64)
    den = np.zeros(shape, dtype=np.float64)
    sat_all = np.ones(shape, dtype=bool)
    black_all = np.ones(shape, dtype=bool)
    lut = inverse.astype(np.float32)
    for im, ti, gi in zip(images, t, g):
        for c in range(3):
            code = im[..., c]
            ok = (code > 0) & (code <= hi)
            x = lut[c][code]
            num[..., c] += np.where(ok, x / gi, 0.0)
            den[..., c] += np.where(ok, ti, 0.0)
            sat_all[..., c] &= code > hi
            black_all[..., c] &= code == 0
    rad = np.divide(num, den, out=np.zeros_like(num), where=den > 0)
    # Saturated everywhere: at least the saturation level over the shortest exposure.
    i_min = int(np.argmin(t * g))
    bound = inverse[:, hi][None, None, :] / (t[i_min] * g[i_min])
    rad = np.where(sat_all, bound, rad)
    # Black everywhere: half the smallest detectable signal of the longest exposure.
    i_max = int(np.argmax(t * g))
    floor = 0.5 * inverse[:, 1][None, None, :] / (t[i_max] * g[i_max])
    rad = np.where(black_all, floor, rad)
    rad *= float(radiance_per_unit)
    if not np.isfinite(rad).all():
        raise InputError("merge produced non-finite radiance (check exposures and response)")
    return Merged(rad.astype(np.float32), sat_all.any(axis=2), black_all.any(axis=2))
