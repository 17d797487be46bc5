"""Both cameras and the probe-to-scene pose refined together (issue #17, rig.calibration.joint).

Truth: two pinhole cameras and the pose between them, chosen here; board corners projected through
them exactly (OpenCV's own projection), without noise or with 0.05 px of it. The refinement starts
from intrinsics and a rotation perturbed as separate calibrations leave them (principal points 2-3
px off, the rotation 0.3 deg): without noise it must find the truth exactly, with noise to what
its views can tell.
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from rig.calibration import joint
from rig.calibration.extrinsics import angle_deg
from rig.calibration.intrinsics import Detection
from sim.calibration_cameras import rotation

OBJ = np.array([[x * 0.03, y * 0.03, 0.0] for y in range(6) for x in range(8)])


def _view(name, K, dist, R, t, rng, noise):
    uv, _ = cv2.projectPoints(OBJ, cv2.Rodrigues(R)[0], t, K, dist)
    pts = uv.reshape(-1, 2) + rng.normal(0, noise, (len(OBJ), 2))
    return Detection(name, (800, 600), np.arange(len(OBJ)), pts, OBJ.copy(), 24)


def _pose(rng, dist_m=0.5):
    R = rotation(rng.normal(size=3), rng.uniform(15, 45))
    t = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.08, 0.08), dist_m]) - R @ OBJ.mean(axis=0)
    return R, t


@pytest.mark.parametrize("noise", [0.0, 0.05])
def test_shared_views_fix_the_principal_points_and_the_rotation_together(noise):
    rng = np.random.default_rng(4)
    Ks = np.array([[700.0, 0, 401.3], [0, 700.8, 297.6], [0, 0, 1]])
    Kp = np.array([[760.0, 0, 318.2], [0, 759.1, 241.9], [0, 0, 1]])
    ds = np.array([-0.12, 0.05, 2e-4, -3e-4, 0.0])
    dp = np.array([-0.05, 0.02, 0.0, 0.0, 0.0])
    Rr = rotation([0.2, 1.0, 0.1], 20.0)            # probe vectors -> scene vectors
    c = np.array([0.15, -0.05, 0.02])                  # the probe's centre in the scene frame
    scene = [_view(f"s{k}", Ks, ds, *_pose(rng), rng, noise) for k in range(8)]
    probe = [_view(f"p{k}", Kp, dp, *_pose(rng), rng, noise) for k in range(8)]
    shared = []
    for k in range(6):
        R, t = _pose(rng, 0.6)
        shared.append((_view(f"a{k}", Ks, ds, R, t, rng, noise),
                       _view(f"b{k}", Kp, dp, Rr.T @ R, Rr.T @ (t - c), rng, noise)))
    Ks0, Kp0 = Ks.copy(), Kp.copy()
    Ks0[0, 2] += 2.0
    Ks0[1, 2] -= 1.5
    Kp0[0, 2] -= 3.0
    Kp0[1, 2] += 2.0
    R0 = rotation([1.0, 0.3, 0.0], 0.3) @ Rr
    res = joint.refine(scene, probe, shared, Ks0, ds, Kp0, dp, R0, c + 0.005)
    # exact data: the truth; 0.05 px noise on 16 + 12 views of 48 corners: within what they tell
    tol = {"rot": 1e-3, "pp": 0.01, "f": 1e-5, "c": 1e-5} if noise == 0 else {"rot": 0.08, "pp": 1.0, "f": 2e-3, "c": 2e-3}
    assert angle_deg(res.probe_to_scene, Rr) < tol["rot"]
    assert np.abs(res.K_scene[:2, 2] - Ks[:2, 2]).max() < tol["pp"]
    assert np.abs(res.K_probe[:2, 2] - Kp[:2, 2]).max() < tol["pp"]
    assert abs(res.K_scene[0, 0] / 700.0 - 1) < tol["f"] and abs(res.K_probe[0, 0] / 760.0 - 1) < tol["f"]
    assert np.linalg.norm(res.probe_position_m - c) < tol["c"]
    assert res.rms_after_px < 2 * noise + 1e-3 and res.rms_before_px > 1.0


def _fisheye_view(name, K, D, R, t, rng, noise):
    from rig.calibration import kannala_brandt

    pts = kannala_brandt.project(OBJ @ R.T + t, K, D) + rng.normal(0, noise, (len(OBJ), 2))
    return Detection(name, (512, 512), np.arange(len(OBJ)), pts, OBJ.copy(), 24)


def _around(rng, off_axis_deg, dist_m=0.3):
    """A board ``off_axis_deg`` from the fisheye's axis, in a random direction about it."""
    R = rotation(rng.normal(size=3), rng.uniform(10, 40))
    a, ph = np.radians(off_axis_deg), rng.uniform(0, 2 * np.pi)
    centre = dist_m * np.array([np.sin(a) * np.cos(ph), np.sin(a) * np.sin(ph), np.cos(a)])
    # face the board towards the lens, then turn it a little
    z = -centre / np.linalg.norm(centre)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = R @ np.stack([x, np.cross(z, x), z], axis=1)
    return R, centre - R @ OBJ.mean(axis=0)


def _fisheye_rig(noise):
    """A pinhole scene camera and a fisheye probe, their own views, shared views and the truth."""
    rng = np.random.default_rng(7)
    Ks = np.array([[700.0, 0, 401.3], [0, 700.8, 297.6], [0, 0, 1]])
    ds = np.array([-0.12, 0.05, 2e-4, -3e-4, 0.0])
    Kp = np.array([[150.5, 0, 255.4], [0, 150.1, 257.9], [0, 0, 1]])
    dp = np.array([0.02, -0.011, 0.003, -0.0005])
    Rr = rotation([0.2, 1.0, 0.1], 25.0)
    c = np.array([0.12, -0.04, 0.02])
    scene = [_view(f"s{k}", Ks, ds, *_pose(rng), rng, noise) for k in range(8)]
    # the probe's own views all round its image circle, some of them past 80 degrees off the axis
    probe = [_fisheye_view(f"p{k}", Kp, dp, *_around(rng, a), rng, noise) for k, a in enumerate(range(0, 100, 10))]
    shared = []
    for k in range(6):
        R, t = _pose(rng, 0.6)
        shared.append((_view(f"a{k}", Ks, ds, R, t, rng, noise),
                       _fisheye_view(f"b{k}", Kp, dp, Rr.T @ R, Rr.T @ (t - c), rng, noise)))
    return scene, probe, shared, (Ks, ds, Kp, dp, Rr, c)


def _refine_from_off(scene, probe, shared, truth, sigma_px=(1.0, 1.0)):
    Ks, ds, Kp, dp, Rr, c = truth
    Kp0 = Kp.copy()
    Kp0[0, 2] -= 2.0
    Kp0[1, 2] += 1.5
    Kp0[0, 0] *= 1.003
    R0 = rotation([1.0, 0.3, 0.0], 0.3) @ Rr
    return joint.refine(scene, probe, shared, Ks, ds, Kp0, dp * 0.8, R0, c + 0.005, models=("pinhole", "fisheye"),
                        sigma_px=sigma_px)


@pytest.mark.parametrize("noise", [0.0, 0.1])
def test_a_fisheye_probe_is_refined_with_the_scene_camera(noise):
    scene, probe, shared, truth = _fisheye_rig(noise)
    Ks, ds, Kp, dp, Rr, c = truth
    res = _refine_from_off(scene, probe, shared, truth)
    tol = {"rot": 1e-3, "pp": 0.01, "f": 1e-5} if noise == 0 else {"rot": 0.15, "pp": 0.5, "f": 2e-3}
    err = angle_deg(res.probe_to_scene, Rr)
    assert err < tol["rot"]
    assert np.abs(res.K_probe[:2, 2] - Kp[:2, 2]).max() < tol["pp"]
    assert abs(res.K_probe[0, 0] / Kp[0, 0] - 1) < tol["f"]
    assert res.dist_probe.shape == (4,)
    if noise:
        # the fit's own standard error accounts for the error it made
        assert 0.2 * err < res.rotation_sigma_deg < 0.15 and err < 4 * res.rotation_sigma_deg
    else:
        assert np.abs(res.dist_probe - dp).max() < 1e-5


def test_stray_corners_do_not_inflate_the_rotations_standard_error():
    scene, probe, shared, truth = _fisheye_rig(0.1)
    noise = (0.1, 0.1)  # each camera's corner noise, as the wizard passes its calibrations' RMS
    clean = _refine_from_off(scene, probe, shared, truth, noise)
    # three corners in each of four scene views misplaced by 15 px (a misdetection)
    rng = np.random.default_rng(11)
    for d in scene[:4]:
        k = rng.choice(d.n, 3, replace=False)
        d.image_points[k] += rng.normal(0, 1, (3, 2)) / np.sqrt(2) * 15.0
    stray = _refine_from_off(scene, probe, shared, truth, noise)
    # the robust loss keeps both the rotation and its error bar where the clean fit had them
    assert angle_deg(stray.probe_to_scene, truth[4]) < 0.15
    assert stray.rotation_sigma_deg < 1.5 * clean.rotation_sigma_deg
