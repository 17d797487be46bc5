"""A disc light's share of a prefiltered specular level, so a shadow can take its highlight out.

The bake (``processing.bake.specular``) stores, per roughness r, the split-sum prefiltered radiance
(Karis 2013, N = V = R)

    P(R) = integral L(l) K(R.l) dl / S,   K(c) = D(h) max(0, c),   S = integral K(R.l) dl.

A light of irradiance E (at normal incidence) spread uniformly over a disc of angular radius rho
around l0 has radiance E / Omega there, so its share of P at R depends only on the angle theta
between R and l0:

    P_light(R) = E x G(theta),   G(theta) = (1 / (S Omega)) integral_disc K(R.l) dl.

Around R the disc covers, at angle beta, an arc of half-angle phi0(beta) (spherical law of
cosines), so the disc integral is one-dimensional: integral K(cos beta) 2 phi0(beta) sin(beta)
dbeta over |theta - rho| <= beta <= theta + rho. The mirror level (r = 0) is the radiance map
itself: there G is the disc, with an edge one texel of that level wide, as the sampled map shows it.
G is tabulated against x = sqrt(theta / pi), which puts most bins near the highlight's centre.
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from processing.sphere import zonal

BINS = 512                 # table length per (light, level)
_QUAD = 384                # quadrature points across the disc, per bin


def theta_of_bin(bins: int = BINS) -> np.ndarray:
    """Angles (radians) at the table's texel centres: x = i / (bins - 1), theta = pi x^2."""
    x = np.arange(bins) / (bins - 1)
    return math.pi * x * x


@lru_cache(maxsize=64)
def _lobe_norm(roughness: float) -> float:
    """S = 2 pi integral_0^pi K(cos beta) sin beta dbeta (substitution beta = pi s^2 for sharp lobes)."""
    k = zonal.ggx_split_sum_kernel(roughness)
    s = (np.arange(1 << 15) + 0.5) / (1 << 15)
    beta = math.pi * s * s
    return float(2 * math.pi * np.sum(k(np.cos(beta)) * np.sin(beta) * 2 * math.pi * s) / (1 << 15))


def _mirror_profile(theta: np.ndarray, rho: float, texel: float) -> np.ndarray:
    """The disc as a radiance map of texel size ``texel`` holds it: a linear edge one texel wide,
    centred on rho (a cone of radius one texel for a source smaller than half a texel); unit integral."""
    rho_e = max(rho, texel / 2)
    prof = np.clip((rho_e - theta) / texel + 0.5, 0.0, 1.0)
    # normalise on a fine grid of the same profile
    t = np.linspace(0.0, min(math.pi, rho_e + texel), 4097)
    p = np.clip((rho_e - t) / texel + 0.5, 0.0, 1.0)
    area = float(np.trapezoid(p * 2 * math.pi * np.sin(t), t))
    return prof / max(area, 1e-30)


@lru_cache(maxsize=256)
def share_table(roughness: float, rho: float, texel: float, bins: int = BINS) -> np.ndarray:
    """G(theta) (1/sr) at ``theta_of_bin(bins)`` for a disc of angular radius ``rho`` (radians) in the
    level of roughness ``roughness`` whose texels span ``texel`` radians; float32 (bins,)."""
    theta = theta_of_bin(bins)
    if roughness <= 0.0:
        return _mirror_profile(theta, rho, texel).astype(np.float32)
    k = zonal.ggx_split_sum_kernel(roughness)
    S = _lobe_norm(float(roughness))
    if rho < 1e-5:
        return (k(np.cos(theta)) / S).astype(np.float32)
    th = theta[:, None]
    lo = np.maximum(th - rho, 0.0)
    hi = np.minimum(th + rho, math.pi)
    s = (np.arange(_QUAD) + 0.5) / _QUAD
    # beta = lo + (hi - lo) s^2: dense where the lobe is sharpest (beta = 0 lies at lo when theta < rho)
    beta = lo + (hi - lo) * s[None] ** 2
    dbeta = (hi - lo) * 2 * s[None] / _QUAD
    sb, cb = np.sin(beta), np.cos(beta)
    den = sb * np.sin(th)
    with np.errstate(divide="ignore", invalid="ignore"):
        cphi = np.where(den > 1e-12, (math.cos(rho) - cb * np.cos(th)) / np.where(den > 1e-12, den, 1.0),
                        np.where(cb >= math.cos(rho), -1.0, 1.0))
    arc = 2 * np.arccos(np.clip(cphi, -1.0, 1.0)) * sb * dbeta
    omega = arc.sum(axis=1)                               # the disc's solid angle, on the same points
    g = (k(cb) * arc).sum(axis=1) / (S * np.maximum(omega, 1e-30))
    return np.where(omega > 0, g, 0.0).astype(np.float32)
