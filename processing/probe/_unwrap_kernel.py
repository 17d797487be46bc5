"""The unwrap as a cached sparse linear operator, applied in one compiled pass (numba).

``processing.probe.unwrap.apply`` samples the probe image at f x f points per output pixel (bilinear, 4
taps each), weights the samples by their row's solid angle and averages them over the samples that
saw the probe. All of that is linear in the image and fixed for a rig, so it is one sparse matrix:
each output pixel is a weighted sum of the (about 16) input pixels its samples touch. The matrix is
built once per table and image size (``processing.probe.unwrap.RemapTable.operator``); applying it reads
each of those pixels once, where remap + block mean writes and rereads f^2 samples per pixel. The
bilinear weights are exact (OpenCV's remap rounds them to 1/32).
"""
from __future__ import annotations

import numpy as np

try:  # a dependency (see processing/hdr/_merge_kernel.py); the unwrap falls back to OpenCV without it
    from numba import njit
except ImportError:  # pragma: no cover - exercised only where numba is missing
    njit = None

AVAILABLE = njit is not None


def _sparse_rows(indptr, indices, weights, order, src, r0, r1, out):
    """out[order[r], c] = sum_k weights[k] src[indices[k], c] over k in indptr[r]:indptr[r + 1], for r in r0:r1.

    src: (N, C) float32, the image's pixels in row-major order; out: (M, C) float32; ``order`` a
    permutation of the M output pixels (the rows come in the order of the pixels they read). Three
    channels (the radiance) take one pass over each row's taps with the sums in registers.
    """
    nc = src.shape[1]
    if nc == 3:
        for r in range(r0, r1):
            s0 = np.float32(0.0)
            s1 = np.float32(0.0)
            s2 = np.float32(0.0)
            for k in range(indptr[r], indptr[r + 1]):
                j = indices[k]
                wk = weights[k]
                s0 += wk * src[j, 0]
                s1 += wk * src[j, 1]
                s2 += wk * src[j, 2]
            o = order[r]
            out[o, 0] = s0
            out[o, 1] = s1
            out[o, 2] = s2
        return
    for r in range(r0, r1):
        o = order[r]
        for c in range(nc):
            acc = np.float32(0.0)
            for k in range(indptr[r], indptr[r + 1]):
                acc += weights[k] * src[indices[k], c]
            out[o, c] = acc


sparse_rows = njit(nogil=True, cache=True, fastmath=True, error_model="numpy")(_sparse_rows) if AVAILABLE else None
