"""The maximum-likelihood merge as one compiled pass over the frames (numba).

Per sample (pixel and channel) the kernel reads the code of every frame once, looks up the frame's
linear value over its gain and its exposure (both 0 where the code is unusable), keeps the two sums
in registers and writes ``sum x / g / sum t``: one read of each frame and one write of the output,
where the OpenCV path (``processing.hdr.merge_opencv``) makes about ten passes per frame. A sample
with no usable code gets its bound in the same pass (see ``processing.hdr.merge``): the largest
clipped value over its exposure, or half the first code of the longest exposure when it is black in
every frame.

The tables are built by the caller (``processing.hdr.merge_compiled``), so the kernel is the same
for 8- and 16-bit codes. Frames come as a tuple of C-contiguous (H, W, 3) arrays, one compiled
version per frame count and depth, cached on disk by numba (the first call of a new count compiles
for about half a second). The kernel holds no Python state and releases the GIL, so bands of rows
run on threads.
"""
from __future__ import annotations

import numpy as np

try:  # numba is a dependency; without it (a platform with no wheel) merge falls back to OpenCV
    from numba import njit
except ImportError:  # pragma: no cover - exercised only where numba is missing
    njit = None

AVAILABLE = njit is not None


def _merge_rows(frames, value, expo, bound, floor, spans, r0, r1, out, clipped, black):
    """Merge rows r0:r1 into ``out``; return the number of samples with no usable code.

    value[j, c, code] : linear value of ``code`` in channel c of frame j over its gain, 0 if unusable.
    expo[j, code]     : exposure time of frame j where ``code`` is usable, else 0.
    bound[j, c, code] : value over exposure x gain where ``code`` is clipped, else -1.
    floor[c]          : the value given to a sample black in every frame.
    spans[y]          : columns [x0, x1) of row y to merge; the rest of the row is set to 0.
    clipped, black    : (H, W) bool, set where some channel has no usable code (never cleared).
    """
    n = len(frames)
    w = out.shape[1]
    unmeasured = 0
    # Unsigned indices: numba then skips its negative-index wraparound test on every access (the
    # loops start at run-time values it cannot prove >= 0), about a quarter of the run time.
    for yi in range(r0, r1):
        y = np.uint64(yi)
        x0 = max(0, spans[y, 0])
        x1 = min(w, spans[y, 1])
        if x1 < x0:
            x1 = x0
        for x in range(0, x0):
            for c in range(3):
                out[y, x, c] = 0.0
        for x in range(x1, w):
            for c in range(3):
                out[y, x, c] = 0.0
        for xi in range(x0, x1):
            x = np.uint64(xi)
            for c in range(3):
                num = np.float32(0.0)
                den = np.float32(0.0)
                for j in range(n):
                    code = frames[j][y, x, c]
                    num += value[j, c, code]
                    den += expo[j, code]
                if den > 0:
                    out[y, x, c] = num / den
                    continue
                unmeasured += 1
                hit = np.float32(-1.0)
                for j in range(n):
                    b = bound[j, c, frames[j][y, x, c]]
                    if b > hit:
                        hit = b
                if hit >= 0:  # clipped somewhere: at least the clipped frames' bound
                    out[y, x, c] = hit
                    clipped[y, x] = True
                else:
                    out[y, x, c] = floor[c]
                    black[y, x] = True
    return unmeasured


merge_rows = njit(nogil=True, cache=True, error_model="numpy")(_merge_rows) if AVAILABLE else None


def _exposure_ratios(frames, inv, g, t, lo, hi, judge_lo, step, ratios, n_good):
    """The samples of ``processing.hdr.exposure_screen.exposure_factors`` in one pass over a regular
    subsample.

    For every subsampled pixel and channel: the maximum-likelihood radiance of all usable frames,
    then for each frame j usable there and well exposed (code >= judge_lo) the log of its own
    radiance over that of the other frames, where those have a usable code and give a positive
    radiance. ratios[j, :n_good[j]] receives them (the order and arithmetic of the numpy version,
    so the medians agree).
    """
    n = len(frames)
    h = frames[0].shape[0]
    w = frames[0].shape[1]
    off = step // 2
    for y in range(off, h, step):
        for x in range(off, w, step):
            for c in range(3):
                num = 0.0
                den = 0.0
                for j in range(n):
                    code = frames[j][y, x, c]
                    if lo <= code <= hi:
                        v = inv[c, code] / g[j]
                        if v > 0:
                            num += v
                            den += t[j]
                for j in range(n):
                    code = frames[j][y, x, c]
                    if code < judge_lo or code > hi:
                        continue
                    v = inv[c, code] / g[j]
                    if not v > 0:
                        continue
                    rest = den - t[j]
                    if not rest > 0:
                        continue
                    others = (num - v) / rest
                    if others > 0:
                        ratios[j, n_good[j]] = np.log(v / t[j]) - np.log(others)
                        n_good[j] += 1


exposure_ratios = njit(nogil=True, cache=True)(_exposure_ratios) if AVAILABLE else None
