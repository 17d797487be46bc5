"""Order-2 (nine coefficient) real spherical harmonics and the irradiance they give.

Basis (real, orthonormal, evaluated on world x, y, z; the order three.js and WebXR use):
    Y00 = 0.282095, Y1-1 = 0.488603 y, Y10 = 0.488603 z, Y11 = 0.488603 x,
    Y2-2 = 1.092548 xy, Y2-1 = 1.092548 yz, Y20 = 0.315392 (3 z^2 - 1),
    Y21 = 1.092548 xz, Y22 = 0.546274 (x^2 - y^2).
Irradiance by Ramamoorthi & Hanrahan (2001), "An efficient representation for irradiance
environment maps": E_lm = A_l L_lm with A_0 = pi, A_1 = 2 pi / 3, A_2 = pi / 4.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from processing.sphere import equirect

ORDER = ["Y00", "Y1-1", "Y10", "Y11", "Y2-2", "Y2-1", "Y20", "Y21", "Y22"]
BAND = np.array([0, 1, 1, 1, 2, 2, 2, 2, 2])
A_BAND = np.array([np.pi, 2.0 * np.pi / 3.0, np.pi / 4.0])


def basis(d: np.ndarray) -> np.ndarray:
    """The nine basis functions at unit directions (..., 3) -> (..., 9)."""
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    return np.stack(
        [
            np.full_like(x, 0.282095),
            0.488603 * y,
            0.488603 * z,
            0.488603 * x,
            1.092548 * x * y,
            1.092548 * y * z,
            0.315392 * (3.0 * z * z - 1.0),
            1.092548 * x * z,
            0.546274 * (x * x - y * y),
        ],
        axis=-1,
    )


@lru_cache(maxsize=8)
def _separable(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """The basis times the pixel solid angle, split into column and row factors (cached).

    On the equirect grid x = sin t sin p, y = cos t, z = -sin t cos p (t the row's polar angle, p the
    column's azimuth), so every Y_k(t, p) sa(t) is sum_m G[row, k, m] F[col, m] with the column
    functions F = (1, cos p, sin p, cos 2p, sin 2p): projecting is then one pass of column sums
    (H x 5 x 3) and a small contraction, with no per-pixel basis table to read.
    """
    t = (np.arange(h, dtype=np.float64) + 0.5) / h * np.pi
    p = ((np.arange(w, dtype=np.float64) + 0.5) / w - 0.5) * 2.0 * np.pi
    cols = np.stack([np.ones_like(p), np.cos(p), np.sin(p), np.cos(2 * p), np.sin(2 * p)], axis=1)
    st, ct = np.sin(t), np.cos(t)
    s2 = st * st
    g = np.zeros((h, 9, 5))
    g[:, 0, 0] = 0.282095
    g[:, 1, 0] = 0.488603 * ct  # y
    g[:, 2, 1] = -0.488603 * st  # z
    g[:, 3, 2] = 0.488603 * st  # x
    g[:, 4, 2] = 1.092548 * st * ct  # x y
    g[:, 5, 1] = -1.092548 * st * ct  # y z
    g[:, 6, 0], g[:, 6, 3] = 0.315392 * (1.5 * s2 - 1.0), 0.315392 * 1.5 * s2  # 3 z^2 - 1, z^2 = s2 (1 + cos 2p) / 2
    g[:, 7, 4] = -0.546274 * s2  # x z = -s2 sin 2p / 2
    g[:, 8, 0], g[:, 8, 3] = 0.546274 * (0.5 * s2 - ct * ct), -0.546274 * 0.5 * s2  # x^2 - y^2
    g *= equirect.row_solid_angle(h, w)[:, None, None]
    cols = cols.astype(np.float32)
    cols.setflags(write=False)
    g.setflags(write=False)
    return cols, g


def project(radiance: np.ndarray) -> np.ndarray:
    """Radiance SH coefficients (9, 3) of an equirect map, with exact per-pixel solid angles."""
    h, w = radiance.shape[:2]
    cols, g = _separable(int(h), int(w))
    rad = np.asarray(radiance, dtype=np.float32).reshape(h, w, -1)
    sums = np.matmul(cols.T, rad)  # (H, 5, 3): each row's column sums, float32 as the map
    return np.einsum("hkm,hmc->kc", g, sums.astype(np.float64))


def window(kind: str = "none", strength: float = 1.0) -> np.ndarray:
    """Per-band factors (3,) applied to whole bands l (never to orders m).

    ``hanning``: (1 + cos(pi l / (L + 1))) / 2 with L = 2 scaled by ``strength``; ``none``: ones.
    Windowing trades the ringing of a bright source (negative irradiance on the far side) for blur.
    """
    l = np.arange(3, dtype=np.float64)
    if kind == "none":
        return np.ones(3)
    if kind == "hanning":
        width = 3.0 / max(strength, 1e-6)
        return np.where(l < width, 0.5 * (1 + np.cos(np.pi * l / width)), 0.0)
    raise ValueError(f"unknown SH window {kind!r} (known: none, hanning)")


def auto_window(coeffs: np.ndarray, samples: int = 2000) -> tuple[np.ndarray, float]:
    """The weakest Hanning band window under which SH9 irradiance is nowhere negative.

    Ringing from a bright source makes unwindowed SH9 irradiance negative on the far side; this
    searches the window strength by bisection between 0 (no window) and 1.5, where band 2 is gone
    and band 1 is halved: E = E_0 (1 + cos) / 2 for a point light, which no positive sum of lights
    can make negative. Returns the band factors and the strength used.
    """
    i = np.arange(samples) + 0.5
    y = 1 - 2 * i / samples
    r = np.sqrt(1 - y * y)
    ph = i * np.pi * (3 - np.sqrt(5))
    d = np.stack([r * np.cos(ph), y, r * np.sin(ph)], axis=-1)
    yb = basis(d)

    def ok(strength: float) -> bool:
        # every channel, not just luminance: a coloured sun can ring one channel below zero alone
        vals = yb @ irradiance_over_pi(coeffs, window("hanning", strength) if strength > 0 else None)
        return bool(vals.min() >= 0)

    if ok(0.0):
        return np.ones(3), 0.0
    lo, hi = 0.0, 1.5
    for _ in range(20):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if ok(mid) else (mid, hi)
    return window("hanning", hi), hi


def irradiance_over_pi(coeffs: np.ndarray, band_window: np.ndarray | None = None) -> np.ndarray:
    """E/pi coefficients (9, 3) from radiance coefficients: multiply by A_l / pi per band."""
    f = A_BAND / np.pi
    if band_window is not None:
        f = f * band_window
    return coeffs * f[BAND][:, None]


def evaluate(coeffs: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Sum of coeffs (9, C) times the basis at directions (..., 3) -> (..., C)."""
    return basis(d) @ coeffs


def webxr(radiance_coeffs: np.ndarray) -> list[float]:
    """27 floats, RGB interleaved per coefficient (the WebXR XRLightEstimate layout).

    These are the radiance coefficients: consumers such as three.js' LightProbe apply the cosine
    convolution themselves (their irradiance evaluation multiplies by pi * A_l-style constants).
    """
    return [float(v) for v in np.asarray(radiance_coeffs, dtype=np.float64).reshape(-1)]
