"""Intrinsics, rotation averaging and the ball fit against analytic truth (exact projections of
known geometry, no rendering): the solvers, independent of corner detection."""
import math

import numpy as np
import pytest

from rig.calibration.board import BoardSpec, CalibrationError
from rig.calibration.extrinsics import angle_deg, average_rotations, probe_to_scene, project_so3
from rig.calibration.intrinsics import Detection, calibrate_fisheye, calibrate_pinhole
from sim.calibration_cameras import FisheyeCamera, PinholeCamera, rotation
from sim.calibration_rig import intrinsics_poses

SPEC = BoardSpec(8, 6, 0.03, 0.022, "DICT_5X5_100")


def _detections(cam, poses, rng, noise=0.1, tag="v"):
    out = []
    obj = SPEC.corner_points()
    for k, (R, t) in enumerate(poses):
        p = obj @ R.T + t
        uv = cam.project(p) + rng.normal(0, noise, (len(obj), 2))
        inside = (uv[:, 0] > 0) & (uv[:, 0] < cam.width - 1) & (uv[:, 1] > 0) & (uv[:, 1] < cam.height - 1)
        ids = np.nonzero(inside)[0]
        out.append(Detection(f"{tag}{k}", (cam.width, cam.height), ids, uv[ids], obj[ids], len(ids) // 2))
    return out


def test_pinhole_recovers_focal_and_distortion():
    rng = np.random.default_rng(3)
    cam = PinholeCamera(700.0, 702.0, 318.0, 242.0, 640, 480, (-0.12, 0.05, 3e-4, -2e-4, 0.0))
    dets = _detections(cam, intrinsics_poses(cam, SPEC, rng, 14), rng)
    res = calibrate_pinhole(dets, "scene")
    assert res.rms_px < 0.15  # the noise is 0.1 px per coordinate: 0.14 px RMS in 2-D
    assert abs(res.K[0, 0] / 700.0 - 1) < 0.003 and abs(res.K[1, 1] / 702.0 - 1) < 0.003
    assert abs(res.dist[0] + 0.12) < 0.01
    assert res.coverage > 0.8


def test_pinhole_drops_a_misdetected_view_and_says_so():
    rng = np.random.default_rng(4)
    cam = PinholeCamera(700.0, 700.0, 320.0, 240.0, 640, 480)
    dets = _detections(cam, intrinsics_poses(cam, SPEC, rng, 10), rng)
    bad = dets[3]
    bad.image_points = bad.image_points + rng.normal(0, 4.0, bad.image_points.shape)
    res = calibrate_pinhole(dets)
    assert bad.name in [n for n, _ in res.rejected] and bad.name not in res.used
    assert abs(res.K[0, 0] / 700.0 - 1) < 0.003


def test_too_few_views_is_guidance_not_a_crash():
    rng = np.random.default_rng(5)
    cam = PinholeCamera(700.0, 700.0, 320.0, 240.0, 640, 480)
    dets = _detections(cam, intrinsics_poses(cam, SPEC, rng, 3), rng)
    dets.append(Detection("empty", (640, 480), np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 3)), 0))
    with pytest.raises(CalibrationError, match="only 3 usable board views.*capture more"):
        calibrate_pinhole(dets, "scene")


def test_fisheye_recovers_an_equidistant_lens():
    rng = np.random.default_rng(6)
    cam = FisheyeCamera(190.0, 322.0, 317.0, 640, 640, 190.0)
    dets = _detections(cam, intrinsics_poses(cam, SPEC, rng, 12), rng, noise=0.08)
    res = calibrate_fisheye(dets, "probe")
    assert abs(res.K[0, 0] / 190.0 - 1) < 0.005
    assert math.hypot(res.K[0, 2] - 322.0, res.K[1, 2] - 317.0) < 1.5
    # equidistant: the Kannala-Brandt terms stay near zero over the calibrated field
    theta = np.linspace(0, 1.4, 50)
    k1, k2, k3, k4 = res.dist
    theta_d = theta * (1 + k1 * theta ** 2 + k2 * theta ** 4 + k3 * theta ** 6 + k4 * theta ** 8)
    assert np.abs(190.0 * (theta_d - theta)).max() < 1.5


def _random_rotation(rng):
    return project_so3(rng.normal(size=(3, 3)))


def test_rotation_average_ignores_outliers():
    rng = np.random.default_rng(7)
    truth = _random_rotation(rng)
    rs = [rotation(rng.normal(size=3), abs(rng.normal(0, 0.1))) @ truth for _ in range(12)]
    rs += [rotation(rng.normal(size=3), 20.0) @ truth for _ in range(3)]
    mean, inl = average_rotations(rs)
    assert angle_deg(mean, truth) < 0.06
    assert not inl[-3:].any() and inl[:12].sum() >= 10


def test_angle_between_rotations_is_the_rotation_angle():
    assert angle_deg(rotation([0, 0, 1], 33.0), np.eye(3)) == pytest.approx(33.0, abs=1e-9)
    assert angle_deg(rotation([1, 1, 0], 179.0), np.eye(3)) == pytest.approx(179.0, abs=1e-6)


def test_probe_to_scene_with_different_camera_models():
    rng = np.random.default_rng(8)
    scene = PinholeCamera(660.0, 660.0, 400.0, 300.0, 800, 600, (-0.1, 0.02, 0.0, 0.0, 0.0))
    probe = FisheyeCamera(180.0, 320.0, 320.0, 640, 640)
    R_ps = rotation([0, 1, 0], 25.0) @ rotation([1, 0, 0], -7.0)
    t_ps = np.array([0.15, -0.05, 0.0])
    pairs = []
    for k in range(6):
        R = rotation([rng.normal(), rng.normal(), 0], rng.uniform(10, 30))
        c = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), rng.uniform(0.5, 0.7)])
        t = c - R @ np.array([0.12, 0.09, 0.0])
        ds = _detections(scene, [(R, t)], rng, tag=f"s{k}")[0]
        dp = _detections(probe, [(R_ps.T @ R, R_ps.T @ (t - t_ps))], rng, tag=f"p{k}")[0]
        pairs.append((f"pair{k}", ds, dp))
    kp = np.array([[180.0, 0, 320.0], [0, 180.0, 320.0], [0, 0, 1]])
    res = probe_to_scene(pairs, ("pinhole", scene.K, np.array(scene.distortion)), ("fisheye", kp, np.zeros(4)))
    assert angle_deg(res.probe_to_scene, R_ps) < 0.15
    assert np.linalg.norm(res.probe_position_m - t_ps) < 0.01


def test_a_fisheyes_focal_std_matches_the_scatter_of_repeated_calibrations():
    # the same small, distant views with fresh noise each time: the reported std of fx must be
    # what the calibrations' own scatter shows (it trades with k1..k4 and the boards' distances)
    cam = FisheyeCamera(150.0, 255.0, 257.0, 512, 512, 190.0)
    poses = intrinsics_poses(cam, SPEC, np.random.default_rng(12), 10)
    fx, std = [], []
    for k in range(12):
        res = calibrate_fisheye(_detections(cam, poses, np.random.default_rng(100 + k), noise=0.25), "probe")
        fx.append(res.K[0, 0])
        std.append(res.std_fx_px)
    spread = float(np.std(fx, ddof=1))
    assert 0.5 * spread < float(np.median(std)) < 2.0 * spread
