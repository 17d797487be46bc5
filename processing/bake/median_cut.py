"""Median cut light extraction (Debevec 2005, "A median cut algorithm for light probe sampling").

The equirect map is cut recursively into 2^n regions of equal energy: each region is split across
its longer side (the azimuthal extent counted at the region's mean latitude, so regions near the
poles are not over-split) at the position that halves its energy, read from a summed-area table of
luminance times solid angle. Each region becomes one light at its energy centroid carrying all of
its flux, so the lights conserve the map's energy exactly and no residual remains.
"""
from __future__ import annotations

import numpy as np

from processing.bake.lights import Light
from processing.sphere import equirect
from processing.sphere.envmap import EnvMap


def _sat(a: np.ndarray) -> np.ndarray:
    s = np.zeros((a.shape[0] + 1, a.shape[1] + 1) + a.shape[2:], dtype=np.float64)
    s[1:, 1:] = np.cumsum(np.cumsum(a, axis=0), axis=1)
    return s


def _box(s: np.ndarray, y0: int, y1: int, x0: int, x1: int):
    return s[y1, x1] - s[y0, x1] - s[y1, x0] + s[y0, x0]


def median_cut(env: EnvMap, iterations: int = 6) -> list[Light]:
    """2**iterations lights that together carry all of the map's flux (RGB irradiance at normal incidence)."""
    rad = env.radiance.astype(np.float64)
    h, w = rad.shape[:2]
    sa = equirect.solid_angle(h, w)
    flux = rad * sa[..., None]
    lum = equirect.luminance(flux)
    d = equirect.directions(h, w)
    s_lum = _sat(lum)
    s_flux = _sat(flux)
    s_dir = _sat(d * lum[..., None])
    s_sa = _sat(sa)
    rows_sin = np.sin((np.arange(h) + 0.5) / h * np.pi)
    regions = [(0, h, 0, w)]
    for _ in range(iterations):
        nxt = []
        for (y0, y1, x0, x1) in regions:
            hh, ww = y1 - y0, x1 - x0
            if hh * ww <= 1:
                nxt.append((y0, y1, x0, x1))
                continue
            # Longer side in angle: azimuth shrinks with sin(theta) at the region's mean latitude.
            wide = ww * (2 * np.pi / w) * rows_sin[y0:y1].mean() > hh * (np.pi / h)
            if (wide and ww > 1) or hh == 1:
                cum = np.array([_box(s_lum, y0, y1, x0, x) for x in range(x0 + 1, x1)])
                tot = _box(s_lum, y0, y1, x0, x1)
                k = x0 + 1 + int(np.searchsorted(cum, 0.5 * tot)) if tot > 0 else (x0 + x1) // 2
                k = min(max(k, x0 + 1), x1 - 1)
                nxt += [(y0, y1, x0, k), (y0, y1, k, x1)]
            else:
                cum = np.array([_box(s_lum, y0, y, x0, x1) for y in range(y0 + 1, y1)])
                tot = _box(s_lum, y0, y1, x0, x1)
                k = y0 + 1 + int(np.searchsorted(cum, 0.5 * tot)) if tot > 0 else (y0 + y1) // 2
                k = min(max(k, y0 + 1), y1 - 1)
                nxt += [(y0, k, x0, x1), (k, y1, x0, x1)]
        regions = nxt
    out = []
    for (y0, y1, x0, x1) in regions:
        e = _box(s_flux, y0, y1, x0, x1)
        v = _box(s_dir, y0, y1, x0, x1)
        omega = float(_box(s_sa, y0, y1, x0, x1))
        nv = np.linalg.norm(v)
        if nv <= 0:
            # A black region: point the (zero) light at the region's centre.
            v = d[(y0 + y1) // 2, (x0 + x1) // 2]
            nv = 1.0
        ang = float(np.degrees(np.arccos(np.clip(1 - omega / (2 * np.pi), -1, 1))))
        clipped = bool(env.clipped[y0:y1, x0:x1].any())
        out.append(Light(v / nv, np.maximum(e, 0.0), omega, ang, clipped, (y1 - y0) * (x1 - x0), np.zeros(3)))
    out.sort(key=lambda L: -L.luminance)
    return out
