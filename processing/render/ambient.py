"""Sky occlusion sources: the residual sky split into regions of equal energy, each a soft light.

The extracted caster lights already cast shadows; what the objects also block is the rest of the
sky. The residual (radiance with the caster lights replaced by their local background) is split by
median cut (Debevec 2005, "A Median Cut Algorithm for Light Probe Sampling", SIGGRAPH poster) into
``n`` regions of about equal energy over the upper hemisphere. Each region becomes a disc light at
its energy centroid carrying the region's flux (irradiance at normal incidence, sum of radiance x
solid angle) with an angular radius from the region's energy-weighted spread, so the PCSS filter
turns it into a soft occlusion. The renderer subtracts each region's blocked share from the
irradiance map exactly as for the lights, so a receiver that sees the whole sky is unchanged.

Only the upper hemisphere is sampled: the ground catcher receives nothing from below the horizon,
and the light from below (the real ground) reaching an object is not blocked by other objects here.
"""
from __future__ import annotations

import heapq
import logging
import math
from dataclasses import dataclass

import numpy as np

from processing.render.products import Light
from processing.sphere import equirect

log = logging.getLogger(__name__)

LUM = np.array([0.2126, 0.7152, 0.0722])
GRID_ROWS = 64          # sampling grid: 64 x 128 over the sphere (2.8 degree cells), top 32 rows used


def residual_sky(radiance: np.ndarray, casters: list[Light]) -> np.ndarray:
    """``radiance`` with each caster's disc (1.5 x its angular radius plus two pixels) replaced by the
    per-channel median of a ring around it: the lights keep only the excess over their local
    background, so this removes what the caster shadows already account for."""
    img = np.asarray(radiance, dtype=np.float32).copy()
    if not casters:
        return img
    h = img.shape[0]
    d = equirect.directions(h).astype(np.float32)
    pix = math.pi / h
    for lt in casters:
        rho = 1.5 * math.radians(lt.angular_radius_deg) + 2 * pix
        cos_a = d @ np.asarray(lt.direction, dtype=np.float32)
        inner = cos_a >= math.cos(min(rho, math.pi))
        ring = (cos_a >= math.cos(min(2 * rho + 2 * pix, math.pi))) & ~inner
        if not inner.any():
            continue
        bg = np.median(img[ring], axis=0) if ring.any() else np.zeros(3, np.float32)
        img[inner] = np.minimum(img[inner], bg)
    return img


@dataclass
class _Region:
    r0: int
    r1: int
    c0: int
    c1: int


def _split(e: np.ndarray, reg: _Region, sin_rows: np.ndarray) -> tuple[_Region, _Region] | None:
    """Cut a region across its longer angular side at the energy median (None: one cell)."""
    rows, cols = reg.r1 - reg.r0, reg.c1 - reg.c0
    if rows * cols <= 1:
        return None
    # angular extents: height in polar angle, width in azimuth at the region's widest row
    d_theta = math.pi / (2 * len(sin_rows))
    height = rows * d_theta
    width = cols * (math.pi / len(sin_rows)) / 2 * float(sin_rows[reg.r0:reg.r1].max())
    sub = e[reg.r0:reg.r1, reg.c0:reg.c1]
    along_cols = (width >= height and cols > 1) or rows == 1
    prof = sub.sum(axis=0) if along_cols else sub.sum(axis=1)
    c = np.cumsum(prof)
    k = int(np.searchsorted(c, c[-1] / 2.0)) + 1        # first index past the median
    k = min(max(k, 1), len(prof) - 1)
    if along_cols:
        return _Region(reg.r0, reg.r1, reg.c0, reg.c0 + k), _Region(reg.r0, reg.r1, reg.c0 + k, reg.c1)
    return _Region(reg.r0, reg.r0 + k, reg.c0, reg.c1), _Region(reg.r0 + k, reg.r1, reg.c0, reg.c1)


def median_cut(sky: np.ndarray, n: int) -> list[Light]:
    """Split the upper hemisphere of the equirect ``sky`` into at most ``n`` regions of about equal
    energy (luminance x solid angle), always cutting the most energetic region; one light each.

    Returns lights sorted by luminance (strongest first). Regions without energy give no light."""
    if n <= 0:
        return []
    h = sky.shape[0]
    g = equirect.resample_area(sky, GRID_ROWS) if h > GRID_ROWS else np.asarray(sky, dtype=np.float32)
    gh = g.shape[0]
    top = gh // 2
    rad = np.maximum(g[:top].astype(np.float64), 0.0)
    sa = equirect.row_solid_angle(gh)[:top]
    flux = rad * sa[:, None, None]                       # (top, 2gh, 3)
    e = flux @ LUM
    if not np.isfinite(e).all() or e.sum() <= 0:
        return []
    dirs = equirect.directions(gh)[:top]
    sin_rows = np.sin((np.arange(top) + 0.5) / gh * math.pi)
    total = float(e.sum())
    heap = [(-total, 0, _Region(0, top, 0, 2 * gh))]
    final, tick = [], 1
    while heap and len(heap) + len(final) < n:
        en, _, reg = heapq.heappop(heap)
        parts = _split(e, reg, sin_rows) if -en > 0 else None
        if parts is None:
            final.append(reg)
            continue
        for p in parts:
            heapq.heappush(heap, (-float(e[p.r0:p.r1, p.c0:p.c1].sum()), tick, p))
            tick += 1
    final += [reg for _, _, reg in heap]
    cell = math.sqrt(float(sa.max()) / math.pi)          # radius of a disc the size of one cell
    out = []
    for reg in final:
        w = e[reg.r0:reg.r1, reg.c0:reg.c1]
        s = float(w.sum())
        if s <= 1e-30 * total:
            continue
        dd = dirs[reg.r0:reg.r1, reg.c0:reg.c1]
        c = (dd * w[..., None]).sum(axis=(0, 1))
        norm = float(np.linalg.norm(c))
        if norm <= 0:
            continue
        c = c / norm
        ang = np.arccos(np.clip(dd @ c, -1.0, 1.0))
        # a uniform disc of radius r has mean angle 2r/3 from its centre (small-angle)
        spread = max(1.5 * float((ang * w).sum() / s), cell)
        fl = flux[reg.r0:reg.r1, reg.c0:reg.c1].sum(axis=(0, 1))
        rr = min(spread, math.pi / 2)
        out.append(Light(c, fl, math.degrees(rr), 2 * math.pi * (1 - math.cos(rr))))
    out.sort(key=lambda l: -float(l.irradiance @ LUM))
    log.debug("median cut: %d sky regions from %d requested", len(out), n)
    return out
