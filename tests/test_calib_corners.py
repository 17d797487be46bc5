"""ChArUco corners at steep views (issue #17): the better of two sub-pixel estimates per corner,
corners their neighbours contradict dropped, steep views reported.

Truths: a board plane imaged through an exact homography (a 65-degree view), with estimates
displaced by known amounts; board poses at known angles.
"""
from __future__ import annotations

import math

import numpy as np

from rig.calibration import intrinsics
from rig.calibration.intrinsics import Detection, choose_corners, steep_views
from sim.calibration_cameras import rotation


def _steep_board(tilt_deg: float = 65.0, n: int = 7, sq: float = 0.03):
    """Board corners (n x n, ``sq`` apart) and their exact images in a pinhole camera (f 900 px)
    looking at the board ``tilt_deg`` off its normal."""
    xs, ys = np.meshgrid(np.arange(n) * sq, np.arange(n) * sq)
    obj = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], axis=1)
    R = rotation([0, 1, 0], tilt_deg)
    t = np.array([-0.09, -0.09, 0.5])
    cam = (obj - obj.mean(axis=0)) @ R.T + t
    img = 900.0 * cam[:, :2] / cam[:, 2:] + np.array([400.0, 300.0])
    return obj, img


def test_each_corner_keeps_the_estimate_its_neighbours_agree_with_and_contradicted_ones_go():
    obj, truth = _steep_board()
    rng = np.random.default_rng(0)
    first = truth + rng.normal(0, 0.02, truth.shape)
    second = truth + rng.normal(0, 0.02, truth.shape)
    slid, wrong = 24, 10
    second[slid] += [0.8, 0.1]           # the second pass slid along an edge; the first did not
    first[wrong] += [1.0, -0.8]          # both estimates of this one are off (a corner by one marker)
    second[wrong] += [1.1, -0.7]
    pts, keep = choose_corners(first, second, obj)
    assert np.allclose(pts[slid], first[slid])
    assert not keep[wrong] and keep.sum() == len(keep) - 1
    err = np.linalg.norm(pts[keep] - truth[keep], axis=1)
    assert err.max() < 0.1


def test_views_seen_steeply_are_reported_with_their_angle():
    import cv2

    obj, _ = _steep_board()
    dets, rvecs, tvecs = [], [], []
    for k, tilt in enumerate((30.0, 66.0)):
        R = rotation([1, 0, 0], tilt)
        c = obj.mean(axis=0)
        t = np.array([0.0, 0.0, 0.6]) - R @ c        # the board's centre straight ahead
        dets.append(Detection(f"v{k}", (800, 600), np.arange(len(obj)), np.zeros((len(obj), 2)), obj, 20))
        rvecs.append(cv2.Rodrigues(R)[0])
        tvecs.append(t)
    steep = steep_views(dets, rvecs, tvecs)
    assert list(steep) == ["v1"] and math.isclose(steep["v1"], 66.0, abs_tol=0.2)
    assert 30.0 < intrinsics.STEEP_DEG < 66.0


def _rendered_view(tilt_deg: float, seed: int):
    """The simulator's board (the packaged spec) rendered at ``tilt_deg`` off the line of sight, with
    blur, noise and 8-bit codes, and its corners' true pixels."""
    import cv2

    from sim.calibration_cameras import PinholeCamera
    from sim.calibration_views import _default_board, _expose, board_plane, default_sensor, render_radiance

    spec = _default_board("mirror_ball")
    cam = PinholeCamera(800.0, 800.0, 400.0, 300.0, 800, 600, (-0.08, 0.03, 0.0, 0.0, 0.0))
    R = rotation([1.0, 0.35, 0.0], tilt_deg)
    centre = np.array([*np.array(spec.size_m) / 2, 0.0])
    t = np.array([0.0, 0.0, 0.42]) - R @ centre
    rng = np.random.default_rng(seed)
    codes, _ = _expose(default_sensor(), render_radiance(cam, [board_plane(spec, R, t, 3.0)], supersample=3), rng)
    det = intrinsics.detect_charuco(codes, spec, "v")
    truth, _ = cv2.projectPoints(det.object_points, cv2.Rodrigues(R)[0], t, cam.K, np.array(cam.distortion))
    return spec, codes, det, truth.reshape(-1, 2)


def test_corners_found_on_the_board_plane_hold_at_a_steep_view():
    spec, codes, det, truth = _rendered_view(64.0, 1)
    assert det.n >= 20
    plane = intrinsics.rectified_corners(intrinsics.to_gray(codes), det.first_points, det.object_points, spec)
    err = lambda p: np.linalg.norm(p - truth, axis=1)  # noqa: E731
    # the square pixel window of the second pass reaches the markers along the compressed direction
    assert np.median(err(plane)) < 0.7 * np.median(err(det.image_points))
    assert np.median(err(plane)) < 0.1
    # chosen per corner among the three estimates, with the corners the neighbours contradict left
    # out: better than among the first two
    pts, keep = choose_corners(det.first_points, det.image_points, det.object_points, plane)
    two, keep2 = choose_corners(det.first_points, det.image_points, det.object_points)
    rms = np.sqrt(np.mean(err(pts)[keep] ** 2))
    assert rms < 0.15 and rms < 0.8 * np.sqrt(np.mean(err(two)[keep2] ** 2))
    assert det.plane_points is not None and np.allclose(det.plane_points, plane)


def test_corners_found_on_the_board_plane_match_the_window_pass_at_a_frontal_view():
    spec, codes, det, truth = _rendered_view(20.0, 2)
    plane = intrinsics.rectified_corners(intrinsics.to_gray(codes), det.first_points, det.object_points, spec)
    err = lambda p: np.linalg.norm(p - truth, axis=1)  # noqa: E731
    assert np.median(err(plane)) < 0.16 and np.median(err(plane)) < 1.3 * np.median(err(det.image_points))


def test_a_corner_whose_plane_fit_fails_keeps_its_position():
    spec, codes, det, truth = _rendered_view(30.0, 3)
    flat = np.full(intrinsics.to_gray(codes).shape, 128, np.uint8)  # no gradients anywhere: singular
    plane = intrinsics.rectified_corners(flat, det.first_points, det.object_points, spec)
    assert np.array_equal(plane, det.first_points)


def test_where_half_the_image_is_flat_those_corners_keep_their_place_and_the_others_are_fitted():
    spec, codes, det, truth = _rendered_view(30.0, 3)
    gray = intrinsics.to_gray(codes)
    split = int(np.median(det.first_points[:, 0]))
    half = gray.copy()
    half[:, split:] = 128                                   # the right half: no contrast at all
    whole = intrinsics.rectified_corners(gray, det.first_points, det.object_points, spec)
    part = intrinsics.rectified_corners(half, det.first_points, det.object_points, spec)
    margin_px = 12.0                                        # wider than a corner's sampled square here
    flat = det.first_points[:, 0] > split + margin_px
    lit = det.first_points[:, 0] < split - margin_px
    assert flat.sum() >= 5 and lit.sum() >= 5
    assert np.array_equal(part[flat], det.first_points[flat])
    assert np.allclose(part[lit], whole[lit], atol=1e-9)
    assert np.median(np.linalg.norm(part[lit] - truth[lit], axis=1)) < 0.16


def test_corners_resampled_in_chunks_give_the_same_corners(monkeypatch):
    spec, codes, det, truth = _rendered_view(45.0, 4)
    gray = intrinsics.to_gray(codes)
    whole = intrinsics.rectified_corners(gray, det.first_points, det.object_points, spec)
    monkeypatch.setattr(intrinsics, "PLANE_CHUNK", 4)   # as a board of thousands of corners is split
    assert np.allclose(intrinsics.rectified_corners(gray, det.first_points, det.object_points, spec), whole,
                       atol=1e-9)
