"""SimCamera behind the protocol: latency, honest metadata, quantisation, refusals, lifecycle."""
import time

import numpy as np
import pytest

import drivers
from drivers.base import Camera
from drivers.sim import SimCamera
from processing.errors import DeviceError


def _cam(**kw):
    kw.setdefault("width", 32)
    kw.setdefault("height", 32)
    kw.setdefault("supersample", 1)
    return SimCamera(**kw)


def _exposure_of(cam, img):
    """Which exposure (of those tried) explains the pixels: nearest noise-free rendering."""
    cands = [500, 1000, 4000, 20000]
    err = [np.abs(cam.sensor.expose(cam.radiance(), e, 1.0, None).astype(float) - img).mean() for e in cands]
    return cands[int(np.argmin(err))]


def test_latency_and_metadata_match_pixels():
    with _cam(role="probe", latency_frames=2, stale_first_frame=False) as cam:
        assert isinstance(cam, Camera) and cam.is_open
        cam.set_exposure(1000)
        for _ in range(3):
            cam.capture()
        cam.set_exposure(4000)
        frames = [cam.capture() for _ in range(4)]
    assert [f.meta.exposure_us for f in frames] == [1000, 1000, 4000, 4000]
    assert [f.meta.sequence for f in frames] == [3, 4, 5, 6]
    for f in frames:
        assert _exposure_of(cam, f.image) == f.meta.exposure_us
    ts = [f.meta.timestamp_ns for f in frames]
    assert all(b > a for a, b in zip(ts, ts[1:]))
    assert not cam.is_open


def test_stale_first_frame_and_initial_control():
    cam = _cam(role="probe")
    cam.set_exposure(500)  # before open: applies from the first real frame, like an initial control
    t0 = time.monotonic_ns()
    cam.open()
    f0, f1 = cam.capture(), cam.capture()
    cam.close()
    default = cam.rig.camera.default_exposure_us
    assert f0.meta.exposure_us == default and f0.meta.timestamp_ns < t0  # a buffer from before open
    assert f1.meta.exposure_us == 500
    assert _exposure_of(cam, f1.image) == 500


def test_quantised_exposure_is_reported():
    with _cam(latency_frames=0, stale_first_frame=False, exposure_step_us=100) as cam:
        assert cam.capabilities().exposure_step_us == 100
        cam.set_exposure(1234, 2.0)
        f = cam.capture()
    assert f.meta.exposure_us == 1200 and f.meta.gain == 2.0


@pytest.mark.parametrize("e, g", [(1000.5, 1.0), (True, 1.0), (5, 1.0), (2_000_000, 1.0), (1000, 0.5),
                                  (1000, float("nan")), ("1000", 1.0)])
def test_refused_values(e, g):
    with _cam() as cam:
        with pytest.raises(DeviceError) as exc:
            cam.set_exposure(e, g)
    assert "\n" not in str(exc.value)


def test_closed_camera_refuses_capture():
    cam = _cam()
    with pytest.raises(DeviceError, match="not open"):
        cam.capture()
    with pytest.raises(DeviceError):
        SimCamera(role="side")


def test_seed_reproducible_and_roles():
    a = []
    for cam in (_cam(seed=3), _cam(seed=3)):
        with cam:
            a.append(cam.capture().image)
    assert np.array_equal(a[0], a[1])
    with drivers.open_camera("sim", role="scene", width=48, height=27, supersample=1) as sc:
        f = sc.capture()
        d = sc.describe()
    assert f.image.shape == (27, 48, 3) and f.image.dtype == np.uint8
    assert d["camera"]["intrinsics"]["width"] == 48 and len(d["camera"]["camera_to_world"]) == 4


def test_describe_probe_manifest_entries():
    cam = _cam(width=64, height=64)
    d = cam.describe()
    assert d["backend"] == "sim" and d["role"] == "probe" and d["id"]
    geo = d["probe"]
    assert geo["type"] == "mirror_ball" and geo["distance"] == 12.0
    assert abs(geo["radius_px"] - 0.9 * 32) < 1e-9 and geo["center_px"] == [31.5, 31.5]
    c = d["camera"]
    assert len(c["response"]["inverse"]) == 3 and len(c["response"]["inverse"][0]) == 256
    assert c["bit_depth"] == 8 and c["radiance_per_unit"] > 0
    assert set(c["intrinsics"]) == {"fx", "fy", "cx", "cy", "width", "height", "distortion"}
    assert np.allclose(d["probe_to_world"], np.diag([1, -1, -1]))


def test_the_world_is_rendered_once_per_camera(monkeypatch):
    # captures only simulate the sensor: the static world's radiance is rendered once and reused
    import sim.probe_render as pr

    calls = []
    real = pr.render_mirror_ball
    monkeypatch.setattr(pr, "render_mirror_ball", lambda *a, **k: calls.append(1) or real(*a, **k))
    with SimCamera(role="probe", supersample=1, stale_first_frame=False) as cam:
        cam.set_exposure(20000)
        frames = [cam.capture() for _ in range(6)]
    assert len(calls) == 1
    assert len({f.meta.sequence for f in frames}) == 6
