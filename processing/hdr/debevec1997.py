"""Camera response calibration from an exposure bracket, monotonic and smooth by construction.

The model is Debevec & Malik's (SIGGRAPH 1997, "Recovering high dynamic range radiance maps from
photographs"): a pixel p of radiance E_p seen at exposure t_j (times gain) gives the code z_pj with

    g(z_pj) = ln E_p + ln t_j,            g = ln f^-1, the log inverse response,

solved per channel by least squares over sampled pixels, with a smoothness penalty. What differs:

- **Monotonic by construction.** g is parameterised by its increments between knots,
  g(k + 1) - g(k) = d_k >= delta > 0, and solved as a bound-constrained least-squares problem
  (Lawson & Hanson's active-set NNLS). The result is strictly increasing, whatever the data.
- **Smooth where it matters, exact for power laws.** The penalty is on the second difference of
  the log-log slope s = dg / d ln z between neighbouring knots, not on g''. Every gamma curve has a
  constant s and a slope changing linearly costs nothing, so gammas, toes and shoulders keep their
  shape; the curve's ends, where data is thin, continue the trend the data shows. This matters
  because with exposures in a geometric progression (ratio r) the data cannot see any error in g
  that is periodic in log exposure with period ln r: only the prior chooses among those curves, and
  a third-order prior damps such oscillations far more than the slow changes of a real curve.
- **Noise-aware weights.** A first pass uses Debevec's hat weights; the residuals then fit a noise
  model var(ln x) = q(z) + a / x + b (code quantisation q from the curve's slope, shot noise a / x,
  a floor b), and the second pass weights each sample by its inverse variance (Robertson et al. 2003
  weight by the same kind of variance).
- **The log radiances are eliminated** in closed form (a weighted mean per pixel), leaving only the
  curve's K - 2 increments as unknowns.
- **Reproducible.** Pixels come from a fixed grid, filtered to smooth regions (where a slight blur or
  misalignment changes little), stratified over each frame's code range and drawn in an order fixed
  by ``seed``.
- **Verified.** Each frame's median residual is its apparent exposure error; a frame off by more than
  ``exposure_tolerance`` (a camera that ignored the exposure request) is reported with its index and,
  by default, left out and the curve solved again (``processing.hdr.exposure_screen``, the screen
  the merge uses too).

Normalisation: equal codes are neutral at the reference code (the middle of the usable range: all
channels get the same value there), and one common scale puts the largest channel's value at the
white level (the saturation code) at 1. The absolute scale of radiance is not observable from a
bracket: merged radiance is relative (``radiance_per_unit`` 1).

16-bit frames: the curve has ``knots`` (default 1024) knots spread evenly over the code range, each
code entering the data term by linear interpolation of g between its two knots; the stored table
has those knots and ``processing.hdr.response.inverse_table`` resamples it to 65536 codes.
"""
from __future__ import annotations

import logging
import math

import numpy as np

from processing.errors import InputError
from processing.hdr import exposure_screen
from processing.hdr.bracket import Bracket, check_bracket
from processing.hdr.nnls import nnls_quadratic

log = logging.getLogger(__name__)

METHOD = "debevec1997-monotone"
_DELTA = 1e-6  # smallest increment of g between knots: keeps the table strictly increasing
_BINS = 32  # code bins per frame for the stratified sampling


def calibrate(images: list[np.ndarray], exposures_s, gains=None, *, samples: int = 2000,
              smoothness: float = 1.0, saturation_margin: float = 3, knots: int | None = None, seed: int = 0,
              exposure_tolerance: float = 1.5, on_mismatch: str = "exclude") -> dict:
    """Recover the inverse response of each channel from a bracket.

    Parameters
    ----------
    images : frames (H, W, 3) uint8 or uint16 RGB codes of a still scene, all the same size.
    exposures_s : exposure time of each frame in seconds (positive; any order).
    gains : analogue gain multiplier of each frame (default 1); exposure x gain is what counts.
    samples : about how many pixels to sample per channel. 2000 takes about 15% longer than 1000 and,
        on the benchmark's 3-frame, 3 EV bracket, lowers the merged radiance error by about 6%.
    smoothness : weight of the log-log-slope penalty (1 is a mild default; 0 leaves only the
        monotonicity constraint).
    saturation_margin : codes this close to the white level count as clipped (8-bit codes).
    knots : knots of the curve (256 for 8-bit frames, default 1024 for 16-bit).
    seed : fixes the pixel sampling order (same images and seed: the same curve).
    exposure_tolerance, on_mismatch : a frame whose apparent exposure differs from its stated one
        by more than this factor is left out (``"exclude"``, at most half of the frames), reported
        (``"warn"``) or refused (``"error"``).

    Returns
    -------
    dict
        A response manifest entry, ``{"model": "table", "inverse": [[K values] x 3], ...}`` with the
        method, normalisation, white level, frames used, samples, noise model, residual RMS and
        warnings; ``processing.hdr.response.inverse_table`` reads it.
    """
    exposure_screen.check_action(on_mismatch)
    if not (math.isfinite(smoothness) and smoothness >= 0):
        raise InputError(f"smoothness must be a number >= 0, got {smoothness}")
    if not (isinstance(samples, int) and samples >= 20):
        raise InputError(f"samples must be an integer >= 20, got {samples}")
    exposure_screen.check_tolerance(exposure_tolerance)
    br = check_bracket(images, exposures_s, gains)
    k = _knot_count(br.bits, knots)
    eff = br.exposures_s * br.gains
    if len(np.unique(eff)) < 2:
        raise InputError("calibration needs at least two different exposures")
    images = [np.ascontiguousarray(im) for im in images]
    fits: dict[str, dict] = {}

    def measure(keep: list[int]) -> list[float]:  # solve on these frames; judge them by the residuals
        with _one_blas_thread():
            fits["last"] = _fit(images, keep, eff, br, k, samples, smoothness, saturation_margin, seed)
        return fits["last"]["factors"]

    screened = exposure_screen.screen(measure, br.exposures_s, exposure_tolerance, on_mismatch,
                                      stage="calibration", effective=eff)
    warnings = br.warnings + screened.warnings
    for w in warnings:  # returned in the record; the caller reports them once
        log.debug("calibration: %s", w)
    return _manifest(fits["last"], br, screened, smoothness, seed, warnings)


def _knot_count(bits: int, knots: int | None) -> int:
    """Knots of the curve: 256 for 8-bit frames, ``knots`` (default 1024) for 16-bit."""
    k = 256 if bits == 8 else int(knots or 1024)
    if bits == 8 and knots not in (None, 256):
        raise InputError("8-bit frames are calibrated with 256 knots (one per code)")
    if not 16 <= k <= 4096:
        raise InputError(f"knots must be in [16, 4096], got {k}")
    return k


def _manifest(fit: dict, br: Bracket, screened: exposure_screen.Screened, smoothness: float, seed: int,
              warnings: list[str]) -> dict:
    """The response manifest entry of the final fit (``processing.hdr.response`` reads it)."""
    return {
        "model": "table",
        "inverse": fit["table"].tolist(),
        "bits": br.bits,
        "method": METHOD,
        "normalisation": "equal codes neutral at the reference code; the largest channel is 1 at the white level",
        "reference_code": fit["ref_code"],
        "white_level": br.white,
        "usable_codes": list(fit["range"]),
        "exposures_us": [float(v) for v in br.exposures_s * 1e6],
        "gains": [float(v) for v in br.gains],
        "frames_used": screened.keep,
        # the residuals fix each frame's exposure only up to a common scale: the relative factors
        "exposure_factors": screened.relative,
        "samples_per_channel": fit["samples"],
        "smoothness": float(smoothness),
        "seed": int(seed),
        "noise_model": fit["noise"],
        "white_point": fit["white"],
        "residual_rms": fit["rms"],
        "warnings": warnings,
    }


def _one_blas_thread():
    """The solves are small (K x K): threaded BLAS only adds waiting, badly so on a busy machine."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional: without it the result is the same, only slower under load
        import contextlib

        return contextlib.nullcontext()
    return threadpool_limits(1, user_api="blas")


def _fit(images, keep, eff, br: Bracket, k, samples, smoothness, margin, seed) -> dict:
    """Solve the curve on the frames ``keep``: its normalised table, each frame's apparent exposure
    factor (from the residuals), the noise models, RMS residuals and what was done at white."""
    ims = [images[i] for i in keep]
    top = (1 << br.bits) - 1
    ln_e = np.log(eff[keep])
    lo, hi = br.usable_range(margin)
    lo = max(lo, int(math.ceil(top / (k - 1))))  # below the first knot g is not modelled (knot 0 is black)
    if hi <= lo + 2:
        raise InputError("the usable code range is too small to calibrate (check the saturation margin)")
    picks, cand = _select(ims, lo, hi, samples, seed)
    scale = (k - 1) / top
    curves, noise, rms, counts, resid = [], [], [], [], []
    for c in range(3):
        z = picks[c]
        if len(z) < 10:
            raise InputError(f"too few pixels seen unclipped in two or more frames to calibrate channel "
                             f"{'RGB'[c]} (the bracket is nearly all black or all clipped)")
        d, model, r, res = _solve_channel(z, ln_e, k, scale, lo, hi, smoothness)
        curves.append(d)
        noise.append(model)
        rms.append(r)
        counts.append(int(len(z)))
        resid.append(res)
    factors = exposure_screen.residual_factors(picks, resid, lo, hi)
    # g at the knots, g(knot 1) = 0; the table is exp(g), knot 0 (code 0) maps to 0
    g = np.zeros((3, k))
    for c in range(3):
        g[c, 2:] = np.cumsum(curves[c])
    white_u = br.white * scale
    white_notes = []
    for c in range(3):
        g[c], note = _observe_white(g[c], cand[:, :, c], ln_e, lo, hi, br.white, scale)
        white_notes.append(note)
    ref_code = (lo + hi) // 2
    ref = np.array([np.interp(ref_code * scale, np.arange(k), g[c]) for c in range(3)])
    g -= ref[:, None]
    at_white = np.array([np.interp(white_u, np.arange(k), g[c]) for c in range(3)])
    g -= at_white.max()
    table = np.exp(g)
    table[:, 0] = 0.0
    return {"table": table, "factors": factors, "noise": noise, "rms": rms, "samples": counts,
            "ref_code": int(ref_code), "range": (int(lo), int(hi)), "white": white_notes}


def _observe_white(g, codes, ln_e, lo, hi, white, scale):
    """Raise the curve's top (hi .. white, unobserved) to the saturation level the data shows.

    A pixel at the white code in one frame and unclipped in the next shorter one had, in the longer
    frame, the linear value the shorter one predicts; the lowest of those predictions is where the
    sensor saturates. Taken (2nd percentile) only when many predictions crowd just above the
    extrapolated curve (for the frames' exposure step), i.e. when the scene really has pixels near
    the threshold; the curve is never lowered. Returns g (knots) and what was done.
    """
    order = np.argsort(ln_e, kind="stable")
    knots = np.arange(len(g), dtype=np.float64)
    preds = []
    gaps = []
    for a, b in zip(order[:-1], order[1:]):
        if ln_e[b] - ln_e[a] <= 1e-9:
            continue
        sel = (codes[b] >= white) & (codes[a] >= lo) & (codes[a] <= hi)
        if sel.any():
            preds.append(np.interp(codes[a][sel] * scale, knots, g) + ln_e[b] - ln_e[a])
            gaps.append(np.full(int(sel.sum()), ln_e[b] - ln_e[a]))
    hi_u, white_u = hi * scale, white * scale
    g_hi = float(np.interp(hi_u, knots, g))
    g_white = float(np.interp(white_u, knots, g))
    if not preds or white_u <= hi_u:
        return g, {"source": "extrapolated"}
    p = np.concatenate(preds)
    if len(p) < 30:
        return g, {"source": "extrapolated", "saturated_pixels": int(len(p))}
    est = float(np.percentile(p, 2))
    crowd = float(np.mean(p <= est + np.log(1.1)))
    # A pair of frames a factor F apart spreads its predictions over ln F: with radiances spread
    # evenly in log, ln(1.1) / ln F of them fall within 10% of the threshold. Half that density
    # (at most 10%) says the scene really has pixels there; wide steps (3 EV) need less crowding.
    needed = min(0.1, 0.5 * np.log(1.1) / max(float(np.median(np.concatenate(gaps))), 1e-9))
    if not (g_white < est <= g_white + np.log(1.3)) or crowd < needed:
        return g, {"source": "extrapolated", "saturated_pixels": int(len(p))}
    slope = (est - g_hi) / (white_u - hi_u)
    top = knots > hi_u
    g = g.copy()
    g[top] = np.maximum(g[top], g_hi + slope * (knots[top] - hi_u))
    return g, {"source": "observed", "saturated_pixels": int(len(p)), "raised_by": float(np.exp(est - g_white))}


def _select(images, lo, hi, target, seed) -> list[np.ndarray]:
    """Per channel, (P, J) codes of deterministic, stratified, smooth-region sample pixels."""
    h, w, _ = images[0].shape
    step = max(1, int(math.ceil(math.sqrt(h * w / 40000))))
    ys = np.arange(step // 2, h, step)
    xs = np.arange(step // 2, w, step)
    yy, xx = np.meshgrid(ys, xs, indexing="ij")
    yy, xx = yy.ravel(), xx.ravel()
    codes = np.stack([im[yy, xx].astype(np.int64) for im in images])  # (J, N, 3)
    # local contrast at each candidate, summed over frames and channels: prefer flat regions
    y1 = np.minimum(yy + 1, h - 1)
    x1 = np.minimum(xx + 1, w - 1)
    grad = np.zeros(len(yy))
    for im, zc in zip(images, codes):
        grad += (np.abs(im[y1, xx].astype(np.int64) - zc) + np.abs(im[yy, x1].astype(np.int64) - zc)).sum(axis=1)
    flat = grad <= np.quantile(grad, 0.75) if len(grad) >= 64 else np.ones(len(grad), bool)
    order = np.random.default_rng(seed).permutation(len(yy))
    order = order[flat[order]]
    nj = len(images)
    per_bin = max(2, int(math.ceil(target / (nj * _BINS))))
    out = []
    for c in range(3):
        zc = codes[:, order, c]  # (J, N')
        ok = (zc >= lo) & (zc <= hi)
        useful = ok.sum(axis=0) >= 2
        chosen = np.zeros(len(order), bool)
        for j in range(nj):
            b = np.where(ok[j] & useful, (zc[j] - lo) * _BINS // (hi - lo + 1), -1)
            for v in range(_BINS):
                idx = np.flatnonzero(b == v)[:per_bin]
                chosen[idx] = True
        out.append(zc[:, chosen].T.copy())  # (P, J)
    return out, codes


def _solve_channel(z, ln_e, k, scale, lo, hi, smoothness):
    """Increments d (K - 2) of g, the fitted noise model, RMS residual and per-frame residuals."""
    u = z * scale
    ok = (z >= lo) & (z <= hi)
    nv = k - 2
    # pass 1: hat weights, positive on the whole usable range
    mid = 0.5 * (lo + hi)
    w = np.where(ok, (0.5 * (hi - lo) + 1.0 - np.abs(z - mid)), 0.0)
    d = _solve(u, ok, w, ln_e, nv, smoothness)
    g = _g_of(d, u)
    r, lev = _residuals(g, ok, w, ln_e)
    # noise model from the residuals: r^2 / (1 - leverage) ~ q(z) + a / x + b
    slope = _slope(d, u) * scale  # dg per code
    q = slope ** 2 / 12.0
    x = np.exp(g - _g_of(d, np.array([[hi * scale]]))[0, 0])
    sel = ok & (lev < 0.999)
    y = r[sel] ** 2 / (1.0 - lev[sel]) - q[sel]
    a, b = _fit_ab(1.0 / np.maximum(x[sel], 1e-12), y)
    var = q + a / np.maximum(x, 1e-12) + b
    w2 = np.where(ok, 1.0 / np.maximum(var, 1e-12), 0.0)
    w2 *= np.count_nonzero(ok) / max(w2.sum(), 1e-300)
    d = _solve(u, ok, w2, ln_e, nv, smoothness)
    g = _g_of(d, u)
    r, _ = _residuals(g, ok, w2, ln_e)
    rms = float(np.sqrt(np.sum(w2 * r ** 2) / max(float(w2.sum()), 1e-300)))  # inverse-variance weighted
    return d, {"quantisation": "slope^2 / 12", "shot": float(a), "floor": float(b)}, rms, np.where(ok, r, np.nan)


def _fit_ab(inv_x, y):
    """Least squares y ~ a * inv_x + b with a, b >= 0."""
    if len(y) < 3:
        return 0.0, 1e-4
    m = np.stack([inv_x, np.ones_like(inv_x)], axis=1)
    sol, *_ = np.linalg.lstsq(m, y, rcond=None)
    a, b = sol
    if a < 0:
        a, b = 0.0, max(float(np.mean(y)), 0.0)
    elif b < 0:
        b = 0.0
        den = float(inv_x @ inv_x)
        a = max(float(inv_x @ y) / den, 0.0) if den > 0 else 0.0
    b = max(b, 1e-8)  # never an infinite weight
    return float(a), float(b)


def _step_hist(k0, a, vals, nv):
    """sum over samples of vals * row, row = the interpolation row of position (k0, a); (nv,)."""
    full = np.bincount(np.minimum(k0, nv), weights=vals, minlength=nv + 1)
    out = np.cumsum(full[::-1])[::-1][1:]  # row[v] = 1 for v < k0
    part = np.bincount(np.minimum(k0, nv), weights=vals * a, minlength=nv + 1)[:nv]
    return out + part


def _positions(u, nv):
    """Split knot positions u >= 1 into the index of their interval and the fraction into it.

    A sample's interpolation row is 1 for the intervals v < k0, ``a`` at v = k0 and 0 above, so that
    g(u) = sum_v row[v] d_v with g(knot 1) = 0.
    """
    s = np.clip(u - 1.0, 0.0, float(nv))
    k0 = np.minimum(np.floor(s).astype(np.int64), nv)
    return k0, s - k0


def _solve(u, ok, w, ln_e, nv, smoothness):
    """Increments of g minimising the weighted data misfit (ln E eliminated) plus the penalty.

    The normal matrix of the log radiances is diagonal, so they are eliminated by a Schur complement:
    H = A - sum_p W_p c_p c_p^T with A the rows' weighted Gram matrix (built from code histograms,
    since every row is a step) and c_p the weighted mean row of pixel p.
    """
    p, nj = u.shape
    w = np.where(ok, w, 0.0)
    wsum = w.sum(axis=1)
    wn = np.divide(w, wsum[:, None], out=np.zeros_like(w), where=wsum[:, None] > 0)
    ebar = (wn * ln_e[None, :]).sum(axis=1)
    k0, a = _positions(u, nv)
    sel = ok.ravel()
    kf, af, wf = k0.ravel()[sel], a.ravel()[sel], w.ravel()[sel]
    # A[v, v'] = sum w row[v] row[v']: steps overlap up to min(k0) ...
    tail = np.cumsum(np.bincount(np.minimum(kf, nv), weights=wf, minlength=nv + 1)[::-1])[::-1]
    idx = np.arange(nv)
    h = tail[np.maximum(idx[:, None], idx[None, :]) + 1].astype(np.float64)
    # ... plus the fractional entry at k0 against the full steps below it, and with itself
    col = np.bincount(np.minimum(kf, nv), weights=wf * af, minlength=nv + 1)[:nv]
    cross = np.where(idx[:, None] < idx[None, :], col[None, :], 0.0)
    h += cross + cross.T
    h[idx, idx] += np.bincount(np.minimum(kf, nv), weights=wf * af * af, minlength=nv + 1)[:nv]
    # c_p: weighted mean row of each pixel, as reverse cumulative sums of scattered weights
    rows_p = np.repeat(np.arange(p), nj)
    kk = np.minimum(k0.ravel(), nv)
    flat = rows_p * (nv + 1) + kk
    m_full = np.bincount(flat, weights=wn.ravel(), minlength=p * (nv + 1)).reshape(p, nv + 1)
    cbar = np.cumsum(m_full[:, ::-1], axis=1)[:, ::-1][:, 1:]
    cbar += np.bincount(flat, weights=(wn * a).ravel(), minlength=p * (nv + 1)).reshape(p, nv + 1)[:, :nv]
    h -= cbar.T @ (cbar * wsum[:, None])
    yf = (w * (ln_e[None, :] - ebar[:, None])).ravel()[sel]
    f = _step_hist(kf, af, yf, nv)
    # log-log slope penalty: s_v = m_v d_v, m_v the interval's centre in knot units
    n_data = max(float(np.count_nonzero(ok)), 1.0)
    k = nv + 2
    lam = smoothness * n_data * 0.08 * (k / 256.0) ** 3  # resolution independent: s'' ~ K^-2 per knot
    if lam > 0:
        h += lam * _penalty(nv)
    h = 0.5 * (h + h.T)
    h[idx, idx] += 1e-9 * max(float(np.trace(h)) / nv, 1e-12)
    # d = delta + e, e >= 0
    f_e = f - h @ np.full(nv, _DELTA)
    return _DELTA + nnls_quadratic(h, f_e)


def _penalty(nv: int) -> np.ndarray:
    """R^T R for the roughness of the log-log slope s_v = m_v d_v (m_v: the interval's centre).

    R takes second differences of s between neighbouring intervals: zero for every power law and
    for slopes that change linearly, so gammas, toes and shoulders keep their shape, while the
    oscillations the data cannot see (periodic in log exposure with the bracket's step) are damped.
    """
    m = np.arange(nv) + 1.5
    r = np.diag(m)
    r = r[2:] - 2.0 * r[1:-1] + r[:-2]
    return r.T @ r


def _g_of(d, u):
    """g at (fractional) knot positions u (any shape), g(knot 1) = 0, below knot 1 extended flat."""
    cum = np.concatenate([[0.0], np.cumsum(d)])  # g at knots 1 .. K-1
    return np.interp(u - 1.0, np.arange(len(cum)), cum)


def _slope(d, u):
    """dg per knot at positions u (the increment of the interval containing u)."""
    v = np.clip(np.floor(u - 1.0).astype(np.int64), 0, len(d) - 1)
    return d[v]


def _residuals(g, ok, w, ln_e):
    """Residuals g(z) - ln E - ln t with ln E the weighted mean per pixel, and each sample's leverage."""
    wsum = w.sum(axis=1, keepdims=True)
    wn = np.divide(w, wsum, out=np.zeros_like(w), where=wsum > 0)
    le = (wn * (g - ln_e[None, :])).sum(axis=1, keepdims=True)
    r = np.where(ok, g - le - ln_e[None, :], 0.0)
    return r, wn
