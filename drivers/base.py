"""The one camera protocol every backend implements (sim, playback, v4l2, depthai, ...).

Units: exposure in integer microseconds, gain as a multiplier (1 = base sensitivity). A frame's
metadata always carries the values the camera ACTUALLY used for that frame, never the request:
after a change, real cameras keep the old setting for a few frames.
"""
from __future__ import annotations

import math
import numbers
from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass

from processing.errors import DeviceError
from processing.formats.take import Frame


@dataclass(frozen=True)
class Capabilities:
    """What a camera accepts and delivers.

    exposure_min_us/exposure_max_us/exposure_step_us: integer microseconds (the device rounds a
    request to its step). gain_min/gain_max: multipliers. width/height: pixels. bit_depth: bits per
    channel of captured frames. has_frame_metadata: the device reports per-frame exposure/gain (if
    False the driver can only infer them, e.g. UVC).

    The remaining fields have defaults so that older backends need not set them:
    exposure_tolerance_us / exposure_tolerance_rel: how far a frame's reported exposure may sit
    from the (quantised) request and still count as that request (sensors quantise to a line time
    the host does not know; the larger of the two bounds applies). gain_tolerance_rel: the same for
    gain (ISO steps). settle_frames: matching frames to drop after a change before one is kept
    (DepthAI: one, since the first matching frame may have started exposing before the change).
    drain_frames: frames a driver without per-frame metadata discards after a change (its queued
    buffers plus the control latency).
    """

    exposure_min_us: int
    exposure_max_us: int
    exposure_step_us: int
    gain_min: float
    gain_max: float
    width: int
    height: int
    bit_depth: int
    has_frame_metadata: bool
    exposure_tolerance_us: int = 0
    exposure_tolerance_rel: float = 0.0
    gain_tolerance_rel: float = 1e-3
    settle_frames: int = 0
    drain_frames: int = 0

    def exposure_matches(self, requested_us: int, reported_us: int) -> bool:
        """True when a frame reporting ``reported_us`` counts as the request ``requested_us``."""
        tol = max(float(self.exposure_tolerance_us), self.exposure_tolerance_rel * abs(requested_us))
        return abs(int(reported_us) - int(requested_us)) <= tol

    def gain_matches(self, requested: float, reported: float) -> bool:
        """True when a reported gain counts as the requested one (relative tolerance)."""
        return abs(float(reported) - float(requested)) <= max(self.gain_tolerance_rel, 1e-9) * max(1.0, abs(requested))

    def to_dict(self) -> dict:
        return asdict(self)


def quantise_exposure(caps: Capabilities, exposure_us: int) -> int:
    """The exposure (integer us) a camera with these capabilities really uses for a request:
    rounded to its step and clamped to the step-aligned range."""
    step = max(1, int(caps.exposure_step_us))
    q = int(round(exposure_us / step)) * step
    lo = -(-int(caps.exposure_min_us) // step) * step
    hi = int(caps.exposure_max_us) // step * step
    return int(min(max(q, lo), max(lo, hi)))


def check_exposure(caps: Capabilities, exposure_us, gain) -> tuple[int, float]:
    """Validate a request against ``caps``; return (int exposure_us, float gain) or raise DeviceError."""
    if isinstance(exposure_us, bool) or not isinstance(exposure_us, numbers.Integral):
        raise DeviceError(f"exposure must be an integer number of microseconds, got {exposure_us!r}")
    e = int(exposure_us)
    if not caps.exposure_min_us <= e <= caps.exposure_max_us:
        raise DeviceError(f"exposure {e} us is outside the camera's range "
                          f"{caps.exposure_min_us}..{caps.exposure_max_us} us")
    if isinstance(gain, bool) or not isinstance(gain, numbers.Real) or not math.isfinite(float(gain)):
        raise DeviceError(f"gain must be a finite number (multiplier), got {gain!r}")
    g = float(gain)
    if not caps.gain_min <= g <= caps.gain_max:
        raise DeviceError(f"gain {g:g} is outside the camera's range {caps.gain_min:g}..{caps.gain_max:g}")
    return e, g


class Camera(ABC):
    """A camera behind one protocol. Use as a context manager: ``with open_camera(...) as cam:``.

    ``open()`` is idempotent; ``close()`` is safe to call twice. Methods other than ``describe``
    and ``capabilities`` raise DeviceError on a closed camera.
    """

    @abstractmethod
    def open(self) -> None:
        """Start the device (idempotent)."""

    @abstractmethod
    def close(self) -> None:
        """Stop the device and release it (idempotent)."""

    @property
    @abstractmethod
    def is_open(self) -> bool:
        """True between open() and close()."""

    @abstractmethod
    def capabilities(self) -> Capabilities:
        """Ranges and image format."""

    @abstractmethod
    def set_exposure(self, exposure_us: int, gain: float = 1.0) -> None:
        """Request a manual exposure (integer us) and gain (multiplier); DeviceError if refused.

        The new values may take effect some frames later: read them back from each frame's meta.
        """

    @abstractmethod
    def capture(self, timeout_s: float = 2.0) -> Frame:
        """The next frame; ``meta`` holds exposure_us, gain, sequence and timestamp_ns
        (time.monotonic_ns clock) actually used. DeviceError on timeout."""

    @abstractmethod
    def describe(self) -> dict:
        """backend, model, id, role, and the manifest entries this camera can supply:
        ``camera`` (for manifest cameras.<role>) and, for a probe, ``probe`` and ``probe_to_world``."""

    def prepare_bracket(self, exposures_us) -> None:  # noqa: B027 (a hook: most backends need nothing)
        """Get ready for a bracket of these exposures (integer us); by default nothing to do.

        Backends whose longest exposure is capped by the frame interval lower their frame rate
        here (DepthAI, V4L2), so the whole bracket is captured at one rate.
        """

    def __enter__(self) -> Camera:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _require_open(self) -> None:
        if not self.is_open:
            raise DeviceError(f"{type(self).__name__} is not open (use it as a context manager or call open())")
