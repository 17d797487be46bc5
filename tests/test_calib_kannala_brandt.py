"""The fisheye model at any angle off the axis, and board poses through it (issue #17,
rig.calibration.kannala_brandt).

Truth: cv2.fisheye's own projection where it is valid (under 90 degrees off the axis); the model's
definition, evaluated from arccos of the direction, beyond; boards placed here at known poses, some
of them straddling 90 degrees, where solving the pose on cv2.fisheye's undistorted plane fails.
"""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from rig.calibration import kannala_brandt as kb
from rig.calibration.board import CalibrationError
from rig.calibration.intrinsics import Detection, board_pose, board_pose_candidates, within_lens
from sim.calibration_cameras import rotation

K = np.array([[151.0, 0.0, 255.4], [0.0, 150.2, 257.9], [0.0, 0.0, 1.0]])
D = np.array([0.021, -0.012, 0.004, -0.0006])
OBJ = np.array([[x * 0.04, y * 0.04, 0.0] for y in range(5) for x in range(6)])


def _dirs(theta_deg, n=64, seed=0):
    rng = np.random.default_rng(seed)
    th = np.radians(np.asarray(theta_deg, float))
    ph = rng.uniform(0, 2 * math.pi, th.shape)
    return np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], axis=-1)


def test_projection_matches_cv2_fisheye_where_it_is_valid():
    d = _dirs(np.linspace(0.0, 85.0, 200)) * np.linspace(0.2, 3.0, 200)[:, None]
    ref, _ = cv2.fisheye.projectPoints(d.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D.reshape(-1, 1))
    assert np.abs(kb.project(d, K, D) - ref.reshape(-1, 2)).max() < 1e-9


def test_projection_and_rays_beyond_ninety_degrees():
    th = np.linspace(0.0, 115.0, 300)
    d = _dirs(th, seed=1)
    uv = kb.project(d * 2.5, K, D)
    # the definition: theta_d from theta, along phi
    t = np.radians(th)
    td = t * (1 + D[0] * t**2 + D[1] * t**4 + D[2] * t**6 + D[3] * t**8)
    ph = np.arctan2(d[:, 1], d[:, 0])
    ref = np.stack([K[0, 0] * td * np.cos(ph) + K[0, 2], K[1, 1] * td * np.sin(ph) + K[1, 2]], axis=1)
    assert np.abs(uv - ref).max() < 1e-9
    back = kb.rays(uv, K, D)
    assert np.abs(back - d).max() < 1e-10
    assert np.abs(np.degrees(kb.angles(uv, K, D)) - th).max() < 1e-8


def _view(R, t, noise=0.0, seed=0):
    pts = kb.project(OBJ @ R.T + t, K, D) + np.random.default_rng(seed).normal(0, noise, (len(OBJ), 2))
    return Detection("v", (512, 512), np.arange(len(OBJ)), pts, OBJ.copy(), 12)


def _across_ninety(yaw_deg):
    """A board beside the lens, turned so that it spans ``yaw_deg`` -/+ ~20 degrees off the axis."""
    R = rotation([0.3, 1.0, 0.2], 35.0)
    centre = np.array([math.sin(math.radians(yaw_deg)), 0.1, math.cos(math.radians(yaw_deg))]) * 0.25
    return R, centre - R @ OBJ.mean(axis=0)


@pytest.mark.parametrize("yaw", [30.0, 75.0, 88.0])
def test_board_pose_is_exact_on_exact_corners(yaw):
    R, t = _across_ninety(yaw)
    det = _view(R, t)
    Rh, th, rms = board_pose(det, "fisheye", K, D)
    sub = within_lens(det, "fisheye", K, D)
    assert sub.n >= 8
    assert rms < 1e-6
    assert math.degrees(np.linalg.norm(cv2.Rodrigues(Rh @ R.T)[0])) < 1e-6
    assert np.linalg.norm(th - t) < 1e-8


def test_board_pose_across_ninety_degrees_where_the_undistorted_plane_fails():
    R, t = _across_ninety(88.0)
    det = _view(R, t, noise=0.1, seed=3)
    theta = np.degrees(kb.angles(det.image_points, K, D))
    assert theta.max() > 95.0  # some corners past 90 degrees: left out as beyond the calibrated range
    Rh, th, rms = board_pose(det, "fisheye", K, D)
    assert rms < 0.2
    assert math.degrees(np.linalg.norm(cv2.Rodrigues(Rh @ R.T)[0])) < 1.0
    assert np.linalg.norm(th - t) < 0.01
    # the old way, IPPE on cv2.fisheye's undistorted plane, with every corner, is far off
    xy = cv2.fisheye.undistortPoints(det.image_points.reshape(-1, 1, 2), K, D.reshape(-1, 1)).reshape(-1, 2)
    ok, rv, tv = cv2.solvePnP(OBJ, xy, np.eye(3), None, flags=cv2.SOLVEPNP_IPPE)
    old = kb.reproject(OBJ, rv, tv, K, D) - det.image_points
    assert np.sqrt(np.mean(np.sum(old**2, axis=1))) > 5.0


def test_both_twins_of_a_distant_board():
    R, t = _across_ninety(40.0)
    t = t * 6.0  # far away and small: IPPE's two solutions fit about equally
    cands = board_pose_candidates(_view(R, t, noise=0.05, seed=5), "fisheye", K, D, slack=10.0)
    assert 1 <= len(cands) <= 2
    assert min(math.degrees(np.linalg.norm(cv2.Rodrigues(c[0] @ R.T)[0])) for c in cands) < 3.0
    assert all(c[1][2] > 0 for c in cands)


def test_a_board_wholly_beyond_the_calibrated_range_is_refused():
    R, t = _across_ninety(125.0)
    with pytest.raises(CalibrationError, match="degrees of the fisheye's axis"):
        board_pose(_view(R, t), "fisheye", K, D)


def test_corners_on_one_line_are_refused_not_solved():
    R, t = _across_ninety(30.0)
    det = _view(R, t)
    row = det.object_points[:, 1] == det.object_points[0, 1]   # one row of the board: a line
    line = Detection("v", det.size, det.ids[row], det.image_points[row], det.object_points[row], 12)
    with pytest.raises(CalibrationError, match="on one line"):
        board_pose(line, "fisheye", K, D)


def test_a_pixel_past_the_models_fold_gets_the_last_rising_angle():
    t = np.radians(np.linspace(0.0, 180.0, 20001))
    td = t * (1 + D[0] * t**2 + D[1] * t**4 + D[2] * t**6 + D[3] * t**8)
    peak = int(np.argmax(td))                  # where this lens's theta_d stops rising (~127 deg)
    assert 100.0 < math.degrees(t[peak]) < 170.0
    r = 1.05 * td[peak] * K[0, 0]              # 5% past the image of that angle
    th = kb.angles(np.array([[K[0, 2] + r, K[1, 2]]]), K, D)[0]
    assert abs(math.degrees(th) - math.degrees(t[peak])) < 0.1


def test_probe_to_scene_with_a_fisheye_board_reaching_past_ninety_degrees():
    from rig.calibration.extrinsics import angle_deg, probe_to_scene

    Ks = np.array([[700.0, 0, 400.0], [0, 700.0, 300.0], [0, 0, 1]])
    Rr = rotation([0.1, 1.0, 0.0], 70.0)      # the probe looks 70 degrees aside of the scene camera
    c = np.array([0.1, 0.0, 0.0])
    rng = np.random.default_rng(9)
    pairs = []
    for k in range(5):
        R = rotation(rng.normal(size=3), rng.uniform(10, 30))
        t = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0.45]) - R @ OBJ.mean(axis=0)
        uv, _ = cv2.projectPoints(OBJ, cv2.Rodrigues(R)[0], t, Ks, np.zeros(5))
        ds = Detection(f"s{k}", (800, 600), np.arange(len(OBJ)), uv.reshape(-1, 2) + rng.normal(0, 0.05, (len(OBJ), 2)),
                       OBJ.copy(), 12)
        Rp, tp = Rr.T @ R, Rr.T @ (t - c)
        dp = Detection(f"p{k}", (512, 512), np.arange(len(OBJ)),
                       kb.project(OBJ @ Rp.T + tp, K, D) + rng.normal(0, 0.1, (len(OBJ), 2)), OBJ.copy(), 12)
        pairs.append((f"pair{k}", ds, dp))
    assert max(np.degrees(kb.angles(p[2].image_points, K, D)).max() for p in pairs) > 90.0
    res = probe_to_scene(pairs, ("pinhole", Ks, np.zeros(5)), ("fisheye", K, D), min_corners=6)
    assert angle_deg(res.probe_to_scene, Rr) < 0.3
    assert len(res.used) >= 4
