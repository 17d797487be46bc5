"""A faithful fake of the DepthAI v3 device side, for tests without an OAK.

Only the device is faked: ``CameraControl``, ``ImgFrame``, ``CameraBoardSocket`` and
``CameraExposureOffset`` are the real depthai classes, so the driver reads real metadata getters
(``getExposureTime`` as a timedelta, ``getSensitivity``, ``getSequenceNum``, ``getTimestamp(START)``
= the END timestamp minus the exposure). Behaviour as documented (and as depthai-core issue 555
reports):

- ``dai.Pipeline(False)`` is host only: creating a ``node.Camera`` raises "Pipeline is host only";
- ``initialControl`` applies from the first frame, except that the first frame after a start may be
  stale (exposed by auto-exposure) when ``stale_first`` is set;
- a control sent on ``inputControl.createInputQueue()`` applies ``latency`` frames later, and the
  non-blocking output queue already holds ``maxSize`` older frames, so metadata lags the request;
- the sensor quantises exposure to its line time and caps it at the frame interval minus a
  readout margin; ISO is clamped to 100..1600 (refused values come back changed, never an error);
- faults: ``ignore_controls`` (the camera never applies a sent control).

Install with ``install(monkeypatch, FakeOAK(radiance))``.
"""
from __future__ import annotations

import datetime as dt
import sys
import time
import types

import depthai as _dai
import numpy as np
from fake_cv2 import srgb_encode


class FakeOAK:
    """One OAK: its scene, its sensor limits and what happened to it."""

    def __init__(self, radiance: np.ndarray, device_id: str = "18443010C1F2E41200", name: str = "1.3",
                 line_time_us: float = 13.7, readout_margin_us: int = 300, latency: int = 3,
                 stale_first: bool = True, ignore_controls: bool = False, max_fps: float = 60.0, seed: int = 0):
        self.radiance = np.asarray(radiance, np.float64)
        self.device_id, self.name = device_id, name
        self.line_time_us, self.readout_margin_us = line_time_us, readout_margin_us
        self.latency, self.stale_first, self.ignore_controls = latency, stale_first, ignore_controls
        self.max_fps = max_fps
        self.rng = np.random.default_rng(seed)
        self.starts: list[float] = []     # fps of every pipeline start
        self.initial_controls: list = []  # the initialControl of every start
        self.sent: list[tuple[int, int]] = []
        self.opened = 0

    def sensor_exposure(self, request_us: int, fps: float) -> int:
        cap = 1e6 / fps - self.readout_margin_us
        e = min(float(request_us), cap)
        return max(1, int(round(round(e / self.line_time_us) * self.line_time_us)))


class _DeviceInfo:
    def __init__(self, oak: FakeOAK):
        self._oak = oak
        self.name = oak.name
        self.deviceId = oak.device_id
        self.state = "X_LINK_UNBOOTED"
        self.protocol = "X_LINK_USB_VSC"
        self.platform = "X_LINK_MYRIAD_X"

    def getDeviceId(self) -> str:
        return self._oak.device_id


def _make_module(oak: FakeOAK | None) -> types.ModuleType:
    mod = types.ModuleType("depthai")
    for k in ("CameraControl", "ImgFrame", "CameraBoardSocket", "CameraExposureOffset", "UsbSpeed"):
        setattr(mod, k, getattr(_dai, k))
    mod.__version__ = _dai.__version__

    class Device:
        @staticmethod
        def getAllAvailableDevices():
            return [_DeviceInfo(oak)] if oak is not None else []

        def __init__(self, info=None):
            if oak is None:
                raise RuntimeError("No available devices")
            oak.opened += 1
            self.closed = False

        def getDeviceName(self):
            return "OAK-D-FAKE"

        def getDeviceId(self):
            return oak.device_id

        def close(self):
            self.closed = True

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.close()

    class _OutQueue:
        def __init__(self, cam, max_size):
            self.cam, self.max_size = cam, max_size
            self.frames: list = []

        def get(self, timeout=None):
            if not self.cam.pipeline.running:
                raise RuntimeError("queue closed")
            while len(self.frames) <= self.max_size:  # the host is always a queue behind the device
                self.frames.append(self.cam.expose())
            return self.frames.pop(0)

        def tryGet(self):
            return self.get()

    class _Output:
        def __init__(self, cam):
            self.cam = cam

        def createOutputQueue(self, maxSize=16, blocking=False):
            self.cam.queue = _OutQueue(self.cam, maxSize)
            return self.cam.queue

    class _InQueue:
        def __init__(self, cam):
            self.cam = cam

        def send(self, ctrl):
            e, iso = int(ctrl.getExposureTime() / dt.timedelta(microseconds=1)), int(ctrl.getSensitivity())
            oak.sent.append((e, iso))
            if not oak.ignore_controls:
                self.cam.pending.append((self.cam.frames + oak.latency, e, iso))

    class _InputControl:
        def __init__(self, cam):
            self.cam = cam

        def createInputQueue(self, *a, **k):
            return _InQueue(self.cam)

    class Camera:
        def __init__(self, pipeline):
            self.pipeline = pipeline
            self.initialControl = _dai.CameraControl()
            self.inputControl = _InputControl(self)
            self.pending: list = []
            self.frames = 0
            self.fps = 30.0
            self.size = (oak.radiance.shape[1], oak.radiance.shape[0])

        def build(self, boardSocket=None, sensorResolution=None, sensorFps=None):
            self.socket = boardSocket
            if sensorFps is not None:
                self.fps = min(float(sensorFps), oak.max_fps)
            return self

        def requestOutput(self, size, type=None, resizeMode=None, fps=None, enableUndistortion=None):
            if tuple(size) != self.size:
                raise RuntimeError(f"fake OAK renders {self.size}, asked {size}")
            if fps is not None:
                self.fps = min(float(fps), oak.max_fps)
            return _Output(self)

        def start(self):
            c = self.initialControl
            self.exposure = int(c.getExposureTime() / dt.timedelta(microseconds=1)) or 20000
            self.iso = int(c.getSensitivity()) or 400
            self.t0 = time.monotonic()
            oak.starts.append(self.fps)
            oak.initial_controls.append(c)

        def expose(self):
            while self.pending and self.pending[0][0] <= self.frames:
                _, self.exposure, self.iso = self.pending.pop(0)
            stale = oak.stale_first and self.frames == 0
            e = oak.sensor_exposure(20000 if stale else self.exposure, self.fps)
            iso = 400 if stale else int(min(max(self.iso, 100), 1600))
            lin = oak.radiance * e * 1e-6 * iso / 100.0
            lin = lin + oak.rng.normal(0, 0.002, lin.shape) * np.sqrt(np.clip(lin, 0, 1) + 1e-4)
            bgr = np.ascontiguousarray((np.round(srgb_encode(lin) * 255).astype(np.uint8))[..., ::-1])
            f = _dai.ImgFrame()
            f.setCvFrame(bgr, _dai.ImgFrame.Type.BGR888i)
            cs = f.cam
            cs.exposureTimeUs, cs.sensitivityIso = int(e), int(iso)
            f.cam = cs
            f.setSequenceNum(self.frames)
            end = self.t0 + self.frames / self.fps + e * 1e-6
            f.setTimestamp(dt.timedelta(seconds=end))
            self.frames += 1
            return f

    class Pipeline:
        def __init__(self, device=True):
            self.host_only = device is False
            self.running = False
            self.cams: list = []

        def create(self, cls):
            if self.host_only and cls is Camera:
                raise RuntimeError("Pipeline is host only, cannot create device node")
            c = cls(self)
            self.cams.append(c)
            return c

        def start(self):
            self.running = True
            for c in self.cams:
                c.start()

        def isRunning(self):
            return self.running

        def stop(self):
            self.running = False

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.stop()

    mod.Device = Device
    mod.Pipeline = Pipeline
    mod.node = types.SimpleNamespace(Camera=Camera)
    return mod


def install(monkeypatch, oak: FakeOAK | None) -> types.ModuleType:
    """Put the fake depthai (one OAK, or none) into sys.modules; returns it."""
    mod = _make_module(oak)
    monkeypatch.setitem(sys.modules, "depthai", mod)
    return mod
