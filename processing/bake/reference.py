"""Brute-force references: the definitions, summed over every pixel, for tests, the demo and
benchmarks. Slow on purpose: nothing here takes a shortcut the fast stages take."""
from __future__ import annotations

import numpy as np

from processing.sphere import equirect
from processing.sphere.colour import LUMA


def irradiance(env: np.ndarray, normals: np.ndarray, chunk: int = 64) -> np.ndarray:
    """E(n) = sum over all pixels of L(l) max(0, n.l) dOmega(l), for normals (N, 3) -> (N, 3)."""
    h, w = env.shape[:2]
    d = equirect.directions(h, w).reshape(-1, 3)
    L = env.reshape(-1, 3).astype(np.float64) * equirect.solid_angle(h, w).reshape(-1, 1)
    out = np.empty((len(normals), 3))
    for i in range(0, len(normals), chunk):
        out[i : i + chunk] = np.maximum(normals[i : i + chunk] @ d.T, 0.0) @ L
    return out


def ggx_prefilter(env: np.ndarray, dirs: np.ndarray, roughness: float, chunk: int = 32) -> np.ndarray:
    """Split-sum P(R) with N = V = R, alpha = roughness^2, summed over every pixel."""
    h, w = env.shape[:2]
    d = equirect.directions(h, w).reshape(-1, 3)
    sa = equirect.solid_angle(h, w).reshape(-1)
    L = env.reshape(-1, 3).astype(np.float64)
    a2 = max(roughness, 1e-3) ** 4
    out = np.empty((len(dirs), 3))
    for i in range(0, len(dirs), chunk):
        r = dirs[i : i + chunk]
        hv = r[:, None, :] + d[None, :, :]
        hv /= np.linalg.norm(hv, axis=-1, keepdims=True) + 1e-12
        nh = np.einsum("ij,ikj->ik", r, hv)
        dd = a2 / (np.pi * ((nh * nh) * (a2 - 1) + 1) ** 2)
        wgt = dd * np.maximum(r @ d.T, 0.0) * sa[None, :]
        out[i : i + chunk] = (wgt @ L) / wgt.sum(axis=1, keepdims=True)
    return out


def fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    y = 1 - 2 * i / n
    r = np.sqrt(1 - y * y)
    phi = i * np.pi * (3 - np.sqrt(5))
    return np.stack([r * np.cos(phi), y, r * np.sin(phi)], axis=-1)


def rel_rms(est: np.ndarray, ref: np.ndarray) -> float:
    """RMS of the luminance error over the mean reference luminance (the acceptance metric)."""
    e, r = est @ LUMA, ref @ LUMA
    return float(np.sqrt(np.mean((e - r) ** 2)) / max(float(np.mean(np.abs(r))), 1e-300))


def angle_deg(a, b) -> float:
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    return float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))
