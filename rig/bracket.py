"""Bracketed capture that verifies itself: a frame counts only when its metadata says it was taken
with the exposure and gain that were asked for (after the camera's own quantisation).

Cameras apply a new control some frames late and may hand out a stale frame first, so after each
change we drop frames until the metadata matches the request, then take the next one, all within
a timeout; a camera that never settles is an error, not a silently wrong bracket.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Callable

from processing.errors import DeviceError
from processing.take import Frame, FrameMetadata

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BracketPlan:
    """Exposures in integer microseconds, shortest first, and one gain multiplier for all."""

    exposures_us: tuple[int, ...]
    gain: float = 1.0

    @classmethod
    def geometric(cls, base_us: int, count: int, ev_step: float, gain: float = 1.0) -> "BracketPlan":
        if count < 1:
            raise DeviceError("a bracket needs at least one exposure")
        if base_us < 1 or ev_step <= 0:
            raise DeviceError("bracket base exposure must be >= 1 us and the EV step positive")
        return cls(tuple(int(round(base_us * 2.0 ** (ev_step * i))) for i in range(count)), float(gain))


def quantise(exposure_us: int, caps) -> int:
    """The exposure a camera with these capabilities will really use for a request."""
    step = max(1, int(caps.exposure_step_us))
    q = int(round(exposure_us / step)) * step
    return min(max(q, int(caps.exposure_min_us)), int(caps.exposure_max_us))


def capture_verified(camera, exposure_us: int, gain: float, timeout_s: float = 5.0, max_frames: int = 30,
                     settle_frames: int = 0) -> tuple[Frame, int]:
    """Set an exposure and return the first frame whose metadata matches it, and the frames dropped.

    ``settle_frames`` extra matching frames are dropped first, for cameras whose first matching frame
    may have started exposing before the change took effect (DepthAI's advice: one more).
    """
    caps = camera.capabilities()
    want = quantise(exposure_us, caps)
    camera.set_exposure(want, gain)
    deadline = time.monotonic() + timeout_s
    dropped = 0
    matched = 0
    while True:
        frame = camera.capture(timeout_s=max(0.05, deadline - time.monotonic()))
        m: FrameMetadata = frame.meta
        if m.exposure_us == want and abs(m.gain - gain) <= 1e-3 * max(1.0, gain):
            matched += 1
            if matched > settle_frames:
                return frame, dropped
        dropped += 1
        if dropped >= max_frames or time.monotonic() > deadline:
            raise DeviceError(
                f"camera never settled at {want} us, gain {gain:g} (last frame reported {m.exposure_us} us, "
                f"gain {m.gain:g} after {dropped} frames)"
            )


def capture_bracket(camera, plan: BracketPlan, progress: Callable[[int, int], None] | None = None) -> list[Frame]:
    """Capture one verified frame per exposure of the plan; metadata records the verification."""
    frames = []
    for i, e in enumerate(plan.exposures_us):
        frame, dropped = capture_verified(camera, e, plan.gain)
        extra = dict(frame.meta.extra)
        extra.update({"requested_exposure_us": int(e), "verified": "metadata", "dropped_frames": dropped})
        m = frame.meta
        frames.append(Frame(frame.image, FrameMetadata(m.exposure_us, m.gain, m.sequence, m.timestamp_ns, extra)))
        log.debug("bracket %d/%d: %d us (dropped %d)", i + 1, len(plan.exposures_us), m.exposure_us, dropped)
        if progress:
            progress(i + 1, len(plan.exposures_us))
    return frames
