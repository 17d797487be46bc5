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
from processing.take import Frame


@dataclass(frozen=True)
class Capabilities:
    """What a camera accepts and delivers.

    exposure_min_us/exposure_max_us/exposure_step_us: integer microseconds (the device rounds a
    request to its step). gain_min/gain_max: multipliers. width/height: pixels. bit_depth: bits per
    channel of captured frames. has_frame_metadata: the device reports per-frame exposure/gain (if
    False the driver can only infer them, e.g. UVC).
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

    def to_dict(self) -> dict:
        return asdict(self)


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

    def __enter__(self) -> "Camera":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _require_open(self) -> None:
        if not self.is_open:
            raise DeviceError(f"{type(self).__name__} is not open (use it as a context manager or call open())")
