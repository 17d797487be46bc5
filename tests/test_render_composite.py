"""Differential compositing, exposure, mirror orientation, output files."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from test_render_helpers import (
    UNIT_EXPOSURE,
    camera_rays,
    constant_products,
    dirs,
    ray_sphere,
    save_exr,
    sun_products,
    write_products,
)

from processing.render import Camera, Material, Scene, SceneObject, look_at, render_composite, save_result

W, H = 160, 120


def _gamma_table(g=2.2):
    lin = (np.arange(256) / 255.0) ** g
    return {"model": "table", "inverse": [lin.tolist()] * 3}


@pytest.mark.parametrize("kind", ["png_srgb", "png_table", "exr"])
def test_no_objects_returns_background_exactly(tmp_path, kind):
    rng = np.random.default_rng(1)
    expo = dict(UNIT_EXPOSURE, response=_gamma_table()) if kind == "png_table" else None
    root = sun_products(tmp_path / "p", [0.3, 1, 0.2], scene_exposure=expo)
    scene = Scene(objects=[])
    if kind == "exr":
        bg = rng.uniform(0, 4, (H, W, 3)).astype(np.float32)
        save_exr(tmp_path / "bg.exr", bg)
        res = render_composite(root, tmp_path / "bg.exr", scene)
        assert np.array_equal(res.composite_linear, bg)
    else:
        codes = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        cv2.imwrite(str(tmp_path / "bg.png"), codes[..., ::-1])
        res = render_composite(root, tmp_path / "bg.png", scene)
        assert np.array_equal(res.composite_srgb, codes)
        assert res.info["encoding"] == ("table" if kind == "png_table" else "srgb")
    assert res.object_mask.max() == 0 and np.isfinite(res.composite_linear).all()


def test_shadow_darkens_background_by_ratio_and_objects_use_exposure(tmp_path):
    expo = {"exposure_us": 20000, "gain": 2.0, "radiance_per_unit": 0.5}
    root = sun_products(tmp_path / "p", [0.4, 1, 0.3], sky=0.2, scene_exposure=expo)
    bg = np.full((H, W, 3), 0.3, np.float32)
    res = render_composite(root, bg)  # default scene
    assert res.info["exposure_scale"] == pytest.approx(0.08)
    full = res.object_mask > 0.999
    np.testing.assert_allclose(res.composite_linear[full], 0.08 * res.object_radiance[full], rtol=1e-5)
    out = res.object_mask == 0
    np.testing.assert_allclose(res.composite_linear[out], bg[out] * res.ground_ratio[out], rtol=1e-6)
    assert res.ground_ratio[out].min() < 0.2  # a shadow is there
    edge = (res.object_mask > 0.05) & (res.object_mask < 0.95)
    assert edge.sum() > 20  # antialiased silhouette
    assert res.composite_srgb.dtype == np.uint8 and res.composite_srgb.shape == (H, W, 3)
    assert res.frame_time_s > 0


def test_gray_world_exposure(tmp_path):
    root = constant_products(tmp_path / "p", 0.5)   # ground_without = E/pi = 0.5
    bg = np.full((H, W, 3), 0.18 * 0.5 * 2.0, np.float32)  # a grey (0.18) ground at exposure 2
    res = render_composite(root, bg)
    assert res.info["exposure_source"] == "gray_world"
    assert res.info["exposure_scale"] == pytest.approx(2.0, rel=1e-4)


def test_mirror_sphere_reflects_environment_in_the_right_orientation(tmp_path):
    h = 64
    d = dirs(h)
    env = (0.5 + 0.5 * d).astype(np.float32)      # red grows towards +X, green +Y, blue +Z
    root = write_products(tmp_path / "p", irradiance=np.full_like(env, 0.5), specular=[(0.0, env), (1.0, env * 0 + 0.5)],
                          scene_exposure=UNIT_EXPOSURE)
    c2w = look_at((0, 0.5, 3), (0, 0.5, 0))
    sc = Scene(objects=[SceneObject("sphere", radius=0.5, position=(0, 0.5, 0), material=Material((1, 1, 1), 0.0, 1.0))])
    sc.camera = Camera(camera_to_world=c2w, fov_y_deg=30.0)
    res = render_composite(root, np.full((H, W, 3), 0.2, np.float32), sc)
    o, rd = camera_rays(c2w, W, H, 30.0)
    t = ray_sphere(o, rd, (0, 0.5, 0), 0.5)
    hit = np.isfinite(t) & (res.object_mask > 0.999)
    n = (o + np.where(hit, t, 0)[..., None] * rd - np.array([0, 0.5, 0])) / 0.5
    refl = rd - 2 * (rd * n).sum(-1, keepdims=True) * n
    inner = hit & (-(rd * n).sum(-1) > 0.4)
    np.testing.assert_allclose(res.object_radiance[inner], 0.5 + 0.5 * refl[inner], atol=0.03)
    # regions: right half of the sphere in the image shows +X (red), left -X; top shows +Y (green)
    cx = W // 2
    right, left = inner & (np.arange(W) > cx + 8), inner & (np.arange(W) < cx - 8)
    assert res.object_radiance[right][:, 0].mean() > 0.75 > 0.25 > res.object_radiance[left][:, 0].mean()
    top = inner & (np.arange(H)[:, None] < H // 2 - 8)
    assert res.object_radiance[top][:, 1].mean() > 0.75
    # the centre reflects the camera's side (+Z): blue high
    assert res.object_radiance[H // 2 - 1:H // 2 + 1, cx - 1:cx + 1, 2].mean() > 0.95


def test_save_result_png_and_exr(tmp_path):
    root = constant_products(tmp_path / "p", 0.5, scene_exposure=UNIT_EXPOSURE)
    res = render_composite(root, np.full((H, W, 3), 0.3, np.float32), supersample=1)
    save_result(res, tmp_path / "o.png")
    save_result(res, tmp_path / "o.exr")
    png = cv2.imread(str(tmp_path / "o.png"))[..., ::-1]
    assert np.array_equal(png, res.composite_srgb)
    import OpenEXR
    with OpenEXR.File(str(tmp_path / "o.exr")) as f:
        np.testing.assert_array_equal(f.channels()["RGB"].pixels, res.composite_linear)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o.exr", "o.png", "p"]
