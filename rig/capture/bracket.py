"""Bracketed capture that verifies itself, and automatic bracket planning from metering.

A frame counts only when it is known to have been exposed as asked:

- cameras with per-frame metadata (sim, DepthAI): after each change, frames are dropped until the
  metadata matches the request (within the camera's stated tolerance), then ``settle_frames``
  more, all within a timeout; a camera that never settles is an error;
- cameras without it (UVC through V4L2): ``drain_frames`` frames are discarded after a change, and
  each frame's brightness is checked against its neighbour's: through the inverse response, on
  pixels unclipped and above the noise floor in both, the median log ratio must match the ratio
  of exposure x gain. A failing frame is recaptured; if it still fails the bracket is refused (or,
  with ``on_fail="warn"``, kept with the failure recorded).

Every frame's record keeps the request, how it was verified, the frames dropped and the brightness
check (method, measured and expected ratio, pixels used, pass/fail).

Planning (``meter`` then ``plan_from_meter``) chooses the shortest exposure so that the brightest
pixel of the probe sits below ``highlight_headroom`` of saturation and the longest so that the
shadow percentile reaches ``shadow_target``, within the camera's limits, and says when the range
cannot be covered (a source clipped even at the shortest exposure, shadows under-exposed at the
longest).
"""
from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from drivers.base import quantise_exposure
from processing.errors import DeviceError
from processing.formats.take import Frame, FrameMetadata

log = logging.getLogger(__name__)

BRIGHTNESS_METHOD = "median log ratio of linearised pixels unclipped and above the noise floor in both frames"


@dataclass(frozen=True)
class BracketPlan:
    """Exposures in integer microseconds, shortest first, and the gain (a multiplier) of each frame.

    ``gains`` (one per exposure) overrides ``gain`` when given; exposure x gain must increase
    strictly along the bracket.
    """

    exposures_us: tuple[int, ...]
    gain: float = 1.0
    gains: tuple[float, ...] | None = None

    def __post_init__(self):
        if not self.exposures_us:
            raise DeviceError("a bracket needs at least one exposure")
        if any(isinstance(e, bool) or not isinstance(e, (int, np.integer)) or e < 1 for e in self.exposures_us):
            raise DeviceError(f"bracket exposures must be positive integers (us), got {list(self.exposures_us)}")
        if self.gains is not None and len(self.gains) != len(self.exposures_us):
            raise DeviceError("a bracket needs one gain per exposure")
        g = self.gains if self.gains is not None else (self.gain,) * len(self.exposures_us)
        if not all(math.isfinite(float(x)) and float(x) > 0 for x in g):
            raise DeviceError("bracket gains must be positive finite multipliers")
        h = [e * float(x) for e, x in zip(self.exposures_us, g)]
        if any(b <= a for a, b in zip(h, h[1:])):
            raise DeviceError(f"bracket exposures x gains must increase strictly, got {list(self.exposures_us)}")

    def gain_for(self, i: int) -> float:
        return float(self.gains[i] if self.gains is not None else self.gain)

    @property
    def all_gains(self) -> list[float]:
        return [self.gain_for(i) for i in range(len(self.exposures_us))]

    @classmethod
    def geometric(cls, base_us: int, count: int, ev_step: float, gain: float = 1.0) -> BracketPlan:
        if count < 1:
            raise DeviceError("a bracket needs at least one exposure")
        if base_us < 1 or ev_step <= 0:
            raise DeviceError("bracket base exposure must be >= 1 us and the EV step positive")
        return cls(tuple(int(round(base_us * 2.0 ** (ev_step * i))) for i in range(count)), float(gain))


def quantise(exposure_us: int, caps) -> int:
    """The exposure a camera with these capabilities will really use for a request."""
    return quantise_exposure(caps, exposure_us)


def _matches(caps, want: int, gain: float, m: FrameMetadata) -> bool:
    if hasattr(caps, "exposure_matches"):
        return caps.exposure_matches(want, m.exposure_us) and caps.gain_matches(gain, m.gain)
    return m.exposure_us == want and abs(m.gain - gain) <= 1e-3 * max(1.0, gain)


def capture_verified(camera, exposure_us: int, gain: float, timeout_s: float = 5.0, max_frames: int = 30,
                     settle_frames: int | None = None, drain_frames: int | None = None) -> tuple[Frame, int]:
    """Set an exposure and return the first frame exposed with it, and the number of frames dropped.

    With per-frame metadata: frames are dropped until one reports the (quantised) request, then
    ``settle_frames`` more (default: the camera's ``settle_frames``); DeviceError when the camera
    never settles within ``timeout_s`` or ``max_frames``. Without metadata: ``drain_frames``
    (default: the camera's) are discarded and the next frame is returned; its exposure is then
    only as good as the brightness check ``capture_bracket`` makes.
    """
    caps = camera.capabilities()
    want = quantise(exposure_us, caps)
    camera.set_exposure(want, gain)
    deadline = time.monotonic() + timeout_s
    dropped = 0
    if not caps.has_frame_metadata:
        drain = int(getattr(caps, "drain_frames", 0) if drain_frames is None else drain_frames)
        for _ in range(drain):
            camera.capture(timeout_s=max(0.05, deadline - time.monotonic()))
            dropped += 1
        return camera.capture(timeout_s=max(0.05, deadline - time.monotonic())), dropped
    settle = int(getattr(caps, "settle_frames", 0) if settle_frames is None else settle_frames)
    matched = 0
    while True:
        frame = camera.capture(timeout_s=max(0.05, deadline - time.monotonic()))
        m: FrameMetadata = frame.meta
        if _matches(caps, want, gain, m):
            matched += 1
            if matched > settle:
                return frame, dropped
        dropped += 1
        if dropped >= max_frames or time.monotonic() > deadline:
            raise DeviceError(
                f"camera never settled at {want} us, gain {gain:g} (last frame reported {m.exposure_us} us, "
                f"gain {m.gain:g} after {dropped} frames): it may be ignoring exposure requests"
            )


# ---------------------------------------------------------------------------------------- brightness
def linearise(image: np.ndarray, inverse: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 normalised linear values of an integer image through the inverse response."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[..., None].repeat(3, axis=-1)
    top = inverse.shape[1] - 1
    if img.dtype not in (np.uint8, np.uint16) or int(img.max(initial=0)) > top:
        img = np.minimum(img.astype(np.int64), top)
    tables = np.asarray(inverse, np.float32)
    out = np.empty(img.shape, np.float32)
    for c in range(3):
        out[..., c] = tables[c][img[..., c]]  # one table lookup per channel
    return out


def brightness_ratio(img_a: np.ndarray, img_b: np.ndarray, inverse: np.ndarray, floor: float = 0.01,
                     clip_margin: int = 2, max_samples: int = 250_000) -> tuple[float | None, int]:
    """How much brighter ``img_b`` is than ``img_a``: exp(median(log lin_b - log lin_a)), and the
    number of samples used (pixel-channels unclipped in both, above ``floor`` of saturation in both).

    Returns (None, n) when fewer than 64 samples qualify (nothing can be said).
    """
    a, b = np.asarray(img_a), np.asarray(img_b)
    if a.shape != b.shape:
        raise DeviceError(f"bracket frames differ in size: {a.shape} and {b.shape}")
    top = inverse.shape[1] - 1
    stride = max(1, int(math.ceil(a.size / max_samples)))
    a = a.reshape(-1, a.shape[-1] if a.ndim == 3 else 1)[::stride]
    b = b.reshape(-1, b.shape[-1] if b.ndim == 3 else 1)[::stride]
    if a.shape[1] == 1:
        a, b = a.repeat(3, 1), b.repeat(3, 1)
    logs = []
    for c in range(3):
        ca, cb = a[:, c].astype(np.int64), b[:, c].astype(np.int64)
        la, lb = inverse[c][np.minimum(ca, top)], inverse[c][np.minimum(cb, top)]
        sat = max(float(inverse[c][top]), 1e-12)
        ok = (ca <= top - clip_margin) & (cb <= top - clip_margin) & (la > floor * sat) & (lb > floor * sat)
        logs.append(np.log(lb[ok]) - np.log(la[ok]))
    d = np.concatenate(logs)
    if d.size < 64:
        return None, int(d.size)
    return float(np.exp(np.median(d))), int(d.size)


@dataclass(frozen=True)
class BrightnessCheck:
    """Did the brightness move from frame ``against`` to this one as the exposure ratio predicts?"""

    against_exposure_us: int
    expected_ratio: float
    measured_ratio: float | None
    pixels: int
    tolerance: float
    passed: bool | None  # None: too few usable pixels to decide
    response: str

    def to_json(self) -> dict:
        return {"method": BRIGHTNESS_METHOD, "against_exposure_us": self.against_exposure_us,
                "expected_ratio": round(self.expected_ratio, 6),
                "measured_ratio": None if self.measured_ratio is None else round(self.measured_ratio, 6),
                "pixels": self.pixels, "tolerance": round(self.tolerance, 6), "pass": self.passed,
                "response": self.response}


def check_pair(prev: Frame, cur: Frame, inverse: np.ndarray, response_known: bool) -> BrightnessCheck:
    """Brightness check of ``cur`` against ``prev`` (adjacent bracket frames).

    Tolerance on the ratio: a factor 1.25 with a known response, 1.6 with an assumed one, and never
    more than half the step (in log terms), so a frame that did not move at all always fails.
    """
    pm, cm = prev.meta, cur.meta
    expected = (cm.exposure_us * cm.gain) / max(pm.exposure_us * pm.gain, 1e-12)
    measured, n = brightness_ratio(prev.image, cur.image, inverse)
    tol = math.exp(min(math.log(1.25 if response_known else 1.6), 0.5 * abs(math.log(max(expected, 1e-12)))))
    passed = None if measured is None else abs(math.log(measured / expected)) <= math.log(tol)
    return BrightnessCheck(int(pm.exposure_us), float(expected), measured, n, float(tol), passed,
                           "known" if response_known else "assumed sRGB")


def camera_inverse(camera, response: dict | None = None) -> tuple[np.ndarray, bool]:
    """The camera's inverse response table (3, 2**bits) and whether it is known (else sRGB assumed)."""
    from processing.hdr.response import inverse_table

    spec = response
    if spec is None:
        try:
            spec = camera.describe().get("camera", {}).get("response")
        except Exception:  # describe() of a half-open device must not hide the capture itself
            spec = None
    bits = int(camera.capabilities().bit_depth)
    bits = bits if bits in (8, 16) else 8
    return inverse_table(spec, bits), spec is not None


# ---------------------------------------------------------------------------------------- bracket
def _with_extra(frame: Frame, extra: dict) -> Frame:
    m = frame.meta
    return Frame(frame.image, FrameMetadata(m.exposure_us, m.gain, m.sequence, m.timestamp_ns, {**m.extra, **extra}))


def capture_bracket(camera, plan: BracketPlan, progress: Callable[[int, int], None] | None = None,
                    response: dict | None = None, on_fail: str = "error", retries: int = 2,
                    timeout_s: float = 5.0) -> list[Frame]:
    """Capture one verified frame per exposure of the plan; each frame's ``extra`` records how.

    Parameters
    ----------
    camera : an open ``drivers.base.Camera``.
    plan : exposures (integer us) and gains.
    progress : called with (frames done, total).
    response : the camera's response (manifest form) for the brightness check; default: from
        ``camera.describe()``, else sRGB assumed (and the check's tolerance widened).
    on_fail : "error" (DeviceError) or "warn" (keep the frame, record ``verified: "failed"``) when a
        frame of a camera without metadata fails its brightness check after ``retries`` recaptures.

    Returns
    -------
    list of Frame, shortest exposure first, metadata as the camera reported it.
    """
    if on_fail not in ("error", "warn"):
        raise DeviceError(f"on_fail must be 'error' or 'warn', got {on_fail!r}")
    caps = camera.capabilities()
    wants = [quantise(e, caps) for e in plan.exposures_us]
    gains = plan.all_gains
    h = [e * g for e, g in zip(wants, gains)]
    for i in range(1, len(h)):
        if h[i] <= h[i - 1]:
            raise DeviceError(f"bracket exposures {plan.exposures_us[i - 1]} and {plan.exposures_us[i]} us both become "
                              f"{wants[i]} us on this camera (range {caps.exposure_min_us}..{caps.exposure_max_us} us, "
                              f"step {caps.exposure_step_us} us)")
    camera.prepare_bracket(wants)
    inverse, known = camera_inverse(camera, response)
    metadata = bool(caps.has_frame_metadata)
    drain0 = int(getattr(caps, "drain_frames", 0))
    frames: list[Frame] = []
    checks: list[BrightnessCheck | None] = []
    attempts: list[int] = []

    def grab(i: int, attempt: int) -> tuple[Frame, int]:
        # each retry drains more: the control may apply later than the camera claims
        return capture_verified(camera, wants[i], gains[i], timeout_s=timeout_s,
                                drain_frames=None if metadata else drain0 + attempt * (drain0 + 1))

    n = len(wants)
    for i in range(n):
        frame, dropped = grab(i, 0)
        chk = check_pair(frames[-1], frame, inverse, known) if i else None
        tries = 1
        while not metadata and chk is not None and chk.passed is False and tries <= retries:
            if i == 1 and tries == retries:  # the first frame may be the wrong one: take it again too
                f0, d0 = grab(0, tries)
                frames[0] = _with_extra(f0, {"dropped_frames": d0})
                attempts[0] += 1
            frame, dropped = grab(i, tries)
            chk = check_pair(frames[-1], frame, inverse, known)
            tries += 1
        extra = {"requested_exposure_us": int(plan.exposures_us[i]), "dropped_frames": dropped}
        if tries > 1:
            extra["attempts"] = tries
        frames.append(_with_extra(frame, extra))
        checks.append(chk)
        attempts.append(tries)
        if chk is not None and chk.passed is False:
            msg = (f"frame at {frame.meta.exposure_us} us failed brightness verification: it is "
                   f"{chk.measured_ratio:.3g}x as bright as the {chk.against_exposure_us} us frame, expected "
                   f"{chk.expected_ratio:.3g}x ({chk.pixels} pixels)")
            if metadata:
                log.warning("%s; the camera's metadata says otherwise, so the frame is kept", msg)
            elif on_fail == "error":
                raise DeviceError(msg + " after " + str(tries) + " tries: the camera may ignore exposure requests")
            else:
                log.warning("%s; kept (on_verify_fail = warn)", msg)
        log.debug("bracket %d/%d: %d us (dropped %d)", i + 1, n, frame.meta.exposure_us, dropped)
        if progress:
            progress(i + 1, n)
    out = []
    for i, fr in enumerate(frames):
        # frame 0 is checked against frame 1 (the only neighbour it has)
        chk = checks[i] if i else (checks[1] if n > 1 else None)
        extra: dict = {}
        if chk is not None:
            extra["brightness_check"] = chk.to_json()
        if metadata:
            extra["verified"] = "metadata"
        elif chk is None or chk.passed is None:
            extra["verified"] = "unverified"
            extra["warning"] = ("single-frame bracket: brightness cannot be checked" if chk is None else
                                "too few well-exposed pixels shared with the neighbouring frame to check brightness")
        else:
            extra["verified"] = "brightness" if chk.passed else "failed"
        out.append(_with_extra(fr, extra))
    return out


def bracket_warnings(frames: list[Frame]) -> list[str]:
    """One line per frame whose verification failed or could not be made."""
    out = []
    for f in frames:
        v = f.meta.extra.get("verified")
        if v in ("failed", "unverified"):
            chk = f.meta.extra.get("brightness_check") or {}
            out.append(f"frame at {f.meta.exposure_us} us: {v}"
                       + (f" (measured {chk.get('measured_ratio')}x, expected {chk.get('expected_ratio')}x)" if chk else ""))
        elif (f.meta.extra.get("brightness_check") or {}).get("pass") is False:
            out.append(f"frame at {f.meta.exposure_us} us: brightness disagrees with the metadata")
    return out


# ---------------------------------------------------------------------------------------- planning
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
