"""Bad input gives one-line InputErrors; scene TOML, look_at and the OBJ parser."""
from __future__ import annotations

import json

import numpy as np
import pytest
from test_render_helpers import UNIT_EXPOSURE, constant_products

from processing.errors import InputError
from processing.render import Camera, Scene, SceneObject, load_products, load_scene, look_at, render_composite
from processing.render.mesh import load_obj

BG = np.full((60, 80, 3), 0.3, np.float32)


def _one_line(exc_info, *words):
    msg = str(exc_info.value)
    assert "\n" not in msg and msg
    for w in words:
        assert w in msg, msg


def test_missing_maps_json(tmp_path):
    with pytest.raises(InputError) as e:
        load_products(tmp_path)
    _one_line(e, "maps.json")


def test_missing_referenced_file(tmp_path):
    root = constant_products(tmp_path / "p")
    (root / "specular_001.exr").unlink()
    with pytest.raises(InputError) as e:
        render_composite(root, BG)
    _one_line(e, "specular_001.exr")


def test_invalid_maps_json(tmp_path):
    root = constant_products(tmp_path / "p")
    (root / "maps.json").write_text("{not json")
    with pytest.raises(InputError) as e:
        load_products(root)
    _one_line(e, "invalid JSON")
    (root / "maps.json").write_text(json.dumps({"format": "other", "version": 1}))
    with pytest.raises(InputError) as e:
        load_products(root)
    _one_line(e, "format")


def test_bad_scene_keys_rejected_by_name(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text("[camera]\nfov_y_deg = 40\nzoom = 2\n")
    with pytest.raises(InputError) as e:
        load_scene(p)
    _one_line(e, "camera.zoom")
    p.write_text('[[objects]]\ntype = "sphere"\n[objects.material]\nshininess = 3\n')
    with pytest.raises(InputError) as e:
        load_scene(p)
    _one_line(e, "shininess")
    p.write_text('[[objects]]\ntype = "teapot"\n')
    with pytest.raises(InputError) as e:
        load_scene(p)
    _one_line(e, "teapot")
    p.write_text('[render]\nx = 1\n')
    with pytest.raises(InputError) as e:
        load_scene(p)
    _one_line(e, "render")


def test_other_bad_inputs(tmp_path):
    root = constant_products(tmp_path / "p", scene_exposure=UNIT_EXPOSURE)
    with pytest.raises(InputError) as e:
        render_composite(root, tmp_path / "nope.png")
    _one_line(e, "nope.png")
    with pytest.raises(InputError) as e:
        render_composite(root, BG, use_sh=True)
    _one_line(e, "sh")
    sc = Scene(camera=Camera(width=100, height=50))
    with pytest.raises(InputError) as e:
        render_composite(root, BG, sc)
    _one_line(e, "100 x 50")
    bad = BG.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(InputError) as e:
        render_composite(root, bad)
    _one_line(e, "NaN")
    with pytest.raises(InputError):
        render_composite(root, BG, Scene(objects=[SceneObject(material=type(SceneObject().material)((2, 0, 0)))]))


def test_scene_toml_roundtrip(tmp_path):
    (tmp_path / "quad.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 0 1\nv 0 0 1\nf 1 2 3 4\n")
    p = tmp_path / "s.toml"
    p.write_text("""
[camera]
width = 80
height = 60
fx = 70.0
fy = 70.0
cx = 39.5
cy = 29.5
eye = [0, 1, 3]
target = [0, 0.4, 0]

[shadows]
casters = 2
map_size = 512

[ground]
albedo = 0.25

[[objects]]
type = "box"
size = [0.5, 0.5, 0.5]
position = [0.3, 0.25, 0]
rotation_deg = [0, 30, 0]
[objects.material]
albedo = [0.9, 0.2, 0.1]
roughness = 0.5
metalness = 0.0

[[objects]]
type = "obj"
path = "quad.obj"
scale = 0.5
position = [-0.8, 0.01, 0]
""")
    sc = load_scene(p)
    assert [o.kind for o in sc.objects] == ["box", "obj"]
    assert sc.shadow_casters == 2 and sc.shadow_map_size == 512 and sc.ground_albedo == 0.25
    assert sc.objects[1].path == str(tmp_path / "quad.obj")
    assert sc.camera.intrinsics(80, 60) == (70.0, 70.0, 39.5, 29.5)
    root = constant_products(tmp_path / "p", scene_exposure=UNIT_EXPOSURE)
    res = render_composite(root, BG, p, supersample=1)
    assert res.object_mask.sum() > 50 and np.isfinite(res.composite_linear).all()


def test_look_at_axes_and_projection():
    m = look_at((0, 1, 3), (0, 0, 0))
    f = np.array([0, -1, -3]) / np.sqrt(10)
    np.testing.assert_allclose(m[:3, 2], f)                      # z forward
    np.testing.assert_allclose(m[:3, 0], [1, 0, 0], atol=1e-12)  # x right
    assert m[1, 1] < 0                                           # y down (world -Y component)
    np.testing.assert_allclose(m[:3, :3].T @ m[:3, :3], np.eye(3), atol=1e-12)
    with pytest.raises(InputError):
        look_at((0, 0, 0), (0, 1, 0), (0, 1, 0))


def test_obj_parser(tmp_path):
    # concave L-shaped hexagon (area 3) with v//vn and negative indices, plus a triangle without normals
    (tmp_path / "m.obj").write_text("""# test
v 0 0 0
v 2 0 0
v 2 0 -1
v 1 0 -1
v 1 0 -2
v 0 0 -2
vn 0 1 0
f 1//1 2//1 3//1 4//1 5//1 6//1
v 0 1 0
v 1 1 0
v 0 2 0
f -3 -2 -1
""")
    m = load_obj(tmp_path / "m.obj")
    tri = m.positions.reshape(-1, 3, 3).astype(np.float64)
    assert len(tri) == 5
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    assert area[:4].sum() == pytest.approx(3.0)
    # ear clipping keeps every triangle inside the polygon: no triangle covers the notch (1.5, -1.5)
    np.testing.assert_allclose(m.normals[:12], np.tile([0, 1, 0], (12, 1)))
    np.testing.assert_allclose(np.abs(m.normals[12:]), np.tile([0, 0, 1], (3, 1)), atol=1e-6)
    for t in tri[:4]:
        c = t.mean(axis=0)
        assert not (c[0] > 1 and c[2] < -1)
    (tmp_path / "bad.obj").write_text("v 0 0 0\nf 1 2 3\n")
    with pytest.raises(InputError) as e:
        load_obj(tmp_path / "bad.obj")
    _one_line(e, "out of range")


def test_obj_cube_renders_like_box(tmp_path):
    lines = [f"v {x} {y} {z}" for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)]
    faces = ["f 1 2 4 3", "f 5 7 8 6", "f 1 5 6 2", "f 3 4 8 7", "f 1 3 7 5", "f 2 6 8 4"]
    (tmp_path / "cube.obj").write_text("\n".join(lines + faces) + "\n")
    root = constant_products(tmp_path / "p", scene_exposure=UNIT_EXPOSURE)
    masks = []
    for obj in (SceneObject("box", position=(0, 0.5, 0), rotation_deg=(0, 25, 0)),
                SceneObject("obj", path=str(tmp_path / "cube.obj"), position=(0, 0.5, 0), rotation_deg=(0, 25, 0))):
        masks.append(render_composite(root, BG, Scene(objects=[obj]), supersample=1).object_mask > 0.5)
    assert masks[0].sum() > 200
    assert (masks[0] & masks[1]).sum() / (masks[0] | masks[1]).sum() > 0.99
