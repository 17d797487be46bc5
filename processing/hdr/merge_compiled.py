"""The merge's compiled path: the tables the numba kernels read, and the calls that run them.

``processing.hdr._merge_kernel`` holds the kernels; this module builds their per-frame tables from
the inverse response, exposures (s) and gains (multipliers), runs the merge on bands of rows on the
thread pool, and gathers the exposure screen's samples (``processing.hdr.exposure_screen``).
"""
from __future__ import annotations

import os

import numpy as np

from processing.errors import InputError
from processing.threads import run_bands


def use_compiled() -> bool:
    """The compiled single-pass merge, unless numba is missing or LIGHTRIG_MERGE=opencv asks for the
    OpenCV path (the two give the same result to float32 rounding; tests run both)."""
    from processing.hdr import _merge_kernel

    return _merge_kernel.AVAILABLE and os.environ.get("LIGHTRIG_MERGE", "").lower() != "opencv"


def kernel_frames(images) -> tuple:
    """The frames as the compiled kernels take them: C-contiguous and all read-only.

    numba types a read-only array (a frame mapped from its file) apart from a writable one, and a
    tuple mixing the two cannot be indexed by frame number: a take with some frames mapped and some
    decoded (an LZW or grey TIFF among plain ones) would not compile. Read-only views of them all
    make one type, whatever was mapped.
    """
    out = []
    for im in images:
        v = np.ascontiguousarray(im).view()
        v.flags.writeable = False
        out.append(v)
    return tuple(out)


def merge_tables(t, g, inv, lo, hi):
    """The compiled merge's tables (see ``processing.hdr._merge_kernel.merge_rows``).

    Parameters
    ----------
    t, g : exposure times (s) and gains of the frames.
    inv : (3, 2**bits) inverse response, scaled to radiance units.
    lo, hi : the usable codes.

    Returns
    -------
    value, expo, bound, floor
        float32 tables, checked so that every merged value stays finite in float32.
    """
    codes = np.arange(inv.shape[1])
    usable = (codes >= lo) & (codes <= hi)
    over = codes > hi
    value = np.stack([np.where(usable, inv / gj, 0.0) for gj in g]).astype(np.float32)
    expo = np.stack([np.where(usable, tj, 0.0) for tj in t]).astype(np.float32)
    bound = np.stack([np.where(over, inv / (tj * gj), -1.0) for tj, gj in zip(t, g)]).astype(np.float32)
    i_long = int(np.argmax(t * g))
    floor = (0.5 * inv[:, 1] / (t[i_long] * g[i_long])).astype(np.float32)
    # sum x / sum t <= n max(x) / min(t): bounding it bounds every merged value
    vmax = float(np.abs(value).max())
    tmin = float(expo[expo > 0].min()) if (expo > 0).any() else 1.0
    worst = max(vmax * len(t) / tmin, float(np.abs(bound).max()), float(np.abs(floor).max()))
    if not (np.isfinite(worst) and worst < 1e37 and np.isfinite(value).all()):
        raise InputError("exposures, gains and response give radiance out of the float32 range", kind="implausible")
    return value, expo, bound, floor


def accumulate(images, t, g, inv, lo, hi, spans):
    """Merge with the compiled kernel, bands of rows on the thread pool.

    Returns
    -------
    rad, clipped, black, unmeasured
        Radiance (H, W, 3) float32 with every sample filled (0 outside ``spans``), the (H, W) clipped
        and black masks, and the number of samples with no usable code.
    """
    from processing.hdr._merge_kernel import merge_rows

    value, expo, bound, floor = merge_tables(t, g, inv, lo, hi)
    frames = kernel_frames(images)
    h, w, _ = images[0].shape
    rad = np.empty((h, w, 3), np.float32)
    clipped = np.zeros((h, w), bool)
    black = np.zeros((h, w), bool)
    unmeasured = sum(run_bands(merge_rows, h, frames, value, expo, bound, floor, spans, out=(rad, clipped, black),
                               min_rows=16))
    return rad, clipped, black, unmeasured


def exposure_ratios(images, inverse, t, g, lo, hi, judge_lo, step) -> list[np.ndarray]:
    """The exposure screen's samples (``processing.hdr.exposure_screen.exposure_factors``) in one
    compiled pass: per frame, the log ratios of its radiance to the other frames' ML radiance."""
    from processing.hdr._merge_kernel import exposure_ratios as kernel

    h, w, _ = images[0].shape
    n_samples = 3 * len(range(step // 2, h, step)) * len(range(step // 2, w, step))
    ratios = np.empty((len(images), n_samples), np.float64)
    n_good = np.zeros(len(images), np.int64)
    kernel(kernel_frames(images), np.ascontiguousarray(inverse, np.float64), g, t, lo, hi, judge_lo, step, ratios, n_good)
    return [ratios[j, :n_good[j]] for j in range(len(images))]
