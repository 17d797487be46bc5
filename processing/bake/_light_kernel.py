"""Exact GGX light sums as one compiled pass (numba).

``processing.bake.specular`` adds the extracted lights to the sharp prefiltered levels as exact sums
over their pixels, sum_p flux_p k(R . d_p), at every output direction R near them. In numpy that
is seven passes over an N x P matrix of cosines; here each pair is a few register operations, and
bands of directions run on threads (the kernel releases the GIL).
"""
from __future__ import annotations

import numpy as np

try:  # a dependency (see processing/hdr/_merge_kernel.py); specular falls back to numpy without it
    from numba import njit
except ImportError:  # pragma: no cover - exercised only where numba is missing
    njit = None

AVAILABLE = njit is not None


def _ggx_light_sums(dirs, px, py, pz, fr, fg, fb, a2, h, scale, r0, r1, out):
    """out[i] = scale * sum_p (fr, fg, fb)[p] c / (a2 + h (1 - c))^2, c = dirs[i] . d_p clamped to [0, 1],
    for i in r0:r1.

    With h = (1 - alpha^2) / 2 this is D(h) max(0, R.l) of GGX with N = V = R (the split-sum lobe),
    up to the constant ``scale`` = alpha^2 / (pi W). The denominator is written around c = 1 so that
    it is alpha^2 there exactly, however small (no cancellation in float32).
    """
    n = px.shape[0]
    one = np.float32(1.0)
    zero = np.float32(0.0)
    for i in range(r0, r1):
        dx = dirs[i, 0]
        dy = dirs[i, 1]
        dz = dirs[i, 2]
        sr = np.float32(0.0)
        sg = np.float32(0.0)
        sb = np.float32(0.0)
        for p in range(n):
            c = min(max(dx * px[p] + dy * py[p] + dz * pz[p], zero), one)
            t = a2 + h * (one - c)
            k = c / (t * t)
            sr += k * fr[p]
            sg += k * fg[p]
            sb += k * fb[p]
        out[i, 0] = sr * scale
        out[i, 1] = sg * scale
        out[i, 2] = sb * scale


ggx_light_sums = njit(nogil=True, cache=True, fastmath=True, error_model="numpy")(_ggx_light_sums) if AVAILABLE else None
