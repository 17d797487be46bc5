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
from printed_square import kernel_spread, printed_square
from scipy.special import ndtr

from rig.calibration import ball_silhouette
from rig.calibration.ball import _fit_outline_robust, linear_table
from rig.calibration.outline_cone import outline_dirs, project

F = 900.0
K = np.array([[F, 0.0, 96.0], [0.0, F, 88.0], [0.0, 0.0, 1.0]])
DIST = np.zeros(5)


def _ball_image(rho: float, horizon: bool, blur: float = 0.45, seed: int = 0, n: int = 4, gradient: float | None = None,
                distort=None, noise: float = 0.003, horizon_px: float = 2.0):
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
    background = 0.45 + 0.08 * r[..., 0] * 10 + 0.05 * r[..., 1] * 10 if gradient is None else \
        0.45 * np.exp(gradient * 10 * r[..., 0])
    depth = np.maximum(alpha - th, 0.0) * F / math.cos(alpha) ** 2
    delta = 2.0 * np.sqrt(2.0 * depth / radius_px)
    env = background * (1.0 + 0.25 * delta)
    if horizon:
        side = r[..., 1] > a[1]                                    # the lower half of the image
        env = np.where(side & (delta > 2.0 * math.sqrt(2.0 * horizon_px / radius_px)), 1.6, env)
    img = np.where(th < alpha, rho * env, background).mean(axis=(2, 3)).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), blur)
    img += np.random.default_rng(seed).normal(0.0, noise, img.shape).astype(np.float32)
    if distort is not None:   # what a response that is off does to "linear" light
        img = distort(img)
    codes = np.clip(np.round(img / 1.7 * 255.0), 0, 255).astype(np.uint8)
    return codes, a, alpha


def _profiles(codes, a, alpha):
    lin = linear_table(np.linspace(0.0, 1.0, 256))[codes]
    return ball_silhouette.binned_profiles(lin, codes < 254, a, alpha, K, DIST, "pinhole")


@pytest.mark.parametrize("rho,horizon", [(0.8, False), (0.85, True), (0.72, True)])
def test_the_rim_is_found_in_every_sector_and_its_reflectivity_measured(rho, horizon):
    codes, a, alpha = _ball_image(rho, horizon)
    p = _profiles(codes, a, alpha)
    sigma = kernel_spread(0.45)   # the whole spread, as the marker's printed edges measure it for locate_ball
    refl = ball_silhouette.rim_reflectivity(p, sigma)
    est, n = refl.median, refl.sectors
    assert abs(est - rho) < 0.02 and n >= 10
    edges = ball_silhouette.locate_silhouette(p, sigma, est, 1.0)
    # the horizon lies 2 px inside the lower half's rim: with this blur (0.48 px, OpenCV's 5-tap kernel for 0.45
    # and the pixel's box) that leaves too little between the two to tell them apart there, and those bins may go
    # unused; everywhere else the rim is found
    ends = project(outline_dirs(a, alpha, p.phi), K, DIST, "pinhole")
    centre = project(a[None], K, DIST, "pinhole")[0]
    lower = ends[:, 1] > centre[1]
    assert edges.ok[~lower].mean() > 0.8 and edges.ok.mean() > (0.4 if horizon else 0.8)
    assert not horizon or edges.inner[lower].mean() > 0.8    # the horizon was seen where it is
    # the true outline is where the bins were taken: every sector's rim lies on it
    assert abs(np.median(edges.offset[edges.ok])) < 0.04
    for half in (ends[:, 0] > centre[0], ends[:, 0] <= centre[0]):   # the image's right and left halves
        assert abs(np.median(edges.offset[edges.ok & half])) < 0.06


@pytest.mark.parametrize("ratio", [0.8, 1.5, 4.0, 14.0])
@pytest.mark.parametrize("gap", [2.6, 3.0, 3.4])
def test_an_edge_inside_the_rim_leaves_the_rim_where_it_is(ratio, gap):
    # 1-D profiles (truth: their definition): a silhouette step at 0.1 px, blur 0.53 px, reflectivity 0.85,
    # and an edge `gap` px inside stepping by `ratio` times the rim's own step. Fitted over a window 2 sigmas
    # short of the edge with nothing taken off, its blurred tail pulled the rim in by up to 0.085 px (14x)
    # and an edge under the rim's step went unwindowed, 0.04-0.08 px
    s = np.arange(-ball_silhouette.INNER, ball_silhouette.OUTER + 1e-9, ball_silhouette.STEP)
    sigma, rho, level, rim = 0.53, 0.85, 0.45, 0.1
    v = level * (1 - (1 - rho) * ndtr((rim - s) / sigma)) + ratio * (1 - rho) * level * ndtr((rim - gap - s) / sigma)
    k = 8
    p = ball_silhouette.BinnedProfiles(np.linspace(0, 2 * np.pi, k, endpoint=False), np.ones(k), s,
                                       np.repeat(v[None], k, 0) + np.random.default_rng(0).normal(0, 1e-5, (k, len(s))),
                                       np.full((k, len(s)), 4.0), np.ones(k, bool))
    edges = ball_silhouette.locate_silhouette(p, sigma, rho, 1.0)
    assert edges.ok.all() and edges.inner.all()
    assert np.all(np.abs(edges.offset - rim) < 0.01)
    assert np.allclose(edges.gap, gap, atol=0.15)


def test_the_outline_is_recovered_from_a_start_half_a_pixel_off():
    codes, a, alpha = _ball_image(0.85, True, seed=3)
    sigma = kernel_spread(0.45)
    start_a = a + np.array([0.4 / F, -0.3 / F, 0.0])
    start_a /= np.linalg.norm(start_a)
    start_alpha = alpha - 0.5 / F
    ca, cal = start_a, start_alpha
    for search in (1.0, 0.6):
        p = _profiles(codes, ca, cal)
        edges = ball_silhouette.locate_silhouette(p, sigma, 0.85, search)
        rays = ball_silhouette.edge_rays(p, edges, ca, cal)[edges.ok]
        ca, cal, _ = _fit_outline_robust(rays, F, edges.weight[edges.ok], ca, cal)
    centre, truth = project(ca[None], K, DIST, "pinhole")[0], project(a[None], K, DIST, "pinhole")[0]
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
    img, corners = printed_square(blur, 0.05, 0.8, 0.002)
    got = ball_silhouette.printed_edge_blur(img.astype(np.float64), np.ones(img.shape, bool), corners)
    spread = kernel_spread(blur)
    assert abs(got / spread - 1.0) < 0.10


def test_through_a_response_that_is_off_each_bin_takes_the_ratio_at_its_own_level():
    # "linear" values with a shoulder the true response lacks: f(x) = x (1 + 0.6 x); the ratio at the
    # rim, f(rho B) / f(B), then falls from 0.83 to 0.78 as the background B rises across the ball
    rho = 0.75
    shoulder = lambda x: x * (1.0 + 0.6 * x)    # noqa: E731
    codes, a, alpha = _ball_image(rho, False, gradient=0.8, distort=lambda x: shoulder(x) / shoulder(1.7) * 1.7)
    p = _profiles(codes, a, alpha)
    sigma = kernel_spread(0.45)
    refl = ball_silhouette.rim_reflectivity(p, sigma)
    per_bin = refl.per_bin(p, sigma)
    m = (p.s >= 1.0) & (p.s <= 2.5)
    level = (p.count[:, m] * p.value[:, m]).sum(axis=1) / np.maximum(p.count[:, m].sum(axis=1), 1e-9)
    c = 1.7 / shoulder(1.7)
    f_b = 1.7 * level                                          # f(B) c, the background through the shoulder
    x = (-c + np.sqrt(c * c + 2.4 * c * np.maximum(f_b, 0.0))) / (1.2 * c)   # B itself
    expected = shoulder(rho * x) / np.maximum(shoulder(x), 1e-9)
    use = p.usable & (x > 0.05)
    assert refl.b != 0.0
    assert np.median(np.abs(per_bin[use] - expected[use])) < 0.015
    # and with it every side's rim lies on the true outline, where one ratio for all would miss
    edges = ball_silhouette.locate_silhouette(p, sigma, per_bin, 1.0)
    single = ball_silhouette.locate_silhouette(p, sigma, refl.median, 1.0)
    for half in (np.cos(p.phi) > 0.5, np.cos(p.phi) < -0.5):
        assert abs(np.median(edges.offset[edges.ok & half])) < 0.06
    assert max(abs(np.median(single.offset[single.ok & half])) for half in (np.cos(p.phi) > 0.5, np.cos(p.phi) < -0.5)) \
        > max(abs(np.median(edges.offset[edges.ok & half])) for half in (np.cos(p.phi) > 0.5, np.cos(p.phi) < -0.5))


def _sector_profiles(levels: np.ndarray, ratios: np.ndarray, per_sector: int = 3) -> ball_silhouette.BinnedProfiles:
    """Profiles with a sharp rim at s = 0 and a flat reflection: per sector of bins, the background
    ``levels[k]`` outside and ``ratios[k]`` times it inside (so each sector's measured ratio is exact)."""
    s = np.arange(-ball_silhouette.INNER, ball_silhouette.OUTER + 1e-9, ball_silhouette.STEP)
    lv = np.repeat(levels, per_sector)[:, None]
    value = np.where(s[None, :] > 0, lv, np.repeat(ratios, per_sector)[:, None] * lv)
    n = len(lv)
    return ball_silhouette.BinnedProfiles((np.arange(n) + 0.5) * 2 * math.pi / n, np.full(n, F), s, value,
                                          np.full(value.shape, 4.0), np.ones(n, bool))


def test_one_odd_sector_at_another_level_does_not_set_the_ratio_s_level_line():
    # the hazard set's view 108/2: sky behind the top of the ball, ground behind the bottom, a ratio of
    # 0.82 on both, and one sector between (a light beside the rim) at 0.51. Only the ground's sectors
    # and that one lie within a factor 2 of the median level; a line through them took its slope from
    # that sector alone, gave the sky's bins 0.49 (the lowest ratio measured) and the radius 0.14 px small
    levels = np.exp(np.r_[np.full(10, -1.21), np.full(19, -0.39), -0.70])
    ratios = np.r_[np.full(29, 0.82), 0.51]
    p = _sector_profiles(levels, ratios)
    refl = ball_silhouette.rim_reflectivity(p, 0.4)
    assert refl.median == pytest.approx(0.82, abs=1e-6)
    assert np.allclose(refl.per_bin(p, 0.4)[:87], 0.82, atol=1e-6)
    # where many sectors carry the spread of levels, a drift with the level is still followed
    levels = np.exp(np.r_[np.full(10, -1.2), np.full(20, -0.54)])
    ratios = 0.95 + 0.15 * np.log(levels)
    p = _sector_profiles(levels, ratios)
    refl = ball_silhouette.rim_reflectivity(p, 0.4)
    assert refl.b == pytest.approx(0.15, abs=1e-6)
    assert np.allclose(refl.per_bin(p, 0.4), np.repeat(ratios, 3), atol=1e-6)


def test_the_sectors_disagreement_is_the_interquartile_range_about_the_median_or_the_line():
    levels = np.exp(np.full(30, -0.4))
    rng = np.random.default_rng(3)
    agree = 0.8 + rng.uniform(-0.01, 0.01, 30)
    refl = ball_silhouette.rim_reflectivity(_sector_profiles(levels, agree), 0.4)
    assert refl.spread == pytest.approx(np.subtract(*np.percentile(agree, [75, 25])), abs=1e-9)
    # half the rim sees the ground beyond a horizon hugging it in the ratio's window
    split = np.r_[np.full(15, 0.78), np.full(15, 0.15)]
    refl = ball_silhouette.rim_reflectivity(_sector_profiles(levels, split), 0.4)
    assert refl.spread == pytest.approx(0.63, abs=1e-6)
    # a drift with the level is no disagreement: measured about the line
    levels = np.exp(np.r_[np.full(10, -1.2), np.full(20, -0.54)])
    refl = ball_silhouette.rim_reflectivity(_sector_profiles(levels, 0.95 + 0.15 * np.log(levels)), 0.4)
    assert refl.spread == pytest.approx(0.0, abs=1e-9)


def test_a_view_without_a_darker_rim_has_no_reflectivity():
    codes, a, alpha = _ball_image(1.0, False)    # a "ball" as bright as its background: no rim step
    p = _profiles(codes, a, alpha)
    est = ball_silhouette.rim_reflectivity(p, 0.55).median
    assert not (est < 0.97)
