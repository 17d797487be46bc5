"""IBL shading on the software renderer against numpy references."""
from __future__ import annotations

import numpy as np
import pytest
from test_render_helpers import UNIT_EXPOSURE, camera_rays, dirs, ray_sphere, save_exr, sh_basis, write_products

from processing.render import Camera, Material, Scene, SceneObject, look_at, render_composite

W, H, FOV = 160, 120, 30.0
C2W = look_at((0, 0.5, 3), (0, 0.5, 0))
CENTRE = (0.0, 0.5, 0.0)
SH = np.array([[0.60, 0.55, 0.50], [0.25, 0.20, 0.10], [0.10, -0.05, 0.05], [0.15, 0.10, -0.05],
               [0.05, 0.02, 0.00], [-0.04, 0.03, 0.02], [0.02, 0.01, 0.03], [0.03, -0.02, 0.01],
               [-0.02, 0.04, 0.00]])


def _scene(material: Material) -> Scene:
    sc = Scene(objects=[SceneObject("sphere", radius=0.5, position=CENTRE, material=material)])
    sc.camera = Camera(camera_to_world=C2W, fov_y_deg=FOV)
    return sc


def _sphere_normals():
    o, d = camera_rays(C2W, W, H, FOV)
    t = ray_sphere(o, d, CENTRE, 0.5)
    hit = np.isfinite(t)
    p = o + np.where(hit, t, 0)[..., None] * d
    n = (p - CENTRE) / 0.5
    return hit, n, d


@pytest.fixture(scope="module")
def sh_products(tmp_path_factory):
    h = 64
    irr = np.einsum("hwk,kc->hwc", sh_basis(dirs(h)), SH)
    black = np.zeros((h, 2 * h, 3))
    return write_products(tmp_path_factory.mktemp("sh"), irradiance=irr, specular=[(0.0, black), (1.0, black)],
                          sh=SH, scene_exposure=UNIT_EXPOSURE)


@pytest.mark.parametrize("use_sh", [False, True])
def test_lambertian_sphere_matches_analytic_sh(sh_products, use_sh):
    bg = np.full((H, W, 3), 0.25, np.float32)
    res = render_composite(sh_products, bg, _scene(Material((1, 1, 1), 1.0, 0.0)), use_sh=use_sh)
    hit, n, d = _sphere_normals()
    expected = np.einsum("hwk,kc->hwc", sh_basis(n), SH)
    inner = hit & (res.object_mask > 0.999) & (-(n * d).sum(-1) > 0.15)
    assert inner.sum() > 0.8 * hit.sum() * 0.9
    err = np.abs(res.object_radiance[inner] - expected[inner])
    assert err.max() < 0.01 * expected[inner].max()
    # exposure 1 from scene_exposure: the composite shows the shading itself
    np.testing.assert_allclose(res.composite_linear[inner], res.object_radiance[inner], rtol=1e-5)
    # silhouette: coverage agrees with the analytic disc
    assert abs(res.object_mask.sum() - hit.sum()) < 0.02 * hit.sum()


def test_specular_levels_bracketed_and_dfg_file_used(tmp_path):
    h = 16
    levels = [(0.0, np.full((h, 2 * h, 3), 1.0)), (0.5, np.full((h, 2 * h, 3), 3.0)),
              (1.0, np.full((h, 2 * h, 3), 7.0))]
    root = write_products(tmp_path, irradiance=np.full((h, 2 * h, 3), 0.5), specular=levels,
                          scene_exposure=UNIT_EXPOSURE)
    dfg = np.zeros((8, 8, 3))
    dfg[..., 0], dfg[..., 1] = 0.5, 0.25
    save_exr(root / "dfg.exr", dfg)
    import json
    maps = json.loads((root / "maps.json").read_text())
    maps["dfg"] = "dfg.exr"
    (root / "maps.json").write_text(json.dumps(maps))
    bg = np.full((H, W, 3), 0.25, np.float32)
    for rough, pre in ((0.25, 2.0), (0.75, 5.0), (0.0, 1.0), (1.0, 7.0)):
        res = render_composite(root, bg, _scene(Material((1, 1, 1), rough, 1.0)), supersample=1)
        v = res.object_radiance[res.object_mask > 0.999]
        # metal: F0 = albedo = 1, no diffuse; prefiltered x (F0 * 0.5 + 0.25)
        np.testing.assert_allclose(v, pre * 0.75, rtol=1e-4)


