"""UVC / V4L2 cameras through OpenCV's V4L2 backend (``cv2.CAP_V4L2``).

The V4L2 backend passes control values through raw (range normalisation is off), so:

- ``CAP_PROP_AUTO_EXPOSURE`` takes the V4L2 menu value: 1 = manual, 3 = auto (aperture priority);
  the old 0.25/0.75 idiom belongs to other backends (0.75 rounds to 1 = manual here);
- ``CAP_PROP_EXPOSURE`` is ``exposure_time_absolute`` in units of 100 us; the driver clamps and
  rounds a request to its range, so every set is read back and the read-back value is recorded;
- ``CAP_PROP_GAIN`` is in device units: lightrig fixes it once (``gain_raw``) and calls that gain 1;
- the stream holds ``buffers`` queued frames exposed before any change, so after a change the
  bracket drains them plus ``settle_frames`` more.

UVC reports no per-frame exposure: frames carry the control's read-back value and
``has_frame_metadata=False``, so ``rig.capture.bracket.capture_bracket`` verifies every frame by its
brightness instead. Exposure is capped by the frame interval: a longer request first lowers the
frame rate (and checks the rate read back).
"""
from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path

import numpy as np

from drivers.base import Camera, Capabilities, check_exposure
from processing.errors import DeviceError
from processing.formats.image_files import swap_red_blue
from processing.formats.take import Frame, FrameMetadata

log = logging.getLogger(__name__)

UNIT_US = 100           # exposure_time_absolute unit
AUTO_EXPOSURE_MANUAL = 1
AUTO_EXPOSURE_AUTO = 3
_ROLES = ("probe", "scene")


def _load_response(response):
    """A manifest response dict, or a JSON file holding one (``{"response": {...}}`` or the dict)."""
    if response is None or isinstance(response, dict):
        return response
    p = Path(response)
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise DeviceError(f"camera response {p}: cannot read it ({exc})") from None
    d = d.get("response", d) if isinstance(d, dict) else d
    if not isinstance(d, dict) or "model" not in d:
        raise DeviceError(f"camera response {p}: no 'model' (expected a lightrig response entry)")
    return d


def camera_entry(backend: str, model: str, bit_depth: int, response=None, intrinsics=None,
                 radiance_per_unit=None, camera_to_world=None, role: str = "probe") -> dict:
    """The manifest ``cameras.<role>`` entry from what the user configured for a real camera."""
    cam: dict = {"backend": backend, "model": model, "bit_depth": int(bit_depth)}
    r = _load_response(response)
    if r is not None:
        cam["response"] = r
    if intrinsics is not None:
        cam["intrinsics"] = dict(intrinsics)
    if radiance_per_unit is not None:
        cam["radiance_per_unit"] = float(radiance_per_unit)
    if camera_to_world is not None and role == "scene":
        cam["camera_to_world"] = [list(map(float, row)) for row in camera_to_world]
    return cam


class V4L2Camera(Camera):
    """A UVC camera on Linux through ``cv2.VideoCapture(device, cv2.CAP_V4L2)``.

    Parameters
    ----------
    device : index, "/dev/videoN", or a USB port path ("1-2.3", the physical socket).
    role : "probe" or "scene".
    width, height, fps, fourcc : requested format (read back; the camera may choose another).
    buffers : driver buffers (changing it restarts the stream; 4 is OpenCV's default).
    settle_frames : frames the control needs beyond the queued buffers.
    gain_raw : raw ``CAP_PROP_GAIN`` to fix (None: leave it); gain 1 means this value.
    white_balance_k : fixed white balance (kelvin); auto white balance is always turned off.
    exposure_limits_us : (min, max) when known; else found by reading back clamped requests.
    response, intrinsics, radiance_per_unit, probe, probe_to_world, camera_to_world : manifest
        entries this camera supplies (response: a dict or a JSON file from ``lightrig hdr calibrate``).
    """

    def __init__(self, device="", role: str = "probe", width: int | None = None, height: int | None = None,
                 fps: float | None = None, fourcc: str | None = None, buffers: int = 4, settle_frames: int = 2,
                 gain_raw: float | None = None, white_balance_k: int | None = None,
                 exposure_limits_us: tuple[int, int] | list[int] | None = None, response=None, intrinsics=None,
                 radiance_per_unit: float | None = None, probe: dict | None = None, probe_to_world=None,
                 camera_to_world=None, read_timeout_s: float = 3.0):
        if role not in _ROLES:
            raise DeviceError(f"unknown camera role {role!r} (known: {', '.join(_ROLES)})")
        if not (isinstance(buffers, int) and buffers >= 1 and isinstance(settle_frames, int) and settle_frames >= 0):
            raise DeviceError("v4l2: buffers must be >= 1 and settle_frames >= 0 (integers)")
        if fourcc is not None and len(str(fourcc)) != 4:
            raise DeviceError(f"v4l2: fourcc must be 4 characters (e.g. MJPG, YUYV), got {fourcc!r}")
        self.device, self.role = device, role
        self.width, self.height, self.fps, self.fourcc = width, height, fps, fourcc
        self.buffers, self.settle_frames = buffers, settle_frames
        self.gain_raw, self.white_balance_k = gain_raw, white_balance_k
        self.exposure_limits_us = tuple(exposure_limits_us) if exposure_limits_us else None
        self.response = _load_response(response)
        self.intrinsics, self.radiance_per_unit = intrinsics, radiance_per_unit
        self.probe, self.probe_to_world, self.camera_to_world = probe, probe_to_world, camera_to_world
        self.read_timeout_s = float(read_timeout_s)
        self._cap = None
        self._cv2 = None
        self._caps: Capabilities | None = None
        self._seq = 0
        self._exposure_us = 0
        self._readback: dict = {}
        self._path = None
        self._model = "uvc"

    # ------------------------------------------------------------------ helpers
    def _set(self, prop: int, value: float, name: str) -> float:
        ok = self._cap.set(prop, float(value))
        got = float(self._cap.get(prop))
        if not ok:
            log.debug("v4l2 %s: set %s=%s refused (reads %s)", self._path, name, value, got)
        return got

    def _frame_interval_us(self) -> float:
        fps = float(self._cap.get(self._cv2.CAP_PROP_FPS))
        return 1e6 / fps if fps > 0 else math.inf

    def _set_fps_for(self, exposure_us: int) -> None:
        """Lower the frame rate until a frame interval holds ``exposure_us``; DeviceError if it cannot."""
        cv2 = self._cv2
        if exposure_us <= self._frame_interval_us():
            return
        want = 1e6 / (exposure_us * 1.05)
        got = self._set(cv2.CAP_PROP_FPS, want, "fps")
        log.info("v4l2 %s: frame rate lowered to %.3g fps for a %d us exposure", self._path, got, exposure_us)
        if exposure_us > self._frame_interval_us():
            raise DeviceError(f"v4l2 {self._path}: a {exposure_us} us exposure needs at most {want:.3g} fps, but the "
                              f"camera runs at {got:.3g} fps (its slowest rate): shorten the bracket")

    # ------------------------------------------------------------------ protocol
    def open(self) -> None:
        if self._cap is not None:
            return
        try:
            import cv2
        except ImportError:
            raise DeviceError("v4l2 backend needs OpenCV: pip install opencv-contrib-python-headless") from None
        from drivers.discovery import resolve_v4l2_device

        self._cv2 = cv2
        self._path = resolve_v4l2_device(self.device)
        cap = cv2.VideoCapture(self._path, cv2.CAP_V4L2)
        if not cap.isOpened():
            raise DeviceError(f"v4l2: cannot open {self._path!r} (no such camera, busy, or no permission)")
        self._cap = cap
        try:
            self._configure()
        except BaseException:
            cap.release()
            self._cap = None
            raise
        self._seq = 0

    def _configure(self) -> None:
        cv2, cap = self._cv2, self._cap
        if self.fourcc:
            self._set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*str(self.fourcc)), "fourcc")
        if self.width:
            self._set(cv2.CAP_PROP_FRAME_WIDTH, self.width, "width")
        if self.height:
            self._set(cv2.CAP_PROP_FRAME_HEIGHT, self.height, "height")
        if self.fps:
            self._set(cv2.CAP_PROP_FPS, self.fps, "fps")
        if int(cap.get(cv2.CAP_PROP_BUFFERSIZE)) != self.buffers:
            self._set(cv2.CAP_PROP_BUFFERSIZE, self.buffers, "buffersize")  # restarts the stream
        if hasattr(cv2, "CAP_PROP_READ_TIMEOUT_MSEC"):
            cap.set(cv2.CAP_PROP_READ_TIMEOUT_MSEC, self.read_timeout_s * 1e3)
        ae = self._set(cv2.CAP_PROP_AUTO_EXPOSURE, AUTO_EXPOSURE_MANUAL, "auto_exposure")
        if int(round(ae)) != AUTO_EXPOSURE_MANUAL:
            raise DeviceError(f"v4l2 {self._path}: the camera refuses manual exposure (auto-exposure control reads "
                              f"{ae:g}, wanted {AUTO_EXPOSURE_MANUAL} = manual)")
        awb = self._set(cv2.CAP_PROP_AUTO_WB, 0, "auto_wb")
        self._readback["auto_wb"] = awb
        if self.white_balance_k is not None:
            self._readback["wb_temperature_k"] = self._set(cv2.CAP_PROP_WB_TEMPERATURE, self.white_balance_k, "wb")
        if self.gain_raw is not None:
            got = self._set(cv2.CAP_PROP_GAIN, self.gain_raw, "gain")
            if abs(got - float(self.gain_raw)) > 1e-6 * max(1.0, abs(self.gain_raw)):
                raise DeviceError(f"v4l2 {self._path}: gain {self.gain_raw:g} refused (reads {got:g})")
        self._readback["gain_raw"] = float(cap.get(cv2.CAP_PROP_GAIN))
        before = float(cap.get(cv2.CAP_PROP_EXPOSURE))
        if self.exposure_limits_us:
            lo, hi = (int(v) for v in self.exposure_limits_us)
        else:  # the driver clamps to its range: read the clamped extremes back
            lo = int(round(self._set(cv2.CAP_PROP_EXPOSURE, 1, "exposure") * UNIT_US))
            hi = int(round(self._set(cv2.CAP_PROP_EXPOSURE, 100_000, "exposure") * UNIT_US))
        if not 0 < lo <= hi:
            raise DeviceError(f"v4l2 {self._path}: exposure control unusable (range reads {lo}..{hi} us)")
        self._exposure_us = int(round(self._set(cv2.CAP_PROP_EXPOSURE, before if before > 0 else lo / UNIT_US,
                                                "exposure") * UNIT_US))
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        buffers = max(1, int(cap.get(cv2.CAP_PROP_BUFFERSIZE)) or self.buffers)
        self._caps = Capabilities(lo, hi, UNIT_US, 1.0, 1.0, w, h, 8, False, drain_frames=buffers + self.settle_frames)
        from drivers.discovery import list_v4l2

        nodes, _ = list_v4l2()
        for n in nodes:
            if n.path == self._path or n.index == self._path:
                self._model = n.name

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
        self._cap = None

    @property
    def is_open(self) -> bool:
        return self._cap is not None

    def capabilities(self) -> Capabilities:
        if self._caps is None:
            raise DeviceError("v4l2: capabilities are known once the camera is open")
        return self._caps

    def prepare_bracket(self, exposures_us) -> None:
        self._require_open()
        self._set_fps_for(max(int(e) for e in exposures_us))

    def set_exposure(self, exposure_us: int, gain: float = 1.0) -> None:
        """Write ``exposure_time_absolute`` (100 us units) and read it back; DeviceError if refused.

        Gain must be 1 (the fixed raw gain). The value read back is what later frames report.
        """
        self._require_open()
        e, _ = check_exposure(self._caps, exposure_us, gain)
        self._set_fps_for(e)
        cv2 = self._cv2
        units = max(1, int(round(e / UNIT_US)))
        got = self._set(cv2.CAP_PROP_EXPOSURE, units, "exposure")
        if got <= 0:
            raise DeviceError(f"v4l2 {self._path}: exposure {e} us refused (control reads {got:g})")
        ae = float(self._cap.get(cv2.CAP_PROP_AUTO_EXPOSURE))
        if int(round(ae)) != AUTO_EXPOSURE_MANUAL:
            raise DeviceError(f"v4l2 {self._path}: the camera left manual exposure (auto-exposure reads {ae:g})")
        self._exposure_us = int(round(got * UNIT_US))
        if abs(got - units) > 0.5:
            log.warning("v4l2 %s: asked for %d us, the camera set %d us", self._path, e, self._exposure_us)

    def capture(self, timeout_s: float = 2.0) -> Frame:
        self._require_open()
        cv2 = self._cv2
        t0 = time.monotonic_ns()
        ok, img = self._cap.read()
        if not ok or img is None:
            raise DeviceError(f"v4l2 {self._path}: no frame within the read timeout")
        if img.ndim == 3 and img.shape[2] == 3:
            img = swap_red_blue(img)  # OpenCV gives BGR; frames are RGB
        elif img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=-1)
        # the V4L2 buffer timestamp (ms, CLOCK_MONOTONIC on uvcvideo) marks the frame's arrival;
        # exposure started about one exposure earlier
        pos_ms = float(self._cap.get(cv2.CAP_PROP_POS_MSEC))
        e = self._exposure_us
        if pos_ms > 0:
            ts, src = int(pos_ms * 1e6) - e * 1000, "v4l2_buffer_minus_exposure"
        else:
            ts, src = t0 - e * 1000, "host_minus_exposure"
        seq = self._seq
        self._seq += 1
        extra = {"exposure_source": "control_readback", "timestamp_source": src}
        return Frame(img, FrameMetadata(e, 1.0, seq, int(ts), extra))

    def describe(self) -> dict:
        caps = self._caps.to_dict() if self._caps else None
        cam = camera_entry("v4l2", self._model, 8, self.response, self.intrinsics, self.radiance_per_unit,
                           self.camera_to_world, self.role)
        if self._readback:
            cam["controls"] = dict(self._readback)
        out = {"backend": "v4l2", "model": self._model, "id": str(self._path if self._path is not None else self.device),
               "role": self.role, "capabilities": caps, "camera": cam}
        if self.role == "probe" and self.probe is not None:
            out["probe"] = dict(self.probe)
        if self.role == "probe" and self.probe_to_world is not None:
            out["probe_to_world"] = [list(map(float, r)) for r in self.probe_to_world]
        return out
