"""The mirror ball's silhouette, fitted to pixels in linear light with the rim's reflectivity known.

A mirror ball's rim is where a camera ray grazes the sphere. The ray it reflects there goes on
almost undeviated, so just inside the rim the ball shows, times its reflectivity rho, the very
background that is seen directly just outside it. Deeper in, at depth d (px) on a ball of radius
R px, the reflection turns by 2 sqrt(2 d / R) radians, so whatever the environment holds there
(a horizon, a window, a light) is compressed into the first pixels. In linear light, along the
outward distance s from a rim at e::

    I(s) = B(s) [1 - (1 - rho) Phi((e - s) / sigma)]          the background, dimmed by rho inside
         + c_sqrt blur(sqrt(e - s)) + c_ramp blur(e - s)       the reflection's drift, zero at the rim
         + c_in Phi((e - g - s) / sigma) + c_bump phi(...)     one edge g px inside the rim (optional)

with B(s) = b0 + b1 s, Phi the normal CDF and sigma the image's blur. Tying the step at the rim to
the background (the first line) is what holds the rim in place: with a free step height, the
drift terms and an inner edge trade against the rim's position, and a horizon or a light a pixel
or two inside pulls the fitted rim in by 0.1-0.3 px.

An edge inside the rim is found with the model above (it must pay for its two columns,
``INNER_PENALTY`` noise variances, and step by at least ``INNER_STEP_MIN`` of the rim's own
step), but the rim is then fitted *without* it: the edge, as the two-edge model fitted it, is
held and taken off the profile, and the one-edge model is fitted over a window that stops
``INNER_CLEAR`` blur sigmas short of it. On three simulated chrome balls of reflectivity
0.87-0.89 with a horizon 2-3 px inside, given their true reflectivity, fitting the edge alongside
the rim left the radius 0.04-0.05 px small without noise and 0.08-0.11 px small with the
sensor's (six noise draws); the window left it -0.022 to +0.012 and -0.032 to -0.007. On 1-D
profiles whose inner edge is an exact blurred step the joint fit is unbiased, so it is what a
ray-traced edge has besides (the reflected sky brightening into the horizon, sub-pixel sampling,
a light beside it) that the edge's free gap and height take up, moving the rim with them. The
held edge taken off the profile keeps its blurred tail out of the window: without it a step
14 times the rim's, 2.6-3.4 px inside at 0.53 px blur, left the rim 0.05-0.09 px inside.

An edge so near that the window would keep less than ``INNER_WINDOW_MIN`` px inside the rim
leaves nothing there to tell the two apart: if it steps by ``INNER_NEAR_STEP`` of the rim's step
or more the bin is not used (fitted together instead, a light 2 px inside a ball seen without
its camera's response, through sRGB, left the radius 0.10 px large); a smaller one is left to
the one-edge model.

Profiles are not interpolated. Every pixel near the outline is assigned to the angular bin that
holds it and to its exact signed distance from the outline (0.125 px bins), and each bin's model
is fitted to those samples, each weighted by its pixel count; a pixel's own area then adds the
same blur in every direction, which the blur measured on the ball marker's printed edges, sampled
the same way, includes (``printed_edge_blur``). Codes are linearised with the probe camera's
response (sRGB when none is calibrated); saturated pixels are left out.

The reflectivity comes from the view itself (``rim_reflectivity``): per bin, the reflection just
inside the blur extrapolated to the rim along its sqrt(depth) drift, over the background just
outside; the median over the bins where that drift fits.

The linear coefficients are eliminated by variable projection (Golub & Pereyra, SIAM J. Numer.
Anal. 10, 1973) on a grid of rim positions (and inner-edge gaps); each bin's weight is the Fisher
information of its rim position, capped by what the rim's own step can tell.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr

from rig.calibration import ball_rim
from rig.calibration import outline_cone as cone

STEP = 0.125          # distance bins, px
INNER = 7.0           # profile window inside the outline, px
OUTER = 5.0           # and outside it
BIN_WIDTH_PX = 3.5    # angular bins round the outline about this wide (36 to 180 of them)
RATIO_SECTORS = 30    # the reflectivity is measured on this many sectors (groups of bins)
GRID = 0.05           # rim positions searched at this spacing, px
GAP_MAX = 3.6         # an inner edge deeper than this is fitted by nothing (the window's inner part holds it)
INNER_PENALTY = 10.0  # what an inner edge must take off a bin's residual, in noise variances
INNER_STEP_MIN = 0.5  # and step by at least this times the rim's own step (the drift terms take smaller ones)
INNER_CLEAR = 2.0     # a bin with an inner edge is fitted from this many blur sigmas outside it
INNER_WINDOW_MIN = 1.5  # a bin whose window keeps less than this inside the rim (px) is not used ...
INNER_NEAR_STEP = 1.0   # ... unless its edge steps by less than this times the rim's (then it is not windowed)
MIN_PIXELS_SIDE = 8   # a bin needs this many pixels on each side of the rim
SATURATED = 254       # codes at or above this are left out (8-bit scale)
FLAT_TOL = 0.03       # the reflection's sqrt(depth) line must fit to this fraction of the background (RMS)
RATIO_WINDOW = (2.3,)  # the reflectivity's levels start this many blur sigmas from the rim on each side
RATIO_LENGTH = 1.3    # and run this far further in, px (a longer line bends with the environment: see rim_reflectivity)
LEVEL_SPAN = 0.3      # sectors whose backgrounds span this much in ln(level), 20th to 80th percentile, fit the
                      # ratio's drift with level
LEVEL_RANGE = 2.0     # over the sectors within this factor of the median background
RHO_STEP = 0.01       # per-bin reflectivities are fitted in groups of values equal to this (about 0.01 px of radius)


@dataclass
class BinnedProfiles:
    """Per angular bin k (azimuth ``phi`` round the ball's axis): the mean linear value and the
    pixel count in each distance bin ``s`` (px, outward from the outline), the outline's scale
    (px per radian of cone angle, along its normal) and whether the bin sees both sides."""

    phi: np.ndarray
    scale: np.ndarray
    s: np.ndarray
    value: np.ndarray
    count: np.ndarray
    usable: np.ndarray


@dataclass
class SilhouetteEdges:
    """Per bin: the rim (px from the outline, outward), its weight (1/px^2), whether an edge was
    found inside it (the module docstring) and whether the bin's rim is usable."""

    offset: np.ndarray
    weight: np.ndarray
    inner: np.ndarray
    ok: np.ndarray
    gap: np.ndarray | None = None   # the inner edge's depth inside the rim (px; NaN where none was found)


def bin_count(radius_px: float) -> int:
    """How many angular bins an outline of this radius gets: about BIN_WIDTH_PX each, 36 to 180."""
    n = int(round(2 * math.pi * radius_px / BIN_WIDTH_PX)) if math.isfinite(radius_px) else 36
    return int(np.clip(n - n % RATIO_SECTORS if n >= RATIO_SECTORS else n, 36, 180))


def binned_profiles(lin: np.ndarray, usable_px: np.ndarray, axis: np.ndarray, alpha: float, K, dist, model: str,
                    n_bins: int | None = None) -> BinnedProfiles:
    """Profiles of the linear image ``lin`` round the outline cone (``axis``, half-angle ``alpha``),
    from the pixels where ``usable_px`` is true (see the module docstring); ``n_bins`` None: by
    ``bin_count`` of the outline's radius."""
    if n_bins is None:
        n_bins = bin_count(math.sqrt(K[0][0] * K[1][1]) * math.tan(alpha))
    h, w = lin.shape
    dphi = 2 * math.pi / n_bins
    phi = (np.arange(n_bins) + 0.5) * dphi
    eps = 1e-4
    o = cone.project(cone.outline_dirs(axis, alpha, phi), K, dist, model)
    o2 = cone.project(cone.outline_dirs(axis, alpha + eps, phi), K, dist, model)
    ctr = cone.project(axis[None], K, dist, model)[0]
    t = np.roll(o, -1, axis=0) - np.roll(o, 1, axis=0)
    n = np.stack([t[:, 1], -t[:, 0]], axis=1)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    n *= np.sign(np.sum(n * (o - ctr), axis=1))[:, None]
    scale = np.sum((o2 - o) * n, axis=1) / eps
    s = np.arange(-INNER, OUTER + 1e-9, STEP)
    value = np.zeros((n_bins, len(s)))
    count = np.zeros((n_bins, len(s)))
    rr = np.linalg.norm(o - ctr, axis=1)
    x0, x1 = max(0, math.floor(o[:, 0].min() - OUTER - 3)), min(w - 1, math.ceil(o[:, 0].max() + OUTER + 3))
    y0, y1 = max(0, math.floor(o[:, 1].min() - OUTER - 3)), min(h - 1, math.ceil(o[:, 1].max() + OUTER + 3))
    if x1 > x0 and y1 > y0 and np.all(np.isfinite(scale)) and np.all(scale > 0):
        yy, xx = np.mgrid[y0:y1 + 1, x0:x1 + 1]
        p = np.stack([xx.ravel(), yy.ravel()], axis=1).astype(np.float64)
        d = np.linalg.norm(p - ctr, axis=1)
        m = (d >= rr.min() - INNER - 2) & (d <= rr.max() + OUTER + 2)
        m &= usable_px[p[:, 1].astype(int), p[:, 0].astype(int)]
        p = p[m]
        if len(p):
            r = cone.rays(p, K, dist, model)
            e1, e2 = cone.basis(axis)
            th = np.arccos(np.clip(r @ axis, -1.0, 1.0))
            ph = np.arctan2(r @ e2, r @ e1) % (2 * math.pi)
            k = np.minimum((ph / dphi).astype(int), n_bins - 1)
            j = np.round(((th - alpha) * scale[k] - s[0]) / STEP).astype(int)
            keep = (j >= 0) & (j < len(s))
            idx = k[keep] * len(s) + j[keep]
            vals = lin[p[keep, 1].astype(int), p[keep, 0].astype(int)]
            count = np.bincount(idx, minlength=n_bins * len(s)).reshape(n_bins, len(s)).astype(np.float64)
            total = np.bincount(idx, vals, minlength=n_bins * len(s)).reshape(n_bins, len(s))
            value = np.where(count > 0, total / np.maximum(count, 1.0), 0.0)
    usable = (count[:, s < -1.5].sum(axis=1) >= MIN_PIXELS_SIDE) & (count[:, s > 1.5].sum(axis=1) >= MIN_PIXELS_SIDE)
    return BinnedProfiles(phi, scale, s, value, count, usable)


def _blurred_ramp(u: np.ndarray) -> np.ndarray:
    """max(u, 0) convolved with the unit normal density (u in blur sigmas)."""
    return u * ndtr(u) + np.exp(-0.5 * u * u) / math.sqrt(2 * math.pi)


def _design(s: np.ndarray, sigma: float, rho: float, e: np.ndarray, gap: np.ndarray | None) -> np.ndarray:
    """The model's columns (..., J, P) for rim positions ``e`` (and inner-edge gaps broadcast with
    them; None: no inner edge)."""
    lin = s / max(abs(s[0]), abs(s[-1]))
    e = np.asarray(e, float)
    u = (e[..., None] - s) / sigma
    dim = 1.0 - (1.0 - rho) * ndtr(u)
    cols = [dim, dim * lin, math.sqrt(sigma) * ball_rim._blurred_sqrt(u), sigma * _blurred_ramp(u)]
    if gap is not None:
        u_in = (e[..., None] - np.asarray(gap, float)[..., None] - s) / sigma
        cols += [ndtr(u_in), np.exp(-0.5 * u_in * u_in)]
    return np.stack(np.broadcast_arrays(*cols), axis=-1)


def _fit(value: np.ndarray, count: np.ndarray, A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least squares of every bin's profile on every model: residual sums (K, ...) and
    coefficients (K, ..., P)."""
    K, J = value.shape
    P = A.shape[-1]
    outer = np.einsum("...jp,...jq->j...pq", A, A).reshape(J, -1)
    N = (count @ outer).reshape(K, *A.shape[:-2], P, P) + 1e-9 * np.eye(P)
    b = np.einsum("kj,...jp->k...p", count * value, A)
    coef = np.linalg.solve(N, b[..., None])[..., 0]
    rss = np.sum(count * value * value, axis=1).reshape((K,) + (1,) * (A.ndim - 2)) - np.sum(b * coef, axis=-1)
    return np.maximum(rss, 0.0), coef


def locate_silhouette(p: BinnedProfiles, sigma: float, rho, search: float = 1.0) -> SilhouetteEdges:
    """Each bin's rim within +-``search`` px of the outline (see the module docstring); ``rho`` the
    reflectivity, one for all bins or one per bin (fitted in groups of equal values to RHO_STEP)."""
    rho = np.broadcast_to(np.asarray(rho, float), (len(p.value),))
    q = np.round(rho / RHO_STEP) * RHO_STEP
    parts = [(q == v, float(v)) for v in np.unique(q)]
    if len(parts) == 1:
        return _locate(p, sigma, parts[0][1], search)
    out = SilhouetteEdges(np.zeros(len(q)), np.zeros(len(q)), np.zeros(len(q), bool), np.zeros(len(q), bool),
                          np.full(len(q), np.nan))
    for m, v in parts:
        sub = BinnedProfiles(p.phi[m], p.scale[m], p.s, p.value[m], p.count[m], p.usable[m])
        got = _locate(sub, sigma, v, search, cap=False)
        out.offset[m], out.weight[m], out.inner[m], out.ok[m] = got.offset, got.weight, got.inner, got.ok
        out.gap[m] = got.gap
    if out.ok.any():
        out.weight = np.where(out.ok, np.minimum(out.weight, 4.0 * np.median(out.weight[out.ok])), 0.0)
    return out


def _locate(p: BinnedProfiles, sigma: float, rho: float, search: float, cap: bool = True) -> SilhouetteEdges:
    e = np.arange(-search, search + 1e-9, GRID)
    gaps = np.arange(math.ceil(max(0.5, 1.25 * sigma) * 10.0) / 10.0, GAP_MAX, 0.1)
    K = len(p.value)
    rows = np.arange(K)
    n_obs = p.count.sum(axis=1)
    rss1, c1 = _fit(p.value, p.count, _design(p.s, sigma, rho, e, None))                       # (K, E)
    rss2, c2 = _fit(p.value, p.count, _design(p.s, sigma, rho, e[:, None], gaps[None, :]))     # (K, E, G)
    noise = np.maximum(rss2.reshape(K, -1).min(axis=1) / np.maximum(n_obs - 8, 1.0), 1e-9)
    # is there an edge inside the rim, and where? (the best rim and gap of the two-edge model)
    ie, ig = np.unravel_index(np.argmin(rss2.reshape(K, -1), axis=1), rss2.shape[1:])
    inner = rss2[rows, ie, ig] + INNER_PENALTY * noise < rss1.min(axis=1)
    c = c2[rows, ie, ig]
    ratio = np.abs(c[:, 4]) / np.maximum((1.0 - rho) * np.abs(c[:, 0]), 1e-12)   # its step over the rim's
    inner &= ratio >= INNER_STEP_MIN
    # the rim itself from the one-edge model, with that edge (as the two-edge model fitted it, held) taken
    # off the profile and over a window that stops INNER_CLEAR sigmas short of it: fitting the edge
    # alongside lets it trade against the rim (see the module docstring)
    q = e[ie] - gaps[ig]
    u_in = (q[:, None] - p.s[None, :]) / sigma
    edge = c[:, 4:5] * ndtr(u_in) + c[:, 5:6] * np.exp(-0.5 * u_in * u_in)
    value = np.where(inner[:, None], p.value - edge, p.value)
    count = np.where(inner[:, None] & (p.s[None, :] < (q + INNER_CLEAR * sigma)[:, None]), 0.0, p.count)
    rss, coef = _fit(value, count, _design(p.s, sigma, rho, e, None))
    # an edge so near the rim that the window keeps too little inside it: nothing there tells the two
    # apart. One that steps by less than the rim's own is left to the one-edge model; a larger one leaves
    # the bin unused
    near = inner & (gaps[ig] - INNER_CLEAR * sigma < INNER_WINDOW_MIN)
    small = near & (ratio < INNER_NEAR_STEP)
    rss = np.where(small[:, None], rss1, np.where(near[:, None], np.inf, rss))
    coef = np.where(small[:, None, None], c1, coef)
    count = np.where(small[:, None], p.count, count)
    # a rim needs a background there: the dimmed level must be positive
    curve = np.where(coef[..., 0] > 0, rss, np.inf)
    i = np.argmin(curve, axis=1)
    ii = np.clip(i, 1, len(e) - 2)
    y0, y1, y2 = curve[rows, ii - 1], curve[rows, ii], curve[rows, ii + 1]
    ok = np.isfinite(y0) & np.isfinite(y1) & np.isfinite(y2) & (i >= 1) & (i <= len(e) - 2) & p.usable
    y0, y1, y2 = (np.where(ok, y, 0.0) for y in (y0, y1, y2))
    d2 = y0 - 2 * y1 + y2
    ok &= d2 > 0
    pos = e[ii] + np.clip(0.5 * (y0 - y2) / np.where(d2 > 0, d2, 1.0), -0.5, 0.5) * GRID
    weight = 0.5 * d2 / (GRID * GRID) / noise
    # never more than the rim's own step can tell: ((1 - rho) B)^2 sum(count phi^2) / sigma^2 / noise
    step = (1.0 - rho) * np.abs(coef[rows, ii, 0])
    u = (pos[:, None] - p.s[None, :]) / sigma
    own = step ** 2 * np.sum(count * np.exp(-u * u), axis=1) / (2 * math.pi) / (sigma * sigma * noise)
    weight = np.where(ok, np.minimum(weight, own), 0.0)
    ok &= weight > 0
    if cap and ok.any():   # a noiseless bin would claim infinite precision
        weight = np.minimum(weight, 4.0 * np.median(weight[ok]))
    return SilhouetteEdges(np.where(ok, pos, 0.0), np.where(ok, weight, 0.0), inner, ok, np.where(inner, gaps[ig], np.nan))


@dataclass
class Reflectivity:
    """The rim's reflectivity as one view measured it: the median over the sectors used, and a line
    in the log of the background level through them, ratio = a + b ln(level). In light linearised
    through a response that is off, the ratio of two levels depends on the level; the line follows
    that (b is 0 when the sectors' levels span too little to say). ``spread``: the interquartile
    range of the sectors' ratios about that (a ball's rim has one reflectivity; sectors that
    disagree saw an edge inside the rim between it and their window)."""

    median: float
    sectors: int
    a: float
    b: float
    lo: float
    hi: float
    spread: float = 0.0

    @property
    def found(self) -> bool:
        """Whether the view gave a reflectivity: a median strictly between 0.05 and 1 (a rim darker
        inside than the background beside it)."""
        return math.isfinite(self.median) and 0.05 < self.median < 1.0

    def at(self, level: np.ndarray) -> np.ndarray:
        level = np.asarray(level, float)
        r = self.a + self.b * np.log(np.where(level > 0, level, 1.0))
        return np.clip(np.where(np.isfinite(r) & (level > 0), r, self.median), self.lo, self.hi)

    def per_bin(self, p: BinnedProfiles, sigma: float) -> np.ndarray:
        """Each bin's reflectivity at its own background level (just outside the rim's blur)."""
        level, n = _outside_level(p.s, p.count, p.value, sigma)
        return self.at(np.where(n > 0, level, -1.0))


def _outside_level(s: np.ndarray, count: np.ndarray, value: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Per row, the mean background just outside the rim's blur (RATIO_WINDOW[0] sigma out, 1.5 px
    wide) and the pixels it holds."""
    m = (s >= RATIO_WINDOW[0] * sigma) & (s <= RATIO_WINDOW[0] * sigma + 1.5)
    n = count[:, m].sum(axis=1)
    return (count[:, m] * value[:, m]).sum(axis=1) / np.maximum(n, 1e-9), n


def rim_reflectivity(p: BinnedProfiles, sigma: float) -> Reflectivity:
    """The ball's reflectivity at its rim from one view (``Reflectivity``; its median NaN when no
    sector shows a rim darker inside).

    Per sector (``RATIO_SECTORS`` groups of bins), the reflection from ``RATIO_WINDOW[0]`` blur
    sigmas inside the rim (clear of the rim's blur) to ``RATIO_LENGTH`` px further in is fitted
    with a line in sqrt(depth), which is how a smooth environment drifts there (its direction
    turns as sqrt(depth)), and extrapolated to the rim; over the background level just outside
    the blur that is the reflectivity. The window is short because it already sees the
    environment 20-30 degrees off the grazing direction (60 px of radius), where it is seldom
    straight: a sky brightening towards the horizon bends the reflection up along the sectors that
    run with the horizon, and the line through a longer window, extrapolated, reads low (on 150
    simulated hazard views at 0.35 px of blur, round the same outlines, 0.007 low on average to
    2.5 px inside the rim, 0.002 to 2.1 px). Sectors where the line does not fit (an edge or a
    light in that range) are left out while six or more others remain."""
    # on sectors of neighbouring bins: a bin alone holds too few pixels in these windows
    k = len(p.phi)
    g = max(1, k // RATIO_SECTORS)
    m = k // g * g
    count = p.count[:m].reshape(-1, g, len(p.s)).sum(axis=1)
    value = (p.count[:m] * p.value[:m]).reshape(-1, g, len(p.s)).sum(axis=1) / np.maximum(count, 1e-9)
    usable = p.usable[:m].reshape(-1, g).all(axis=1)
    start = RATIO_WINDOW[0] * sigma
    inner = (p.s <= -start) & (p.s >= -(start + RATIO_LENGTH))
    x = np.sqrt(-p.s[inner])[None, :]
    w, y = count[:, inner], value[:, inner]
    n = w.sum(axis=1)
    mx = (w * x).sum(axis=1) / np.maximum(n, 1e-9)
    my = (w * y).sum(axis=1) / np.maximum(n, 1e-9)
    sxx = (w * (x - mx[:, None]) ** 2).sum(axis=1)
    slope = (w * (x - mx[:, None]) * (y - my[:, None])).sum(axis=1) / np.maximum(sxx, 1e-12)
    at_rim = my - slope * mx
    misfit = np.sqrt((w * (y - at_rim[:, None] - slope[:, None] * x) ** 2).sum(axis=1) / np.maximum(n, 1e-9))
    outside, n_out = _outside_level(p.s, count, value, sigma)
    base = usable & (n >= 6) & (n_out >= 3) & (sxx > 0) & (outside > 0) & (at_rim > 0) & (at_rim < outside)
    smooth = base & (misfit < FLAT_TOL * outside)
    use = smooth if smooth.sum() >= 6 else base
    if not use.any():
        return Reflectivity(float("nan"), 0, float("nan"), 0.0, 0.0, 1.0)
    measured, lv = at_rim[use] / outside[use], np.log(outside[use])
    med = float(np.median(measured))
    lo, hi = float(measured.min()), float(measured.max())
    a, b, fitted = med, 0.0, False
    # the line only over backgrounds within a factor LEVEL_RANGE of the median one: a light or a
    # window beside the ball is no sample of the response's drift
    near = np.abs(lv - np.median(lv)) <= math.log(LEVEL_RANGE)
    ratio, lv = measured[near], lv[near]
    if len(ratio):   # and the bins' ratios kept within what those sectors measured
        lo, hi = min(float(ratio.min()), med), max(float(ratio.max()), med)
    # and only when many sectors carry the levels' spread: between a few odd sectors at another level
    # (beside a light's or a window's reflection) and the rest, a line takes its slope from those few
    if len(ratio) >= 8 and float(np.subtract(*np.percentile(lv, [80, 20]))) > LEVEL_SPAN:
        # a robust line: least squares, then again without the sectors beyond 3 robust sigmas
        keep = np.ones(len(ratio), bool)
        for _ in range(2):
            B, A0 = np.polyfit(lv[keep], ratio[keep], 1)
            res = ratio - (A0 + B * lv)
            mad = 1.4826 * float(np.median(np.abs(res[keep])))
            keep = np.abs(res) <= max(3.0 * mad, 1e-6)
            if keep.sum() < 6:
                break
        fitted = bool(keep.sum() >= 6)
        a, b = (float(A0), float(B)) if fitted else (med, 0.0)
    # how far the sectors disagree: about the line over the sectors it was fitted to, else about the median
    about = ratio - (a + b * lv) if fitted else measured
    spread = float(np.subtract(*np.percentile(about, [75, 25])))
    return Reflectivity(med, int(use.sum()), a, b, lo, hi, spread)


def printed_edge_blur(lin: np.ndarray, usable_px: np.ndarray, corners_px: np.ndarray, half: float = 3.0) -> float:
    """The image's blur sigma (px) as pixel-sampled profiles see it, from the ball marker's four
    outer edges (black border on white margin): per edge, the blurred step (level, slope, step)
    that fits its middle 60% best over a grid of positions and blurs; the median over the edges
    (NaN: none usable)."""
    c = np.asarray(corners_px, float)
    found = [e[0] for e in (printed_edge_fit(lin, usable_px, c, i, half) for i in range(4)) if e is not None]
    return float(np.median(found)) if found else float("nan")


def printed_edge_fit(lin: np.ndarray, usable_px: np.ndarray, corners_px: np.ndarray, i: int, half: float = 3.0,
                     span: tuple[float, float] = (0.2, 0.8)) -> tuple[float, float, np.ndarray] | None:
    """Edge ``i`` of a printed square (from corner i to corner i + 1 of ``corners_px``, (4, 2)) in
    the linear image: the blurred step that fits the part of it within ``span`` (fractions of its
    length from corner i; the middle 60% by default) best, within ``half`` px of the line through
    the two corners. Returns (blur sigma px, the step's offset from that line px,
    outward, to 0.005 px, and the outward unit normal), or None when the edge is too short or too
    little of it is usable."""
    h, w = lin.shape
    c = np.asarray(corners_px, float)
    p0, p1 = c[i], c[(i + 1) % 4]
    t = p1 - p0
    length = float(np.linalg.norm(t))
    if not length > 4.0:
        return None
    t /= length
    n = np.array([t[1], -t[0]])
    if n @ ((p0 + p1) / 2 - c.mean(axis=0)) < 0:
        n = -n
    x0, x1 = max(0, math.floor(min(p0[0], p1[0]) - half - 2)), min(w - 1, math.ceil(max(p0[0], p1[0]) + half + 2))
    y0, y1 = max(0, math.floor(min(p0[1], p1[1]) - half - 2)), min(h - 1, math.ceil(max(p0[1], p1[1]) + half + 2))
    if x1 <= x0 or y1 <= y0:
        return None
    yy, xx = np.mgrid[y0:y1 + 1, x0:x1 + 1]
    q = np.stack([xx.ravel(), yy.ravel()], axis=1).astype(np.float64)
    along, s = (q - p0) @ t, (q - p0) @ n
    m = (along > span[0] * length) & (along < span[1] * length) & (np.abs(s) <= half)
    m &= usable_px[q[:, 1].astype(int), q[:, 0].astype(int)]
    if m.sum() < 20:
        return None
    s, v = s[m], lin[q[m, 1].astype(int), q[m, 0].astype(int)]
    sigmas = np.arange(0.25, 1.5 + 1e-9, 0.01)
    pos = np.arange(-1.0, 1.0 + 1e-9, 0.02)
    # coarse grid first, then the 0.01 px grid of blurs round its best, then the position to 0.005 px
    best_s, best_e = _best_step(s, v, half, sigmas[::5], pos[::5])
    fine_s = sigmas[np.abs(sigmas - best_s) <= 0.055]
    fine_e = pos[np.abs(pos - best_e) <= 0.11]
    sigma, edge = _best_step(s, v, half, fine_s, fine_e)
    edge = _best_step(s, v, half, np.array([sigma]), edge + np.arange(-0.02, 0.02 + 1e-9, 0.005))[1]
    return sigma, edge, n


def _best_step(s: np.ndarray, v: np.ndarray, half: float, sigmas: np.ndarray, pos: np.ndarray) -> tuple[float, float]:
    """The blur and position of the blurred step (with level and slope) that fits (s, v) best."""
    u = (s[None, None, :] - pos[None, :, None]) / sigmas[:, None, None]
    A = np.stack(np.broadcast_arrays(np.ones_like(u), (s / half)[None, None, :], ndtr(u)), axis=-1)
    Q, _ = np.linalg.qr(A)
    rss = np.sum(v * v) - np.sum(np.einsum("j,sejp->sep", v, Q) ** 2, axis=-1)
    i, j = np.unravel_index(np.argmin(rss), rss.shape)
    return float(sigmas[i]), float(pos[j])


def edge_rays(p: BinnedProfiles, edges: SilhouetteEdges, axis: np.ndarray, alpha: float) -> np.ndarray:
    """Unit rays (K, 3) through each bin's rim: the outline cone widened by offset / scale."""
    return cone.outline_dirs(axis, alpha + edges.offset / p.scale, p.phi)
