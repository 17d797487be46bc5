"""Split-sum DFG LUT (Karis 2013) for GGX with the Smith-Schlick G, computed in numpy.

LUT[j, i] = (scale, bias) at NdotV = (i + 0.5) / N, roughness = (j + 0.5) / N, alpha = roughness^2,
so that the specular term is  prefiltered(R) * (F0 * scale + bias).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np


def _hammersley(n: int) -> tuple[np.ndarray, np.ndarray]:
    i = np.arange(n, dtype=np.uint32)
    b = i.copy()
    b = ((b << 16) | (b >> 16)) & 0xFFFFFFFF
    b = ((b & 0x55555555) << 1) | ((b & 0xAAAAAAAA) >> 1)
    b = ((b & 0x33333333) << 2) | ((b & 0xCCCCCCCC) >> 2)
    b = ((b & 0x0F0F0F0F) << 4) | ((b & 0xF0F0F0F0) >> 4)
    b = ((b & 0x00FF00FF) << 8) | ((b & 0xFF00FF00) >> 8)
    return (i + 0.5) / n, b.astype(np.float64) / 2.0**32


@lru_cache(maxsize=4)
def dfg_lut(size: int = 32, samples: int = 512) -> np.ndarray:
    """(size, size, 2) float32 LUT; rows = roughness, columns = NdotV."""
    nv = (np.arange(size) + 0.5) / size
    rough = (np.arange(size) + 0.5) / size
    u1, u2 = _hammersley(samples)
    out = np.zeros((size, size, 2))
    # View vector in the tangent frame with N = +z.
    vx, vz = np.sqrt(1.0 - nv * nv), nv                                    # (size,)
    phi = 2.0 * np.pi * u2                                                  # (S,)
    for j, r in enumerate(rough):
        a = r * r
        cos_t = np.sqrt((1.0 - u1) / (1.0 + (a * a - 1.0) * u1))            # GGX importance sample
        sin_t = np.sqrt(1.0 - cos_t * cos_t)
        hx, hy, hz = sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t        # (S,)
        vh = vx[:, None] * hx[None, :] + vz[:, None] * hz[None, :]          # (size, S)
        lz = 2.0 * vh * hz[None, :] - vz[:, None]                           # L = 2 (V.H) H - V
        k = a / 2.0                                                          # Schlick-Smith, IBL remap
        nl = np.clip(lz, 0.0, 1.0)
        g = (nv[:, None] / (nv[:, None] * (1 - k) + k)) * (nl / (nl * (1 - k) + k))
        vh_c = np.clip(vh, 0.0, 1.0)
        g_vis = np.where(lz > 0, g * vh_c / (hz[None, :] * nv[:, None]), 0.0)
        fc = (1.0 - vh_c) ** 5
        out[j, :, 0] = ((1.0 - fc) * g_vis).mean(axis=1)
        out[j, :, 1] = (fc * g_vis).mean(axis=1)
    return out.astype(np.float32)
