"""Luxonis OAK cameras through the DepthAI v3 API.

The pipeline is one ``dai.node.Camera`` built on a board socket; its ``initialControl`` sets the
manual exposure, the ISO and a fixed white balance from the first frame, and later changes go as
``dai.CameraControl`` messages on ``inputControl.createInputQueue()``. Frames come from one
``requestOutput`` queue. Each ``ImgFrame`` reports the exposure (``getExposureTime``, a timedelta)
and ISO (``getSensitivity``) it was really taken with, so the bracket accepts a frame only when that
metadata matches the request (to the sensor's line-time quantisation), then drops one more frame
(the first matching frame may have started exposing before the change). Sequence numbers and the
exposure-START timestamp (``getTimestamp(CameraExposureOffset.START)``, on the host's steady
clock, i.e. ``time.monotonic_ns``) are kept.

Gain is ISO / ``iso_base`` (ISO 100 = gain 1). An exposure cannot exceed the frame interval, so a
bracket whose longest exposure needs it restarts the pipeline at a lower frame rate first.
"""
from __future__ import annotations

import datetime as _dt
import importlib
import logging
import math
from contextlib import ExitStack

import numpy as np

from drivers.base import Camera, Capabilities, check_exposure
from drivers.v4l2 import camera_entry
from processing.errors import DeviceError
from processing.formats.image_files import swap_red_blue
from processing.formats.take import Frame, FrameMetadata

log = logging.getLogger(__name__)

_ROLES = ("probe", "scene")
_READOUT_MARGIN_US = 500  # vertical blanking the sensor needs beside the exposure in one frame


def _import_dai():
    try:
        return importlib.import_module("depthai")
    except ImportError:
        raise DeviceError("depthai backend needs the DepthAI library: pip install depthai") from None


def _us(td) -> int:
    return int(round(td / _dt.timedelta(microseconds=1))) if isinstance(td, _dt.timedelta) else int(td)


def _ns(td) -> int:
    return int(td / _dt.timedelta(microseconds=1)) * 1000 if isinstance(td, _dt.timedelta) else int(td)


def _one_line(exc: BaseException) -> str:
    s = str(exc).strip()
    return s.splitlines()[0] if s else type(exc).__name__


class DepthAICamera(Camera):
    """An OAK camera socket behind the lightrig camera protocol.

    Parameters
    ----------
    role : "probe" or "scene".
    device : device id (MX id) or name (USB port path as DepthAI names it); "" = the first found.
    socket : board socket name ("CAM_A" is the colour camera on most OAKs).
    width, height : output size in pixels. fps : the normal frame rate; min_fps : the lowest the
        driver goes to for long exposures.
    iso_base : the ISO that counts as gain 1. iso_max : the highest ISO.
    white_balance_k : fixed white balance in kelvin (auto white balance never runs).
    exposure_min_us : the shortest exposure. queue_size : output queue depth (non-blocking: the
        oldest frames are dropped, never the newest).
    exposure_tolerance_us / exposure_tolerance_rel : how far the reported exposure may be from the
        request (the sensor rounds to its line time).
    response, intrinsics, radiance_per_unit, probe, probe_to_world, camera_to_world : manifest
        entries this camera supplies.
    """

    def __init__(self, role: str = "probe", device: str = "", socket: str = "CAM_A", width: int = 1920,
                 height: int = 1080, fps: float = 30.0, min_fps: float = 1.0, iso_base: int = 100,
                 iso_max: int = 1600, white_balance_k: int = 5500, exposure_min_us: int = 1, queue_size: int = 4,
                 exposure_tolerance_us: int = 40, exposure_tolerance_rel: float = 0.01, response=None,
                 intrinsics=None, radiance_per_unit: float | None = None, probe: dict | None = None,
                 probe_to_world=None, camera_to_world=None):
        if role not in _ROLES:
            raise DeviceError(f"unknown camera role {role!r} (known: {', '.join(_ROLES)})")
        if not (fps > 0 and 0 < min_fps <= fps):
            raise DeviceError(f"depthai: need 0 < min_fps <= fps, got fps={fps!r}, min_fps={min_fps!r}")
        if not (isinstance(iso_base, int) and 0 < iso_base <= iso_max):
            raise DeviceError("depthai: need 0 < iso_base <= iso_max (integers)")
        if not 1000 <= int(white_balance_k) <= 12000:
            raise DeviceError(f"depthai: white_balance_k must be 1000..12000 K, got {white_balance_k!r}")
        self.role, self.device, self.socket = role, str(device or ""), str(socket)
        self.width, self.height = int(width), int(height)
        self.fps, self.min_fps = float(fps), float(min_fps)
        self.iso_base, self.iso_max, self.white_balance_k = int(iso_base), int(iso_max), int(white_balance_k)
        self.queue_size = int(queue_size)
        self.response, self.intrinsics, self.radiance_per_unit = response, intrinsics, radiance_per_unit
        self.probe, self.probe_to_world, self.camera_to_world = probe, probe_to_world, camera_to_world
        max_us = int(1e6 / self.min_fps) - _READOUT_MARGIN_US
        self._caps = Capabilities(int(exposure_min_us), max_us, 1, 1.0, self.iso_max / self.iso_base,
                                  self.width, self.height, 8, True, exposure_tolerance_us=int(exposure_tolerance_us),
                                  exposure_tolerance_rel=float(exposure_tolerance_rel),
                                  gain_tolerance_rel=0.5 / self.iso_base + 0.01, settle_frames=1)
        self._dai = None
        self._stack: ExitStack | None = None
        self._out_q = self._ctrl_q = None
        self._running_fps = self.fps
        self._request = (10_000, self.iso_base)
        self._info = None
        self._model = "OAK"
        self._id = self.device

    # ------------------------------------------------------------------ pipeline
    def _device_info(self, dai):
        try:
            infos = list(dai.Device.getAllAvailableDevices())
        except Exception as exc:
            raise DeviceError(f"depthai: device search failed: {_one_line(exc)}") from None
        if not infos:
            raise DeviceError("depthai: no DepthAI device found (check the cable, udev rules and `lightrig devices`)")
        if not self.device:
            return infos[0]
        want = self.device.replace("-", ".")
        for i in infos:
            if self.device in (str(i.getDeviceId()), str(i.name)) or str(i.name).replace("-", ".") == want:
                return i
        known = ", ".join(f"{i.getDeviceId()} ({i.name})" for i in infos)
        raise DeviceError(f"depthai: no device {self.device!r} (found: {known})")

    def _frame_us(self, fps: float) -> int:
        return int(1e6 / fps) - _READOUT_MARGIN_US

    def _start(self, fps: float) -> None:
        dai = self._dai
        stack = ExitStack()
        try:
            info = self._info or self._device_info(dai)
            self._info = info
            device = stack.enter_context(dai.Device(info))
            pipeline = stack.enter_context(dai.Pipeline(device))
            try:
                sock = getattr(dai.CameraBoardSocket, self.socket)
            except AttributeError:
                raise DeviceError(f"depthai: unknown board socket {self.socket!r} (e.g. CAM_A, CAM_B, CAM_C)") from None
            cam = pipeline.create(dai.node.Camera).build(sock, sensorFps=fps)
            e, iso = self._request
            ctrl = cam.initialControl
            ctrl.setManualExposure(int(min(e, self._frame_us(fps))), int(iso))
            ctrl.setAutoWhiteBalanceMode(dai.CameraControl.AutoWhiteBalanceMode.OFF)
            ctrl.setManualWhiteBalance(self.white_balance_k)
            out = cam.requestOutput((self.width, self.height), dai.ImgFrame.Type.BGR888i, fps=fps)
            self._out_q = out.createOutputQueue(maxSize=self.queue_size, blocking=False)
            self._ctrl_q = cam.inputControl.createInputQueue()
            pipeline.start()
            try:
                self._model = str(device.getDeviceName())
                self._id = str(device.getDeviceId())
            except Exception:  # naming is cosmetic; older firmware lacks getDeviceName
                self._id = str(info.getDeviceId())
        except DeviceError:
            stack.close()
            raise
        except Exception as exc:  # XLink / pipeline errors are plain RuntimeErrors
            stack.close()
            raise DeviceError(f"depthai: cannot start the camera: {_one_line(exc)}") from None
        self._stack, self._running_fps = stack, float(fps)
        log.info("depthai %s: %s at %.3g fps", self._id, self.socket, fps)

    def _stop(self) -> None:
        if self._stack is not None:
            stack, self._stack = self._stack, None
            self._out_q = self._ctrl_q = None
            stack.close()

    def _fps_for(self, exposure_us: int) -> float:
        if exposure_us <= self._frame_us(self.fps):
            return self.fps
        return max(self.min_fps, min(self.fps, 1e6 / (exposure_us + _READOUT_MARGIN_US + 1)))

    # ------------------------------------------------------------------ protocol
    def open(self) -> None:
        if self._stack is not None:
            return
        self._dai = _import_dai()
        self._start(self._fps_for(self._request[0]))

    def close(self) -> None:
        self._stop()

    @property
    def is_open(self) -> bool:
        return self._stack is not None

    def capabilities(self) -> Capabilities:
        return self._caps

    def prepare_bracket(self, exposures_us) -> None:
        """Restart at a lower frame rate if the longest exposure does not fit a frame interval,
        or back at the normal rate if it now fits."""
        self._require_open()
        fps = self._fps_for(max(int(e) for e in exposures_us))
        if not math.isclose(fps, self._running_fps, rel_tol=1e-6):
            self._request = (int(min(exposures_us)), self._request[1])
            self._stop()
            self._start(fps)

    def set_exposure(self, exposure_us: int, gain: float = 1.0) -> None:
        """Send ``CameraControl.setManualExposure(us, iso)``; frames report it a few frames later."""
        self._require_open()
        e, g = check_exposure(self._caps, exposure_us, gain)
        iso = int(round(g * self.iso_base))
        self._request = (e, iso)
        if e > self._frame_us(self._running_fps):
            self._stop()
            self._start(self._fps_for(e))  # initialControl carries the new request
            return
        ctrl = self._dai.CameraControl()
        ctrl.setManualExposure(int(e), iso)
        try:
            self._ctrl_q.send(ctrl)
        except Exception as exc:
            raise DeviceError(f"depthai {self._id}: control not sent: {_one_line(exc)}") from None

    def capture(self, timeout_s: float = 2.0) -> Frame:
        self._require_open()
        if not (isinstance(timeout_s, (int, float)) and math.isfinite(timeout_s) and timeout_s > 0):
            raise DeviceError(f"capture timeout must be a positive number of seconds, got {timeout_s!r}")
        try:
            msg = self._out_q.get(_dt.timedelta(seconds=float(timeout_s)))
        except Exception as exc:
            raise DeviceError(f"depthai {self._id}: frame queue failed: {_one_line(exc)}") from None
        if isinstance(msg, tuple):  # some bindings return (message, timed_out)
            msg = msg[0]
        if msg is None:
            raise DeviceError(f"depthai {self._id}: no frame within {timeout_s:g} s")
        dai = self._dai
        img = np.asarray(msg.getCvFrame())
        img = swap_red_blue(img) if img.ndim == 3 else np.repeat(img[..., None], 3, axis=-1)  # BGR -> RGB
        e = _us(msg.getExposureTime())
        iso = int(msg.getSensitivity())
        ts = _ns(msg.getTimestamp(dai.CameraExposureOffset.START))
        extra = {"iso": iso, "timestamp_end_ns": _ns(msg.getTimestamp(dai.CameraExposureOffset.END)),
                 "fps": self._running_fps}
        try:
            extra["color_temperature_k"] = int(msg.getColorTemperature())
        except Exception:  # not every sensor reports it
            pass
        return Frame(img, FrameMetadata(e, iso / self.iso_base, int(msg.getSequenceNum()), ts, extra))

    def describe(self) -> dict:
        cam = camera_entry("depthai", self._model, 8, self.response, self.intrinsics, self.radiance_per_unit,
                           self.camera_to_world, self.role)
        cam["socket"] = self.socket
        cam["white_balance_k"] = self.white_balance_k
        out = {"backend": "depthai", "model": self._model, "id": self._id, "role": self.role,
               "capabilities": self._caps.to_dict(), "camera": cam}
        if self.role == "probe" and self.probe is not None:
            out["probe"] = dict(self.probe)
        if self.role == "probe" and self.probe_to_world is not None:
            out["probe_to_world"] = [list(map(float, r)) for r in self.probe_to_world]
        return out
