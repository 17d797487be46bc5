"""Does each frame's brightness follow its stated exposure? One screen for the merge and the calibration.

A camera that ignores an exposure request (it kept the previous time, or its auto-exposure took
over) gives a frame whose codes belong to another exposure. Every radiance computed with the stated
time is then wrong by the ratio, so both the merge and the response calibration ask of each frame:
what exposure x gain does it look like, relative to the other frames?

The answer is a frame's *apparent exposure factor*, apparent / stated: exp of the median, over its
well-exposed samples, of the log ratio between what the frame says and what the other frames say.
The two callers measure those log ratios differently, because they stand at different points:

- the merge has a response (``exposure_factors``): per sample, the frame's radiance
  ``inverse[code] / (t g)`` against the maximum-likelihood radiance of the other frames,
  ``sum x / g / sum t`` (the merge's own estimate, Granados et al. 2010);
- the calibration has no response yet: it fits one (Debevec & Malik 1997), and a frame's residuals
  ``g(z) - ln E - ln t`` (``residual_factors``) are its log ratios against the curve and the other
  frames' consensus on each pixel's radiance.

The rest is shared (``screen``): a frame is judged only where well exposed (codes from a tenth of
the usable range up: the darkest codes carry black-level offsets, flare and quantisation that say
nothing about the exposure); factors are compared with each other, since a factor shared by every
frame is only a scale; the worst frame beyond ``tolerance`` is excluded, warned about or refused,
and the rest is measured again without it; at most half the frames are ever left out, and only
from 3 frames up, since with two one cannot tell which is wrong.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from processing.errors import InputError
from processing.hdr import merge_compiled

MISMATCH_ACTIONS = ("exclude", "warn", "error")
_MIN_RESPONSE_SAMPLES = 50  # samples a frame needs to be judged against a known response
_MIN_RESIDUAL_SAMPLES = 20  # residuals a frame needs to be judged by the calibration (all channels)


def check_action(action: str) -> None:
    """Refuse an ``on_mismatch`` that is not one of ``MISMATCH_ACTIONS`` (``InputError``)."""
    if action not in MISMATCH_ACTIONS:
        raise InputError(f"on_mismatch must be one of {', '.join(MISMATCH_ACTIONS)}, got {action!r}")


def check_tolerance(tolerance: float) -> None:
    """Refuse an ``exposure_tolerance`` that is not a factor above 1 (``InputError``)."""
    if not (math.isfinite(tolerance) and tolerance > 1):
        raise InputError(f"exposure_tolerance must be a factor above 1, got {tolerance}")


def judged_from(lo: int, hi: int) -> int:
    """The lowest code a frame is judged at: a tenth of the usable codes lo..hi, at least lo."""
    return max(lo, (hi + 1) // 10)


def median_factor(log_ratios: np.ndarray, min_samples: int) -> float:
    """exp of the median log ratio: a frame's apparent / stated exposure; NaN below ``min_samples``."""
    if len(log_ratios) < min_samples:
        return float("nan")
    return float(np.exp(np.median(log_ratios)))


def exposure_factors(images, exposures_s, gains, inverse, lo: int, hi: int, max_pixels: int = 6000) -> np.ndarray:
    """Each frame's apparent exposure over its stated one, judged against the other frames.

    Parameters
    ----------
    images : frames (H, W, 3) uint8 or uint16 RGB codes.
    exposures_s : exposure time of each frame, seconds.
    gains : analogue gain of each frame, a multiplier.
    inverse : (3, 2**bits) inverse response: the normalised linear value of each code.
    lo, hi : the usable codes (below lo black, above hi clipped).
    max_pixels : the ratios are taken on a regular subsample of at most this many pixels.

    Returns
    -------
    np.ndarray
        (J,) float64: for the samples usable in frame j (and well exposed there) and in some other
        frame, the median ratio of frame j's radiance to the maximum-likelihood radiance of the
        others. NaN where fewer than 50 samples qualify.
    """
    t = np.asarray(exposures_s, np.float64)
    g = np.asarray(gains, np.float64)
    h, w, _ = images[0].shape
    step = max(1, int(math.ceil(math.sqrt(h * w / max_pixels))))
    judge_lo = judged_from(lo, hi)
    if merge_compiled.use_compiled():
        ratios = merge_compiled.exposure_ratios(images, inverse, t, g, lo, hi, judge_lo, step)
        return np.array([median_factor(r, _MIN_RESPONSE_SAMPLES) for r in ratios])
    sub = np.stack([im[step // 2::step, step // 2::step].reshape(-1, 3) for im in images])  # (J, N, 3)
    ch = np.broadcast_to(np.arange(3), sub.shape)
    x = inverse[ch, sub] / g[:, None, None]
    ok = (sub >= lo) & (sub <= hi) & (x > 0)
    judged = ok & (sub >= judge_lo)
    num = np.where(ok, x, 0.0).sum(axis=0)
    den = np.where(ok, t[:, None, None], 0.0).sum(axis=0)
    out = np.full(len(images), np.nan)
    for j in range(len(images)):
        rest_den = den - t[j]
        sel = judged[j] & (rest_den > 0)
        others = (num[sel] - x[j][sel]) / rest_den[sel]  # the ML radiance of the other frames
        good = others > 0
        r = np.log(x[j][sel][good] / t[j]) - np.log(others[good])
        out[j] = median_factor(r, _MIN_RESPONSE_SAMPLES)
    return out


def residual_factors(codes: Sequence[np.ndarray], residuals: Sequence[np.ndarray], lo: int, hi: int) -> list[float]:
    """Each frame's apparent exposure over its stated one, from a fitted response's log residuals.

    Parameters
    ----------
    codes : per channel, (P, J) codes of the sampled pixels in each frame.
    residuals : per channel, (P, J) log residuals ``g(z) - ln E - ln t`` of those samples (Debevec &
        Malik 1997's model, ln E the pixel's fitted log radiance), NaN where a sample was not used.
    lo, hi : the usable codes of the fit.

    Returns
    -------
    list of float
        Per frame, exp of its median residual over the well-exposed samples of every channel; NaN
        where fewer than 20 qualify.
    """
    well = judged_from(lo, hi)
    judged = [np.where(z >= well, r, np.nan) for z, r in zip(codes, residuals)]
    out = []
    for j in range(judged[0].shape[1]):
        v = np.concatenate([r[:, j] for r in judged])
        out.append(median_factor(v[np.isfinite(v)], _MIN_RESIDUAL_SAMPLES))
    return out


def relative_factors(factors) -> np.ndarray:
    """Factors over their geometric median (from 3 finite ones up): only departures from the others count."""
    f = np.asarray(factors, np.float64)
    fin = np.isfinite(f) & (f > 0)
    if fin.sum() < 3:
        return f
    return f / math.exp(float(np.median(np.log(f[fin]))))


@dataclass
class Screened:
    """What the screen decided.

    Attributes
    ----------
    keep : indices of the frames kept, in their order.
    factors : each frame's apparent exposure factor as measured (the last measurement it was part of).
    relative : the same over the kept frames' geometric median, as the decisions saw them.
    warnings : one sentence per frame found off, saying what was done with it.
    """

    keep: list[int]
    factors: list[float]
    relative: list[float]
    warnings: list[str]


def screen(measure: Callable[[list[int]], Sequence[float]], exposures_s: np.ndarray, tolerance: float, action: str,
           *, stage: str, suspect: str | None = None, effective: np.ndarray | None = None) -> Screened:
    """Leave out (or report) the frames whose brightness contradicts their stated exposure.

    Parameters
    ----------
    measure : given the indices of the frames kept so far, their apparent exposure factors (NaN
        where a frame cannot be judged): ``exposure_factors`` or ``residual_factors`` on them.
    exposures_s : stated exposure time of every frame, seconds (for the messages).
    tolerance : a frame whose relative factor is beyond this factor either way is off.
    action : ``"exclude"`` the worst frame off (with a warning) and measure again, only
        ``"warn"``, or raise ``InputError`` (``"error"``).
    stage : what a left-out frame is left out of (``"merge"``, ``"calibration"``), for the message.
    suspect : another possible cause named in the message (the merge: "the response is wrong").
    effective : exposure x gain of every frame; when given, a frame is left out only if at least
        two different ones remain (``InputError`` otherwise), as a calibration needs.

    Returns
    -------
    Screened
        The frames kept, their measured and relative factors, and the warnings.
    """
    check_action(action)
    check_tolerance(tolerance)
    n = len(exposures_s)
    keep = list(range(n))
    factors = [float("nan")] * n
    relative = [float("nan")] * n
    warnings: list[str] = []
    for _ in range(n // 2 + 1):
        f = np.asarray(measure(keep), np.float64)
        rel = relative_factors(f)
        for i, fi, ri in zip(keep, f, rel):
            factors[i], relative[i] = float(fi), float(ri)
        fin = np.isfinite(rel) & (rel > 0)
        dev = np.where(fin, np.abs(np.log(np.where(fin, rel, 1.0))), 0.0)
        k = int(np.argmax(dev))
        if dev[k] <= math.log(tolerance):
            break
        i = keep[k]
        stated = exposures_s[i] * 1e6
        msg = (f"frame {i} (exposure {stated:.0f} us) is exposed like {stated * rel[k]:.0f} us (x{rel[k]:.2f} against "
               "the other frames): the camera may have ignored the exposure request"
               + (f", or {suspect}" if suspect else ""))
        if action == "error":
            raise InputError(msg, kind="exposures")
        if action == "warn" or len(keep) < 3 or n - len(keep) + 1 > n // 2:
            warnings.append(msg + "; kept")
            break
        warnings.append(msg + f"; left out of the {stage}")
        keep.pop(k)
        if effective is not None and len(np.unique(effective[keep])) < 2:
            raise InputError(msg + "; too few consistent frames remain", kind="exposures")
    return Screened(keep, factors, relative, warnings)
