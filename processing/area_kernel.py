"""Block means of supersampled equirect maps as one compiled pass (numba).

The unwrap samples the probe at f x f points per output pixel (``processing.probe.apply``); the
output pixel is their solid-angle-weighted mean over the samples that saw the probe. OpenCV's area
resize has a fast path only for a factor of 2 (about 6 ms for a factor of 3 at 1536 x 768 against
under 2 ms here), so the weighting, the block sums and the final scale are one loop instead.
"""
from __future__ import annotations

import numpy as np

try:  # a dependency (see processing/merge_kernel.py); the unwrap falls back to OpenCV without it
    from numba import njit
except ImportError:  # pragma: no cover - exercised only where numba is missing
    njit = None

AVAILABLE = njit is not None


def _weighted_block_mean(src, f, row_weight, scale, r0, r1, out):
    """out[y, x, c] = scale[y, x] * the mean over the f x f block of row_weight[row] * src[row, col, c],
    for output rows r0:r1."""
    w = out.shape[1]
    nc = out.shape[2]
    acc = np.zeros(nc, np.float32)
    inv_n = np.float32(1.0 / (f * f))
    for y in range(r0, r1):
        for x in range(w):
            for c in range(nc):
                acc[c] = 0.0
            for i in range(f):
                row = y * f + i
                wt = row_weight[row]
                for j in range(f):
                    col = x * f + j
                    for c in range(nc):
                        acc[c] += wt * src[row, col, c]
            s = scale[y, x, 0] * inv_n
            for c in range(nc):
                out[y, x, c] = acc[c] * s


weighted_block_mean = njit(nogil=True, cache=True)(_weighted_block_mean) if AVAILABLE else None
