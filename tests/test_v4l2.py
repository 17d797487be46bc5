"""The V4L2 backend against a faithful fake of cv2.VideoCapture + uvcvideo (tests/fake_cv2.py).

The truth is the fake's own record of the exposure each delivered frame really had.
"""
import fake_cv2
import numpy as np
import pytest

import drivers
from processing.errors import DeviceError
from rig.capture.bracket import BracketPlan, capture_bracket


def _scene(h=24, w=32):
    """Radiance log-spaced over four decades (0.1 .. 1000), slightly coloured."""
    r = np.logspace(-1, 3, h * w).reshape(h, w)
    return np.stack([r, 0.9 * r, 0.8 * r], axis=-1)


def _open(monkeypatch, **kw):
    dev = fake_cv2.FakeUVC(_scene(), **kw)
    fake_cv2.install(monkeypatch, {"/dev/video0": dev})
    cam = drivers.open_camera("v4l2", device="/dev/video0", response={"model": "srgb"})
    return cam, dev


def test_manual_mode_range_and_readback(monkeypatch):
    cam, dev = _open(monkeypatch, exposure_range_units=(3, 2047))
    with cam:
        caps = cam.capabilities()
        assert (caps.exposure_min_us, caps.exposure_max_us, caps.exposure_step_us) == (300, 204_700, 100)
        assert caps.has_frame_metadata is False and caps.drain_frames == 4 + 2
        assert caps.gain_min == caps.gain_max == 1.0
        cam.set_exposure(1_000)
        assert cam._cap.get(fake_cv2._cv2.CAP_PROP_AUTO_EXPOSURE) == 1  # 1 = manual on V4L2
        assert cam._cap.get(fake_cv2._cv2.CAP_PROP_EXPOSURE) == 10      # 100 us units
        f = cam.capture()
        assert f.meta.exposure_us == 1_000 and f.meta.extra["exposure_source"] == "control_readback"
        assert f.image.dtype == np.uint8 and f.image.shape == (24, 32, 3)
        d = cam.describe()
        assert d["backend"] == "v4l2" and d["camera"]["response"] == {"model": "srgb"}
        assert d["camera"]["controls"]["auto_wb"] == 0
        with pytest.raises(DeviceError, match="outside"):
            cam.set_exposure(100)


def test_refused_manual_exposure_is_one_line(monkeypatch):
    dev = fake_cv2.FakeUVC(_scene(), refuse_manual=True)
    fake_cv2.install(monkeypatch, {"/dev/video0": dev})
    with pytest.raises(DeviceError) as exc:
        drivers.open_camera("v4l2", device="/dev/video0")
    assert "refuses manual exposure" in str(exc.value) and "\n" not in str(exc.value)
    fake_cv2.install(monkeypatch, {})
    with pytest.raises(DeviceError, match="cannot open"):
        drivers.open_camera("v4l2", device="/dev/video7")


def test_bracket_verified_by_brightness(monkeypatch):
    cam, dev = _open(monkeypatch)
    plan = BracketPlan((100, 1_000, 10_000, 30_000))
    with cam:
        frames = capture_bracket(cam, plan)
    assert [f.meta.exposure_us for f in frames] == [100, 1_000, 10_000, 30_000]
    for f in frames:
        # the fake's record of what this frame was really exposed with (sequence = read index)
        assert dev.delivered[f.meta.sequence] == f.meta.exposure_us
        assert f.meta.extra["verified"] == "brightness"
        chk = f.meta.extra["brightness_check"]
        assert chk["pass"] and chk["pixels"] > 100
        assert abs(np.log(chk["measured_ratio"] / chk["expected_ratio"])) < np.log(1.1)
        assert f.meta.extra["dropped_frames"] >= 5  # 4 queued buffers + 1 frame of latency
    ts = [f.meta.timestamp_ns for f in frames]
    assert all(b > a for a, b in zip(ts, ts[1:]))


def test_late_control_is_caught_and_retried(monkeypatch):
    dev = fake_cv2.FakeUVC(_scene(), latency=4)
    fake_cv2.install(monkeypatch, {"/dev/video0": dev})
    # a driver that believes the control applies after 1 frame: the first attempt is stale
    with drivers.open_camera("v4l2", device="/dev/video0", response={"model": "srgb"}, settle_frames=0,
                             buffers=1) as cam:
        frames = capture_bracket(cam, BracketPlan((100, 1_000, 10_000)), retries=3)
    assert [dev.delivered[f.meta.sequence] for f in frames] == [100, 1_000, 10_000]
    assert any(f.meta.extra.get("attempts", 1) > 1 for f in frames)
    assert all(f.meta.extra["verified"] == "brightness" for f in frames)


def test_ignored_exposure_request_is_an_error_or_recorded(monkeypatch):
    cam, dev = _open(monkeypatch, ignore_exposure=True)
    with cam:
        with pytest.raises(DeviceError) as exc:
            capture_bracket(cam, BracketPlan((100, 1_000, 10_000)), retries=1)
    msg = str(exc.value)
    assert "failed brightness verification" in msg and "ignore exposure" in msg and "\n" not in msg
    cam, dev = _open(monkeypatch, ignore_exposure=True)
    with cam:
        frames = capture_bracket(cam, BracketPlan((100, 1_000, 10_000)), retries=0, on_fail="warn")
    assert [f.meta.extra["verified"] for f in frames] == ["failed", "failed", "failed"]
    assert all(f.meta.extra["brightness_check"]["pass"] is False for f in frames)


def test_long_exposure_lowers_the_frame_rate(monkeypatch):
    cam, dev = _open(monkeypatch)
    with cam:
        frames = capture_bracket(cam, BracketPlan((1_000, 10_000, 100_000)))
        fps = cam._cap.get(fake_cv2._cv2.CAP_PROP_FPS)
    assert fps <= 10.0
    assert [dev.delivered[f.meta.sequence] for f in frames] == [1_000, 10_000, 100_000]
    cam, dev = _open(monkeypatch)
    with cam:  # 400 ms cannot fit even the slowest mode (5 fps)
        with pytest.raises(DeviceError, match="slowest rate"):
            capture_bracket(cam, BracketPlan((1_000, 400_000)))


def test_port_path_resolves_through_sysfs(tmp_path, monkeypatch):
    from drivers.discovery import resolve_v4l2_device

    dev = tmp_path / "dev"
    dev.mkdir()
    usb = tmp_path / "sys/devices/pci0000:00/usb1/1-2/1-2.3/1-2.3:1.0"
    usb.mkdir(parents=True)
    (usb / "bInterfaceClass").write_text("0e\n")
    (usb.parent / "idVendor").write_text("046d\n")
    (usb.parent / "idProduct").write_text("085b\n")
    v4l = tmp_path / "sys/class/video4linux"
    for n, idx in (("video2", "0"), ("video3", "1")):
        (dev / n).write_text("")
        (v4l / n).mkdir(parents=True)
        (v4l / n / "name").write_text("Logitech Webcam C925e\n")
        (v4l / n / "index").write_text(idx + "\n")
        (v4l / n / "device").symlink_to(usb)
    assert resolve_v4l2_device("1-2.3", dev, v4l) == str(dev / "video2")
    assert resolve_v4l2_device("usb:1-2.3", dev, v4l) == str(dev / "video2")
    assert resolve_v4l2_device("2", dev, v4l) == 2
    with pytest.raises(DeviceError, match="1-2.3"):
        resolve_v4l2_device("1-4", dev, v4l)
