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
