"""Scene camera, rig loading and ground-truth files."""
import json
import math

import numpy as np
import pytest

from processing.errors import InputError
from sim.camera_model import Intrinsics, look_at
from sim.rig import load_sim_rig, sim_rig_from_dict
from sim.scene_render import GroundTexture, render_scene
from sim.world import World


def test_look_at_is_an_opencv_pose():
    m = look_at([0, 1, 3], [0, 0, 0])
    r = m[:3, :3]
    assert np.allclose(r @ r.T, np.eye(3)) and math.isclose(np.linalg.det(r), 1.0)
    assert np.allclose(r[:, 2], np.array([0, -1, -3]) / math.sqrt(10))  # z forward towards the origin
    assert np.allclose(r[:, 0], [1, 0, 0])  # x right
    assert r[1, 1] < 0  # y down (mostly -Y)


def test_scene_plane_shading_and_horizon():
    c = 1.5
    w = World.from_dict({"sky": {"zenith": [c] * 3, "horizon": [c] * 3}, "ground": {"radiance": [0, 0, 0]}})
    intr = Intrinsics.from_vfov(64, 48, 50.0)
    pose = look_at([0, 1, 3], [0, 0, 0])
    flat = GroundTexture(albedo_min=0.3, albedo_max=0.3, tint=(1, 1, 1))
    img = render_scene(w, intr, pose, flat, supersample=1)
    assert img.dtype == np.float32 and img.shape == (48, 64, 3)
    # E_up = pi c for a uniform sky, so the plane shows albedo * c; the sky shows c
    assert np.allclose(img[-1], 0.3 * c, rtol=1e-3) and np.allclose(img[0], c)
    # the horizon row: the camera pitches down by atan(1/3), so the horizon is fy tan(pitch) above cy
    v_h = intr.cy - intr.fy * math.tan(math.atan(1 / 3))
    rows = np.nonzero(np.isclose(img[:, 32, 0], c))[0]
    assert abs(rows.max() + 0.5 - v_h) <= 1.0


def test_scene_checker_has_texture():
    w = World.from_dict({"sky": {"zenith": [1] * 3, "horizon": [1] * 3}, "ground": {"radiance": [0, 0, 0]}})
    img = render_scene(w, Intrinsics.from_vfov(64, 36, 50), look_at([0, 1, 3], [0, 0, 0]), supersample=1)
    bottom = img[-6:, :, 1]
    assert bottom.max() / bottom.min() > 1.8  # squares of albedo 0.2 .. 0.5


def test_default_rig():
    rig = load_sim_rig()
    assert rig.probe.width == 1024 and rig.probe.distance == 12.0
    intr = rig.probe.intrinsics()
    assert math.isclose(intr.fx * math.tan(math.asin(1 / 12)), 0.9 * 512)
    assert np.allclose(rig.probe.rotation, np.diag([1, -1, -1]))
    assert rig.scene.width == 640 and np.allclose(rig.scene.camera_to_world[:3, 3], [0, 1, 3])
    w = rig.load_world()
    assert len(w.suns) == 1 and len(w.areas) == 1


@pytest.mark.parametrize("d, word", [({"probes": {}}, "probes"), ({"probe": {"widht": 3}}, "widht"),
                                     ({"probe": {"mirror_ball": {"distance": 0.5}}}, "distance"),
                                     ({"sensor": {"probe": {"bit_depth": 10}}}, "bit_depth"),
                                     ({"probe": {"probe_to_world": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]}}, "rotation")])
def test_rig_validation(d, word):
    with pytest.raises(InputError, match=word):
        sim_rig_from_dict(d)


def test_save_ground_truth(tmp_path):
    import OpenEXR

    from sim.ground_truth import save_ground_truth

    rig = load_sim_rig()
    w = rig.load_world()
    truth = save_ground_truth(tmp_path, w, rig, env_height=16, supersample=2)
    env = OpenEXR.File(str(truth / "environment.exr")).channels()["RGB"].pixels
    assert env.shape == (16, 32, 3) and np.allclose(env, w.render_equirect(16, 2))
    assert json.loads((truth / "lights.json").read_text())[0]["kind"] == "sun"
    cams = json.loads((truth / "cameras.json").read_text())
    assert cams["probe"]["probe"]["type"] == "mirror_ball" and "camera_to_world" in cams["scene"]["camera"]
    assert sorted(p.name for p in truth.iterdir()) == ["cameras.json", "environment.exr", "lights.json"]
