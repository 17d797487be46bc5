"""Bracket planning from metering: how short and how long the probe's exposures must be.

``meter`` captures verified frames of the probe, shortening the exposure while the brightest pixel
is clipped and lengthening it while the shadows sit in the noise; ``plan_from_meter`` then chooses
the shortest exposure so that the brightest pixel sits below ``highlight_headroom`` of saturation
and the longest so that the shadow percentile reaches ``shadow_target``, within the camera's
limits, and says when the range cannot be covered (a source clipped even at the shortest
exposure, shadows under-exposed at the longest).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from processing.errors import DeviceError
from processing.formats.take import Frame
from rig.capture.bracket import BracketPlan, capture_verified, quantise
from rig.capture.brightness import linearise


@dataclass(frozen=True)
class MeterSample:
    """One metering frame: normalised linear statistics over the region of interest."""

    exposure_us: int
    gain: float
    highlight: float       # the brightest pixel's largest channel, as a fraction of saturation
    highlight_clipped: bool
    shadow: float          # the shadow percentile of the channel mean, fraction of saturation
    shadow_reliable: bool  # above the noise floor and not clipped

    def to_json(self) -> dict:
        return {"exposure_us": self.exposure_us, "gain": self.gain, "highlight": round(self.highlight, 6),
                "highlight_clipped": self.highlight_clipped, "shadow": round(self.shadow, 6),
                "shadow_reliable": self.shadow_reliable}


@dataclass
class MeterResult:
    """Radiance rates (normalised linear per second at gain 1) of the brightest pixel and the shadows."""

    highlight_rate: float
    highlight_clipped_at_min: bool
    shadow_rate: float | None
    samples: list[MeterSample] = field(default_factory=list)
    last_frame: Frame | None = None


def frame_stats(image: np.ndarray, inverse: np.ndarray, roi: np.ndarray | None, shadow_percentile: float = 2.0,
                ignore_brightest: int = 0, floor: float = 0.02) -> tuple[float, bool, float, bool]:
    """(highlight, highlight_clipped, shadow, shadow_reliable) of one frame; see ``MeterSample``."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[..., None].repeat(3, axis=-1)
    top = inverse.shape[1] - 1
    sat = np.maximum(inverse[:, top], 1e-12)
    lin = linearise(img, inverse)
    lin *= (1.0 / sat).astype(np.float32)
    if roi is None:
        px, codes = lin.reshape(-1, 3), img.reshape(-1, img.shape[-1])
    else:
        if not roi.any():
            raise DeviceError("metering region is empty (check the probe geometry)")
        px, codes = lin[roi], img[roi]
    # channel-wise maxima/means: much faster than reductions over a length-3 axis
    peak = np.maximum(np.maximum(px[:, 0], px[:, 1]), px[:, 2])
    cmax = codes[:, 0] if codes.shape[1] == 1 else np.maximum(np.maximum(codes[:, 0], codes[:, 1]), codes[:, 2])
    clipped = cmax >= top - 1
    k = min(int(ignore_brightest), peak.size - 1)
    highlight = float(np.partition(peak, peak.size - 1 - k)[peak.size - 1 - k])  # the (k+1)-th brightest
    highlight_clipped = int(clipped.sum()) > k  # clipped pixels beyond the ones ignored
    mean = (px[:, 0] + px[:, 1] + px[:, 2]) * np.float32(1 / 3)
    shadow = float(np.percentile(mean, shadow_percentile))
    q = mean <= shadow
    shadow_reliable = bool(shadow >= floor and not clipped[q].any())
    return highlight, highlight_clipped, shadow, shadow_reliable


def meter(camera, inverse: np.ndarray, roi: np.ndarray | None = None, start_us: int | None = None,
          gain: float = 1.0, shadow_percentile: float = 2.0, ignore_brightest: int = 0,
          max_iterations: int = 12, timeout_s: float = 5.0) -> MeterResult:
    """Meter a camera: find the radiance rate of the brightest pixel and of the shadows.

    Captures verified frames, shortening the exposure (by up to 16x a step) while the brightest
    pixel is clipped and lengthening it while the shadows sit in the noise, within the camera's
    limits. ``roi`` (H, W) bool restricts the statistics (the ball's disc for a probe).
    """
    caps = camera.capabilities()
    emin, emax = int(caps.exposure_min_us), int(caps.exposure_max_us)
    e = int(start_us) if start_us else int(round(math.sqrt(emin * emax)))
    e = quantise(min(max(e, emin), emax), caps)
    samples: list[MeterSample] = []
    hl_rate = None
    hl_clipped_min = False
    sh_rate = None
    frame = None
    tried: set[int] = set()
    for _ in range(max_iterations):
        frame, _ = capture_verified(camera, e, gain, timeout_s=timeout_s)
        e_real, g_real = frame.meta.exposure_us, frame.meta.gain
        tried.add(e)
        hl, clip, sh, sh_ok = frame_stats(frame.image, inverse, roi, shadow_percentile, ignore_brightest)
        samples.append(MeterSample(int(e_real), float(g_real), hl, clip, sh, sh_ok))
        hx = max(e_real * g_real * 1e-6, 1e-12)
        if hl_rate is None and not clip and hl > 0.02:
            hl_rate = hl / hx
        if sh_rate is None and sh_ok:
            sh_rate = sh / hx
        if clip and e <= quantise(emin, caps):
            hl_clipped_min = True
            hl_rate = max(hl_rate or 0.0, 1.0 / hx)  # a lower bound: saturation over the shortest
        nxt = None
        if hl_rate is None and clip:
            nxt = max(emin, int(e / 16))
        elif hl_rate is None:  # everything dark: the highlight is in the noise
            nxt = min(emax, int(e * min(16.0, 0.5 / max(hl, 1e-3))))
        elif sh_rate is None and not sh_ok:
            if clip and sh >= 0.02:  # shadows bright yet clipped pixels in the percentile: go shorter
                nxt = max(emin, int(e / 4))
            else:
                nxt = min(emax, int(e * min(16.0, 0.25 / max(sh, 1e-3))))
        if nxt is None:
            break
        nxt = quantise(nxt, caps)
        if nxt in tried:
            break
        e = nxt
    if hl_rate is None:  # dark everywhere up to the longest exposure: the brightest is below the floor
        hl_rate = 0.02 / max(emax * gain * 1e-6, 1e-12)
    return MeterResult(float(hl_rate), hl_clipped_min, None if sh_rate is None else float(sh_rate), samples, frame)


def _geometric_frames(short: float, span: float, count: int, caps, g0: float, gmax: float):
    """Exposures (quantised) and gains of ``count`` frames spanning ``span`` stops from ``short``
    (an exposure x gain product, us); frames merged by quantisation are dropped."""
    emax = int(caps.exposure_max_us)
    step = span / (count - 1) if count > 1 else 0.0
    exps: list[int] = []
    gains: list[float] = []
    for i in range(count):
        hx = short * 2.0 ** (step * i)
        gi = g0
        if hx > emax * g0:  # needs more than the longest exposure: raise the gain (auto policy)
            gi = min(gmax, hx / emax)
        e = quantise(int(round(hx / gi)), caps)
        if exps and e * gi <= exps[-1] * gains[-1]:
            continue
        exps.append(e)
        gains.append(round(float(gi), 6))
    return exps, gains, step


def plan_from_meter(m: MeterResult, caps, ev_step: float = 3.321928, max_count: int = 9,
                    highlight_headroom: float = 0.8, shadow_target: float = 0.18, gain_policy: str = "fixed",
                    gain: float = 1.0, gain_max: float = 8.0) -> tuple[BracketPlan, dict]:
    """Choose a bracket from metering; returns the plan and a record for the take's ``bracket``.

    Shortest: ``highlight_headroom / highlight_rate`` (never below the camera's minimum; if the
    source clips even there, ``clipped_at_shortest``). Longest: ``shadow_target / shadow_rate``,
    at most the camera's maximum (with ``gain_policy="auto"`` the gain of frames beyond it rises,
    up to ``gain_max``); if still short, ``shadows_underexposed``. In between, geometric steps of at
    most ``ev_step`` stops, widened when more than ``max_count`` frames would be needed.
    """
    emin, emax = int(caps.exposure_min_us), int(caps.exposure_max_us)
    g0 = float(gain) if gain_policy == "fixed" else max(float(caps.gain_min), 1e-6)
    gmax = min(float(gain_max), float(caps.gain_max)) if gain_policy == "auto" else g0
    # exposure x gain products, in microseconds at gain 1
    h_short = highlight_headroom / max(m.highlight_rate, 1e-12) * 1e6
    short = max(h_short, emin * g0)
    clipped = m.highlight_clipped_at_min or h_short < emin * g0 * 0.999
    if m.shadow_rate is None:
        long_need = emax * gmax
        under = True
    else:
        long_need = shadow_target / max(m.shadow_rate, 1e-12) * 1e6
        under = long_need > emax * gmax * 1.001
    long_ = min(max(long_need, short), emax * gmax)
    short = min(short, emax * g0)
    span = math.log2(max(long_ / short, 1.0))
    need = 1 if span < 1e-6 else int(math.ceil(span / ev_step - 1e-9)) + 1
    widened = need > max_count
    count = min(need, max_count)
    while True:
        exps, gains, step = _geometric_frames(short, span, count, caps, g0, gmax)
        h = np.log2(np.asarray(exps, float) * np.asarray(gains))
        # quantisation near the shortest exposure can stretch a step: add a frame if allowed
        if count >= max_count or len(h) < 2 or np.diff(h).max() <= ev_step + 0.05:
            break
        count += 1
    uniform = all(g == gains[0] for g in gains)
    plan = BracketPlan(tuple(exps), gains[0], None if uniform else tuple(gains))
    info = {"mode": "auto", "exposures_us": list(exps), "gains": gains,
            "ev_step": round(step, 6), "count": len(exps),
            "clipped_at_shortest": bool(clipped), "shadows_underexposed": bool(under),
            "ev_step_widened": bool(widened),
            "highlight_rate_per_s": m.highlight_rate, "shadow_rate_per_s": m.shadow_rate,
            "highlight_headroom": highlight_headroom, "shadow_target": shadow_target,
            "metering": [s.to_json() for s in m.samples]}
    return plan, info
