"""PlaybackCamera serves a take written by processing.formats.take.write_take behind the same protocol."""
import numpy as np
import pytest

import drivers
from drivers.sim import SimCamera
from processing.errors import DeviceError
from processing.formats.take import frame_records, read_take, write_take


@pytest.fixture
def take(tmp_path):
    cam = SimCamera(role="probe", width=24, height=24, supersample=1, latency_frames=0, stale_first_frame=False)
    frames = []
    with cam:
        for e in (1000, 4000, 16000):
            cam.set_exposure(e)
            frames.append(cam.capture())
        cam.set_exposure(4000)
        frames.append(cam.capture())  # a second frame at 4000 us
        d = cam.describe()
    manifest = {"probe": d["probe"], "probe_to_world": d["probe_to_world"], "cameras": {"probe": d["camera"]}}
    root = write_take(tmp_path / "t1", manifest, frame_records("probe", frames))
    return root, frames


def test_playback_serves_matching_frames(take):
    root, frames = take
    with drivers.open_camera("playback", take_dir=root, role="probe") as cam:
        caps = cam.capabilities()
        assert (caps.exposure_min_us, caps.exposure_max_us, caps.width, caps.bit_depth) == (1000, 16000, 24, 8)
        cam.set_exposure(16000, 1.0)
        f = cam.capture()
        assert f.meta.exposure_us == 16000 and np.array_equal(f.image, frames[2].image)
        assert f.meta.sequence == frames[2].meta.sequence and f.meta.timestamp_ns == frames[2].meta.timestamp_ns
        cam.set_exposure(4000)
        a, b, c = cam.capture(), cam.capture(), cam.capture()
        assert [a.meta.sequence, b.meta.sequence, c.meta.sequence] == [1, 3, 1]  # cycles in order
        d = cam.describe()
    take_m = read_take(root, load_images=False).manifest
    assert d["probe"] == take_m["probe"] and d["camera"]["radiance_per_unit"] == take_m["cameras"]["probe"]["radiance_per_unit"]


def test_playback_refuses_unrecorded_exposure(take):
    root, _ = take
    with drivers.open_camera("playback", take_dir=root) as cam:
        with pytest.raises(DeviceError) as exc:
            cam.set_exposure(2000)
    msg = str(exc.value)
    assert "1000 us" in msg and "4000 us" in msg and "16000 us" in msg and "\n" not in msg


def test_playback_errors(tmp_path, take):
    with pytest.raises(DeviceError, match="not a directory"):
        drivers.open_camera("playback", take_dir=tmp_path / "missing")
    with pytest.raises(DeviceError, match="no scene frames"):
        drivers.open_camera("playback", take_dir=take[0], role="scene")
