"""The mirror ball's rim, told apart from the reflections just inside it.

Near its rim a mirror ball shows, compressed into a few pixels, what lies almost straight behind
it; a horizon, a window frame or a light reflected there is an edge a pixel or two inside the rim,
often far stronger than the rim itself. The rim has a shape those edges lack: it is the outermost
edge, and across it the image goes from the ball's reflection of what lies behind it to that
same background seen directly, so the reflection (times the ball's reflectivity, below 1) is the
darker side.

Along each ray the intensity profile is fitted, by variable projection (Golub & Pereyra, "The
differentiation of pseudo-inverses and nonlinear least squares problems whose variables
separate", SIAM J. Numer. Anal. 10, 1973: the linear coefficients are eliminated, the edge
positions searched on a grid), with a model of the rim and at most one more edge inside it::

    I(s) = c0 + c1 s + c_in Phi((e_in - s) / sigma) + c_rim Phi((e_rim - s) / sigma),   e_in < e_rim

(s the signed distance along the ray, outward; Phi the normal CDF, a blurred step; sigma the
blur, chosen per ray among SIGMAS up to the one measured on the ball marker's printed edges,
``edge_blur``: the reflection's compressed fine structure near the rim passes for extra blur, and
a model rim blurred too much sits inside the true one). The rim is ``e_rim`` with ``c_rim < 0``
(darker inside). Each ray's weight is the Fisher information of ``e_rim`` (the curvature of the
residual over ``e_rim``, over the noise variance), so rays whose rim is weak, or has a second
edge too close to resolve, count little in the outline fit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.special import ndtr

STEP = 0.25      # profile sampling along a ray, px
INNER = 7.0      # window inside the current outline, px
OUTER = 5.0      # window outside it, px
SEARCH = 3.0     # the rim is looked for within +-SEARCH px of the current outline
SIGMAS = (0.35, 0.5, 0.7, 0.95)
MIN_RIM_SNR = 3.0   # the rim's step over the profile's noise (standard deviation)
MAX_RIM_STEP = 0.5  # the rim's step at most this fraction of the background's level (image codes)
EDGE_HALF = 3.0  # half-window across a printed edge, px


@dataclass
class RimEdges:
    """Per ray: rim position (px along the ray from the outline point, outward), its weight (1/px^2),
    the rim's step (inside minus outside, image units), the background level outside, the inner
    edge's distance inside the rim (inf when the ray has one edge) and whether the ray was usable."""

    offset: np.ndarray
    weight: np.ndarray
    step: np.ndarray
    outside: np.ndarray
    gap: np.ndarray
    ok: np.ndarray
    sigma: float


def profiles(gray: np.ndarray, centre_px: np.ndarray, outline_px: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                                         np.ndarray, np.ndarray]:
    """Bilinear intensity profiles along the rays from ``centre_px`` through ``outline_px``:
    sample positions s (J,), profiles (K, J), unit outward directions (K, 2) and which rays lie
    wholly inside the image (K,)."""
    n = outline_px - centre_px
    nn = np.linalg.norm(n, axis=1, keepdims=True)
    n = n / np.where(nn > 1e-9, nn, 1.0)
    s = np.arange(-INNER, OUTER + 1e-9, STEP)
    prof, inside = _sample_lines(gray, outline_px, n, s)
    return s, prof, n, inside


def _sample_lines(gray: np.ndarray, origin_px: np.ndarray, direction: np.ndarray, s: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear samples (K, J) of ``gray`` at origin_px[k] + s[j] direction[k], and which lines lie
    wholly inside the image (K,)."""
    import cv2

    q = origin_px[:, None, :] + s[None, :, None] * direction[:, None, :]
    prof = cv2.remap(gray.astype(np.float32), q[..., 0].astype(np.float32), q[..., 1].astype(np.float32),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    h, w = gray.shape
    inside = ((q[..., 0] >= 0) & (q[..., 0] <= w - 1) & (q[..., 1] >= 0) & (q[..., 1] <= h - 1)).all(axis=1)
    return prof, inside


def _design(s: np.ndarray, sigma: float, e_rim: np.ndarray, gap: np.ndarray) -> np.ndarray:
    """The model's columns (..., J, 5) for rim positions and inner-edge gaps broadcast together:
    level, slope, the rim's step, the inner feature's step and its bump (a thin line, or the step's
    own shape, which a response curve makes asymmetric), and the reflection's rise or fall towards
    the rim."""
    lin = s / max(abs(s[0]), abs(s[-1]))
    e_rim, gap = np.broadcast_arrays(np.asarray(e_rim, float), np.asarray(gap, float))
    u_rim = (e_rim[..., None] - s) / sigma
    u_in = (e_rim[..., None] - gap[..., None] - s) / sigma
    A = np.empty((*e_rim.shape, len(s), 6))
    A[..., 0] = 1.0
    A[..., 1] = lin
    A[..., 2] = ndtr(u_rim)
    A[..., 3] = ndtr(u_in)
    A[..., 4] = np.exp(-0.5 * u_in ** 2)
    # the reflection inside the rim: at depth d it shows directions 2 sqrt(2 d / r) off the one behind
    # the ball, so its brightness runs as sqrt(d) there (blurred like the rest)
    A[..., 5] = math.sqrt(sigma) * _blurred_sqrt(u_rim)
    return A


_SQ_X = np.linspace(-8.0, 80.0, 8801)


def _sqrt_table() -> np.ndarray:
    t = np.linspace(-8.0, 8.0, 1601)
    w = np.exp(-0.5 * t ** 2)
    w /= w.sum()
    return np.array([np.sum(w * np.sqrt(np.maximum(x - t, 0.0))) for x in _SQ_X])


_SQ_Y = _sqrt_table()


def _blurred_sqrt(u: np.ndarray) -> np.ndarray:
    """sqrt(max(u, 0)) convolved with the unit normal density (u in blur sigmas)."""
    return np.interp(u, _SQ_X, _SQ_Y)


@lru_cache(maxsize=16)
def _basis(s_key: tuple[float, ...], sigma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The grid's models, which the profiles do not change (so one view's passes share them): rim
    positions (E,), gaps (G,), each model's orthonormal basis (J, E*G*P) and the rows that give its
    level, slope and rim step from a profile (J, E*G*3)."""
    s = np.asarray(s_key)
    e = np.arange(-SEARCH, SEARCH + 1e-9, 0.1)
    g = _gaps(sigma)
    Q, R = np.linalg.qr(_design(s, sigma, e[:, None], g[None, :]))     # (E, G, J, 6), (E, G, 6, 6)
    E, G, J, P = Q.shape
    coef = Q @ np.linalg.inv(R).transpose(0, 1, 3, 2)[..., :3]          # coefficients = R^-1 Q^T p
    return e, g, Q.transpose(2, 0, 1, 3).reshape(J, E * G * P), coef.transpose(2, 0, 1, 3).reshape(J, E * G * 3)


def _grid(s: np.ndarray, sigma: float, prof: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every ray's fit to every model on the grid: rim positions (E,), gaps (G,), the residual sum
    of squares (K, E, G), the rim's step c_rim (K, E, G) and the background level at the rim (K, E, G), by
    projection on each model's basis."""
    e, g, Q, coef = _basis(tuple(float(x) for x in s), float(sigma))
    K, E, G = len(prof), len(e), len(g)
    proj = (prof @ Q).reshape(K, E, G, -1)
    rss = np.sum(prof ** 2, axis=1)[:, None, None] - np.einsum("kegp,kegp->keg", proj, proj)
    c = (prof @ coef).reshape(K, E, G, 3)
    outside = c[..., 0] + c[..., 1] * (e[None, :, None] / max(abs(s[0]), abs(s[-1])))   # the background at the rim
    return e, g, np.maximum(rss, 0.0), c[..., 2], outside


def _gaps(sigma: float) -> np.ndarray:
    # from just resolvable to the window's depth (a feature that deep is as good as none)
    # on the rim grid's own 0.1 px lattice, so that the inner edge can hold still while the rim moves
    return np.arange(math.ceil(max(0.5, 1.25 * sigma) * 10.0) / 10.0, INNER - SEARCH - 0.4, 0.1)


def locate_rim(s: np.ndarray, prof: np.ndarray, valid: np.ndarray, sigma: float | None = None) -> RimEdges:
    """The rim along every ray (see the module docstring): per ray the best model over the blur,
    the rim's position and the inner feature's, among those whose rim is darker inside."""
    K = len(prof)
    rows = np.arange(K)
    best = np.full(K, np.inf)
    pick = np.zeros((K, 3), int)          # per ray: blur index, rim index, gap index of its best model
    c_best = np.zeros(K)
    sigmas = SIGMAS
    if sigma is not None and math.isfinite(sigma):
        # the reflection's own fine structure passes for more blur than there is: the measured blur bounds it
        sigmas = (*[x for x in SIGMAS if x < sigma], float(sigma))
    curves = np.empty((len(sigmas), K, 2 * int(round(SEARCH / 0.1)) + 1))
    for si, sg in enumerate(sigmas):
        e, g, rss, c_rim, outside = _grid(s, sg, prof)
        # a silhouette's profile: the reflection of the background just inside the rim, darker than the
        # background by the ball's reflectivity (over MAX_RIM_STEP of it would take a ball darker than any mirror)
        # and a step that stands out of the noise: else any ripple outside the rim could play the rim
        noise = np.maximum(rss.reshape(K, -1).min(axis=1) / (len(s) - 8), 1e-6)
        real = -c_rim > MIN_RIM_SNR * np.sqrt(noise)[:, None, None]
        rss = np.where(real & (-c_rim <= MAX_RIM_STEP * np.maximum(outside, 0.0)), rss, np.inf)
        gi_all = np.argmin(rss, axis=2)                                 # (K, E): best inner feature per rim
        curves[si] = np.take_along_axis(rss, gi_all[..., None], axis=2)[..., 0]
        kbest = np.argmin(curves[si], axis=1)
        val = curves[si][rows, kbest]
        better = val < best
        best = np.where(better, val, best)
        gi = gi_all[rows, kbest]
        pick[better] = np.stack([np.full(K, si), kbest, gi], axis=1)[better]
        c_best = np.where(better, c_rim[rows, kbest, gi], c_best)
    si, i, j = pick.T
    sig = np.asarray(sigmas, float)[si]
    gaps = [_gaps(sg) for sg in sigmas]
    gap = np.array([gaps[a][b] for a, b in zip(si, j)])
    ii = np.clip(i, 1, len(e) - 2)
    y0, y1, y2 = curves[si, rows, ii - 1], curves[si, rows, ii], curves[si, rows, ii + 1]
    found = np.isfinite(best) & (i >= 1) & (i <= len(e) - 2) & np.isfinite(y0) & np.isfinite(y1) & np.isfinite(y2)
    y0, y1, y2 = (np.where(found, y, 0.0) for y in (y0, y1, y2))
    d2 = y0 - 2 * y1 + y2
    found &= d2 > 0
    d2 = np.where(found, d2, 1.0)
    pos = np.where(found, e[ii] + np.clip(0.5 * (y0 - y2) / d2, -0.5, 0.5) * 0.1, 0.0)
    noise = np.maximum(y1 / (len(s) - 8), 1e-6)
    # Fisher information of the rim (1/px^2), less where a second edge is too close to tell apart
    close = np.clip((gap - sig) / (2.0 * sig), 0.0, 1.0) ** 2
    # and never more than the rim's own step can tell (its Fisher information alone)
    u = (pos[:, None] - s[None, :]) / sig[:, None]
    own = c_best ** 2 * np.sum(np.exp(-u * u), axis=1) / (2 * math.pi) / (sig * sig * noise)
    weight = np.where(found, np.minimum(0.5 * d2 / 0.1 ** 2 / noise, own) * close, 0.0)
    ok = found & valid & (np.abs(c_best) > 4.0 * np.sqrt(noise)) & (weight > 0)   # the rim stands out of the noise
    # a noiseless profile would claim infinite precision: cap each ray at 4x the median's weight
    if ok.any():
        weight = np.minimum(weight, 4.0 * np.median(weight[ok]))
    return RimEdges(np.where(found, pos, 0.0), np.where(ok, weight, 0.0), np.where(found, c_best, 0.0), np.zeros(K),
                    np.where(found, gap, np.inf), ok, float(np.median(sig[ok])) if ok.any() else float("nan"))


def sector_bias(phi: np.ndarray, resid_px: np.ndarray, weight: np.ndarray, sectors: int = 8
                ) -> tuple[np.ndarray, np.ndarray]:
    """Per sector of the outline (``sectors`` equal ones, the first centred on +u, then towards +v): the weighted mean
    residual (px, outward positive; NaN where the sector holds no weight) of the edge points the
    fit used, and the sector's share of the total weight. A rim pulled in along one side leaves
    its sector inside the fitted outline and the opposite one outside it."""
    k = (np.floor(((phi + math.pi / sectors) % (2 * math.pi)) / (2 * math.pi) * sectors)).astype(int) % sectors
    tot = float(np.sum(weight))
    bias = np.full(sectors, np.nan)
    share = np.zeros(sectors)
    for j in range(sectors):
        wj = weight[k == j]
        if wj.sum() > 0:
            bias[j] = float(np.sum(wj * resid_px[k == j]) / wj.sum())
            share[j] = float(wj.sum() / tot) if tot > 0 else 0.0
    return bias, share


def edge_blur(gray: np.ndarray, ends: np.ndarray, outward: np.ndarray) -> float:
    """The image's blur (sigma, px, as the rim's profiles see it) from printed straight edges.

    ends: (N, 2, 2) the two end points of each edge (px); outward: (N, 2) unit normals. Profiles
    across the middle 60% of each edge, sampled as ``profiles`` samples the rim, are fitted with a
    blurred step (level, slope, step) over a grid of positions and blurs; the median of the
    profiles' own best blurs is returned (robust to a crowded or damaged edge; NaN: none usable).
    """
    t = np.linspace(0.2, 0.8, 16)
    pts = (ends[:, None, 0] * (1 - t)[None, :, None] + ends[:, None, 1] * t[None, :, None]).reshape(-1, 2)
    n = np.repeat(outward, len(t), axis=0)
    s = np.arange(-EDGE_HALF, EDGE_HALF + 1e-9, STEP)
    prof, inside = _sample_lines(gray, pts, n, s)
    prof = prof[inside]
    if len(prof) < 8:
        return float("nan")
    e = np.arange(-1.5, 1.5 + 1e-9, 0.05)
    sig = np.arange(0.3, 1.2 + 1e-9, 0.025)
    step = ndtr((s[None, None, :] - e[None, :, None]) / sig[:, None, None])   # (S, E, J), lighter outwards
    A = np.stack(np.broadcast_arrays(np.ones_like(step), (s / EDGE_HALF)[None, None, :], step), axis=-1)
    Q, _ = np.linalg.qr(A)
    proj = np.einsum("kj,sejp->ksep", prof, Q)
    rss = np.sum(prof ** 2, axis=1)[:, None, None] - np.sum(proj ** 2, axis=-1)   # (K, S, E)
    return float(np.median(sig[np.argmin(rss.min(axis=2), axis=1)]))
