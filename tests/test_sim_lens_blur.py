"""The simulator's two orders of blur and pixel (``render_radiance``'s ``lens``), measured on the
ball marker's printed edges as the calibration measures them (truth: the spreads' definitions), and
the ball located under the lens's blur (truth: the simulator's sphere)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from rig.calibration import ball as ball_module
from rig.calibration import ball_silhouette
from sim.calibration_rig import ball_marker_pose, default_scene
from sim.calibration_views import (
    BallHazards,
    _default_board,
    default_sensor,
    marker_plane,
    render_hazard_ball_view,
    render_radiance,
)

SPEC = _default_board("mirror_ball")


def _marker_blur(lens: bool) -> float:
    sc = default_scene(np.random.default_rng(3))
    rng = np.random.default_rng(30)
    R, t = ball_marker_pose(sc, SPEC, rng)
    rad = render_radiance(sc.probe_cam, [marker_plane(SPEC, R, t, 2.5)], supersample=3, blur_px=0.4, lens=lens)
    lin = rad.mean(axis=2).astype(np.float64)
    K, dist = sc.probe_cam.K, np.array(sc.probe_cam.distortion)
    corners = ball_module._marker_corners(R, t, SPEC, K, dist, "pinhole")
    return ball_silhouette.printed_edge_blur(lin, np.ones(lin.shape, bool), corners)


def test_a_lens_blurs_before_the_pixel_integrates():
    # blurred on the 3x finer grid of the sub-samples, the kernel is the Gaussian it names: the spread is
    # that Gaussian and the 3 x 3 sub-samples' box (variance (S^2 - 1) / (12 S^2) across any edge)
    assert _marker_blur(True) == pytest.approx(math.sqrt(0.4 ** 2 + 8 / 108), rel=0.05)


def test_the_default_blurs_the_pixel_grid_with_a_few_taps():
    # OpenCV's kernel for 0.4 px sampled at whole pixels: a variance of about 0.08 px^2, half the
    # Gaussian's, in side taps of 4% a pixel out; the edges it leaves fit a far narrower step
    import cv2

    kernel = cv2.getGaussianKernel(5, 0.4).ravel()
    assert float(np.sum(kernel * (np.arange(5) - 2.0) ** 2)) < 0.6 * 0.4 ** 2
    assert kernel[1] == pytest.approx(0.04, abs=0.01) and kernel[0] < 1e-4
    assert _marker_blur(False) < 0.8 * math.sqrt(0.4 ** 2 + 8 / 108)


def test_a_hazard_view_renders_either_way():
    sc = default_scene(np.random.default_rng(3))
    hz = BallHazards(reflectivity=0.85, horizon_inside_px=2.0)
    a, truth_a = render_hazard_ball_view(sc, SPEC, hz, 31)
    b, truth_b = render_hazard_ball_view(sc, SPEC, hz, 31, lens=True)
    assert a.shape == b.shape and a.dtype == b.dtype == np.uint8
    assert truth_a == truth_b
    # the same scene: the frames differ only near edges, by the blur's shape
    diff = np.abs(a.astype(int) - b.astype(int))
    assert np.median(diff) <= 1 and diff.max() > 5


def test_the_ball_is_located_within_the_targets_under_a_lens_s_blur():
    # benchmark view 107/0 (a 0.82 ball, the horizon 2.6 px and a light 0.7 px inside) rendered with the
    # lens's blur: the marker's edges measure 0.485 px and the ratio's window starts 1.1 px in
    from rig.benchmarks.ball_hazards import set_views

    sc, views = set_views(107, 1, only=0, lens=True)
    hz, codes, truth = views[0]
    inverse = default_sensor().response.inverse(np.arange(256) / 255.0)
    res = ball_module.locate_ball(codes, SPEC, sc.probe_cam.K, np.array(sc.probe_cam.distortion), inverse=inverse)
    assert res.blur_px == pytest.approx(math.sqrt(0.4 ** 2 + 8 / 108), rel=0.05)
    assert np.linalg.norm(res.center_px - truth["center_px"]) < 0.15
    assert abs(res.radius_px - truth["radius_px"]) < 0.1
    assert abs(res.reflectivity - hz.reflectivity) < 0.05
    assert ball_module.self_check([res]) == []
