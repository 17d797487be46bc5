"""A shadowed caster light's specular highlight is taken out, against a CPU reference.

The specular levels are built here by brute-force quadrature (sky + the sun disc convolved with the
split-sum GGX lobe), independently of processing.render.highlights; the renderer must remove exactly
the sun's share where an occluder blocks it and keep it where nothing does."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from test_render_helpers import UNIT_EXPOSURE, camera_rays, dirs, ray_sphere, save_exr, write_products

from processing.render import Camera, Material, Scene, SceneObject, look_at, render_composite

W, H, FOV = 128, 96, 30.0
C2W = look_at((0, 0.5, 3), (0, 0.5, 0))
CENTRE = np.array([0.0, 0.5, 0.0])
SUN = np.array([0.0, 1.0, 1.0]) / math.sqrt(2)     # above and behind the camera: highlight in view
SUN_E, SUN_DEG, SKY = 5.0, 2.0, 0.2
LEVELS = (0.0, 0.25, 0.5)
A, B = 0.5, 0.25                                     # constant DFG table: metal F0 = 1 -> x 0.75


def _ggx(c, r):
    """Split-sum kernel D(h) max(0, R.l) at R.l = c (N = V = R), alpha = r^2."""
    a2 = r ** 4
    nh2 = (1 + c) / 2
    return a2 / np.pi / (nh2 * (a2 - 1) + 1) ** 2 * np.maximum(c, 0)


def _disc(n=400):
    """n directions spread evenly over the sun disc (equal solid angle each)."""
    k = np.arange(n) + 0.5
    ct = 1 - k / n * (1 - math.cos(math.radians(SUN_DEG)))
    st = np.sqrt(1 - ct * ct)
    ph = k * 2.399963
    e1 = np.array([1.0, 0, 0])
    e2 = np.cross(SUN, e1)
    return ct[:, None] * SUN + st[:, None] * (np.cos(ph)[:, None] * e1 + np.sin(ph)[:, None] * e2)


def sun_share(R: np.ndarray, r: float) -> np.ndarray:
    """The sun's share of the prefiltered level of roughness r at directions R (..., 3)."""
    omega = 2 * math.pi * (1 - math.cos(math.radians(SUN_DEG)))
    if r == 0:
        return np.where(R @ SUN >= math.cos(math.radians(SUN_DEG)), SUN_E / omega, 0.0)
    t = np.linspace(0, math.pi, 200001)
    S = 2 * math.pi * np.trapezoid(_ggx(np.cos(t), r) * np.sin(t), t)
    disc = _disc()
    flat = R.reshape(-1, 3)
    out = np.concatenate([_ggx(np.clip(flat[i:i + 4096] @ disc.T, -1, 1), r).mean(axis=1)
                          for i in range(0, len(flat), 4096)])
    return (SUN_E * out / S).reshape(R.shape[:-1])


@pytest.fixture(scope="module")
def products(tmp_path_factory):
    root = tmp_path_factory.mktemp("hl")
    levels = []
    for r in LEVELS:
        h = 256 if r == 0 else 128
        d = dirs(h)
        levels.append((r, (SKY + sun_share(d, r))[..., None] * np.ones(3)))
    irr = np.full((32, 64, 3), SKY)
    omega = 2 * math.pi * (1 - math.cos(math.radians(SUN_DEG)))
    lights = [{"direction": SUN.tolist(), "irradiance": [SUN_E] * 3, "solid_angle": omega,
               "angular_radius_deg": SUN_DEG}]
    write_products(root, irradiance=irr, specular=levels, lights=lights, scene_exposure=UNIT_EXPOSURE,
                   radiance=levels[0][1])
    dfg = np.zeros((8, 8, 3))
    dfg[..., 0], dfg[..., 1] = A, B
    save_exr(root / "dfg.exr", dfg)
    maps = json.loads((root / "maps.json").read_text())
    maps["dfg"] = "dfg.exr"
    (root / "maps.json").write_text(json.dumps(maps))
    return root


def _scene(roughness: float, occluder: bool) -> Scene:
    objs = [SceneObject("sphere", radius=0.5, position=tuple(CENTRE), material=Material((1, 1, 1), roughness, 1.0))]
    if occluder:
        # a roof along the sun direction, above the frame: the whole sphere is in its umbra
        objs.append(SceneObject("plane", size=(3.0, 3.0), position=tuple(CENTRE + SUN * 2.5)))
    sc = Scene(objects=objs, ground=False, shadow_casters=1, ambient_samples=0)
    sc.camera = Camera(camera_to_world=C2W, fov_y_deg=FOV)
    return sc


def _sphere_reflections():
    o, d = camera_rays(C2W, W, H, FOV)
    t = ray_sphere(o, d, CENTRE, 0.5)
    hit = np.isfinite(t)
    n = (o + np.where(hit, t, 0)[..., None] * d - CENTRE) / 0.5
    refl = d - 2 * (d * n).sum(-1, keepdims=True) * n
    return hit & (-(n * d).sum(-1) > 0.3), n, refl


@pytest.mark.parametrize("roughness", [0.25, 0.4])
def test_highlight_kept_in_light_and_removed_in_shadow(products, roughness):
    inner, n, refl = _sphere_reflections()
    a, b = (0.25, 0.25) if roughness == 0.25 else (0.25, 0.5)
    t = (roughness - a) / (b - a) if b > a else 0.0
    share = (1 - t) * sun_share(refl, a) + t * sun_share(refl, b)
    assert share[inner].max() > 10 * SKY                      # a real highlight is in view

    lit = render_composite(products, np.zeros((H, W, 3), np.float32), _scene(roughness, False))
    m = inner & (lit.object_mask > 0.999)
    peak = (SKY + share[m].max()) * (A + B)
    err = np.abs(lit.object_radiance[m][:, 1] - (SKY + share[m]) * (A + B))
    # unshadowed: the level as sampled (bilinear on a 128-row map: a few percent at the sharp peak)
    assert err.max() < 0.08 * peak and err.mean() < 0.005 * peak, (err.max() / peak, err.mean() / peak)

    dark = render_composite(products, np.zeros((H, W, 3), np.float32), _scene(roughness, True))
    m = inner & (dark.object_mask > 0.999) & ((n @ SUN) > 0.05)
    assert m.sum() > 500
    err = np.abs(dark.object_radiance[m][:, 1] - SKY * (A + B))
    # the highlight (peak about 10x the sky here) is gone: what is left is the sky's reflection
    assert err.max() < 0.04 * peak and err.mean() < 0.005 * peak, (err.max() / peak, err.mean() / peak)


def test_mirror_reflection_of_a_shadowed_sun_is_removed(products):
    inner, n, refl = _sphere_reflections()
    res = render_composite(products, np.zeros((H, W, 3), np.float32), _scene(0.0, True))
    m = inner & (res.object_mask > 0.999) & ((n @ SUN) > 0.05)
    sun_px = m & (refl @ SUN > math.cos(math.radians(SUN_DEG * 3)))
    assert sun_px.sum() >= 1
    # no pixel keeps more than a small fraction of the sun's radiance (about 12000 x the sky)
    omega = 2 * math.pi * (1 - math.cos(math.radians(SUN_DEG)))
    left = res.object_radiance[m][:, 1] / (A + B) - SKY
    assert left.max() < 0.05 * SUN_E / omega, left.max() / (SUN_E / omega)
