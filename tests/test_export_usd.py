"""USD export (processing.export.usd), read back with usd-core's own pxr.

The truths the stage is held to: UsdLux's latlong convention as the schema states it (the OpenEXR
latitude-longitude map, implemented here from that text), UsdLux's ``normalize`` formula for
distant lights, USD's own camera frustum (GfCamera) against the OpenCV projection of the same
points, USD's own validators, and the synthetic map's analytic sky and sun.
"""
from __future__ import annotations

import json
import math
import sys

import numpy as np
import pytest

from processing.errors import InputError
from processing.formats.image_files import read_exr
from processing.formats.products import load_products, write_products
from processing.pipeline import bake_env
from processing.sphere import envmap, equirect

pxr = pytest.importorskip("pxr", reason="usd-core is a dev dependency: pip install -e '.[dev]'")
from pxr import Gf, Usd, UsdGeom, UsdLux, UsdRender, UsdShade, UsdValidation  # noqa: E402

from processing.export import usd  # noqa: E402

H = 64
SUN = np.array([0.6, 0.5, -0.62]) / np.linalg.norm([0.6, 0.5, -0.62])
SUN_RGB = np.array([2000.0, 1800.0, 1500.0])
SKY_RGB = np.array([0.6, 0.8, 1.0])
INTR = {"fx": 900.0, "fy": 880.0, "cx": 330.3, "cy": 250.7, "width": 640, "height": 480}
EXPOSURE = {"exposure_us": 8000.0, "gain": 2.0, "radiance_per_unit": 4.0}  # t g / rpu = 0.004


def sky(d: np.ndarray) -> np.ndarray:
    """The smooth sky of the synthetic map: a gradient in x, y and z (none of its mirror images equal it)."""
    return (0.35 + 0.15 * d[..., 1:2] + 0.1 * d[..., 0:1] - 0.06 * d[..., 2:3]) * SKY_RGB


def opencv_look_at(eye, target) -> np.ndarray:
    """camera_to_world of an OpenCV camera (x right, y down, z forward) at ``eye`` looking at ``target``."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 1.0, 0.0])  # right, with world +Y up and y down
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, eye
    return m


CAM_TO_WORLD = opencv_look_at((1.5, 1.2, 3.0), (0.0, 0.4, 0.0))


@pytest.fixture(scope="module")
def products_dir(tmp_path_factory):
    """Products baked by the current code from a map with a smooth sky and a peaked sun disc,
    with a scene camera and exposure recorded in maps.json as a take would."""
    d = equirect.directions(H)
    ang = np.degrees(np.arccos(np.clip(d @ SUN, -1, 1)))
    img = sky(d) + np.where(ang[..., None] < 4.0, SUN_RGB * np.exp(-(ang[..., None] / 2.0) ** 2), 0.0)
    root = tmp_path_factory.mktemp("usd") / "products"
    write_products(bake_env(envmap.from_array(img.astype(np.float32), "synthetic")), root)
    maps = json.loads((root / "maps.json").read_text())
    maps["scene_camera"] = {"intrinsics": INTR, "camera_to_world": CAM_TO_WORLD.tolist()}
    maps["scene_exposure"] = EXPOSURE
    (root / "maps.json").write_text(json.dumps(maps))
    return root


@pytest.fixture(scope="module")
def products(products_dir):
    p = load_products(products_dir)
    assert p.residual_path is not None and p.lights, "the fixture should bake a residual and a light"
    return p


@pytest.fixture(scope="module")
def stage_dir(products, tmp_path_factory):
    out = tmp_path_factory.mktemp("usd_out")
    written = usd.export(products, out)
    assert written == [out / "lightrig.usda", out / "radiance_residual.exr"]
    return out


@pytest.fixture(scope="module")
def stage(stage_dir):
    return Usd.Stage.Open(str(stage_dir / "lightrig.usda"))


def world_dir(prim, local) -> np.ndarray:
    """A local direction of ``prim`` in world space (USD matrices act on row vectors)."""
    m = UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default())
    return np.array(m.TransformDir(Gf.Vec3d(*local)))


def angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return math.degrees(math.acos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


# ---------------------------------------------------------------- UsdLux latlong, from the schema's text
def latlong_dir(u, v) -> np.ndarray:
    """The dome's local direction at texture coordinates (u right, v down, in [0, 1]) per UsdLux's
    OpenEXR latlong text: longitude +pi at the left edge to -pi at the right, latitude +pi/2 at the
    top; latitude 0, longitude 0 is +Z, longitude pi/2 is +X, latitude pi/2 is +Y."""
    lon, lat = np.pi * (1.0 - 2.0 * np.asarray(u)), np.pi * (0.5 - np.asarray(v))
    return np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], axis=-1)


def latlong_uv(d) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of ``latlong_dir``."""
    d = np.asarray(d, float) / np.linalg.norm(d, axis=-1, keepdims=True)
    lon, lat = np.arctan2(d[..., 0], d[..., 2]), np.arcsin(np.clip(d[..., 1], -1, 1))
    return (np.pi - lon) / (2 * np.pi), (np.pi / 2 - lat) / np.pi


def dome_texture(stage, dome_prim) -> np.ndarray:
    asset = UsdLux.DomeLight(dome_prim).GetTextureFileAttr().Get()
    assert UsdLux.DomeLight(dome_prim).GetTextureFormatAttr().Get() == "latlong"
    assert asset.resolvedPath, f"the dome's texture {asset.path} does not resolve"
    return read_exr(asset.resolvedPath)


# ---------------------------------------------------------------- tests
def test_stage_metadata_and_usd_validators(stage, stage_dir):
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert stage.GetDefaultPrim().GetPath() == "/World"
    assert stage.GetRootLayer().GetFileFormat().formatId == "usda"
    assert (stage_dir / "lightrig.usda").read_text().startswith("#usda 1.0")
    errors = UsdValidation.ValidationContext(UsdValidation.ValidationRegistry().GetOrLoadAllValidators()).Validate(stage)
    assert not [e.GetMessage() for e in errors]


def test_dome_carries_the_residual_beside_the_stage(stage, stage_dir, products):
    dome = stage.GetPrimAtPath("/World/Lights/Environment")
    assert dome.IsA(UsdLux.DomeLight)
    assert (stage_dir / "radiance_residual.exr").read_bytes() == products.residual_path.read_bytes()
    assert UsdLux.DomeLight(dome).GetTextureFileAttr().Get().path == "./radiance_residual.exr"  # relative: the folder moves
    assert UsdLux.DomeLight(dome).GetIntensityAttr().Get() == 1.0
    assert stage.GetRootLayer().customLayerData["lightrig"]["dome_contains_lights"] is False


def test_dome_texel_of_the_sun_lands_on_the_light_direction(stage, products):
    """The sun's brightest texel in radiance.exr (the dome's texture grid: the residual is the same
    map with the sun taken out), placed by UsdLux's latlong rule and the dome's transform, points at
    the extracted light and at the map's true sun, to within a texel."""
    dome = stage.GetPrimAtPath("/World/Lights/Environment")
    tex = dome_texture(stage, dome)
    rad = read_exr(products.radiance_path)
    assert tex.shape == rad.shape
    i, j = np.unravel_index(np.argmax(rad.sum(axis=2)), rad.shape[:2])
    d = world_dir(dome, latlong_dir((j + 0.5) / rad.shape[1], (i + 0.5) / rad.shape[0]))
    texel_deg = 180.0 / rad.shape[0]
    assert angle_deg(d, products.lights[0].direction) < texel_deg
    assert angle_deg(d, SUN) < texel_deg
    assert tex[i, j].sum() < 0.01 * rad[i, j].sum()  # the residual has the sun taken out there


def test_dome_sky_reads_back_as_the_analytic_sky(stage):
    """World directions looked up in the dome texture through the inverse of the dome's transform
    and UsdLux's latlong rule give the synthetic sky's value there (away from the sun's disc)."""
    dome = stage.GetPrimAtPath("/World/Lights/Environment")
    tex = dome_texture(stage, dome)
    rng = np.random.default_rng(3)
    d = rng.normal(size=(400, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[(d @ SUN < math.cos(math.radians(15))) & (np.abs(d[:, 1]) < 0.95)]
    to_local = UsdGeom.Xformable(dome).ComputeLocalToWorldTransform(Usd.TimeCode.Default()).GetInverse()
    local = np.array([to_local.TransformDir(Gf.Vec3d(*v)) for v in d])
    u, v = latlong_uv(local)
    h, w = tex.shape[:2]
    got = tex[np.minimum((v * h).astype(int), h - 1), np.minimum((u * w).astype(int), w - 1)]
    # a texel is 2.8 degrees: the sky's gradient (at most 0.19 per radian) moves it under 0.007 x RGB
    np.testing.assert_allclose(got, sky(d), atol=0.012)


def test_distant_lights_point_and_spread_like_lights_json(stage, products):
    for k, light in enumerate(products.lights):
        prim = stage.GetPrimAtPath(f"/World/Lights/Light_{k:02d}")
        assert prim.IsA(UsdLux.DistantLight)
        emission = world_dir(prim, (0.0, 0.0, -1.0))  # UsdLux: a DistantLight emits along its local -Z
        np.testing.assert_allclose(emission, -light.direction, atol=1e-6)
        assert UsdLux.DistantLight(prim).GetAngleAttr().Get() == pytest.approx(2 * light.angular_radius_deg, rel=1e-6)
        assert UsdGeom.Imageable(prim).ComputeVisibility() == UsdGeom.Tokens.inherited
    assert not stage.GetPrimAtPath(f"/World/Lights/Light_{len(products.lights):02d}")


def usdlux_normal_irradiance(light: UsdLux.DistantLight) -> np.ndarray:
    """Irradiance at normal incidence of a DistantLight per UsdLux's LightAPI text: luminance
    ``intensity 2^exposure color``, divided when ``normalize`` is on by ``pi sin^2(theta_max)``
    (``(2 - sin^2) pi`` past pi/2, 1 for angle 0), emitted uniformly over a disc of half-angle
    theta_max, whose cosine-weighted solid angle is ``pi sin^2(theta_max)`` (a cap past pi/2 adds
    nothing from behind the plane: the far hemisphere's part is not seen)."""
    lum = light.GetIntensityAttr().Get() * 2.0 ** light.GetExposureAttr().Get() * np.array(light.GetColorAttr().Get())
    tmax = min(max(math.radians(light.GetAngleAttr().Get()) / 2, 0.0), math.pi)
    s2 = math.sin(tmax) ** 2
    if light.GetNormalizeAttr().Get() and tmax > 0:
        lum = lum / (s2 * math.pi if tmax <= math.pi / 2 else (2 - s2) * math.pi)
    if tmax == 0:
        return lum  # a delta light: its luminance is the irradiance it delivers
    return lum * math.pi * (s2 if tmax <= math.pi / 2 else 1.0)


def test_distant_light_irradiance_under_usdlux_normalize(stage, products):
    for k, light in enumerate(products.lights):
        lt = UsdLux.DistantLight(stage.GetPrimAtPath(f"/World/Lights/Light_{k:02d}"))
        np.testing.assert_allclose(usdlux_normal_irradiance(lt), light.irradiance, rtol=2e-6)
        # the intensity is the illuminance (luminance of the irradiance), the colour lights.json's
        assert lt.GetIntensityAttr().Get() == pytest.approx(light.luminance, rel=1e-6)


def test_the_lights_sum_with_the_dome_to_the_full_map(stage, products):
    """Residual plus the lights' irradiance, integrated over the sun's side, gives what
    radiance.exr gives: nothing counted twice, nothing lost."""
    dome = stage.GetPrimAtPath("/World/Lights/Environment")
    tex, rad = dome_texture(stage, dome), read_exr(products.radiance_path)
    dirs, sa = equirect.directions(tex.shape[0]), equirect.solid_angle(tex.shape[0])
    cos = np.clip(dirs @ SUN, 0, None)[..., None] * sa[..., None]
    e_full = (rad * cos).sum(axis=(0, 1))
    e_lights = sum(usdlux_normal_irradiance(UsdLux.DistantLight(stage.GetPrimAtPath(f"/World/Lights/Light_{k:02d}")))
                   * max(0.0, float(L.direction @ SUN)) for k, L in enumerate(products.lights))
    np.testing.assert_allclose((tex * cos).sum(axis=(0, 1)) + e_lights, e_full, rtol=0.01)


def test_camera_projects_world_points_like_opencv(stage):
    cam = UsdGeom.Camera(stage.GetPrimAtPath("/World/Camera"))
    assert cam
    frustum = cam.GetCamera(Usd.TimeCode.Default()).frustum
    view_proj = frustum.ComputeViewMatrix() * frustum.ComputeProjectionMatrix()
    rng = np.random.default_rng(7)
    pts = rng.uniform([-1.0, 0.0, -1.0], [1.0, 1.0, 1.0], size=(50, 3))
    cam_pts = (pts - CAM_TO_WORLD[:3, 3]) @ CAM_TO_WORLD[:3, :3]  # world -> OpenCV camera
    assert (cam_pts[:, 2] > 0).all()
    u_cv = INTR["fx"] * cam_pts[:, 0] / cam_pts[:, 2] + INTR["cx"]
    v_cv = INTR["fy"] * cam_pts[:, 1] / cam_pts[:, 2] + INTR["cy"]
    ndc = np.array([view_proj.Transform(Gf.Vec3d(*p)) for p in pts])
    # NDC [-1, 1] spans the whole image, [-0.5, W - 0.5] in OpenCV's pixel-centre coordinates; +y is up
    u_usd = (ndc[:, 0] + 1) / 2 * INTR["width"] - 0.5
    v_usd = (1 - ndc[:, 1]) / 2 * INTR["height"] - 0.5
    np.testing.assert_allclose(u_usd, u_cv, atol=2e-3)
    np.testing.assert_allclose(v_usd, v_cv, atol=2e-3)
    pos = UsdGeom.Xformable(cam).ComputeLocalToWorldTransform(Usd.TimeCode.Default()).ExtractTranslation()
    np.testing.assert_allclose(np.array(pos), CAM_TO_WORLD[:3, 3], atol=1e-12)
    np.testing.assert_allclose(world_dir(cam.GetPrim(), (0, 0, -1)), CAM_TO_WORLD[:3, 2], atol=1e-12)  # looks along OpenCV z
    near, far = cam.GetClippingRangeAttr().Get()
    assert 0 < near <= 0.01 and far >= 100


def test_render_settings_and_exposure_come_from_the_take(stage):
    settings = UsdRender.Settings(stage.GetPrimAtPath(stage.GetMetadata("renderSettingsPrimPath")))
    assert tuple(settings.GetResolutionAttr().Get()) == (INTR["width"], INTR["height"])
    assert settings.GetPixelAspectRatioAttr().Get() == pytest.approx(INTR["fy"] / INTR["fx"], rel=1e-6)
    assert settings.GetCameraRel().GetTargets() == ["/World/Camera"]
    cam = UsdGeom.Camera(stage.GetPrimAtPath("/World/Camera"))
    t_g_over_rpu = EXPOSURE["exposure_us"] * 1e-6 * EXPOSURE["gain"] / EXPOSURE["radiance_per_unit"]
    assert cam.ComputeLinearExposureScale() == pytest.approx(t_g_over_rpu, rel=1e-6)


def test_ground_is_an_upward_shadow_catcher_at_y0(stage):
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Ground"))
    pts = np.array(mesh.GetPointsAttr().Get(), float)
    idx = list(mesh.GetFaceVertexIndicesAttr().Get())
    assert list(mesh.GetFaceVertexCountsAttr().Get()) == [4] and len(pts) == 4
    assert (pts[:, 1] == 0).all() and np.ptp(pts[:, 0]) >= 20 and np.ptp(pts[:, 2]) >= 20
    a, b, c = pts[idx[0]], pts[idx[1]], pts[idx[2]]
    assert mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.rightHanded
    assert np.cross(b - a, c - a)[1] > 0  # counter-clockwise from above: the face looks up
    assert mesh.GetSubdivisionSchemeAttr().Get() == UsdGeom.Tokens.none
    assert mesh.GetPrim().GetAttribute("lightrig:shadowCatcher").Get() is True
    material, _ = UsdShade.MaterialBindingAPI(mesh.GetPrim()).ComputeBoundMaterial()
    shader = material.ComputeSurfaceSource()[0]
    assert shader.GetIdAttr().Get() == "UsdPreviewSurface"
    assert tuple(shader.GetInput("diffuseColor").Get()) == pytest.approx((0.18, 0.18, 0.18))


def test_without_a_residual_the_dome_has_the_radiance_and_the_lights_are_hidden(products_dir, tmp_path):
    p = load_products(products_dir)
    p.residual_path = None  # products from before the residual map
    usd.export(p, tmp_path)
    stage = Usd.Stage.Open(str(tmp_path / "lightrig.usda"))
    assert UsdLux.DomeLight(stage.GetPrimAtPath("/World/Lights/Environment")).GetTextureFileAttr().Get().path \
        == "./radiance.exr"
    assert (tmp_path / "radiance.exr").read_bytes() == p.radiance_path.read_bytes()
    assert stage.GetRootLayer().customLayerData["lightrig"]["dome_contains_lights"] is True
    for k in range(len(p.lights)):
        assert UsdGeom.Imageable(stage.GetPrimAtPath(f"/World/Lights/Light_{k:02d}")).ComputeVisibility() \
            == UsdGeom.Tokens.invisible


def test_probe_only_products_have_no_camera(products_dir, tmp_path):
    p = load_products(products_dir)
    p.meta = {k: v for k, v in p.meta.items() if k != "scene_camera"}
    usd.export(p, tmp_path)
    stage = Usd.Stage.Open(str(tmp_path / "lightrig.usda"))
    assert not stage.GetPrimAtPath("/World/Camera") and not stage.GetPrimAtPath("/Render/Settings")
    assert stage.GetPrimAtPath("/World/Lights/Environment")


def test_bad_inputs_are_one_line_input_errors(products_dir, tmp_path, monkeypatch):
    p = load_products(products_dir)
    bad = json.loads(json.dumps(p.meta))
    bad["scene_camera"]["camera_to_world"] = (np.diag([2.0, 2.0, 2.0, 1.0])).tolist()  # a scale, not a pose
    p.meta = bad
    with pytest.raises(InputError, match="rigid"):
        usd.export(p, tmp_path)
    p = load_products(products_dir)
    p.residual_path = p.radiance_path = None
    with pytest.raises(InputError, match="no radiance map"):
        usd.export(p, tmp_path)


def test_missing_usd_core_names_the_install_command(products, tmp_path, monkeypatch):
    for name in [m for m in sys.modules if m == "pxr" or m.startswith("pxr.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "pxr", None)  # import pxr now raises ImportError
    with pytest.raises(InputError) as exc:
        usd.export(products, tmp_path)
    assert "pip install 'lightrig[usd]'" in str(exc.value) and "\n" not in str(exc.value)
    assert not list(tmp_path.iterdir())


def test_export_leaves_the_products_untouched(products, products_dir, tmp_path):
    before = {f.name: f.read_bytes() for f in products_dir.iterdir()}
    written = usd.export(products, tmp_path)
    assert {f.name: f.read_bytes() for f in products_dir.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in written)
