"""Shadows from the strongest lights: position against a CPU ray cast, penumbra width, no acne."""
from __future__ import annotations

import math

import numpy as np
import pytest
from test_render_helpers import UNIT_EXPOSURE, camera_rays, ray_sphere, sun_products

from processing.render import Camera, Material, Scene, SceneObject, look_at, render_composite

W, H, FOV = 160, 120, 50.0
C2W = look_at((0, 2.0, 3.0), (0, 0.2, 0))
CENTRE, RADIUS = np.array([0.0, 0.5, 0.0]), 0.5
SUN = np.array([0.5, 0.8, 0.25]) / np.linalg.norm([0.5, 0.8, 0.25])
SKY, SUN_E = 0.2, 10.0


def _scene(casters=1) -> Scene:
    # sky occlusion off: these tests isolate the caster light's shadow (test_render_ambient.py has the sky)
    sc = Scene(objects=[SceneObject("sphere", radius=RADIUS, position=tuple(CENTRE),
                                    material=Material((1, 1, 1), 1.0, 0.0))], shadow_casters=casters,
               ambient_samples=0)
    sc.camera = Camera(camera_to_world=C2W, fov_y_deg=FOV)
    return sc


def _render(tmp_path, radius_deg, casters=1, supersample=2):
    root = sun_products(tmp_path / f"p{radius_deg}", SUN, SUN_E, radius_deg, SKY, scene_exposure=UNIT_EXPOSURE)
    return render_composite(root, np.full((H, W, 3), 0.4, np.float32), _scene(casters), supersample=supersample)


def _ground_points():
    o, d = camera_rays(C2W, W, H, FOV)
    t = np.where(d[..., 1] < 0, -o[1] / np.where(d[..., 1] < 0, d[..., 1], -1), np.inf)
    t_obj = ray_sphere(o, d, CENTRE, RADIUS)
    ground = np.isfinite(t) & (t < t_obj)
    p = o + np.where(ground, t, 0)[..., None] * d
    return ground, p


def _disc_samples(axis, radius_deg, n):
    """n directions spread uniformly over the cone of half-angle radius_deg around axis."""
    a = np.array([0.0, 1.0, 0.0]) if abs(axis[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(a, axis)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    k = np.arange(n) + 0.5
    r = np.tan(math.radians(radius_deg)) * np.sqrt(k / n)
    phi = k * 2.399963
    d = axis + r[:, None] * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _reference_visibility(p, radius_deg, n=256):
    vis = np.zeros(p.shape[:-1])
    for l in _disc_samples(SUN, radius_deg, n):
        vis += ~np.isfinite(ray_sphere(p, np.broadcast_to(l, p.shape), CENTRE, RADIUS))
    return vis / n


def _erode(m):
    out = m.copy()
    out[1:] &= m[:-1]
    out[:-1] &= m[1:]
    out[:, 1:] &= m[:, :-1]
    out[:, :-1] &= m[:, 1:]
    return out


def _ratio_of_visibility(vis):
    lit = SKY + SUN_E * SUN[1] / np.pi
    return (SKY + vis * SUN_E * SUN[1] / np.pi) / lit


@pytest.fixture(scope="module")
def renders(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("shadows")
    return {r: _render(tmp, r) for r in (0.25, 2.0, 6.0)}


def test_hard_shadow_matches_cpu_ray_cast(renders):
    res = renders[0.25]
    ground, p = _ground_points()
    ground &= res.object_mask == 0
    ref_shadow = ground & np.isfinite(ray_sphere(p, np.broadcast_to(SUN, p.shape), CENTRE, RADIUS))
    mid = _ratio_of_visibility(0.5)
    gpu_shadow = ground & (res.ground_ratio[..., 1] < mid)
    assert ref_shadow.sum() > 300
    iou = (ref_shadow & gpu_shadow).sum() / (ref_shadow | gpu_shadow).sum()
    assert iou > 0.9, iou
    # umbra is as dark as the light's share says; lit ground is untouched (no acne)
    core = _erode(ref_shadow & (_reference_visibility(p, 0.25, 16) == 0) & _erode(res.object_mask == 0))
    assert core.sum() > 150
    np.testing.assert_allclose(res.ground_ratio[core], _ratio_of_visibility(0.0), rtol=0.02)
    lit = ground & (_reference_visibility(p, 2.0, 64) == 1)
    assert (res.ground_ratio[lit] > 0.999).all()


def test_penumbra_widens_with_angular_radius_and_matches_area_light(renders):
    ground, p = _ground_points()
    widths = {}
    for r, res in renders.items():
        g = ground & (res.object_mask == 0)
        v = (res.ground_ratio[..., 1] - _ratio_of_visibility(0.0)) / (1 - _ratio_of_visibility(0.0))
        ref = _reference_visibility(p, r)
        widths[r] = (int((g & (v > 0.1) & (v < 0.9)).sum()), int((g & (ref > 0.1) & (ref < 0.9)).sum()))
        err = np.abs(v[g] - ref[g])
        assert err.mean() < 0.02, (r, err.mean())
        pen = g & (ref > 0.05) & (ref < 0.95)
        if pen.sum() > 50:
            assert np.abs(v[pen] - ref[pen]).mean() < 0.12, (r, np.abs(v[pen] - ref[pen]).mean())
    gpu = [widths[r][0] for r in sorted(widths)]
    assert gpu[0] < gpu[1] < gpu[2] and gpu[2] > 2.5 * gpu[1], widths
    # growth of the penumbra area (pixels; the antialiased edge adds a constant) matches the reference
    grow_gpu, grow_ref = widths[6.0][0] - widths[2.0][0], widths[6.0][1] - widths[2.0][1]
    assert abs(grow_gpu - grow_ref) < 0.3 * grow_ref, widths


def test_no_self_shadow_acne_on_lit_side(renders):
    res = renders[2.0]
    o, d = camera_rays(C2W, W, H, FOV)
    t = ray_sphere(o, d, CENTRE, RADIUS)
    hit = np.isfinite(t) & (res.object_mask > 0.999)
    n = (o + np.where(hit, t, 0)[..., None] * d - CENTRE) / RADIUS
    nl = n @ SUN
    lit = hit & (nl > 0.1) & (-(n * d).sum(-1) > 0.3)
    expected = SKY + SUN_E * nl / np.pi
    spec = 0.0  # the specular levels hold the sky only: F0 x DFG x SKY stays within the tolerance
    rel = res.object_radiance[lit][:, 1] / expected[lit]
    assert lit.sum() > 500
    assert np.all(rel > 0.99) and np.all(rel < 1.12), (rel.min(), rel.max(), spec)
    # shadowed side gets only the sky (the sun's share removed where n.l > 0 but occluded: none here)
    dark = hit & (nl < -0.1)
    np.testing.assert_allclose(res.object_radiance[dark][:, 1], SKY, rtol=0.12)


def test_zero_casters_casts_no_shadow(tmp_path):
    res = _render(tmp_path, 1.0, casters=0, supersample=1)
    assert res.info["shadow_casters"] == 0
    assert np.all(res.ground_ratio[res.object_mask == 0] == 1.0)


def _ray_box(o, d, lo, hi):
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(d == 0, 1e-30, d)
        t0, t1 = (np.asarray(lo) - o) * inv, (np.asarray(hi) - o) * inv
    tn, tf = np.minimum(t0, t1).max(-1), np.maximum(t0, t1).min(-1)
    return np.where((tf >= np.maximum(tn, 0)) & (tf > 0), np.maximum(tn, 0), np.inf)


def test_box_on_the_ground_default_settings_no_acne_no_peter_panning(tmp_path):
    """Default scene settings (1 caster, sky occlusion on): the shadow of a box resting on the ground
    reaches its base with no lit gap, and its sunlit faces carry no shadow speckle."""
    from test_render_helpers import dirs, write_products

    sun = np.array([-1.0, 1.0, 0.3]) / np.linalg.norm([-1.0, 1.0, 0.3])
    h = 32
    d = dirs(h)
    irr = SKY + SUN_E * np.clip(d @ sun, 0, None)[..., None] / np.pi * np.ones(3)
    black = np.zeros((h, 2 * h, 3))
    lights = [{"direction": sun.tolist(), "irradiance": [SUN_E] * 3, "angular_radius_deg": 0.5}]
    root = write_products(tmp_path / "p", irradiance=irr, specular=[(0.0, black), (1.0, black)],
                          radiance=np.full((h, 2 * h, 3), SKY), lights=lights, scene_exposure=UNIT_EXPOSURE)
    c2w = look_at((1.6, 1.3, 1.9), (0.5, 0.2, 0.0))
    w, hh, fov = 240, 180, 45.0
    sc = Scene(objects=[SceneObject("box", size=(1, 1, 1), position=(0, 0.5, 0), material=Material((1, 1, 1), 1.0, 0.0))])
    sc.camera = Camera(camera_to_world=c2w, fov_y_deg=fov)
    res = render_composite(root, np.full((hh, w, 3), 0.4, np.float32), sc)
    o, dr = camera_rays(c2w, w, hh, fov)
    lo, hi = np.array([-0.5, 0, -0.5]), np.array([0.5, 1, 0.5])
    t_box = _ray_box(o, dr, lo, hi)

    # sunlit faces (top: n.l = 0.69, +z: n.l = 0.21) show exactly sky + sun: convex, nothing blocks them
    p = o + np.where(np.isfinite(t_box), t_box, 0)[..., None] * dr
    inset = (np.all((p > lo + 0.02) | (np.abs(p - lo) < 1e-6), axis=-1)
             & np.all((p < hi - 0.02) | (np.abs(p - hi) < 1e-6), axis=-1))
    full = np.isfinite(t_box) & (res.object_mask > 0.999) & inset
    for axis, nrm in ((1, np.array([0, 1.0, 0])), (2, np.array([0, 0, 1.0]))):
        face = full & (np.abs(p[..., axis] - hi[axis]) < 1e-6)
        assert face.sum() > 300, axis
        expected = SKY + SUN_E * (nrm @ sun) / np.pi
        rel = res.object_radiance[face][:, 1] / expected
        assert rel.min() > 0.995 and rel.max() < 1.005, (axis, rel.min(), rel.max())

    # ground beside the +x face (away from the sun): in the umbra right up to the base
    t_g = np.where(dr[..., 1] < 0, -o[1] / np.where(dr[..., 1] < 0, dr[..., 1], -1), np.inf)
    g = o + np.where(np.isfinite(t_g), t_g, 0)[..., None] * dr
    ground = np.isfinite(t_g) & (t_g < t_box) & (res.object_mask == 0)
    umbra = SKY / (SKY + SUN_E * sun[1] / np.pi)          # the sun's share gone (the sky's loss on top)
    band = ground & (g[..., 0] > 0.5) & (g[..., 0] < 0.53) & (np.abs(g[..., 2]) < 0.4)
    assert band.sum() > 20
    assert res.ground_ratio[band][:, 1].max() <= umbra + 1e-3, res.ground_ratio[band][:, 1].max()
    # and the shadow's outline matches a CPU ray cast towards the sun
    hit = np.isfinite(_ray_box(g + 1e-6 * np.array([0, 1, 0]), np.broadcast_to(sun, g.shape), lo, hi))
    ref, gpu = ground & hit, ground & (res.ground_ratio[..., 1] < (1 + umbra) / 2)
    assert ref.sum() > 1000
    assert (ref & gpu).sum() / (ref | gpu).sum() > 0.93
