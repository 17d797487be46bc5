"""Bracketed capture that verifies itself.

A frame counts only when it is known to have been exposed as asked:

- cameras with per-frame metadata (sim, DepthAI): after each change, frames are dropped until the
  metadata matches the request (within the camera's stated tolerance), then ``settle_frames``
  more, all within a timeout; a camera that never settles is an error;
- cameras without it (UVC through V4L2): ``drain_frames`` frames are discarded after a change, and
  each frame's brightness is checked against its neighbour's (``rig.capture.brightness``). A
  failing frame is recaptured; if it still fails the bracket is refused (or, with
  ``on_fail="warn"``, kept with the failure recorded).

Every frame's record keeps the request, how it was verified, the frames dropped and the brightness
check (method, measured and expected ratio, pixels used, pass/fail). Planning a bracket from
metering is ``rig.capture.metering``.
"""
from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from drivers.base import quantise_exposure
from processing.errors import DeviceError
from processing.formats.take import Frame, FrameMetadata
from rig.capture.brightness import BrightnessCheck, camera_inverse, check_pair

log = logging.getLogger(__name__)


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


# ---------------------------------------------------------------------------------------- bracket
def _with_extra(frame: Frame, extra: dict) -> Frame:
    m = frame.meta
    return Frame(frame.image, FrameMetadata(m.exposure_us, m.gain, m.sequence, m.timestamp_ns, {**m.extra, **extra}))


def _camera_exposures(plan: BracketPlan, caps) -> list[int]:
    """The plan's exposures as the camera will use them; DeviceError when two of them merge."""
    wants = [quantise(e, caps) for e in plan.exposures_us]
    h = [e * g for e, g in zip(wants, plan.all_gains)]
    for i in range(1, len(h)):
        if h[i] <= h[i - 1]:
            raise DeviceError(f"bracket exposures {plan.exposures_us[i - 1]} and {plan.exposures_us[i]} us both become "
                              f"{wants[i]} us on this camera (range {caps.exposure_min_us}..{caps.exposure_max_us} us, "
                              f"step {caps.exposure_step_us} us)")
    return wants


def _refuse_or_warn(frame: Frame, chk: BrightnessCheck, tries: int, metadata: bool, on_fail: str) -> None:
    """A frame that failed its brightness check: kept with a warning, or the bracket refused."""
    msg = (f"frame at {frame.meta.exposure_us} us failed brightness verification: it is "
           f"{chk.measured_ratio:.3g}x as bright as the {chk.against_exposure_us} us frame, expected "
           f"{chk.expected_ratio:.3g}x ({chk.pixels} pixels)")
    if metadata:
        log.warning("%s; the camera's metadata says otherwise, so the frame is kept", msg)
    elif on_fail == "error":
        raise DeviceError(msg + " after " + str(tries) + " tries: the camera may ignore exposure requests")
    else:
        log.warning("%s; kept (on_verify_fail = warn)", msg)


def _verification(chk: BrightnessCheck | None, metadata: bool) -> dict:
    """A frame's ``extra`` record of how its exposure was verified."""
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
    return extra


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
    wants = _camera_exposures(plan, caps)
    gains = plan.all_gains
    camera.prepare_bracket(wants)
    inverse, known = camera_inverse(camera, response)
    metadata = bool(caps.has_frame_metadata)
    drain0 = int(getattr(caps, "drain_frames", 0))
    frames: list[Frame] = []
    checks: list[BrightnessCheck | None] = []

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
            frame, dropped = grab(i, tries)
            chk = check_pair(frames[-1], frame, inverse, known)
            tries += 1
        extra = {"requested_exposure_us": int(plan.exposures_us[i]), "dropped_frames": dropped}
        if tries > 1:
            extra["attempts"] = tries
        frames.append(_with_extra(frame, extra))
        checks.append(chk)
        if chk is not None and chk.passed is False:
            _refuse_or_warn(frame, chk, tries, metadata, on_fail)
        log.debug("bracket %d/%d: %d us (dropped %d)", i + 1, n, frame.meta.exposure_us, dropped)
        if progress:
            progress(i + 1, n)
    # frame 0 is checked against frame 1 (the only neighbour it has)
    return [_with_extra(fr, _verification(checks[i] if i else (checks[1] if n > 1 else None), metadata))
            for i, fr in enumerate(frames)]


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
