"""The merge's numpy path (16-bit frames without numba), and the bounds both fallback paths give
the samples with no usable code.

The radiance is the maximum-likelihood ``sum x / g / sum t`` of ``processing.hdr.merge`` (Granados
et al. 2010), gathered from per-frame tables of 2**bits entries. A sample with no usable code gets
what the compiled kernel gives it in its own pass: the largest clipped value over its exposure x
gain (a lower bound: the radiance is at least that), or, black in every frame, half the first code's
value over the longest exposure x gain (the middle of the interval it lies in).
"""
from __future__ import annotations

import numpy as np

from processing.errors import InputError


def accumulate(images, t, g, inv, lo, hi):
    """Merge frames of any depth with numpy gathers.

    Parameters
    ----------
    images : frames (H, W, 3) of codes.
    t, g : exposure times (s) and gains of the frames.
    inv : (3, 2**bits) inverse response.
    lo, hi : the usable codes.

    Returns
    -------
    rad, idx
        Radiance (H, W, 3) float32, 0 where unmeasured, and the flat (pixel, channel) indices of
        the samples with no usable code.
    """
    shape = images[0].shape
    num = np.zeros(shape, np.float32)
    den = np.zeros(shape, np.float32)
    n = inv.shape[1]
    usable = (np.arange(n) >= lo) & (np.arange(n) <= hi)
    for im, ti, gi in zip(images, t, g):
        for c in range(3):
            vt = np.where(usable, inv[c] / gi, 0.0).astype(np.float32)
            tt = np.where(usable, ti, 0.0).astype(np.float32)
            code = im[..., c]
            num[..., c] += np.take(vt, code)
            den[..., c] += np.take(tt, code)
    zero = den <= 0
    np.divide(num, den, out=num, where=~zero)
    num[zero] = 0.0
    return num, np.flatnonzero(zero)


def fill_unmeasured(rad, idx, images, t, g, inv, hi):
    """Give the samples at flat (pixel, channel) indices ``idx``, which have no usable code, their
    bound (in place).

    Returns
    -------
    clipped, black
        (H, W) bool: some channel had no usable code and was clipped in some frame (its value is
        a lower bound), or was black in every frame.
    """
    h, w, _ = rad.shape
    if len(idx) == 0:
        return np.zeros((h, w), bool), np.zeros((h, w), bool)
    cs = idx % 3
    bound = np.zeros(len(idx), np.float64)
    clipped_any = np.zeros(len(idx), bool)
    for im, ti, gi in zip(images, t, g):
        code = im.reshape(-1)[idx]
        over = code > hi
        # a clipped sample says the radiance is at least its code's value over its exposure
        np.maximum(bound, np.where(over, inv[cs, code] / (ti * gi), 0.0), out=bound)
        clipped_any |= over
    i_long = int(np.argmax(t * g))
    floor = 0.5 * inv[cs, 1] / (t[i_long] * g[i_long])
    fill = np.where(clipped_any, bound, floor)
    if not (np.isfinite(fill).all() and (np.abs(fill) < 3e38).all()):
        raise InputError("exposures and response give clipped-pixel bounds out of the float32 range", kind="implausible")
    rad.reshape(-1)[idx] = fill.astype(np.float32)
    clipped = np.zeros(h * w, bool)
    black = np.zeros(h * w, bool)
    pix = idx // 3
    clipped[pix[clipped_any]] = True
    black[pix[~clipped_any]] = True
    return clipped.reshape(h, w), black.reshape(h, w)
