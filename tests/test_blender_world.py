"""Lightrig's maps in Blender: Cycles renders a white Lambertian sphere lit by a products map, and
the sphere is lit from where lightrig's own lights.json says the light is.

Three routes are held to that truth:

* the world node setup docs/interop.md gives for Blender (Texture Coordinate "Generated" ->
  Mapping (Point, rotation Z = -90 degrees) -> Environment Texture (radiance.exr, equirectangular)
  -> Background), with lightrig's +Y up / -Z forward world taken to Blender's +Z up / +Y forward
  by the usual Y-up to Z-up turn (+90 degrees about X: lightrig (x, y, z) is Blender (x, -z, y));
* the same world on the residual map plus the documented Sun lamp per light (``sun_lamp``), which
  must shade the sphere as the full map does (direction and strength);
* the USD export (processing.export.usd) read by Blender's own USD importer, which converts the
  Y-up stage, the DomeLight and the DistantLights its own way.

Derivation of the Mapping rotation, from Cycles' equirectangular lookup (intern/cycles kernel,
``direction_to_equirectangular``: ``u = 0.5 - atan2(b.y, b.x) / 2pi``, ``v = 1 - acos(b.z) / pi``,
v = 1 the image's top row) and lightrig's (``u = 0.5 + atan2(x, -z) / 2pi``, ``v = acos(y) / pi``
from the top): the texel for lightrig direction d is where Cycles looks up ``M d = (-d.z, -d.x,
d.y)``. Shown at Blender direction ``C d = (d.x, -d.z, d.y)``, the lookup vector must be
``M C^-1 b = (b.y, -b.x, b.z)``: a rotation of -90 degrees about Z.

Blender runs in a subprocess (its ``bpy`` module keeps global state and brings its own libraries).
The test is skipped where ``bpy`` is not installed (``pip install bpy``: cp311 wheels, ~300 MB).
"""
from __future__ import annotations

import importlib.util
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from processing.formats.image_files import read_exr
from processing.formats.products import load_products, write_products
from processing.pipeline import bake_env
from processing.sphere import envmap, equirect
from processing.sphere.colour import LUMA

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(importlib.util.find_spec("bpy") is None,
                                 reason="bpy (Blender as a Python module) is not installed: pip install bpy")]

H = 64
SIZE = 96  # rendered image, square
LENS_MM, SENSOR_MM = 50.0, 36.0
EYE = np.array([0.0, 0.0, 4.0])  # lightrig: the camera on +Z looking along -Z (lightrig forward), +Y up
SUNS = {"upper_right": (0.6, 0.5, 0.62), "lower_left": (-0.5, -0.3, 0.8)}
WORLD_ROTATION_DEG = [0.0, 0.0, -90.0]  # the Mapping node of docs/interop.md (Point, Euler XYZ)

BLENDER_SCRIPT = r'''
import json, math, sys
import bpy


def world_nodes(world, job):
    nt = world.node_tree
    nt.nodes.clear()
    coords = nt.nodes.new("ShaderNodeTexCoord")
    mapping = nt.nodes.new("ShaderNodeMapping")
    mapping.vector_type = "POINT"
    mapping.inputs["Rotation"].default_value = tuple(math.radians(a) for a in job["rotation_deg"])
    env = nt.nodes.new("ShaderNodeTexEnvironment")
    env.projection = "EQUIRECTANGULAR"
    env.image = bpy.data.images.load(job["radiance"])
    background = nt.nodes.new("ShaderNodeBackground")
    output = nt.nodes.new("ShaderNodeOutputWorld")
    nt.links.new(coords.outputs["Generated"], mapping.inputs["Vector"])
    nt.links.new(mapping.outputs["Vector"], env.inputs["Vector"])
    nt.links.new(env.outputs["Color"], background.inputs["Color"])
    nt.links.new(background.outputs["Background"], output.inputs["Surface"])
    for i, sun in enumerate(job.get("suns", [])):
        lamp = bpy.data.lights.new(f"sun{i}", "SUN")
        lamp.energy, lamp.color, lamp.angle = sun["strength"], sun["color"], math.radians(sun["angle_deg"])
        ob = bpy.data.objects.new(f"sun{i}", lamp)
        ob.rotation_euler = tuple(math.radians(a) for a in sun["rotation_deg"])
        bpy.context.scene.collection.objects.link(ob)


def usd_import(scene, world, job):
    bpy.ops.wm.usd_import(filepath=job["stage"])
    for ob in [o for o in scene.objects if o.type in ("MESH", "CAMERA")]:  # the ground would cut the sphere
        bpy.data.objects.remove(ob)
    return {"suns": [[ob.name, ob.data.energy, ob.data.angle] for ob in scene.objects if ob.type == "LIGHT"],
            "mapping_deg": [[math.degrees(a) for a in n.inputs["Rotation"].default_value]
                            for n in world.node_tree.nodes if n.bl_idname == "ShaderNodeMapping"]}


def white_sphere():
    bpy.ops.mesh.primitive_uv_sphere_add(segments=96, ring_count=48, radius=1.0, location=(0, 0, 0))
    sphere = bpy.context.active_object
    bpy.ops.object.shade_smooth()
    mat = bpy.data.materials.new("white")
    mat.use_nodes = True
    mat.node_tree.nodes.clear()
    diffuse = mat.node_tree.nodes.new("ShaderNodeBsdfDiffuse")
    diffuse.inputs["Color"].default_value = (0.8, 0.8, 0.8, 1.0)
    diffuse.inputs["Roughness"].default_value = 0.0  # Lambertian
    out = mat.node_tree.nodes.new("ShaderNodeOutputMaterial")
    mat.node_tree.links.new(diffuse.outputs["BSDF"], out.inputs["Surface"])
    sphere.data.materials.append(mat)


def camera(scene, job):
    cam = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
    scene.collection.objects.link(cam)
    scene.camera = cam
    cam.location = job["eye_blender"]
    cam.rotation_euler = (math.pi / 2, 0.0, 0.0)  # looks along Blender +Y (lightrig -Z), Blender +Z up
    cam.data.lens = job["lens_mm"]
    cam.data.sensor_fit = "HORIZONTAL"
    cam.data.sensor_width = job["sensor_mm"]


reports = {}
for job in json.loads(sys.argv[-1]):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = job["samples"]
    scene.cycles.use_denoising = False
    scene.cycles.seed = 1
    scene.render.resolution_x = scene.render.resolution_y = job["size"]
    scene.render.resolution_percentage = 100
    scene.view_settings.view_transform = "Standard"
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    world = bpy.data.worlds.new("lightrig")
    scene.world = world  # the USD importer fills the scene's world, if it has one
    world.use_nodes = True
    if job["mode"] == "world":
        world_nodes(world, job)
    else:
        reports[job["out"]] = usd_import(scene, world, job)
    white_sphere()
    camera(scene, job)
    scene.render.filepath = job["out"]
    bpy.ops.render.render(write_still=True)
print("LIGHTRIG_REPORTS " + json.dumps(reports))
'''


def lightrig_to_blender(v) -> list[float]:
    """Y-up to Z-up: lightrig (x, y, z) is Blender (x, -z, y) (a +90 degree turn about X)."""
    x, y, z = (float(c) for c in v)
    return [x, -z, y]


def render_all(jobs: dict[str, dict], tmp) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
    """Render every job in one Blender process (its start-up is most of a small render's time):
    name -> (image, what the USD importer made, for the USD jobs)."""
    base = {"samples": 32, "size": SIZE, "lens_mm": LENS_MM, "sensor_mm": SENSOR_MM, "eye_blender": lightrig_to_blender(EYE)}
    full = [{**base, **job, "out": str(tmp / f"{name}.exr")} for name, job in jobs.items()]
    script = tmp / "blender_jobs.py"
    script.write_text(BLENDER_SCRIPT)
    run = subprocess.run([sys.executable, str(script), json.dumps(full)], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    reports = {}
    for line in run.stdout.splitlines():
        if line.startswith("LIGHTRIG_REPORTS "):
            reports = json.loads(line.split(" ", 1)[1])
    images = {name: read_exr(job["out"]) for name, job in zip(jobs, full)}
    return images, {name: reports.get(job["out"], {}) for name, job in zip(jobs, full)}


def lit_direction(img: np.ndarray) -> np.ndarray:
    """The direction (lightrig world) that lights the rendered unit sphere (``shading_fit``'s)."""
    w = shading_fit(img)
    return w / np.linalg.norm(w)


def shading_fit(img: np.ndarray) -> np.ndarray:
    """``k s``: the light's direction (lightrig world) scaled by its shading slope, from the sphere.

    Each pixel's ray from the pinhole camera (lightrig axes, pixel centres at i + 0.5) meets the
    sphere at normal n; a Lambertian sphere under a dominant small light has ``L = k n.s + b``
    where lit (a dim smooth sky adds a nearly linear term), so a least-squares fit over the well
    lit pixels gives ``s`` even where the lit cap runs past the silhouette."""
    size = img.shape[0]
    f = (size / 2) / (SENSOR_MM / 2 / LENS_MM)
    r, c = np.mgrid[0:size, 0:size]
    d = np.stack([(c + 0.5 - size / 2) / f, (size / 2 - r - 0.5) / f, -np.ones((size, size))], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    b = d @ EYE
    disc = b * b - (EYE @ EYE - 1.0)
    hit = disc > 0.02  # away from the silhouette, where pixels mix sphere and sky
    n = EYE + (-b - np.sqrt(np.maximum(disc, 0)))[..., None] * d
    lum = img[..., :3] @ LUMA.astype(np.float32)
    lit = hit & (lum > 0.35 * lum[hit].max())
    a = np.column_stack([n[lit], np.ones(lit.sum())])
    return np.linalg.lstsq(a, lum[lit], rcond=None)[0][:3]


def angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return math.degrees(math.acos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


def sun_lamp(light) -> dict:
    """The Blender Sun lamp of docs/interop.md for a lightrig light.

    A Sun emits along its local -Z, so its +Z must point at the light: Blender direction ``C d =
    (d.x, -d.z, d.y)``. Euler XYZ (``Rz Ry Rx``) with ``Rx = acos(d.y)`` tips +Z from Blender's
    zenith to the light's zenith angle, and ``Rz = atan2(d.x, d.z)`` swings it round to
    ``(sin Rz sin Rx, -cos Rz sin Rx, cos Rx)``. Strength is irradiance (W/m^2 in Blender's units:
    lightrig's scene units), so Strength x Color = lights.json's irradiance; Angle is the full
    angular diameter."""
    d = np.asarray(light.direction, float)
    e = np.asarray(light.irradiance, float)
    return {"rotation_deg": [math.degrees(math.acos(np.clip(d[1], -1, 1))), 0.0, math.degrees(math.atan2(d[0], d[2]))],
            "strength": float(e.max()), "color": (e / e.max()).tolist(), "angle_deg": 2 * light.angular_radius_deg}


def bake_sun(root, sun) -> object:
    """Products of a dim sky with one small bright sun towards ``sun`` (lightrig world)."""
    s = np.asarray(sun, float) / np.linalg.norm(sun)
    d = equirect.directions(H)
    ang = np.degrees(np.arccos(np.clip(d @ s, -1, 1)))[..., None]
    img = (0.3 + 0.05 * d[..., 1:2]) * np.array([0.6, 0.8, 1.0]) + np.where(ang < 4, 3000.0 * np.exp(-(ang / 2) ** 2), 0.0)
    write_products(bake_env(envmap.from_array(img.astype(np.float32), "sun")), root)
    return load_products(root)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Products for each sun, the USD export of the first (with its residual, and as products from
    before the residual map), and their renders: the documented world nodes, the world nodes with
    the rotation left out, and Blender's import of each stage."""
    from processing.export import usd

    pytest.importorskip("pxr", reason="usd-core is a dev dependency: pip install -e '.[dev]'")
    tmp = tmp_path_factory.mktemp("blender")
    products = {name: bake_sun(tmp / name, sun) for name, sun in SUNS.items()}
    assert all(len(p.lights) == 1 for p in products.values())
    jobs = {f"world_{name}": {"mode": "world", "radiance": str(p.radiance_path), "rotation_deg": WORLD_ROTATION_DEG}
            for name, p in products.items()}
    first = products["upper_right"]
    jobs["residual_and_sun"] = {"mode": "world", "radiance": str(first.residual_path), "rotation_deg": WORLD_ROTATION_DEG,
                                "suns": [sun_lamp(L) for L in first.lights]}
    jobs["unrotated"] = {"mode": "world", "radiance": str(first.radiance_path), "rotation_deg": [0.0, 0.0, 0.0]}
    for variant in ("usd_residual", "usd_full"):
        p = load_products(first.root)
        if variant == "usd_full":
            p.residual_path = None  # the dome carries the sun; the distant light is authored invisible
        (tmp / variant).mkdir()
        usd.export(p, tmp / variant)
        jobs[variant] = {"mode": "usd", "stage": str(tmp / variant / "lightrig.usda")}
    images, reports = render_all(jobs, tmp)
    return products, images, reports


@pytest.mark.parametrize("sun", sorted(SUNS))
def test_documented_world_nodes_light_the_sphere_from_lightrigs_light(scenes, sun):
    products, images, _ = scenes
    assert angle_deg(lit_direction(images[f"world_{sun}"]), products[sun].lights[0].direction) < 4.0


def test_documented_sun_lamp_over_the_residual_matches_the_full_map(scenes):
    """The residual on the world plus the documented Sun lamp light the sphere as the full map
    does: from the same direction, with the same strength (the fitted shading slope)."""
    products, images, _ = scenes
    full, split = shading_fit(images["world_upper_right"]), shading_fit(images["residual_and_sun"])
    assert angle_deg(split, products["upper_right"].lights[0].direction) < 4.0
    assert angle_deg(split, full) < 3.0
    assert np.linalg.norm(split) == pytest.approx(np.linalg.norm(full), rel=0.05)


def test_wrong_world_rotation_is_seen(scenes):
    """The check can tell: with the Mapping's rotation left at 0 the sphere is lit from elsewhere."""
    products, images, _ = scenes
    assert angle_deg(lit_direction(images["unrotated"]), products["upper_right"].lights[0].direction) > 30.0


def test_blender_usd_import_of_the_dome_agrees_with_the_documented_rotation(scenes):
    """Without the residual the dome carries the sun (the distant light is invisible, so Blender
    skips it): Blender's own importer turns the DomeLight into the documented Mapping rotation,
    and the sphere is lit from lightrig's light."""
    products, images, reports = scenes
    report = reports["usd_full"]
    assert report["suns"] == [] and len(report["mapping_deg"]) == 1, report
    np.testing.assert_allclose(report["mapping_deg"][0], WORLD_ROTATION_DEG, atol=1e-4)
    assert angle_deg(lit_direction(images["usd_full"]), products["upper_right"].lights[0].direction) < 4.0


def test_blender_usd_import_of_the_distant_light_points_it_like_lightrig(scenes):
    """With the residual on the dome the sun is the DistantLight: Blender's Sun lamp lights the
    sphere from lightrig's direction. (Blender 5.0's importer sets the lamp's strength to 4 x the
    intensity and its angle to 2 x inputs:angle, its own conversion: docs/interop.md.)"""
    products, images, reports = scenes
    assert len(reports["usd_residual"]["suns"]) == 1, reports["usd_residual"]
    assert angle_deg(lit_direction(images["usd_residual"]), products["upper_right"].lights[0].direction) < 4.0
