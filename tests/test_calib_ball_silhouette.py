"""The silhouette locator (rig.calibration.ball_silhouette) against analytic balls (issue #17).

Truth: a ball rendered here from its definition, independently of the locator. Every sub-sample
ray within the cone (axis a, half-angle alpha) sees the reflection, times rho, of the environment
in the direction that turns by 2 sqrt(2 d / R) from the grazing one at depth d px; outside it, the
background directly. The environment holds a drift and, on one side, a horizon 2 px inside the
rim, brighter beyond. 4 x 4 sub-samples per pixel, a Gaussian blur, noise, 8-bit linear codes.
"""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from rig.calibration import ball_silhouette
from rig.calibration.ball import _fit_outline_robust, _project, linear_table

F = 900.0
K = np.array([[F, 0.0, 96.0], [0.0, F, 88.0], [0.0, 0.0, 1.0]])
DIST = np.zeros(5)


def _ball_image(rho: float, horizon: bool, blur: float = 0.45, seed: int = 0, n: int = 4):
    a = np.array([0.004, -0.003, 1.0])
    a /= np.linalg.norm(a)
    alpha = math.atan(41.3 / F)
    h, w = 176, 192
    off = (np.arange(n) + 0.5) / n - 0.5
    u = (np.arange(w)[None, :, None, None] + off[None, None, None, :])
    v = (np.arange(h)[:, None, None, None] + off[None, None, :, None])
    u, v = np.broadcast_arrays(u, v)
    r = np.stack([(u - K[0, 2]) / F, (v - K[1, 2]) / F, np.ones_like(u)], axis=-1)
    r /= np.linalg.norm(r, axis=-1, keepdims=True)
    th = np.arccos(np.clip(r @ a, -1, 1))
    radius_px = F * math.tan(alpha)
    background = 0.45 + 0.08 * r[..., 0] * 10 + 0.05 * r[..., 1] * 10
    depth = np.maximum(alpha - th, 0.0) * F / math.cos(alpha) ** 2
    delta = 2.0 * np.sqrt(2.0 * depth / radius_px)
    env = background * (1.0 + 0.25 * delta)
    if horizon:
        side = r[..., 1] > a[1]                                    # the lower half of the image
        env = np.where(side & (delta > 2.0 * math.sqrt(2.0 * 2.0 / radius_px)), 1.6, env)
    img = np.where(th < alpha, rho * env, background).mean(axis=(2, 3)).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), blur)
    img += np.random.default_rng(seed).normal(0.0, 0.003, img.shape).astype(np.float32)
    codes = np.clip(np.round(img / 1.7 * 255.0), 0, 255).astype(np.uint8)
    return codes, a, alpha


def _profiles(codes, a, alpha):
    lin = linear_table(np.linspace(0.0, 1.0, 256))[codes]
    return ball_silhouette.binned_profiles(lin, codes < 254, a, alpha, K, DIST, "pinhole")


@pytest.mark.parametrize("rho,horizon", [(0.8, False), (0.85, True), (0.72, True)])
def test_the_rim_is_found_in_every_sector_and_its_reflectivity_measured(rho, horizon):
    codes, a, alpha = _ball_image(rho, horizon)
    p = _profiles(codes, a, alpha)
    sigma = math.sqrt(0.45 ** 2 + 1 / 12)
    refl = ball_silhouette.rim_reflectivity(p, sigma)
    est, n = refl.median, refl.sectors
    assert abs(est - rho) < 0.02 and n >= 10
    edges = ball_silhouette.locate_silhouette(p, sigma, est, 1.0)
    assert edges.ok.mean() > 0.8
    # the true outline is where the bins were taken: every sector's rim lies on it
    assert abs(np.median(edges.offset[edges.ok])) < 0.04
    for half in (np.cos(p.phi) > 0, np.cos(p.phi) <= 0):
        assert abs(np.median(edges.offset[edges.ok & half])) < 0.06


def test_the_outline_is_recovered_from_a_start_half_a_pixel_off():
    codes, a, alpha = _ball_image(0.85, True, seed=3)
    sigma = math.sqrt(0.45 ** 2 + 1 / 12)
    start_a = a + np.array([0.4 / F, -0.3 / F, 0.0])
    start_a /= np.linalg.norm(start_a)
    start_alpha = alpha - 0.5 / F
    ca, cal = start_a, start_alpha
    for search in (1.0, 0.6):
        p = _profiles(codes, ca, cal)
        edges = ball_silhouette.locate_silhouette(p, sigma, 0.85, search)
        rays = ball_silhouette.edge_rays(p, edges, ca, cal)[edges.ok]
        ca, cal, _ = _fit_outline_robust(rays, F, edges.weight[edges.ok], ca, cal)
    centre, truth = _project(ca[None], K, DIST, "pinhole")[0], _project(a[None], K, DIST, "pinhole")[0]
    assert np.linalg.norm(centre - truth) < 0.05
    assert abs(F * math.tan(cal) - F * math.tan(alpha)) < 0.05
    # and the edge rays it used lie on the cone they came from
    assert np.allclose(np.linalg.norm(rays, axis=1), 1.0)
    assert np.all(np.abs(np.arccos(np.clip(rays @ ca, -1, 1)) - cal) * F < 1.0)


@pytest.mark.parametrize("blur", [0.35, 0.5, 0.8])
def test_the_blur_of_pixel_sampled_printed_edges(blur):
    # a dark square on white, box-filtered over 4 x 4 sub-samples (a pixel's area: variance 1/12 across
    # any edge) and blurred by OpenCV's sampled Gaussian kernel; fitted as a blurred step, its sigma is
    # the whole spread's standard deviation to within 10% (the pixel's box is no Gaussian)
    ss, n = 4, 120
    big = np.full((n * ss, n * ss), 0.8, np.float32)
    big[30 * ss + 1:90 * ss - 2, 33 * ss + 3:87 * ss + 1] = 0.05
    img = cv2.resize(big, (n, n), interpolation=cv2.INTER_AREA)
    img = cv2.GaussianBlur(img, (0, 0), blur) + np.random.default_rng(1).normal(0, 0.002, img.shape).astype(np.float32)
    x0, x1 = 33 + 3 / ss - 0.5, 87 + 1 / ss - 0.5
    y0, y1 = 30 + 1 / ss - 0.5, 90 - 2 / ss - 0.5
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    got = ball_silhouette.printed_edge_blur(img.astype(np.float64), np.ones(img.shape, bool), corners)
    kernel = cv2.getGaussianKernel(int(round(blur * 8 + 1)) | 1, blur).ravel()
    x = np.arange(len(kernel)) - len(kernel) // 2
    spread = math.sqrt(float(np.sum(kernel * x * x)) + 1 / 12)
    assert abs(got / spread - 1.0) < 0.10


def test_a_view_without_a_darker_rim_has_no_reflectivity():
    codes, a, alpha = _ball_image(1.0, False)    # a "ball" as bright as its background: no rim step
    p = _profiles(codes, a, alpha)
    est = ball_silhouette.rim_reflectivity(p, 0.55).median
    assert not (est < 0.97)
