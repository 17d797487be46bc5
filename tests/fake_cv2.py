"""A faithful fake of ``cv2.VideoCapture`` on the V4L2 backend in front of a UVC camera.

Behaviour as documented for OpenCV's V4L2 backend (range normalisation off) and uvcvideo:

- ``CAP_PROP_AUTO_EXPOSURE`` is the V4L2 menu: 1 = manual, 3 = aperture priority; a value is
  rounded to an integer, other menu values are refused (``set`` returns False);
- ``CAP_PROP_EXPOSURE`` is ``exposure_time_absolute`` in 100 us units, rounded and clamped to the
  control's range by the driver, read back by ``get``; it is inactive (refused) in auto mode;
- the sensor applies a control ``latency`` frames after it is written, and ``buffers`` frames
  exposed before are already queued, so the next ``buffers + latency`` reads are stale; the very
  first frames after open were exposed by auto-exposure;
- the exposure really used is capped by the frame interval; ``CAP_PROP_FPS`` picks the nearest
  supported rate and restarts the stream (the queue refills), as does ``CAP_PROP_BUFFERSIZE``;
- no per-frame metadata; ``CAP_PROP_POS_MSEC`` is the buffer timestamp (monotonic ms).

Pixels: sRGB-encoded ``radiance x exposure_s x gain`` clipped at 1, with a little seeded noise.
Faults: ``ignore_exposure`` (writes read back as written but the sensor never changes),
``refuse_manual`` (auto-exposure cannot be turned off).

Install with ``install(monkeypatch, {"/dev/video0": FakeUVC(...)})``: everything but
``VideoCapture`` is the real cv2, so images are still written by real OpenCV.
"""
from __future__ import annotations

import sys
import time
import types

import cv2 as _cv2
import numpy as np


def srgb_encode(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


class FakeUVC:
    """The camera behind the fake: a fixed scene (radiance image) and the control state."""

    def __init__(self, radiance: np.ndarray, name: str = "Fake UVC Camera", fps_modes=(30.0, 15.0, 10.0, 5.0),
                 exposure_range_units=(1, 5000), auto_exposure_us: int = 3000, latency: int = 1,
                 ignore_exposure: bool = False, refuse_manual: bool = False, noise: float = 0.002, seed: int = 0,
                 gain_range=(0, 255)):
        self.radiance = np.asarray(radiance, np.float64)
        self.name = name
        self.fps_modes = tuple(float(f) for f in fps_modes)
        self.exposure_range_units = exposure_range_units
        self.auto_exposure_us = int(auto_exposure_us)
        self.latency = int(latency)
        self.ignore_exposure, self.refuse_manual = ignore_exposure, refuse_manual
        self.noise = float(noise)
        self.rng = np.random.default_rng(seed)
        self.gain_range = gain_range
        self.delivered: list[int] = []   # the exposure (us) each read frame really had, in read order
        self.restarts = 0

    def render(self, exposure_us: float, gain: float) -> np.ndarray:
        lin = self.radiance * exposure_us * 1e-6 * gain
        lin = lin + self.rng.normal(0.0, self.noise, lin.shape) * np.sqrt(np.clip(lin, 0, 1) + 1e-4)
        rgb = np.round(srgb_encode(lin) * 255).astype(np.uint8)
        return np.ascontiguousarray(rgb[..., ::-1])  # BGR, as OpenCV delivers


class FakeVideoCapture:
    devices: dict = {}

    def __init__(self, index=None, apiPreference=None):
        self._dev = self.devices.get(index) if index is not None else None
        self.api = apiPreference
        self._open = self._dev is not None and apiPreference == _cv2.CAP_V4L2
        if not self._open:
            return
        d = self._dev
        self.props = {
            _cv2.CAP_PROP_AUTO_EXPOSURE: 3.0, _cv2.CAP_PROP_EXPOSURE: float(d.auto_exposure_us // 100),
            _cv2.CAP_PROP_BUFFERSIZE: 4.0, _cv2.CAP_PROP_FPS: d.fps_modes[0], _cv2.CAP_PROP_GAIN: 0.0,
            _cv2.CAP_PROP_AUTO_WB: 1.0, _cv2.CAP_PROP_WB_TEMPERATURE: 4600.0,
            _cv2.CAP_PROP_FRAME_WIDTH: float(d.radiance.shape[1]), _cv2.CAP_PROP_FRAME_HEIGHT: float(d.radiance.shape[0]),
        }
        self._sensor_exposure_us = d.auto_exposure_us
        self._pending: list[tuple[int, int]] = []  # (sensor frame index it applies at, exposure us)
        self._sensor_frames = 0
        self._clock_ms = time.monotonic() * 1e3
        self._last_ts = 0.0
        self._queue: list[tuple[np.ndarray, int, float]] = []
        self._restart()

    # --- the device side
    def _interval_us(self) -> float:
        return 1e6 / self.props[_cv2.CAP_PROP_FPS]

    def _expose(self) -> tuple[np.ndarray, int, float]:
        while self._pending and self._pending[0][0] <= self._sensor_frames:
            self._sensor_exposure_us = self._pending.pop(0)[1]
        self._sensor_frames += 1
        e = min(self._sensor_exposure_us, int(self._interval_us()))  # capped by the frame interval
        gain = 1.0 + self.props[_cv2.CAP_PROP_GAIN] / 32.0
        self._clock_ms += self._interval_us() / 1e3
        return self._dev.render(e, gain), e, self._clock_ms

    def _restart(self) -> None:
        self._dev.restarts += 1
        self._queue = [self._expose() for _ in range(int(self.props[_cv2.CAP_PROP_BUFFERSIZE]))]

    # --- the VideoCapture API
    def isOpened(self) -> bool:
        return self._open

    def release(self) -> None:
        self._open = False

    def read(self):
        if not self._open:
            return False, None
        img, e, ts = self._queue.pop(0)
        self._queue.append(self._expose())
        self._dev.delivered.append(e)
        self._last_ts = ts
        return True, img

    def get(self, prop) -> float:
        if not self._open:
            return 0.0
        if prop == _cv2.CAP_PROP_POS_MSEC:
            return self._last_ts
        return float(self.props.get(prop, -1.0))

    def set(self, prop, value) -> bool:
        if not self._open:
            return False
        d = self._dev
        v = int(round(float(value)))
        if prop == _cv2.CAP_PROP_AUTO_EXPOSURE:
            if v not in (1, 3) or (d.refuse_manual and v == 1):
                return False
            self.props[prop] = float(v)
            if v == 3:
                self._pending.append((self._sensor_frames + d.latency, d.auto_exposure_us))
            return True
        if prop == _cv2.CAP_PROP_EXPOSURE:
            if self.props[_cv2.CAP_PROP_AUTO_EXPOSURE] != 1:
                return False  # inactive while auto-exposure runs
            lo, hi = d.exposure_range_units
            v = min(max(v, lo), hi)
            self.props[prop] = float(v)
            if not d.ignore_exposure:
                self._pending.append((self._sensor_frames + d.latency, v * 100))
            return True
        if prop == _cv2.CAP_PROP_GAIN:
            self.props[prop] = float(min(max(v, d.gain_range[0]), d.gain_range[1]))
            return True
        if prop == _cv2.CAP_PROP_AUTO_WB:
            self.props[prop] = float(v != 0)
            return True
        if prop == _cv2.CAP_PROP_WB_TEMPERATURE:
            if self.props[_cv2.CAP_PROP_AUTO_WB]:
                return False
            self.props[prop] = float(min(max(v, 2800), 6500))
            return True
        if prop == _cv2.CAP_PROP_FPS:
            want = float(value)
            self.props[prop] = min(d.fps_modes, key=lambda f: abs(1 / f - 1 / want))  # nearest interval
            self._restart()
            return True
        if prop == _cv2.CAP_PROP_BUFFERSIZE:
            self.props[prop] = float(max(1, v))
            self._restart()
            return True
        if prop in (_cv2.CAP_PROP_FRAME_WIDTH, _cv2.CAP_PROP_FRAME_HEIGHT):
            return float(v) == self.props[prop]
        if prop == getattr(_cv2, "CAP_PROP_READ_TIMEOUT_MSEC", -99):
            return True
        return False


def install(monkeypatch, devices: dict) -> types.ModuleType:
    """Put a cv2 whose VideoCapture is the fake into sys.modules; returns the fake module."""
    mod = types.ModuleType("cv2")
    mod.__dict__.update({k: v for k, v in vars(_cv2).items() if not k.startswith("__")})

    class VC(FakeVideoCapture):
        pass

    VC.devices = dict(devices)
    mod.VideoCapture = VC
    monkeypatch.setitem(sys.modules, "cv2", mod)
    return mod
