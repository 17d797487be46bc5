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

import logging
import math
from collections.abc import Callable

import numpy as np

from processing.bake.lights import Light
from processing.bake.median_cut import Cumulative, Region, split, split_greedy
from processing.sphere import equirect
from processing.sphere.colour import luminance

log = logging.getLogger(__name__)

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


def _widest_row_wider(sin_rows: np.ndarray) -> Callable[[Region], bool]:
    """Angular extents of a region: height in polar angle, width in azimuth at its widest row."""
    d_theta = math.pi / (2 * len(sin_rows))

    def wider(reg: Region) -> bool:
        height = reg.rows * d_theta
        width = reg.cols * (math.pi / len(sin_rows)) / 2 * float(sin_rows[reg.r0:reg.r1].max())
        return width >= height

    return wider


def _direct_cumulative(e: np.ndarray) -> Cumulative:
    """``Cumulative`` summed from the energy grid ``e`` itself (a coarse grid: no tables needed)."""
    def cumulative(reg: Region, by_columns: bool) -> tuple[np.ndarray, float]:
        sub = e[reg.r0:reg.r1, reg.c0:reg.c1]
        c = np.cumsum(sub.sum(axis=0) if by_columns else sub.sum(axis=1))
        return c[:-1], c[-1]

    return cumulative


def _region_light(reg: Region, e: np.ndarray, flux: np.ndarray, dirs: np.ndarray, cell: float,
                  min_energy: float) -> Light | None:
    """A disc light at the region's energy centroid carrying its flux, sized by its energy spread
    (None for a region with no energy to speak of)."""
    w = e[reg.r0:reg.r1, reg.c0:reg.c1]
    s = float(w.sum())
    if s <= min_energy:
        return None
    dd = dirs[reg.r0:reg.r1, reg.c0:reg.c1]
    c = (dd * w[..., None]).sum(axis=(0, 1))
    norm = float(np.linalg.norm(c))
    if norm <= 0:
        return None
    c = c / norm
    ang = np.arccos(np.clip(dd @ c, -1.0, 1.0))
    # a uniform disc of radius r has mean angle 2r/3 from its centre (small-angle)
    spread = max(1.5 * float((ang * w).sum() / s), cell)
    fl = flux[reg.r0:reg.r1, reg.c0:reg.c1].sum(axis=(0, 1))
    rr = min(spread, math.pi / 2)
    return Light(c, fl, solid_angle=2 * math.pi * (1 - math.cos(rr)), angular_radius_deg=math.degrees(rr))


def median_cut(sky: np.ndarray, n: int) -> list[Light]:
    """Split the upper hemisphere of the equirect ``sky`` into at most ``n`` regions of about equal
    energy (luminance x solid angle), always cutting the most energetic region; one light each.

    Parameters
    ----------
    sky : numpy.ndarray
        Equirect radiance (H, 2H, 3), scene-linear; resampled (area) to ``GRID_ROWS`` rows first.
    n : int
        Most regions (lights) wanted.

    Returns
    -------
    list of Light
        Sorted by luminance (strongest first): irradiance at normal incidence (RGB), angular radius
        (degrees) and the solid angle (sr) of that disc. Regions without energy give no light.
    """
    if n <= 0:
        return []
    h = sky.shape[0]
    g = equirect.resample_area(sky, GRID_ROWS) if h > GRID_ROWS else np.asarray(sky, dtype=np.float32)
    gh = g.shape[0]
    top = gh // 2
    rad = np.maximum(g[:top].astype(np.float64), 0.0)
    sa = equirect.row_solid_angle(gh)[:top]
    flux = rad * sa[:, None, None]                       # (top, 2gh, 3)
    e = luminance(flux)
    if not np.isfinite(e).all() or e.sum() <= 0:
        return []
    dirs = equirect.directions(gh)[:top]
    sin_rows = np.sin((np.arange(top) + 0.5) / gh * math.pi)
    total = float(e.sum())
    wider, cumulative = _widest_row_wider(sin_rows), _direct_cumulative(e)
    regions = split_greedy(Region(0, top, 0, 2 * gh), n, lambda reg: float(e[reg.r0:reg.r1, reg.c0:reg.c1].sum()),
                           lambda reg: split(reg, wider, cumulative))
    cell = math.sqrt(float(sa.max()) / math.pi)          # radius of a disc the size of one cell
    out = [lt for reg in regions if (lt := _region_light(reg, e, flux, dirs, cell, 1e-30 * total)) is not None]
    out.sort(key=lambda l: -l.luminance)
    log.debug("median cut: %d sky regions from %d requested", len(out), n)
    return out
