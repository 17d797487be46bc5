"""The DepthAI backend against a faithful fake of the device side (tests/fake_depthai.py), and the
real host-only pipeline where it can say something."""
import datetime as dt

import fake_depthai
import numpy as np
import pytest

import drivers
from processing.errors import DeviceError
from rig.capture.bracket import BracketPlan, capture_bracket, capture_verified


def _scene(h=24, w=32):
    r = np.logspace(-1, 3, h * w).reshape(h, w)
    return np.stack([r, 0.9 * r, 0.8 * r], axis=-1)


def _cam(**kw):
    return drivers.open_camera("depthai", width=32, height=24, response={"model": "srgb"}, **kw)


def test_bracket_accepts_only_frames_whose_metadata_matches(monkeypatch):
    oak = fake_depthai.FakeOAK(_scene())
    fake_depthai.install(monkeypatch, oak)
    plan = BracketPlan((100, 1_000, 10_000, 30_000))
    with _cam() as cam:
        frames = capture_bracket(cam, plan)
    c = oak.initial_controls[0]
    assert str(c.awbMode).endswith("OFF") and c.wbColorTemp == 5500  # white balance locked
    for f, want in zip(frames, plan.exposures_us):
        m = f.meta
        # the sensor's line-time quantisation: what the frame really had, within the tolerance
        assert m.exposure_us == oak.sensor_exposure(want, 30.0)
        assert abs(m.exposure_us - want) <= max(40, 0.01 * want)
        assert m.gain == 1.0 and m.extra["iso"] == 100
        assert m.extra["verified"] == "metadata" and m.extra["brightness_check"]["pass"]
        # latency 3 + a queue of 4 old frames + one more for safety
        assert m.extra["dropped_frames"] >= 3
        assert m.timestamp_ns == m.extra["timestamp_end_ns"] - m.exposure_us * 1000  # exposure START
    seqs = [f.meta.sequence for f in frames]
    assert all(b > a for a, b in zip(seqs, seqs[1:]))
    assert oak.sent[-1] == (30_000, 100)


def test_gain_is_iso_over_base(monkeypatch):
    oak = fake_depthai.FakeOAK(_scene())
    fake_depthai.install(monkeypatch, oak)
    with _cam() as cam:
        f, _ = capture_verified(cam, 2_000, 4.0)
        assert cam.capabilities().gain_max == 16.0
        with pytest.raises(DeviceError, match="outside"):
            cam.set_exposure(2_000, 32.0)
    assert f.meta.extra["iso"] == 400 and f.meta.gain == 4.0


def test_long_exposure_restarts_at_a_lower_frame_rate(monkeypatch):
    oak = fake_depthai.FakeOAK(_scene())
    fake_depthai.install(monkeypatch, oak)
    with _cam() as cam:
        frames = capture_bracket(cam, BracketPlan((1_000, 10_000, 200_000)))
    assert oak.starts[0] == 30.0 and oak.starts[-1] < 5.0
    assert 1e6 / oak.starts[-1] >= 200_000
    assert abs(frames[-1].meta.exposure_us - 200_000) <= 2_000
    assert frames[-1].meta.extra["fps"] == oak.starts[-1]


def test_camera_that_never_settles_is_a_clear_error(monkeypatch):
    oak = fake_depthai.FakeOAK(_scene(), ignore_controls=True)
    fake_depthai.install(monkeypatch, oak)
    with _cam() as cam:
        cam.capture()
        with pytest.raises(DeviceError) as exc:
            capture_verified(cam, 5_000, 1.0, timeout_s=2.0, max_frames=12)
    msg = str(exc.value)
    assert "never settled" in msg and "5000 us" in msg and "\n" not in msg


def test_no_device_and_unknown_device(monkeypatch):
    fake_depthai.install(monkeypatch, None)
    with pytest.raises(DeviceError, match="no DepthAI device found"):
        _cam()
    fake_depthai.install(monkeypatch, fake_depthai.FakeOAK(_scene()))
    with pytest.raises(DeviceError, match="no device 'XYZ'"):
        _cam(device="XYZ")
    with _cam(device="1.3") as cam:  # by name (USB port path as DepthAI names it)
        assert cam.describe()["id"] == "18443010C1F2E41200"


def test_missing_depthai_names_the_install_command(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "depthai", None)  # import depthai -> ImportError
    with pytest.raises(DeviceError, match="pip install depthai"):
        _cam()


def test_real_host_only_pipeline_refuses_a_camera_node():
    """The real library: a host-only pipeline cannot hold a device camera (what the fake mimics),
    and a real ImgFrame carries the metadata the driver reads, with START = END - exposure."""
    dai = pytest.importorskip("depthai")
    with dai.Pipeline(False) as p:
        with pytest.raises(RuntimeError, match="host only"):
            p.create(dai.node.Camera)
    f = dai.ImgFrame()
    cs = f.cam
    cs.exposureTimeUs, cs.sensitivityIso = 8_000, 200
    f.cam = cs
    f.setTimestamp(dt.timedelta(seconds=10))
    from drivers.depthai_camera import _ns, _us

    assert _us(f.getExposureTime()) == 8_000 and f.getSensitivity() == 200
    assert _ns(f.getTimestamp(dai.CameraExposureOffset.START)) == 10_000_000_000 - 8_000_000
