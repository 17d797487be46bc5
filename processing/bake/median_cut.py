"""Median cut (Debevec 2005, "A Median Cut Algorithm for Light Probe Sampling", SIGGRAPH poster).

An equirect grid of energy (luminance x solid angle) is cut into rectangular regions of about
equal energy: a region is split across its longer angular side at the position that halves its
energy, and each final region becomes one light at its energy centroid. The core here (``Region``,
``cut_index``, ``split``, and the two schedules ``split_rounds`` and ``split_greedy``) serves both
callers; each keeps what is its own:

- ``median_cut`` below (lights.json): the whole map at full resolution, energies from summed-area
  tables, ``iterations`` rounds that split every region (2^n lights), and every region a light,
  so the lights carry the map's flux exactly and no residual remains.
- ``processing.render.ambient.median_cut`` (the renderer's sky occlusion): the upper hemisphere
  of a coarse grid, direct sums, the most energetic region split first until there are ``n``,
  and each region a soft disc light sized by its energy spread.

The two also measure a region's azimuthal extent differently (here at its mean latitude, there at
its widest row); each keeps its measure so that its lights stay as they were.
"""
from __future__ import annotations

import heapq
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from processing.bake.lights import Light
from processing.sphere import equirect
from processing.sphere.colour import luminance
from processing.sphere.envmap import EnvMap


@dataclass(frozen=True)
class Region:
    """Rows [r0, r1) and columns [c0, c1) of an equirect grid (row 0 at the top, +Y)."""

    r0: int
    r1: int
    c0: int
    c1: int

    @property
    def rows(self) -> int:
        return self.r1 - self.r0

    @property
    def cols(self) -> int:
        return self.c1 - self.c0

    def halves(self, k: int, by_columns: bool) -> tuple[Region, Region]:
        """The two regions either side of a cut ``k`` columns (or rows) in from the region's start."""
        if by_columns:
            return Region(self.r0, self.r1, self.c0, self.c0 + k), Region(self.r0, self.r1, self.c0 + k, self.c1)
        return Region(self.r0, self.r0 + k, self.c0, self.c1), Region(self.r0 + k, self.r1, self.c0, self.c1)


Cumulative = Callable[[Region, bool], tuple[np.ndarray, float]]
"""``(region, by_columns) -> (before, total)``: ``before[j]`` the energy of the region's first
j + 1 columns (rows), for the n - 1 cuts inside its n columns (rows); ``total`` that of all n."""


def cut_index(before: np.ndarray, total: float) -> int:
    """Where to cut n slices of energy so that the first part holds half of it: k in [1, n - 1].

    ``before`` (length n - 1) and ``total`` as ``Cumulative`` returns them; the cut is the first
    one with at least half of ``total`` before it. A region without energy is cut in the middle.
    """
    n = len(before) + 1
    k = 1 + int(np.searchsorted(before, 0.5 * total)) if total > 0 else n // 2
    return min(max(k, 1), n - 1)


def split(reg: Region, azimuth_longer: Callable[[Region], bool], cumulative: Cumulative) -> tuple[Region, Region] | None:
    """Cut ``reg`` across its longer angular side at its energy median (None: a single cell).

    ``azimuth_longer(reg)``: whether the region is wider (in azimuth) than tall (in polar angle);
    a region one cell wide is always cut across its rows, one cell tall across its columns.
    """
    if reg.rows * reg.cols <= 1:
        return None
    by_columns = (azimuth_longer(reg) and reg.cols > 1) or reg.rows == 1
    before, total = cumulative(reg, by_columns)
    return reg.halves(cut_index(before, total), by_columns)


Splitter = Callable[[Region], "tuple[Region, Region] | None"]


def split_rounds(root: Region, rounds: int, splitter: Splitter) -> list[Region]:
    """Split every region ``rounds`` times over (up to 2^rounds regions; single cells stay whole).

    Regions come in tree order: each region's first half before its second.
    """
    regions = [root]
    for _ in range(rounds):
        nxt: list[Region] = []
        for reg in regions:
            parts = splitter(reg)
            nxt += [reg] if parts is None else list(parts)
        regions = nxt
    return regions


def split_greedy(root: Region, n: int, energy: Callable[[Region], float], splitter: Splitter) -> list[Region]:
    """Split the most energetic region first until there are ``n`` regions (or none can be split).

    A region without energy, or a single cell, is final. Returns the final regions in the order
    they became final, then the rest in the order of the priority queue.
    """
    heap = [(-energy(root), 0, root)]
    final: list[Region] = []
    tick = 1  # unique tie-breaker: regions themselves are never compared
    while heap and len(heap) + len(final) < n:
        en, _, reg = heapq.heappop(heap)
        parts = splitter(reg) if -en > 0 else None
        if parts is None:
            final.append(reg)
            continue
        for p in parts:
            heapq.heappush(heap, (-energy(p), tick, p))
            tick += 1
    return final + [reg for _, _, reg in heap]


# ---------------------------------------------------------------- lights.json: the whole map
def _sat(a: np.ndarray) -> np.ndarray:
    s = np.zeros((a.shape[0] + 1, a.shape[1] + 1) + a.shape[2:], dtype=np.float64)
    s[1:, 1:] = np.cumsum(np.cumsum(a, axis=0), axis=1)
    return s


def _box(s: np.ndarray, y0: int, y1: int, x0: int, x1: int):
    """Sum over rows [y0, y1) and columns [x0, x1) of the array whose summed-area table is ``s``."""
    return s[y1, x1] - s[y0, x1] - s[y1, x0] + s[y0, x0]


def _sum(s: np.ndarray, reg: Region):
    return _box(s, reg.r0, reg.r1, reg.c0, reg.c1)


def _sat_cumulative(s_lum: np.ndarray) -> Cumulative:
    """``Cumulative`` read from the summed-area table of the energy."""
    def cumulative(reg: Region, by_columns: bool) -> tuple[np.ndarray, float]:
        y0, y1, x0, x1 = reg.r0, reg.r1, reg.c0, reg.c1
        if by_columns:
            before = [_box(s_lum, y0, y1, x0, x) for x in range(x0 + 1, x1)]
        else:
            before = [_box(s_lum, y0, y, x0, x1) for y in range(y0 + 1, y1)]
        return np.array(before), _sum(s_lum, reg)

    return cumulative


def _mean_latitude_wider(h: int, w: int) -> Callable[[Region], bool]:
    """Longer side in angle: the azimuthal extent shrinks with sin(theta) at the region's mean
    latitude, so regions near the poles are not over-split."""
    rows_sin = np.sin((np.arange(h) + 0.5) / h * np.pi)

    def wider(reg: Region) -> bool:
        return reg.cols * (2 * np.pi / w) * rows_sin[reg.r0:reg.r1].mean() > reg.rows * (np.pi / h)

    return wider


def median_cut(env: EnvMap, iterations: int = 6) -> list[Light]:
    """2**iterations lights that together carry all of the map's flux.

    Parameters
    ----------
    env : EnvMap
        Radiance map (scene-linear), at full resolution.
    iterations : int
        Rounds of splitting: up to 2**iterations regions (single pixels are not split further).

    Returns
    -------
    list of Light
        One per region, brightest first: irradiance at normal incidence (RGB, the region's
        radiance x solid angle), direction at the region's luminance centroid, solid angle the
        region's (sr) and the radius of the disc of that solid angle.
    """
    rad = env.radiance.astype(np.float64)
    h, w = rad.shape[:2]
    sa = equirect.solid_angle(h, w)
    flux = rad * sa[..., None]
    lum = luminance(flux)
    d = equirect.directions(h, w)
    s_flux = _sat(flux)
    s_dir = _sat(d * lum[..., None])
    s_sa = _sat(sa)
    wider, cumulative = _mean_latitude_wider(h, w), _sat_cumulative(_sat(lum))
    regions = split_rounds(Region(0, h, 0, w), iterations, lambda reg: split(reg, wider, cumulative))
    out = []
    for reg in regions:
        e = _sum(s_flux, reg)
        v = _sum(s_dir, reg)
        omega = float(_sum(s_sa, reg))
        nv = np.linalg.norm(v)
        if nv <= 0:
            # A black region: point the (zero) light at the region's centre.
            v = d[(reg.r0 + reg.r1) // 2, (reg.c0 + reg.c1) // 2]
            nv = 1.0
        ang = float(np.degrees(np.arccos(np.clip(1 - omega / (2 * np.pi), -1, 1))))
        clipped = bool(env.clipped[reg.r0:reg.r1, reg.c0:reg.c1].any())
        out.append(Light(v / nv, np.maximum(e, 0.0), omega, ang, clipped, reg.rows * reg.cols, np.zeros(3)))
    out.sort(key=lambda L: -L.luminance)
    return out
