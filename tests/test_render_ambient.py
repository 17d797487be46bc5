"""Sky occlusion: median-cut sky regions and the ground/object occlusion against analytic truths."""
from __future__ import annotations

import math

import numpy as np
import pytest
from test_render_helpers import UNIT_EXPOSURE, camera_rays, dirs, ray_sphere, write_products

from processing.bake.lights import Light
from processing.errors import InputError
from processing.render import Camera, Material, Scene, SceneObject, load_scene, look_at, render_composite
from processing.render.ambient import median_cut, residual_sky

R = 0.5
W, H, FOV = 200, 150, 50.0
C2W = look_at((0, 2.2, 2.6), (0, 0.2, 0))


def _solid_angles(h):
    edges = np.arange(h + 1) / h * np.pi
    return np.repeat(((np.cos(edges[:-1]) - np.cos(edges[1:])) * np.pi / h)[:, None], 2 * h, axis=1)


def test_median_cut_of_a_uniform_sky_gives_equal_regions_that_sum_to_the_sky():
    sky = np.full((64, 128, 3), 2.0, np.float32)
    lights = median_cut(sky, 16)
    assert len(lights) == 16
    flux = np.array([l.irradiance[1] for l in lights])
    assert flux.sum() == pytest.approx(2.0 * 2 * math.pi, rel=1e-6)     # radiance x hemisphere
    assert flux.max() < 1.35 * flux.min()                                # about equal energy
    d = np.array([l.direction for l in lights])
    assert (d[:, 1] > 0).all()
    # the energy centroid of the regions is the hemisphere's: straight up
    c = (d * flux[:, None]).sum(axis=0)
    assert c[1] / np.linalg.norm(c) > 0.99
    # each region's angular size is about its share of the hemisphere
    omega = np.array([l.solid_angle for l in lights])
    assert 0.5 < omega.mean() / (2 * math.pi / 16) < 2.0


def test_residual_sky_takes_out_the_caster_lights_only():
    h = 64
    d = dirs(h)
    sun = np.array([0.3, 0.8, -0.2])
    sun /= np.linalg.norm(sun)
    lamp = np.array([-0.5, 0.4, 0.6])
    lamp /= np.linalg.norm(lamp)
    rad = np.full((h, 2 * h, 3), 0.5)
    rad[d @ sun > math.cos(math.radians(3))] += 500.0
    rad[d @ lamp > math.cos(math.radians(4))] += 20.0
    out = residual_sky(rad, [Light(sun, np.full(3, 10.0), angular_radius_deg=3.0)])
    np.testing.assert_allclose(out[d @ sun > math.cos(math.radians(6))], 0.5)
    # the lamp (not a caster) stays in the sky: it still gets occluded as part of it
    assert np.array_equal(out[d @ lamp > math.cos(math.radians(4))], rad[d @ lamp > math.cos(math.radians(4))])


def _occluded_fraction(dist: np.ndarray, n: int = 20000) -> np.ndarray:
    """Cosine-weighted fraction of the sky a sphere of radius R resting on the ground hides from
    ground points at distance dist from its contact point (numerical: cosine-distributed rays)."""
    k = np.arange(n) + 0.5
    r, ph = np.sqrt(k / n), k * 2.399963
    rays = np.stack([r * np.cos(ph), np.sqrt(1 - r * r), r * np.sin(ph)], axis=-1)
    out = []
    for dd in dist:
        p = np.array([dd, 0.0, 0.0])
        out.append(np.isfinite(ray_sphere(p, rays, (0, R, 0), R)).mean())
    return np.array(out)


@pytest.fixture(scope="module")
def uniform_sky(tmp_path_factory):
    img = np.full((32, 64, 3), 1.0, np.float32)
    return write_products(tmp_path_factory.mktemp("uni"), irradiance=img, specular=[(0.0, img), (1.0, img)],
                          scene_exposure=UNIT_EXPOSURE)


def _render(root, objects, **kw):
    sc = Scene(objects=objects, **kw)
    sc.camera = Camera(camera_to_world=C2W, fov_y_deg=FOV)
    return render_composite(root, np.full((H, W, 3), 0.4, np.float32), sc)


def test_ground_under_a_sphere_loses_the_analytic_share_of_a_uniform_sky(uniform_sky):
    res = _render(uniform_sky, [SceneObject("sphere", radius=R, position=(0, R, 0),
                                            material=Material((1, 1, 1), 1.0, 0.0))])
    o, d = camera_rays(C2W, W, H, FOV)
    t = np.where(d[..., 1] < 0, -o[1] / np.where(d[..., 1] < 0, d[..., 1], -1), np.inf)
    ground = np.isfinite(t) & (t < ray_sphere(o, d, (0, R, 0), R)) & (res.object_mask == 0)
    p = o + np.where(ground, t, 0)[..., None] * d
    dist = np.hypot(p[..., 0], p[..., 2])
    table_d = np.linspace(0.3, 4.0, 75)
    frac = _occluded_fraction(table_d)
    # sanity of the reference: a sphere touching the plane hides (R / D)^3 of the cosine-weighted sky
    np.testing.assert_allclose(frac, (R / np.hypot(table_d, R)) ** 3, atol=2e-3)
    expected = 1.0 - np.interp(dist, table_d, frac)
    got = res.ground_ratio[..., 1]
    m = ground & (dist > 0.5) & (dist < 3.5)
    assert m.sum() > 10000 and (ground & (dist < 0.7)).sum() > 300
    err = got[m] - expected[m]
    assert abs(err.mean()) < 0.005 and np.abs(err).mean() < 0.012, (err.mean(), np.abs(err).mean())
    for lo, hi in ((0.5, 0.7), (0.7, 1.0), (1.0, 1.5), (1.5, 2.5)):
        b = ground & (dist >= lo) & (dist < hi)
        assert abs(got[b].mean() - expected[b].mean()) < 0.03, (lo, hi, got[b].mean(), expected[b].mean())
    # darkest right at the contact, nothing lost far away
    near = ground & (dist < 0.6)
    assert got[near].mean() < 0.8
    assert np.all(np.isfinite(res.composite_linear))


def ray_box(o: np.ndarray, d: np.ndarray, lo, hi) -> np.ndarray:
    """Distance to the first hit of rays o + t d with an axis-aligned box (slab test); inf if missed."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(d == 0, 1e-30, d)
        t0, t1 = (np.asarray(lo) - o) * inv, (np.asarray(hi) - o) * inv
    tn = np.minimum(t0, t1).max(-1)
    tf = np.maximum(t0, t1).min(-1)
    return np.where((tf >= np.maximum(tn, 0)) & (tf > 0), np.maximum(tn, 0), np.inf)


@pytest.fixture(scope="module")
def diffuse_sky(tmp_path_factory):
    """Uniform sky of radiance 1, black specular levels: a white Lambertian surface shows E / pi."""
    one, black = np.full((32, 64, 3), 1.0, np.float32), np.zeros((32, 64, 3), np.float32)
    return write_products(tmp_path_factory.mktemp("dif"), irradiance=one, specular=[(0.0, black), (1.0, black)],
                          radiance=one, scene_exposure=UNIT_EXPOSURE)


def test_sky_occlusion_on_objects(diffuse_sky):
    """A convex sphere hides nothing from itself; a cube's top face beside a wall loses the share of
    the sky the wall hides (CPU ray cast of cosine-distributed rays against the wall)."""
    res = _render(diffuse_sky, [SceneObject("sphere", radius=R, position=(0, R, 0),
                                            material=Material((1, 1, 1), 1.0, 0.0))])
    v = res.object_radiance[res.object_mask > 0.999][:, 1]
    assert v.min() > 0.99 and v.max() < 1.0 + 1e-4, (v.min(), v.max())

    wlo, whi = np.array([-2.0, 0.0, -0.8]), np.array([2.0, 3.0, -0.6])
    wall = SceneObject("box", size=tuple(whi - wlo), position=tuple((whi + wlo) / 2), material=Material((1, 1, 1), 1.0, 0.0))
    cube = SceneObject("box", size=(0.8, 0.4, 0.8), position=(0, 0.2, 0.0), material=Material((1, 1, 1), 1.0, 0.0))
    c2w = look_at((0, 3.5, 1.2), (0, 0.0, -0.1))
    w, h = 160, 120
    o, d = camera_rays(c2w, w, h, 40.0)
    t_cube = ray_box(o, d, (-0.4, 0, -0.4), (0.4, 0.4, 0.4))
    p = o + np.where(np.isfinite(t_cube), t_cube, 0)[..., None] * d
    face = np.isfinite(t_cube) & (np.abs(p[..., 1] - 0.4) < 1e-6) & (t_cube < ray_box(o, d, wlo, whi))
    face &= (np.abs(p[..., 0]) < 0.37) & (np.abs(p[..., 2]) < 0.37)
    n = 4096
    k = np.arange(n) + 0.5
    rr, ph = np.sqrt(k / n), k * 2.399963
    rays = np.stack([rr * np.cos(ph), np.sqrt(1 - rr * rr), rr * np.sin(ph)], axis=-1)
    pts = p[face]
    expected = np.array([1.0 - np.isfinite(ray_box(q + 1e-6 * np.array([0, 1, 0]), rays, wlo, whi)).mean() for q in pts])
    assert len(pts) > 400 and expected.max() - expected.min() > 0.1       # a real gradient across the face
    # default 16 regions: a wall hiding 30-45 % of the sky comes out a few percent too dark; 64 converge
    for samples, tol_mean, tol_max in ((16, 0.05, 0.12), (64, 0.015, 0.05)):
        sc = Scene(objects=[wall, cube], ground=False, ambient_samples=samples)
        sc.camera = Camera(camera_to_world=c2w, fov_y_deg=40.0)
        top = render_composite(diffuse_sky, np.full((h, w, 3), 0.4, np.float32), sc)
        assert (top.object_mask[face] > 0.999).all()
        got = top.object_radiance[face][:, 1]
        err = got - expected
        assert abs(err.mean()) < tol_mean and np.abs(err).max() < tol_max, (samples, err.mean(), np.abs(err).max())
        near, far = pts[:, 2] < -0.2, pts[:, 2] > 0.2
        assert got[near].mean() < got[far].mean() - 0.05


def test_ambient_toml_and_validation(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text("[ambient]\nsamples = 4\nmap_size = 64\nground_map_size = 128\n")
    sc = load_scene(p)
    assert (sc.ambient_samples, sc.ambient_map_size, sc.ambient_ground_size) == (4, 64, 128)
    p.write_text("[ambient]\nsamples = 65\n")
    with pytest.raises(InputError, match="ambient: samples"):
        load_scene(p)
    p.write_text("[ambient]\nrays = 3\n")
    with pytest.raises(InputError, match="unknown key ambient.rays"):
        load_scene(p)
