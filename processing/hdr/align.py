"""Alignment of handheld brackets by median threshold bitmaps (translation only).

Ward, "Fast, robust image registration for compositing high dynamic range photographs from
hand-held exposures" (Journal of Graphics Tools 8(2), 2003). Each frame is reduced to grey and
thresholded at its own median: the bitmaps of differently exposed frames of one scene agree, whatever
the camera response, except near the median, where noise decides; those pixels are excluded. The
shift is found coarse to fine on an image pyramid, testing the 9 neighbouring offsets at each level
and keeping the one with the fewest disagreeing pixels.

Shifts are integer pixels ``(dx, dy)``: the aligned frame is ``aligned[y, x] = frame[y - dy, x - dx]``,
edges repeated. Rotation is not modelled (a handheld bracket shot quickly is mostly a translation).
"""
from __future__ import annotations

import logging
import math

import numpy as np

from processing.errors import InputError

log = logging.getLogger(__name__)


def _grey(img: np.ndarray) -> np.ndarray:
    """8-bit-range grey (float32) from RGB codes, Ward's luminance weights (54, 183, 19) / 256."""
    x = np.asarray(img, dtype=np.float32)
    if x.ndim == 3:
        x = x[..., 0] * (54 / 256) + x[..., 1] * (183 / 256) + x[..., 2] * (19 / 256)
    if img.dtype == np.uint16:
        x = x * (255.0 / 65535.0)
    return x


def threshold_bitmaps(grey: np.ndarray, exclusion: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """(bitmap, keep): above the median, and not within ``exclusion`` (8-bit grey levels) of it."""
    med = float(np.median(grey))
    return grey > med, np.abs(grey - med) > exclusion


def _half(x: np.ndarray) -> np.ndarray:
    import cv2

    h, w = x.shape
    return cv2.resize(x, (max(1, w // 2), max(1, h // 2)), interpolation=cv2.INTER_AREA)


def _shift2d(a: np.ndarray, dx: int, dy: int, fill) -> np.ndarray:
    """Translate a 2-D array by (dx, dy), filling the uncovered border with ``fill``."""
    out = np.full_like(a, fill)
    h, w = a.shape
    ys, yd = (slice(0, h - dy), slice(dy, h)) if dy >= 0 else (slice(-dy, h), slice(0, h + dy))
    xs, xd = (slice(0, w - dx), slice(dx, w)) if dx >= 0 else (slice(-dx, w), slice(0, w + dx))
    out[yd, xd] = a[ys, xs]
    return out


def _cost(ref_b, ref_k, b, k, dx, dy) -> int:
    sb = _shift2d(b, dx, dy, False)
    sk = _shift2d(k, dx, dy, False)  # pixels shifted in from outside never count
    return int(np.count_nonzero((ref_b ^ sb) & ref_k & sk))


def estimate_shift(reference: np.ndarray, frame: np.ndarray, max_shift: int = 32,
                   exclusion: float = 4.0) -> tuple[int, int]:
    """Integer (dx, dy) that moves ``frame`` onto ``reference`` (both RGB or grey codes)."""
    if reference.shape[:2] != frame.shape[:2]:
        raise InputError(f"cannot align frames of different sizes: {reference.shape[:2]} and {frame.shape[:2]}")
    if not (isinstance(max_shift, int) and max_shift >= 1):
        raise InputError(f"max_shift must be a positive integer, got {max_shift}")
    levels = max(0, int(math.ceil(math.log2(max_shift))))
    a, b = _grey(reference), _grey(frame)
    pyr = [(a, b)]
    for _ in range(levels):
        a, b = _half(a), _half(b)
        if min(a.shape) < 8:
            break
        pyr.append((a, b))
    dx = dy = 0
    for level, (ga, gb) in enumerate(reversed(pyr)):
        if level:
            dx, dy = 2 * dx, 2 * dy
        ra, ka = threshold_bitmaps(ga, exclusion)
        rb, kb = threshold_bitmaps(gb, exclusion)
        best = None
        for oy in (-1, 0, 1):
            for ox in (-1, 0, 1):
                c = _cost(ra, ka, rb, kb, dx + ox, dy + oy)
                if best is None or c < best[0]:
                    best = (c, dx + ox, dy + oy)
        _, dx, dy = best
    return int(dx), int(dy)


def apply_shift(img: np.ndarray, dx: int, dy: int) -> np.ndarray:
    """Translate an image by integer (dx, dy), repeating the edge rows and columns."""
    if dx == 0 and dy == 0:
        return img
    h, w = img.shape[:2]
    ys = np.clip(np.arange(h) - dy, 0, h - 1)
    xs = np.clip(np.arange(w) - dx, 0, w - 1)
    return np.ascontiguousarray(img[ys][:, xs])


def align_bracket(images: list[np.ndarray], exposures_s=None, max_shift: int = 32,
                  exclusion: float = 4.0) -> tuple[list[np.ndarray], list[tuple[int, int]]]:
    """Align every frame to the middle exposure (the middle frame when no exposures are given).

    Returns the aligned frames and the (dx, dy) applied to each. Each frame is matched to its
    neighbour towards the reference and the shifts are chained, so frames far apart in exposure
    (whose bitmaps share less) are never compared directly.
    """
    n = len(images)
    if n == 0:
        raise InputError("no frames to align")
    order = list(range(n)) if exposures_s is None else [int(i) for i in np.argsort(np.asarray(exposures_s), kind="stable")]
    mid = n // 2
    shifts: dict[int, tuple[int, int]] = {order[mid]: (0, 0)}
    for direction in (-1, 1):
        k = mid + direction
        while 0 <= k < n:
            prev = order[k - direction]
            dx, dy = estimate_shift(images[prev], images[order[k]], max_shift, exclusion)
            px, py = shifts[prev]
            shifts[order[k]] = (px + dx, py + dy)
            k += direction
    out = [apply_shift(im, *shifts[i]) for i, im in enumerate(images)]
    result = [shifts[i] for i in range(n)]
    log.info("alignment shifts (dx, dy): %s", result)
    return out, result
