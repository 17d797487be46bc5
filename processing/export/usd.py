"""USD export: the products as a UsdLux light rig, the scene camera and a ground shadow catcher.

Writes ``lightrig.usda`` (ASCII USD) and the dome's texture beside it. The stage (metres, +Y up,
default prim ``/World``) holds:

* ``/World/Lights/Environment``: a ``UsdLuxDomeLight`` textured by the residual environment
  (``radiance_residual.exr``: the map with the extracted lights taken out) in ``latlong`` format,
  rotated 180 degrees about +Y so that each texel lands on lightrig's direction for it (below).
  Products without a residual fall back to the full ``radiance.exr``; the distant lights are then
  authored invisible, since the dome already holds them.
* ``/World/Lights/Light_NN``: one ``UsdLuxDistantLight`` per extracted light (lights.json order,
  brightest first), emitting along minus the light's ``direction``, ``inputs:angle`` its full
  angular diameter, ``inputs:normalize`` on, so that ``intensity * color`` is its irradiance at
  normal incidence (``intensity`` the luminance, ``color`` the irradiance over it).
* ``/World/Camera``: the take's scene camera (maps.json ``scene_camera``) as a ``UsdGeomCamera``
  with ``/Render/Settings`` giving its resolution and pixel aspect ratio; absent for probe-only
  products (whose world has no absolute scale: its metres are nominal).
* ``/World/Ground``: a 20 m square at y = 0 marked ``lightrig:shadowCatcher = true``, with a grey
  UsdPreviewSurface (albedo 0.18) for renderers that are not told to catch shadows on it.

Conventions, from the UsdLux schema of usd-core 26.11 (``pxr/pluginfo/usdLux/resources/usdLux/
schema.usda``; the same text as openusd.org's DomeLight page):

* DomeLight latlong texture: the OpenEXR latitude-longitude map. Longitude runs from +pi at the
  left edge to -pi at the right, latitude from +pi/2 at the top to -pi/2 at the bottom; latitude 0,
  longitude 0 is +Z and longitude +pi/2 is +X, the top pole +Y (the dome's local frame, then its
  prim transform). Hydra Storm's lookup is the same with texel centres at (i + 0.5) / N
  (``u = (atan2(z, x) + pi/2) / 2pi``, ``v = acos(y) / pi``: OpenUSD's usdImaging/plugin/usdShaders/
  shaders/previewSurface.glslfx, ``projectToLatLong``). So the dome's local direction of image
  coordinate u is lightrig's rotated 180 degrees about +Y (lightrig puts -Z at u = 0.5, USD +Z),
  and the prim's ``rotateY = 180`` puts each texel on lightrig's direction. (The OpenEXR text puts
  the first and last texel *centres* on the seam: a tool doing that literally is off by at most
  half a texel near the seam.) Blender 5.0's USD importer turns this dome into the world Mapping
  rotation Z = -90 degrees that Cycles' own lookup calls for (tests/test_blender_world.py).
* DistantLight: light travels along the prim's local -Z. With ``normalize`` on, the luminance is
  divided by ``pi sin^2(theta_max)`` (theta_max half the angle; ``(2 - sin^2) pi`` past 90
  degrees, 1 for angle 0), which is the irradiance at normal incidence of a uniform disc of unit
  radiance: so ``intensity * 2^exposure * color`` is the normal-incidence irradiance, whatever the
  angle. Texture values and light intensities share lightrig's scene-linear units (a dome texel of
  value 1 emits a luminance of 1 with the dome's intensity 1, exposure 0).
* Camera: looks along local -Z, +Y up (OpenCV's x right, y down, z forward with y and z flipped);
  apertures and focal length in tenths of a scene unit (decimetres here: a 36 mm film back is
  0.36). Only their ratios set the projection.
"""
from __future__ import annotations

import logging
import math
import os
import shutil
from pathlib import Path

import numpy as np

from processing.errors import InputError
from processing.export.camera import KEYS, scene_camera
from processing.sphere.colour import luminance

log = logging.getLogger(__name__)

STAGE_NAME = "lightrig.usda"
FORMAT = "lightrig-usd"
VERSION = 1
FILM_BACK_M = 0.036  # horizontal aperture of the exported camera (a full-frame 36 mm film back)
FILM_UNIT_M = 0.1  # UsdGeomCamera's lens and film unit: a tenth of a scene unit (scene unit: 1 m)
CLIPPING_M = (0.01, 1000.0)
GROUND_HALF_SIZE_M = 10.0
GROUND_ALBEDO = 0.18  # the grey of lightrig's own renderer's ground
DOME_ROTATE_Y_DEG = 180.0  # UsdLux latlong frame -> lightrig's world (see the module docstring)
INSTALL = "pip install 'lightrig[usd]' (or pip install usd-core)"


def _pxr():
    """The pxr modules this export needs, or an InputError saying how to install them."""
    try:
        from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdRender, UsdShade
    except ImportError:
        raise InputError(f"USD export needs usd-core's pxr module: {INSTALL}") from None
    return Gf, Sdf, Usd, UsdGeom, UsdLux, UsdRender, UsdShade


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:  # another filesystem, or one without hard links
        shutil.copyfile(src, dst)


def _dome_texture(products) -> tuple[Path, bool]:
    """(the dome's source map, whether it is the residual without the extracted lights)."""
    residual = getattr(products, "residual_path", None)
    if residual is not None:
        return Path(residual), True
    if products.radiance_path is None:
        raise InputError(f"{products.root}: the products have no radiance map (maps.json 'radiance') to light a dome with")
    return Path(products.radiance_path), False


def light_angles_deg(direction) -> tuple[float, float]:
    """(rotate X, rotate Y) in degrees turning local +Z to ``direction`` (a unit vector).

    ``rotateXYZ = (-elevation, azimuth, 0)``: rotating +Z by -elevation about X lifts it to
    ``(0, sin e, cos e)``, then the azimuth ``atan2(x, z)`` about Y swings it round to ``direction``.
    Local -Z, the DistantLight's emission, then points along ``-direction``.
    """
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    elevation = math.degrees(math.asin(max(-1.0, min(1.0, float(d[1])))))
    azimuth = math.degrees(math.atan2(float(d[0]), float(d[2])))
    return -elevation, azimuth


def light_intensity_colour(irradiance) -> tuple[float, tuple[float, float, float]]:
    """(intensity, colour) with ``intensity * colour == irradiance``: the intensity is the
    irradiance's BT.709 luminance (so it reads as illuminance in the scene's units), the colour has
    luminance 1 (lights.json's ``colour``)."""
    e = np.asarray(irradiance, dtype=np.float64)
    lum = float(luminance(e))
    if not lum > 0:
        return 0.0, (1.0, 1.0, 1.0)
    c = e / lum
    return lum, (float(c[0]), float(c[1]), float(c[2]))


def camera_apertures(fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> dict:
    """UsdGeomCamera lens and film values (tenths of a metre) reproducing OpenCV intrinsics.

    OpenCV puts pixel centres at integer coordinates, so the image spans ``[-0.5, width - 0.5]``.
    USD's film window is ``horizontalAperture`` wide, centred ``horizontalApertureOffset`` from the
    optical axis (+x right, +y up, at distance ``focalLength``). Matching ``u = fx x/z + cx`` and
    ``v = fy y/z + cy`` gives ``horizontalAperture = width focalLength / fx``, ``verticalAperture =
    height focalLength / fy``, ``horizontalApertureOffset = (width/2 - cx - 1/2) focalLength / fx``
    and ``verticalApertureOffset = (cy + 1/2 - height/2) focalLength / fy`` (+y up flips its sign).
    """
    h_ap = FILM_BACK_M / FILM_UNIT_M
    focal = h_ap * fx / width
    return {
        "focalLength": focal,
        "horizontalAperture": h_ap,
        "verticalAperture": height * focal / fy,
        "horizontalApertureOffset": (width / 2.0 - cx - 0.5) * focal / fx,
        "verticalApertureOffset": (cy + 0.5 - height / 2.0) * focal / fy,
    }


def _scene_camera(meta: dict) -> tuple[dict, np.ndarray] | None:
    """maps.json's ``scene_camera`` as (intrinsics, camera_to_world 4 x 4), or None with a warning
    where it is absent or lacks intrinsics (the stage then has no camera)."""
    cam = meta.get("scene_camera")
    intr = cam.get("intrinsics") if isinstance(cam, dict) else None
    if cam and (not isinstance(intr, dict) or any(k not in intr for k in KEYS)):
        log.warning("maps.json scene_camera lacks one of %s: the USD stage has no camera", ", ".join(KEYS))
        return None
    return scene_camera(meta)


def _set_stage_metadata(stage, UsdGeom, world, dome_source: str, dome_is_residual: bool) -> None:
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    stage.SetDefaultPrim(world)
    stage.GetRootLayer().customLayerData = {"lightrig": {
        "format": FORMAT,
        "version": VERSION,
        "world": "right-handed, +Y up, -Z forward, metres",
        "dome_texture": dome_source,
        "dome_contains_lights": not dome_is_residual,
    }}


def _define_dome(stage, Sdf, UsdGeom, UsdLux, path: str, texture_name: str) -> None:
    dome = UsdLux.DomeLight.Define(stage, path)
    dome.CreateTextureFileAttr(Sdf.AssetPath(f"./{texture_name}"))
    dome.CreateTextureFormatAttr(UsdLux.Tokens.latlong)
    dome.CreateIntensityAttr(1.0)
    dome.CreateExposureAttr(0.0)
    dome.CreateGuideRadiusAttr(1000.0)  # 1 km in metres
    UsdGeom.Xformable(dome).AddRotateYOp(UsdGeom.XformOp.PrecisionDouble).Set(DOME_ROTATE_Y_DEG)
    dome.GetPrim().SetDocumentation(
        "lightrig environment: UsdLux latlong (OpenEXR) texture; rotateY 180 maps its frame onto lightrig's "
        "(-Z forward at the image centre)")


def _define_light(stage, Gf, Sdf, UsdGeom, UsdLux, path: str, light, visible: bool) -> None:
    lt = UsdLux.DistantLight.Define(stage, path)
    intensity, colour = light_intensity_colour(light.irradiance)
    lt.CreateIntensityAttr(intensity)
    lt.CreateColorAttr(Gf.Vec3f(*colour))
    lt.CreateExposureAttr(0.0)
    lt.CreateNormalizeAttr(True)  # intensity x colour is then the normal-incidence irradiance
    lt.CreateAngleAttr(2.0 * float(light.angular_radius_deg))
    rx, ry = light_angles_deg(light.direction)
    UsdGeom.Xformable(lt).AddRotateXYZOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(rx, ry, 0.0))
    if not visible:
        lt.CreateVisibilityAttr(UsdGeom.Tokens.invisible)
    prim = lt.GetPrim()
    prim.SetDocumentation(
        "lightrig extracted light: emits along -direction; intensity x color = irradiance at normal incidence (normalize on)"
        + ("" if visible else "; invisible because the dome's texture already contains it"))
    # lights.json's values, for tools (and checks) that read them back without decomposing the transform
    for name, v in (("lightrig:direction", light.direction), ("lightrig:irradiance", light.irradiance)):
        prim.CreateAttribute(name, Sdf.ValueTypeNames.Double3, custom=True).Set(Gf.Vec3d(*(float(c) for c in v)))
    prim.CreateAttribute("lightrig:solidAngle", Sdf.ValueTypeNames.Double, custom=True).Set(float(light.solid_angle))


def _define_camera(stage, Gf, Sdf, UsdGeom, UsdRender, path: str, intr: dict, cam_to_world: np.ndarray) -> None:
    cam = UsdGeom.Camera.Define(stage, path)
    cam.CreateProjectionAttr(UsdGeom.Tokens.perspective)
    for name, value in camera_apertures(intr["fx"], intr["fy"], intr["cx"], intr["cy"], intr["width"], intr["height"]).items():
        cam.GetPrim().GetAttribute(name).Set(float(value))
    cam.CreateClippingRangeAttr(Gf.Vec2f(*CLIPPING_M))
    cam.CreateFStopAttr(0.0)  # no depth of field: the take gives no focus distance
    # OpenCV camera axes (y down, z forward) -> USD's (y up, looking along -z); USD matrices act on row vectors.
    m = cam_to_world @ np.diag([1.0, -1.0, -1.0, 1.0])
    UsdGeom.Xformable(cam).AddTransformOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Matrix4d(*m.T.flatten().tolist()))
    cam.GetPrim().SetDocumentation("lightrig scene camera (maps.json scene_camera): OpenCV intrinsics as USD film values")
    width, height = int(round(intr["width"])), int(round(intr["height"]))
    settings = UsdRender.Settings.Define(stage, "/Render/Settings")
    settings.CreateResolutionAttr(Gf.Vec2i(width, height))
    settings.CreatePixelAspectRatioAttr(float(intr["fy"] / intr["fx"]))  # a pixel's width over its height
    settings.CreateCameraRel().SetTargets([Sdf.Path(path)])
    stage.SetMetadata("renderSettingsPrimPath", "/Render/Settings")


def _set_exposure(stage, UsdGeom, path: str, exposure_scale: float | None) -> None:
    """The scene camera's exposure (display-linear value per unit scene radiance) as USD's
    ``exposure`` (log2 of the linear scale, the other exposure controls at their unit defaults)."""
    if exposure_scale is None or not exposure_scale > 0:
        return
    UsdGeom.Camera.Get(stage, path).CreateExposureAttr(float(math.log2(exposure_scale)))


def _define_ground(stage, Gf, Sdf, UsdGeom, UsdShade, path: str) -> None:
    s = GROUND_HALF_SIZE_M
    mesh = UsdGeom.Mesh.Define(stage, path)
    # counter-clockwise seen from above: the face's normal is +Y (USD's right-handed orientation)
    mesh.CreatePointsAttr([Gf.Vec3f(-s, 0, -s), Gf.Vec3f(-s, 0, s), Gf.Vec3f(s, 0, s), Gf.Vec3f(s, 0, -s)])
    mesh.CreateFaceVertexCountsAttr([4])
    mesh.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    mesh.CreateNormalsAttr([Gf.Vec3f(0, 1, 0)])
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.constant)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateExtentAttr([Gf.Vec3f(-s, 0, -s), Gf.Vec3f(s, 0, s)])
    prim = mesh.GetPrim()
    prim.CreateAttribute("lightrig:shadowCatcher", Sdf.ValueTypeNames.Bool, custom=True).Set(True)
    prim.SetDocumentation("lightrig ground (y = 0): a shadow catcher; make it one in your renderer (docs/interop.md)")
    mat = UsdShade.Material.Define(stage, "/World/Looks/Ground")
    shader = UsdShade.Shader.Define(stage, "/World/Looks/Ground/PreviewSurface")
    shader.CreateIdAttr("UsdPreviewSurface")
    shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(GROUND_ALBEDO, GROUND_ALBEDO, GROUND_ALBEDO))
    shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(1.0)
    shader.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0)
    mat.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(prim).Bind(mat)


def export(products, out_dir: Path) -> list[Path]:
    """Write ``lightrig.usda`` and the dome's texture into ``out_dir``.

    Parameters
    ----------
    products : processing.bake.baker.Products
        Loaded products (``load_products``): the radiance (or residual) map's path, the lights,
        maps.json (``meta``: ``scene_camera``) and the scene exposure.
    out_dir : pathlib.Path
        An existing, empty directory.

    Returns
    -------
    list of pathlib.Path
        The stage, then the texture.

    Raises
    ------
    InputError
        usd-core is not installed, the products have no radiance map, or the scene camera is
        malformed.
    """
    Gf, Sdf, Usd, UsdGeom, UsdLux, UsdRender, UsdShade = _pxr()
    out_dir = Path(out_dir)
    src, is_residual = _dome_texture(products)
    camera = _scene_camera(products.meta or {})
    if not is_residual and products.lights:
        log.warning("%s: no residual map; the dome carries the full radiance and the %d distant lights are authored "
                    "invisible (else they would count twice)", products.root, len(products.lights))
    texture = out_dir / src.name
    _link_or_copy(src, texture)
    stage_path = out_dir / STAGE_NAME
    stage = Usd.Stage.CreateNew(str(stage_path))
    world = UsdGeom.Xform.Define(stage, "/World").GetPrim()
    _set_stage_metadata(stage, UsdGeom, world, src.name, is_residual)
    UsdGeom.Scope.Define(stage, "/World/Lights")
    _define_dome(stage, Sdf, UsdGeom, UsdLux, "/World/Lights/Environment", texture.name)
    for i, light in enumerate(products.lights):
        _define_light(stage, Gf, Sdf, UsdGeom, UsdLux, f"/World/Lights/Light_{i:02d}", light, visible=is_residual)
    if camera is not None:
        _define_camera(stage, Gf, Sdf, UsdGeom, UsdRender, "/World/Camera", *camera)
        _set_exposure(stage, UsdGeom, "/World/Camera", products.exposure_scale)
    _define_ground(stage, Gf, Sdf, UsdGeom, UsdShade, "/World/Ground")
    stage.GetRootLayer().Save()
    return [stage_path, texture]
