"""The unwrap against the simulator: images rendered by sim/probe_render.py (real ray tracing,
no code shared with processing/probe/unwrap.py), unwrapped, compared with the world they came from."""
import math

import numpy as np
import pytest

from processing.bake.reference import angle_deg
from processing.probe import unwrap
from processing.probe.geometry import probe_from_json
from processing.probe.intrinsics import Intrinsics as CameraIntrinsics
from processing.probe.intrinsics import pixel_ray
from processing.probe.mirror_ball import ball_pixel_directions, ball_pixel_solid_angles
from processing.sphere import equirect
from sim.camera_model import Intrinsics
from sim.probe_render import fisheye_geometry, mirror_ball_geometry, render_fisheye, render_mirror_ball
from sim.world import World

R_PW = np.diag([1.0, -1.0, -1.0])  # camera looks along world -Z, image up = world +Y

def _ball_table(geo: dict, intr, rot, out_h: int, supersample: int = 2):
    """The unwrap's table of a mirror-ball record, through its typed geometry."""
    return probe_from_json(geo).remap_table(rot, out_h, supersample, intr)



def _world(sun_dir):
    return World.from_dict({
        "sky": {"zenith": [0.5, 1.0, 3.0], "horizon": [3.0, 2.0, 1.0]},
        "ground": {"radiance": [0.3, 0.2, 0.1]},
        "sun": [{"direction": list(sun_dir), "angular_radius_deg": 3.0, "radiance": [500.0, 500.0, 500.0]}],
    })


def _ball(n, dist, center_off=(0.0, 0.0)):
    f = 0.9 * (n / 2) / math.tan(math.asin(1 / dist))
    intr = Intrinsics(f, f, (n - 1) / 2, (n - 1) / 2, n, n)
    c = np.array([center_off[0], center_off[1], 1.0])
    c = dist * c / np.linalg.norm(c)
    return intr, c


def _unwrap(img, geo, intr, out_h, rot=R_PW):
    intr_p = CameraIntrinsics(intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height)
    t = _ball_table(geo, intr_p, rot, out_h)
    return unwrap.apply(t, img, out_h)


def _sun_dir(env):
    lum = equirect.luminance(env.astype(np.float64))
    w = np.where(lum > 50, lum, 0) * equirect.solid_angle(env.shape[0])
    v = (equirect.directions(env.shape[0]) * w[..., None]).reshape(-1, 3).sum(0)
    return v / np.linalg.norm(v)


@pytest.mark.parametrize("center_off", [(0.0, 0.0), (0.006, -0.004)])  # off-axis: an ellipse, still inside the frame
def test_ball_unwrap_matches_the_world(center_off):
    sun = np.array([0.5, 0.45, -0.74])  # in front of the camera: imaged near the rim
    world = _world(sun / np.linalg.norm(sun))
    intr, c = _ball(192, 12.0, center_off)
    img = render_mirror_ball(world, intr, c, 1.0, R_PW, supersample=3)
    geo = mirror_ball_geometry(intr, c, 1.0)
    r = geo["radius_px"] * 1.01
    assert r < geo["center_px"][0] < intr.width - r and r < geo["center_px"][1] < intr.height - r
    env, valid = _unwrap(img, geo, intr, 48)
    truth = world.render_equirect(48, supersample=4)
    # away from the sun's edge and the blind cone, radiance agrees pixel for pixel
    d = equirect.directions(48)
    far = (d @ (sun / np.linalg.norm(sun)) < math.cos(math.radians(12))) & valid
    behind = np.degrees(np.arccos(np.clip(d @ (R_PW @ [0, 0, -1.0]), -1, 1))) < 25  # rim region
    sel = far & ~behind
    rel = np.abs(env[sel] - truth[sel]) / truth[sel]
    assert np.median(rel) < 0.01 and np.percentile(rel, 95) < 0.06
    assert angle_deg(_sun_dir(env), sun) < 0.3
    # the blind cone (half-angle asin(1/D) around the far side of the ball) is masked
    cone = np.degrees(np.arccos(np.clip(d @ (R_PW @ [0, 0, 1.0]), -1, 1))) < math.degrees(math.asin(1 / 12)) - 1
    assert not valid[cone].any()


def test_orthographic_shortcut_is_measurably_wrong_at_finite_distance():
    sun = np.array([0.55, 0.5, -0.67])
    sun /= np.linalg.norm(sun)
    world = _world(sun)
    intr, c = _ball(192, 6.0)
    img = render_mirror_ball(world, intr, c, 1.0, R_PW, supersample=3)
    geo = mirror_ball_geometry(intr, c, 1.0)
    env, _ = _unwrap(img, geo, intr, 64)
    env_o, _ = _unwrap(img, {**geo, "distance": None}, intr, 64)
    assert angle_deg(_sun_dir(env), sun) < 0.3
    assert angle_deg(_sun_dir(env_o), sun) > 1.5


def test_rotation_is_applied_once():
    # Turn the rig 90 degrees about +Y: the unwrapped map must still put the sun where it is.
    sun = np.array([-0.3, 0.6, -0.74])
    sun /= np.linalg.norm(sun)
    world = _world(sun)
    ry = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    rot = ry @ R_PW
    intr, c = _ball(160, 12.0)
    img = render_mirror_ball(world, intr, c, 1.0, rot, supersample=3)
    env, _ = _unwrap(img, mirror_ball_geometry(intr, c, 1.0), intr, 48, rot)
    assert angle_deg(_sun_dir(env), sun) < 0.5


def test_fisheye_past_180_degrees():
    sun = np.array([0.2, 0.3, -0.93])
    sun /= np.linalg.norm(sun)
    world = _world(sun)
    n, fov = 160, 200.0
    f = 0.95 * (n / 2) / math.radians(fov / 2)
    rot = R_PW
    img = render_fisheye(world, n, n, f, ((n - 1) / 2, (n - 1) / 2), fov, rot, supersample=3)
    geo = fisheye_geometry(f, ((n - 1) / 2, (n - 1) / 2), fov)
    t = probe_from_json(geo).remap_table(rot, 48)
    env, valid = unwrap.apply(t, img, 48)
    truth = world.render_equirect(48, supersample=4)
    d = equirect.directions(48)
    off_axis = np.degrees(np.arccos(np.clip(d @ (rot @ [0, 0, 1.0]), -1, 1)))
    assert valid[off_axis < 98].all() and not valid[off_axis > 101].any()  # 200 deg: 10 deg past the side
    sel = valid & (off_axis < 95) & (d @ sun < math.cos(math.radians(12)))
    rel = np.abs(env[sel] - truth[sel]) / truth[sel]
    assert np.median(rel) < 0.01
    assert angle_deg(_sun_dir(env), _sun_dir(truth)) < 0.3


def test_fill_unobserved_is_finite_and_reports_solid_angle():
    env = np.ones((16, 32, 3), np.float32)
    valid = np.ones((16, 32), bool)
    valid[6:9, 10:13] = False
    env[~valid] = 0
    out, sr = unwrap.fill_unobserved(env, valid)
    assert np.allclose(out, 1.0) and sr == pytest.approx(equirect.solid_angle(16)[~valid].sum())


def _directions(n=400, seed=0, max_deg=85):
    rng = np.random.default_rng(seed)
    th = np.radians(rng.uniform(0, max_deg, n))
    ph = rng.uniform(0, 2 * np.pi, n)
    return np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)


def test_opencv_fisheye_model_matches_cv2_fisheye():
    import cv2

    K = {"fx": 310.0, "fy": 305.0, "cx": 320.5, "cy": 240.2, "alpha": 0.001}
    D = [0.05, -0.01, 0.002, -0.0005]
    d = _directions()
    u, v, ok = probe_from_json({"type": "fisheye", "model": "opencv_fisheye", "K": K, "D": D, "fov_deg": 180}).project(d)
    km = np.array([[K["fx"], K["alpha"] * K["fx"], K["cx"]], [0, K["fy"], K["cy"]], [0, 0, 1]])
    ref, _ = cv2.fisheye.projectPoints(d.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), km, np.array(D), alpha=K["alpha"])
    assert ok.all() and np.abs(np.stack([u, v], -1) - ref.reshape(-1, 2)).max() < 1e-6


def test_omnidir_model_matches_cv2_omnidir():
    import cv2

    K = {"fx": 250.0, "fy": 252.0, "cx": 300.0, "cy": 310.0, "s": 0.5}
    D = [-0.1, 0.02, 0.001, -0.002]
    xi = 0.9
    d = _directions(max_deg=120)
    u, v, ok = probe_from_json({"type": "fisheye", "model": "omnidir", "K": K, "D": D, "xi": xi, "fov_deg": 250}).project(d)
    km = np.array([[K["fx"], K["s"], K["cx"]], [0, K["fy"], K["cy"]], [0, 0, 1]])
    ref, _ = cv2.omnidir.projectPoints(d.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), km, xi, np.array([D]))
    assert ok.all() and np.abs(np.stack([u, v], -1) - ref.reshape(-1, 2)).max() < 1e-6


def test_calibrated_fisheye_unwrap_against_the_world():
    # An image made through cv2.fisheye's own inverse (undistortPoints), unwrapped by our forward model.
    import cv2

    sun = np.array([0.2, 0.35, -0.915])
    sun /= np.linalg.norm(sun)
    world = _world(sun)
    n = 200
    K = {"fx": 70.0, "fy": 70.0, "cx": 99.5, "cy": 99.5}
    D = [0.02, -0.004, 0.0, 0.0]
    km = np.array([[70.0, 0, 99.5], [0, 70.0, 99.5], [0, 0, 1]])
    uu, vv = np.meshgrid(np.arange(n, dtype=np.float64), np.arange(n, dtype=np.float64))
    und = cv2.fisheye.undistortPoints(np.stack([uu, vv], -1).reshape(-1, 1, 2), km, np.array(D)).reshape(n, n, 2)
    rays = np.concatenate([und, np.ones((n, n, 1))], -1)
    img = world.radiance((rays / np.linalg.norm(rays, axis=-1, keepdims=True)) @ R_PW.T).astype(np.float32)
    geo = {"type": "fisheye", "model": "opencv_fisheye", "K": K, "D": D, "fov_deg": 150.0}
    env, valid = unwrap.apply(probe_from_json(geo).remap_table(R_PW, 48, 1), img, 48)
    truth = world.render_equirect(48, supersample=4)
    d = equirect.directions(48)
    sel = valid & (d @ sun < math.cos(math.radians(12)))
    assert valid.sum() > 0.25 * valid.size
    rel = np.abs(env[sel] - truth[sel]) / truth[sel]
    assert np.median(rel) < 0.02


@pytest.mark.parametrize("dist", [3.0, 12.0])
def test_ball_pixel_solid_angles_sum_to_what_the_ball_covers(dist):
    intr, c = _ball(241, dist)
    geo = mirror_ball_geometry(intr, c, 1.0)
    k = CameraIntrinsics(intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height)
    sa = ball_pixel_solid_angles(probe_from_json(geo), k)
    blind = 2 * np.pi * (1 - np.cos(np.arcsin(1 / dist)))
    covered = 4 * np.pi - blind
    # the rim's partial pixels see a sliver next to the blind cone: a little is lost, never gained
    assert 0.93 * covered < sa.sum() <= covered
    # and the forward map agrees with the simulator's independent ray tracer
    from sim.probe_render import mirror_ball_rays

    u, v = np.array([120.0, 150.3]), np.array([121.0, 80.7])
    d_sim, hit = mirror_ball_rays(intr, u, v, c, 1.0)
    d_ours, hit2 = ball_pixel_directions(probe_from_json(geo), k, u, v)
    assert hit.all() and hit2.all() and np.allclose(d_ours, d_sim, atol=1e-9)


def test_ball_centre_ray_undoes_lens_distortion():
    import cv2

    k = CameraIntrinsics(500.0, 500.0, 320.0, 240.0, 640, 480, (-0.2, 0.05, 0.001, -0.001, 0.0))
    c = np.array([0.4, -0.3, 12.0])
    uv, _ = cv2.projectPoints(c.reshape(1, 1, 3), np.zeros(3), np.zeros(3),
                              np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]), np.array(k.distortion))
    ray = pixel_ray(*uv.reshape(2), k)
    assert angle_deg(ray, c) < 1e-4


def _ss_table(n=200, out_h=32, ss=3):
    intr, c = _ball(n, 6.0)
    geo = mirror_ball_geometry(intr, c, 1.0)
    intr_p = CameraIntrinsics(intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height)
    return _ball_table(geo, intr_p, R_PW, out_h, ss)


def test_supersampled_unwrap_of_a_constant_image_is_that_constant():
    # area average normalised by coverage: a constant stays exactly constant wherever seen
    t = _ss_table()
    img = np.full((200, 200, 3), 7.25, np.float32)
    env, valid = unwrap.apply(t, img, 32)
    assert valid.mean() > 0.95
    np.testing.assert_allclose(env[valid], 7.25, rtol=2e-5)


def test_mask_unwrap_flags_what_the_radiance_unwrap_touches():
    import cv2

    t = _ss_table()
    rng = np.random.default_rng(4)
    mask = rng.random((200, 200)) < 0.002
    mask[90:96, 120:123] = True  # a small clipped sun
    reach = lambda m: unwrap.apply(t, m.astype(np.float32)[..., None], 32)[0][..., 0] > 0  # noqa: E731
    new = unwrap.apply_mask(t, mask, 32)
    assert new.any() and (reach(mask) <= new).all()  # never misses a pixel the bilinear unwrap reads
    grown = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert (new <= reach(grown)).all()  # and flags nothing farther than one input pixel away


@pytest.mark.parametrize("ss", [2, 3])
def test_sparse_operator_and_remap_paths_agree(monkeypatch, ss):
    from processing.probe import _unwrap_kernel

    if not _unwrap_kernel.AVAILABLE:
        pytest.skip("numba is not installed: pip install numba")
    t = _ss_table(ss=ss)
    yy, xx = np.mgrid[0:200, 0:200]
    img = np.stack([1 + np.sin(xx / 9.0) ** 2, 2 + np.cos(yy / 13.0), 1 + (xx + yy) / 400.0], -1).astype(np.float32)
    fast, valid_fast = unwrap.apply(t, img, 32)
    monkeypatch.setattr(_unwrap_kernel, "AVAILABLE", False)
    slow, valid_slow = unwrap.apply(t, img, 32)
    np.testing.assert_array_equal(valid_fast, valid_slow)
    # OpenCV's remap rounds bilinear weights to 1/32; the operator's are exact
    np.testing.assert_allclose(fast[valid_fast], slow[valid_slow], rtol=2e-3)


@pytest.mark.parametrize("ss", [1, 3])
def test_footprint_spans_hold_every_pixel_the_unwrap_reads(ss):
    t = _ss_table(ss=ss)
    rng = np.random.default_rng(6)
    img = rng.random((200, 200, 3)).astype(np.float32) + 0.5
    spans = t.footprint_spans(200, 200)
    cols = np.arange(200)[None, :]
    outside = (cols < spans[:, :1]) | (cols >= spans[:, 1:])
    assert 0.3 < outside.mean() < 0.6  # a ball of 0.9 of the half-frame: the corners and the rim
    cut = img.copy()
    cut[outside] = 0.0
    a, va = unwrap.apply(t, img, 32)
    b, vb = unwrap.apply(t, cut, 32)
    np.testing.assert_array_equal(va, vb)
    np.testing.assert_array_equal(a, b)  # nothing outside the spans is ever read


def test_an_output_size_the_table_was_not_made_for_is_refused():
    t = _ss_table(ss=3)
    with pytest.raises(ValueError):
        unwrap.apply(t, np.ones((200, 200, 3), np.float32), 16)  # the table is for 32 rows
