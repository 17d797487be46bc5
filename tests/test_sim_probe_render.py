"""Mirror ball and fisheye rendering checked against geometry derived independently here."""
import math

import numpy as np
import pytest

from sim.camera_model import Intrinsics
from sim.probe_render import (
    ball_outline,
    fisheye_geometry,
    fisheye_rays,
    mirror_ball_geometry,
    mirror_ball_rays,
    render_fisheye,
    render_mirror_ball,
)
from sim.world import World

R_PW = np.diag([1.0, -1.0, -1.0])  # camera looks along world -Z


def _cam(n=65, d=12.0, fill=0.9):
    f = fill * (n / 2) / math.tan(math.asin(1 / d))
    return Intrinsics(f, f, (n - 1) / 2, (n - 1) / 2, n, n), np.array([0.0, 0.0, d])


def _angle(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    c = np.sum(a * b, -1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.arccos(np.clip(c, -1, 1))


def test_centre_pixel_reflects_back_to_camera():
    intr, c = _cam()
    d, hit = mirror_ball_rays(intr, np.array(intr.cx), np.array(intr.cy), c, 1.0)
    assert hit and np.allclose(R_PW @ d, R_PW @ [0, 0, -1], atol=1e-12)
    assert np.allclose(R_PW @ d, [0, 0, 1])  # world +Z: behind the camera


def test_apparent_radius_and_blind_cone():
    for dist in (3.0, 12.0):
        intr, c = _cam(d=dist)
        geo = mirror_ball_geometry(intr, c, 1.0)
        assert math.isclose(geo["radius_px"], intr.fx * math.tan(math.asin(1 / dist)), rel_tol=1e-12)
        assert geo["distance"] == dist and geo["center_px"] == [intr.cx, intr.cy]
        # bisect the hit edge along the row through the centre
        lo, hi = 0.0, intr.width
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            _, h = mirror_ball_rays(intr, np.array(intr.cx + mid), np.array(intr.cy), c, 1.0)
            lo, hi = (mid, hi) if h else (lo, mid)
        assert abs(lo - geo["radius_px"]) < 1e-6
        # just inside the rim the reflection grazes: it continues nearly along the view ray
        u = np.array(intr.cx + lo * (1 - 1e-9))
        d, h = mirror_ball_rays(intr, u, np.array(intr.cy), c, 1.0)
        view = intr.rays(u, np.array(intr.cy))
        assert h and _angle(d, view) < 1e-3
        rim_dir = d
        # no reflected ray enters the blind cone of half-angle asin(1/D) around the optical axis
        uu, vv = np.meshgrid(np.linspace(0, intr.width - 1, 301), np.linspace(0, intr.height - 1, 301))
        d, h = mirror_ball_rays(intr, uu, vv, c, 1.0)
        blind = math.asin(1 / dist)
        assert _angle(d[h], [0, 0, 1]).min() >= blind - 1e-9
        assert abs(_angle(rim_dir, [0, 0, 1]) - blind) < 1e-3  # the cone's edge is seen at the rim


def test_reflected_angle_finite_distance_formula():
    # A ray at angle a from the axis meets the ball with incidence i, sin i = D sin a; it returns at
    # 2i - a from the back direction. D -> inf gives the orthographic 2 asin(r).
    for dist in (12.0, 1e5):
        intr, c = _cam(n=201, d=dist)
        rad = intr.fx * math.tan(math.asin(1 / dist))
        r_img = np.array([0.1, 0.5, 0.9, 0.99])
        u = intr.cx + r_img * rad
        d, hit = mirror_ball_rays(intr, u, np.full_like(u, intr.cy), c, 1.0)
        assert hit.all()
        gamma = _angle(d, [0, 0, -1])
        a = np.arctan((u - intr.cx) / intr.fx)
        assert np.allclose(gamma, 2 * np.arcsin(dist * np.sin(a)) - a, atol=1e-9)
        ortho = 2 * np.arcsin(r_img)
        if dist > 1e4:
            assert np.abs(gamma - ortho).max() < 1e-3
        else:
            # at D = 12 the orthographic formula is off by up to ~asin(1/D) = 4.8 deg near the rim
            err = np.degrees(np.abs(gamma - ortho))
            assert err[-1] > 2.0 and err[-1] < math.degrees(math.asin(1 / dist)) + 0.5 and err[0] < 0.5


def test_render_constant_world_and_reflectivity():
    w = World.from_dict({"sky": {"zenith": [2, 2, 2], "horizon": [2, 2, 2]}, "ground": {"radiance": [2, 2, 2]}})
    intr, c = _cam(n=33)
    img = render_mirror_ball(w, intr, c, 1.0, R_PW, supersample=2, reflectivity=[0.5, 1.0, 0.8])
    assert img.dtype == np.float32 and img.shape == (33, 33, 3)
    mid = img[16, 16]
    assert np.allclose(mid, [1.0, 2.0, 1.6]) and np.allclose(img[0, 0], 2.0)


def test_render_up_down_world():
    # sky 1 above, ground 0 below: the ball's top (image up = world +Y) is bright, bottom dark
    w = World.from_dict({"sky": {"zenith": [1, 1, 1], "horizon": [1, 1, 1]}, "ground": {"radiance": [0, 0, 0]}})
    intr, c = _cam(n=33)
    img = render_mirror_ball(w, intr, c, 1.0, R_PW, supersample=3, jitter=True, seed=1)
    assert img[8, 16, 0] == 1.0 and img[24, 16, 0] == 0.0


def test_off_axis_outline_is_the_exact_conic():
    intr = Intrinsics(300.0, 300.0, 99.5, 99.5, 200, 200)
    c = np.array([2.0, -1.0, 8.0])
    el = ball_outline(intr, c, 1.0)
    a, b = el["semi_axes_px"]
    assert a > b > 0
    geo = mirror_ball_geometry(intr, c, 1.0)
    assert a > geo["radius_px"] * 1.01  # the outline is stretched radially off-axis
    th = math.radians(el["angle_deg"])
    for ax, (cs, sn) in ((a, (math.cos(th), math.sin(th))), (b, (-math.sin(th), math.cos(th)))):
        for sgn in (1, -1):
            for k, expect in ((0.999, True), (1.001, False)):
                u = np.array(el["center_px"][0] + sgn * k * ax * cs)
                v = np.array(el["center_px"][1] + sgn * k * ax * sn)
                assert bool(mirror_ball_rays(intr, u, v, c, 1.0)[1]) is expect


def test_fisheye_rays_and_render():
    f, ctr, fov = 20.0, [31.5, 31.5], 180.0
    d, ok = fisheye_rays(np.array(ctr[0]), np.array(ctr[1]), f, ctr, fov)
    assert ok and np.allclose(d, [0, 0, 1])
    d, ok = fisheye_rays(np.array(ctr[0] + f * math.pi / 2), np.array(ctr[1]), f, ctr, fov)
    assert ok and np.allclose(d, [1, 0, 0], atol=1e-12)
    _, ok = fisheye_rays(np.array(ctr[0] + f * math.pi / 2 * 1.01), np.array(ctr[1]), f, ctr, fov)
    assert not ok
    w = World.from_dict({"sky": {"zenith": [1, 1, 1], "horizon": [1, 1, 1]}, "ground": {"radiance": [0, 0, 0]}})
    up = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # camera z -> world +Y (looking at the zenith)
    img = render_fisheye(w, 64, 64, f, ctr, fov, up, supersample=2)
    assert np.allclose(img[32, 32], 1.0) and np.allclose(img[0, 0], 0.0)
    assert fisheye_geometry(f, ctr, fov) == {"type": "fisheye", "model": "equidistant", "center_px": ctr,
                                             "focal_px": f, "fov_deg": fov}


def test_bad_inputs():
    intr, _ = _cam()
    from processing.errors import InputError

    with pytest.raises(InputError):
        mirror_ball_rays(intr, np.array(0.0), np.array(0.0), np.array([0, 0, 0.5]), 1.0)
    w = World.from_dict({"sky": {"zenith": [1, 1, 1], "horizon": [1, 1, 1]}, "ground": {"radiance": [0, 0, 0]}})
    with pytest.raises(InputError):
        render_mirror_ball(w, intr, [0, 0, 12], 1.0, np.diag([1.0, 1.0, -1.0]))
