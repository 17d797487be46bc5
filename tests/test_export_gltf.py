"""glTF export (issue #16): the Khronos glTF-Validator on every kind of products, and each part of
the file read back against an independent truth: the EXT_lights_image_based SH as functions on
the sphere, the cube faces decoded by the spec's RGBD formula and located by the documented face
convention (bright spots on known faces), the residual's prefilter against a brute-force sum, the
directional lights and the camera against lights.json and the take's scene camera."""
from __future__ import annotations

import json
import shutil
import statistics
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from processing.bake import reference
from processing.bake.baker import BakeOptions, bake
from processing.errors import InputError
from processing.export import gltf
from processing.formats import image_files
from processing.formats.products import load_products, write_products
from processing.pipeline import bake_env
from processing.sphere import cubemap, envmap, equirect

NODE_DIR = Path(__file__).parent / "node"
VALIDATOR_JS = NODE_DIR / "validate_gltf.cjs"
FACES = ("px", "nx", "py", "ny", "pz", "nz")
REC709 = np.array([0.2126, 0.7152, 0.0722])
SUN = np.array([0.45, 0.6, -0.66]) / np.linalg.norm([0.45, 0.6, -0.66])
SPOT_RED = np.array([0.3, 0.2, 0.9]) / np.linalg.norm([0.3, 0.2, 0.9])  # behind lightrig's forward (world +Z)
SPOT_GREEN = np.array([0.9, 0.3, -0.2]) / np.linalg.norm([0.9, 0.3, -0.2])  # right, a little up


def sky(h: int) -> np.ndarray:
    d = equirect.directions(h)
    return np.maximum(np.stack([0.4 + 0.3 * d[..., 1], 0.5 + 0.35 * d[..., 1], 0.8 + 0.4 * d[..., 1]], -1), 0.05)


def disc(h: int, centre, radius_deg: float) -> np.ndarray:
    return (equirect.directions(h) @ centre) > np.cos(np.radians(radius_deg))


# ------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def sun_dir(tmp_path_factory) -> Path:
    """A sky with a small sun: lights extracted, a residual written (the residual IBL path)."""
    img = sky(128) + disc(128, SUN, 2.5)[..., None] * np.array([1.0, 0.95, 0.85]) * 4000.0
    return write_products(bake_env(envmap.from_array(img.astype(np.float32), "sun")), tmp_path_factory.mktemp("sun") / "p")


@pytest.fixture(scope="module")
def spot_dir(tmp_path_factory) -> Path:
    """A sky with a red and a green spot, baked without lights (the products' own levels and SH)."""
    img = sky(64) + disc(64, SPOT_RED, 4.0)[..., None] * np.array([40.0, 0.0, 0.0]) \
        + disc(64, SPOT_GREEN, 4.0)[..., None] * np.array([0.0, 40.0, 0.0])
    p = bake(envmap.from_array(img.astype(np.float32), "spots"), BakeOptions(extract_lights=False))  # no planner: no lights
    assert not p.lights
    return write_products(p, tmp_path_factory.mktemp("spots") / "p")


@pytest.fixture(scope="module")
def old_dir(sun_dir, tmp_path_factory) -> Path:
    """The sun products as written before residual maps existed: lights, but no residual."""
    dst = tmp_path_factory.mktemp("old") / "p"
    shutil.copytree(sun_dir, dst)
    maps = json.loads((dst / "maps.json").read_text())
    del maps["radiance_residual"]
    (dst / "maps.json").write_text(json.dumps(maps))
    (dst / "radiance_residual.exr").unlink()
    return dst


@pytest.fixture(scope="module")
def take_dir(tmp_path_factory) -> Path:
    """Products of a simulated take: they carry the scene camera."""
    from rig.capture.record import record_sim_take
    from rig.cli.main import main

    root = tmp_path_factory.mktemp("take")
    record_sim_take(root / "take", seed=3, probe_size=64, scene_size=(48, 32))
    assert main(["process", str(root / "take"), "--out", str(root / "p")]) == 0
    return root / "p"


def export_dir(products_dir: Path, tmp_path: Path, products=None) -> tuple[Path, dict]:
    out = tmp_path / "gltf"
    out.mkdir(parents=True)
    files = gltf.export(products if products is not None else load_products(products_dir), out)
    assert sorted(f.name for f in files) == sorted(f.name for f in out.iterdir())
    return out, json.loads((out / gltf.GLTF_NAME).read_text())


# ------------------------------------------------------------------------------ independent readers
def validate(path: Path) -> dict:
    """The Khronos glTF-Validator's report (node, tests/node/validate_gltf.cjs)."""
    if shutil.which("node") is None:
        pytest.fail("node is not installed: run `make test` (its set-up installs Node.js and the test readers)")
    if not (NODE_DIR / "node_modules" / "gltf-validator").is_dir():
        pytest.fail("tests/node/node_modules/gltf-validator is missing: run `make test` (npm ci --prefix tests/node)")
    run = subprocess.run(["node", str(VALIDATOR_JS), str(path)], cwd=NODE_DIR, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout)


def decode_rgbd(path: Path) -> np.ndarray:
    """The spec's RGBD (Babylon.js fromRGBD): rgb^2.2 / alpha, from an 8-bit RGBA PNG read by Pillow."""
    with Image.open(path) as im:
        assert im.mode == "RGBA", f"{path.name}: {im.mode}"
        q = np.asarray(im, dtype=np.float64) / 255.0
    return q[..., :3] ** 2.2 / q[..., 3:]


def rgbd_bound(path: Path) -> np.ndarray:
    """Half an 8-bit code of the gamma-2.2 value, as a decoded-value error bound per channel."""
    with Image.open(path) as im:
        q = np.asarray(im, dtype=np.float64)
    lo, hi = np.maximum(q[..., :3] - 0.5, 0.0) / 255.0, np.minimum(q[..., :3] + 0.5, 255.0) / 255.0
    g = q[..., :3] / 255.0
    return np.maximum(hi ** 2.2 - g ** 2.2, g ** 2.2 - lo ** 2.2) / (q[..., 3:] / 255.0)


def documented_directions(n: int) -> np.ndarray:
    """World directions (6, n, n, 3) of the exported texels, written out from the documented
    convention: PNG row r, column c -> s = (2c+1)/n - 1, t = 1 - (2r+1)/n; the OpenGL table
    (+X: sc = -rz, tc = -ry; -X: sc = rz, tc = -ry; +Y: sc = rx, tc = rz; -Y: sc = rx, tc = -rz;
    +Z: sc = rx, tc = -ry; -Z: sc = -rx, tc = -ry) gives the cube direction; world = (x, y, -z)."""
    k = (2.0 * np.arange(n) + 1.0) / n - 1.0
    s, t = np.meshgrid(k, -k)
    one = np.ones_like(s)
    table = [(one, -t, -s), (-one, -t, s), (s, one, t), (s, -one, -t), (s, -t, one), (-s, -t, -one)]
    c = np.stack([np.stack(f, -1) for f in table])
    c /= np.linalg.norm(c, axis=-1, keepdims=True)
    return c * np.array([1.0, 1.0, -1.0])


def expected_faces(img: np.ndarray, n: int) -> np.ndarray:
    """The map resampled to the documented texels: lightrig's OpenGL-table cube (from_equirect),
    each exported texel looked up where its documented direction falls (it must hit a texel centre)."""
    gl = cubemap.from_equirect(img, n, gltf.supersample(img.shape[0], n))
    d = documented_directions(n)
    face, s, t = cubemap.face_and_coords(d)
    j = np.rint((s + 1.0) * 0.5 * n - 0.5).astype(int)
    i = np.rint((t + 1.0) * 0.5 * n - 0.5).astype(int)
    np.testing.assert_allclose(cubemap.directions(n)[face, i, j], d, atol=1e-9)  # a permutation of texel centres
    return gl[face, i, j]


def babylon_basis(c: np.ndarray) -> np.ndarray:
    """Babylon.js's SH basis (sphericalPolynomial.ts: Condon-Shortley signs) at cube directions c."""
    x, y, z = c[..., 0], c[..., 1], c[..., 2]
    k0, k1, k2, k20, k22 = np.sqrt(1 / (4 * np.pi)), np.sqrt(3 / (4 * np.pi)), np.sqrt(15 / (4 * np.pi)), \
        np.sqrt(5 / (16 * np.pi)), np.sqrt(15 / (16 * np.pi))
    return np.stack([k0 + 0 * x, -k1 * y, k1 * z, -k1 * x, k2 * x * y, -k2 * y * z, k20 * (3 * z * z - 1),
                     -k2 * x * z, k22 * (x * x - y * y)], -1)


def lightrig_basis(d: np.ndarray) -> np.ndarray:
    """docs/conventions.md's basis: real, orthonormal, no phase, on world x, y, z."""
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    return np.stack([0.282095 + 0 * x, 0.488603 * y, 0.488603 * z, 0.488603 * x, 1.092548 * x * y, 1.092548 * y * z,
                     0.315392 * (3 * z * z - 1), 1.092548 * x * z, 0.546274 * (x * x - y * y)], -1)


def rotate(q, v) -> np.ndarray:
    """A glTF quaternion [x, y, z, w] applied to v."""
    x, y, z, w = q
    m = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    return m @ np.asarray(v, float)


def ibl(doc: dict) -> dict:
    return doc["extensions"]["EXT_lights_image_based"]["lights"][0]


def mip_faces(out: Path, doc: dict, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Decoded radiance (6, n, n, 3) of mip k (times intensity) and its error bound."""
    light = ibl(doc)
    paths = [out / doc["images"][i]["uri"] for i in light["specularImages"][k]]
    assert [p.stem for p in paths] == [f"ibl_m{k}_{f}" for f in FACES]
    scale = light["intensity"]
    return np.stack([decode_rgbd(p) for p in paths]) * scale, np.stack([rgbd_bound(p) for p in paths]) * scale


# ------------------------------------------------------------------------------ tests
@pytest.mark.parametrize("which", ["sun_dir", "spot_dir", "old_dir", "take_dir"])
def test_the_khronos_validator_reports_no_errors(which, request, tmp_path):
    out, doc = export_dir(request.getfixturevalue(which), tmp_path)
    report = validate(out / gltf.GLTF_NAME)
    issues = report["issues"]
    for m in issues["messages"]:
        if m["severity"] == 1:
            print(f"validator warning: {m['code']} at {m['pointer']}: {m['message']}")
    assert issues["numErrors"] == 0, [m for m in issues["messages"] if m["severity"] == 0]
    # the validator decoded every face as an 8-bit RGBA PNG of the mip's size
    sizes = {r["uri"]: r["image"] for r in report["info"]["resources"]}
    n0 = ibl(doc)["specularImageSize"]
    for k, row in enumerate(ibl(doc)["specularImages"]):
        for i in row:
            im = sizes[doc["images"][i]["uri"]]
            assert (im["width"], im["height"], im["format"], im["bits"]) == (n0 >> k, n0 >> k, "rgba", 8)
    assert report["info"]["hasDefaultScene"]


def test_rgbd_is_babylons_encoding_and_decodes_within_half_a_code():
    rng = np.random.default_rng(1)
    v = np.exp(rng.uniform(np.log(1e-4), np.log(255.0), (4000, 3)))
    v[::7, 1] = 0.0
    enc = gltf.rgbd_encode(v)
    # toRGBD written out: D = clamp(floor(max(255 / max(m, 1e-7), 1)) / 255, 0, 1), rgb = clamp((v D)^(1/2.2), 0, 1)
    m = np.maximum(v.max(axis=1, keepdims=True), 1e-7)
    d = np.clip(np.floor(np.maximum(255.0 / m, 1.0)) / 255.0, 0.0, 1.0)
    want = np.rint(np.concatenate([np.clip((v * d) ** (1 / 2.2), 0, 1), d], 1) * 255).astype(np.uint8)
    np.testing.assert_array_equal(enc, want)
    q = enc.astype(np.float64) / 255.0
    dec = q[:, :3] ** 2.2 / q[:, 3:]
    code = enc[:, :3].astype(np.float64)
    hi, lo = (np.minimum(code + 0.5, 255) / 255.0) ** 2.2, (np.maximum(code - 0.5, 0) / 255.0) ** 2.2
    step = np.maximum(hi - q[:, :3] ** 2.2, q[:, :3] ** 2.2 - lo) / q[:, 3:]
    assert (np.abs(dec - v) <= step * (1 + 1e-9)).all()
    big = v.max(axis=1) >= 1.0  # the D range: m D lies in (0.5, 1], half a code at 186 of 255 is 0.6 %
    assert (np.abs(dec - v)[big].max(axis=1) <= 0.006 * v[big].max(axis=1)).all()


def test_sh_coefficients_are_the_irradiance_in_the_extensions_basis(spot_dir, tmp_path):
    p = load_products(spot_dir)
    _, doc = export_dir(spot_dir, tmp_path)
    light = ibl(doc)
    got = np.array(light["irradianceCoefficients"]) * light["intensity"]
    a = np.array(json.loads((spot_dir / "sh.json").read_text())["irradiance_over_pi"])
    # the spec's scaling written out: E = pi * (E / pi); Babylon's phase on y, x, yz, xz; the mirror z -> -z
    np.testing.assert_allclose(got, np.pi * a * np.array([1, -1, -1, -1, 1, 1, 1, 1, 1])[:, None], rtol=1e-12, atol=1e-15)
    # as functions: Babylon's E(c) at cube directions c equals lightrig's pi * sum a Y(d) at d = (cx, cy, -cz)
    c = reference.fibonacci_sphere(500)
    np.testing.assert_allclose(babylon_basis(c) @ got, np.pi * lightrig_basis(c * [1, 1, -1]) @ a, rtol=1e-5, atol=1e-9)
    # and against the products' irradiance map (E / pi) projected numerically: SH9 of a smooth map
    irr = p.irradiance.astype(np.float64)
    dirs, sa = equirect.directions(irr.shape[0]), equirect.solid_angle(irr.shape[0])
    proj = np.einsum("hwk,hwc->kc", babylon_basis(dirs * [1, 1, -1]) * sa[..., None], np.pi * irr)
    assert np.abs(proj - got).max() <= 0.02 * got[0].max()


def test_residual_sh_plus_the_lights_is_the_whole_maps_irradiance(sun_dir, tmp_path):
    p = load_products(sun_dir)
    _, doc = export_dir(sun_dir, tmp_path)
    light = ibl(doc)
    assert light["extras"]["contains_extracted_lights"] is False
    got = np.array(light["irradianceCoefficients"]) * light["intensity"]
    res = image_files.read_exr(p.residual_path).astype(np.float64)
    h = res.shape[0]
    # radiance SH of the residual by a plain pixel sum, convolved with A_l = pi, 2 pi / 3, pi / 4
    dirs, sa = equirect.directions(h), equirect.solid_angle(h)
    lr = np.einsum("hwk,hwc->kc", babylon_basis(dirs * [1, 1, -1]) * sa[..., None], res)
    a_l = np.array([np.pi] + [2 * np.pi / 3] * 3 + [np.pi / 4] * 5)
    np.testing.assert_allclose(got, lr * a_l[:, None], rtol=1e-4, atol=1e-6 * np.abs(got).max())
    # the sun counted once: SH of the residual + the directional lights = the whole map's irradiance (brute force)
    n = reference.fibonacci_sphere(64)
    e_ibl = babylon_basis(n * [1, 1, -1]) @ got
    lights = doc["extensions"]["KHR_lights_punctual"]["lights"]
    nodes = [nd for nd in doc["nodes"] if "extensions" in nd]
    e_lights = sum(np.maximum(n @ -rotate(nd["rotation"], [0, 0, -1]), 0.0)[:, None]
                   * np.array(lights[nd["extensions"]["KHR_lights_punctual"]["light"]]["color"])
                   * lights[nd["extensions"]["KHR_lights_punctual"]["light"]]["intensity"] for nd in nodes)
    full = image_files.read_exr(p.radiance_path)
    assert reference.rel_rms(e_ibl + e_lights, reference.irradiance(full, n)) < 0.02


def test_directional_lights_point_where_lights_json_says(sun_dir, old_dir, tmp_path):
    listed = json.loads((sun_dir / "lights.json").read_text())["lights"]
    assert listed
    for products_dir, in_default in ((sun_dir, True), (old_dir, False)):
        _, doc = export_dir(products_dir, tmp_path / products_dir.parent.name)
        lights = doc["extensions"]["KHR_lights_punctual"]["lights"]
        assert "KHR_lights_punctual" in doc["extensionsUsed"] and "extensionsRequired" not in doc
        nodes = [i for i, nd in enumerate(doc["nodes"]) if "KHR_lights_punctual" in nd.get("extensions", {})]
        assert len(nodes) == len(listed) == len(lights)
        # only residual products light the default scene with them; else a second scene holds them
        assert all((i in doc["scenes"][doc["scene"]].get("nodes", [])) == in_default for i in nodes)
        if not in_default:
            assert doc["scenes"][1]["nodes"] == nodes and ibl(doc)["extras"]["contains_extracted_lights"] is True
        for i in nodes:
            nd = doc["nodes"][i]
            L = lights[nd["extensions"]["KHR_lights_punctual"]["light"]]
            # load_products sorts lights brightest first, as lights.json lists them
            want = listed[nd["extensions"]["KHR_lights_punctual"]["light"]]
            assert L["type"] == "directional"
            np.testing.assert_allclose(np.linalg.norm(nd["rotation"]), 1.0, atol=1e-12)
            travel = rotate(nd["rotation"], [0, 0, -1])
            np.testing.assert_allclose(travel, -np.array(want["direction"]) / np.linalg.norm(want["direction"]), atol=1e-9)
            rgb = np.array(L["color"]) * L["intensity"]
            np.testing.assert_allclose(rgb, want["irradiance"], rtol=1e-12)
            assert max(L["color"]) == pytest.approx(1.0)
            assert L["extras"]["illuminance_lux"] == pytest.approx(float(rgb @ REC709), rel=1e-12)


def test_light_rotation_handles_every_direction():
    rng = np.random.default_rng(5)
    dirs = np.vstack([rng.normal(size=(200, 3)), [[0, 0, 1], [0, 0, -1], [0, 1, 0], [1e-9, 0, -1]]])
    for d in dirs:
        d = d / np.linalg.norm(d)
        np.testing.assert_allclose(rotate(gltf.light_rotation(d), [0, 0, -1]), -d, atol=1e-9)


def test_faces_decode_to_the_products_levels_on_the_documented_texels(spot_dir, tmp_path):
    p = load_products(spot_dir)
    out, doc = export_dir(spot_dir, tmp_path)
    light = ibl(doc)
    levels = dict(p.specular)
    assert light["extras"]["mip_roughness"] == [r for r, _ in p.specular] == [0.0, 0.25, 0.5, 0.75, 1.0]
    n0 = light["specularImageSize"]
    assert n0 & (n0 - 1) == 0 and n0 >> (len(levels) - 1) >= 16
    for k, r in enumerate(light["extras"]["mip_roughness"]):
        got, bound = mip_faces(out, doc, k)
        want = expected_faces(levels[r], n0 >> k)
        assert (np.abs(got - want) <= bound + 1e-6 * light["intensity"]).all(), f"mip {k}"


def test_bright_spots_land_on_the_faces_the_convention_gives(spot_dir, tmp_path):
    out, doc = export_dir(spot_dir, tmp_path)
    faces, _ = mip_faces(out, doc, 0)
    n = faces.shape[1]
    texel = np.degrees(2.0 / n)
    dirs = documented_directions(n)
    for channel, spot, face, lower, left in ((0, SPOT_RED, "nz", None, None), (1, SPOT_GREEN, "px", True, True)):
        excess = faces[..., channel] - faces[..., 2]  # the sky is blue-heavy; the spot is not
        f, r, c = np.unravel_index(np.argmax(excess), excess.shape)
        assert reference.angle_deg(dirs[f, r, c], spot) < 5.0 + texel  # within the 4-degree disc
        # the spec's table by hand: the cube direction of world (x, y, z) is (x, y, -z); its major
        # axis names the face. Red (0.3, 0.2, 0.9) -> (0.3, 0.2, -0.9): -Z. Green (0.9, 0.3, -0.2)
        # -> (0.9, 0.3, 0.2): +X, at s = -cz / cx < 0 (left) and t = -cy / cx < 0, which the
        # flipped rows put in the lower half (t = 1 - (2r + 1) / n).
        assert FACES[f] == face
        if lower is not None:
            assert (r > n / 2) == lower and (c < n / 2) == left


def test_residual_levels_are_the_residual_prefiltered(sun_dir, tmp_path):
    p = load_products(sun_dir)
    out, doc = export_dir(sun_dir, tmp_path)
    light = ibl(doc)
    res = image_files.read_exr(p.residual_path)
    got0, bound0 = mip_faces(out, doc, 0)
    want0 = expected_faces(res, light["specularImageSize"])
    assert (np.abs(got0 - want0) <= bound0 + 1e-6 * light["intensity"]).all()
    assert got0.max() < 0.01 * 4000.0  # no sun in the image-based light
    # a rough mip against the split-sum definition summed over every residual pixel
    k = light["extras"]["mip_roughness"].index(0.5)
    got, _ = mip_faces(out, doc, k)
    n = got.shape[1]
    pick = np.random.default_rng(2).choice(6 * n * n, 60, replace=False)
    dirs = documented_directions(n).reshape(-1, 3)[pick]
    ref = reference.ggx_prefilter(res, dirs, 0.5)
    assert reference.rel_rms(got.reshape(-1, 3)[pick], ref) < 0.02


def test_uneven_roughness_levels_are_interpolated_to_even_mips(spot_dir, tmp_path):
    p = load_products(spot_dir)
    kept = [(r, img) for r, img in p.specular if r != 0.5]  # 0, 0.25, 0.75, 1 -> mips at 0, 1/3, 2/3, 1
    p.specular = kept
    out, doc = export_dir(spot_dir, tmp_path, products=p)
    light = ibl(doc)
    np.testing.assert_allclose(light["extras"]["mip_roughness"], [0, 1 / 3, 2 / 3, 1])
    got, bound = mip_faces(out, doc, 1)
    n = got.shape[1]
    w = (1 / 3 - 0.25) / (0.75 - 0.25)
    want = (1 - w) * expected_faces(kept[1][1], n) + w * expected_faces(kept[2][1], n)
    assert (np.abs(got - want) <= bound + 1e-5 * light["intensity"]).all()


def test_camera_is_the_takes_scene_camera(take_dir, tmp_path):
    p = load_products(take_dir)
    cam = p.meta["scene_camera"]
    intr, c2w = cam["intrinsics"], np.array(cam["camera_to_world"])
    _, doc = export_dir(take_dir, tmp_path)
    node = next(nd for nd in doc["nodes"] if "camera" in nd)
    assert node in [doc["nodes"][i] for i in doc["scenes"][doc["scene"]]["nodes"]]
    persp = doc["cameras"][node["camera"]]["perspective"]
    assert persp["yfov"] == pytest.approx(2 * np.arctan(intr["height"] / (2 * intr["fy"])), rel=1e-12)
    assert persp["aspectRatio"] == pytest.approx(intr["width"] / intr["height"], rel=1e-12)  # square pixels here
    assert 0 < persp["znear"] < persp["zfar"]
    np.testing.assert_allclose(node["translation"], c2w[:3, 3], atol=1e-12)
    # glTF's camera looks along its -Z with +Y up; OpenCV's along +z with y down
    np.testing.assert_allclose(rotate(node["rotation"], [0, 0, -1]), c2w[:3, :3] @ [0, 0, 1], atol=1e-9)
    np.testing.assert_allclose(rotate(node["rotation"], [0, 1, 0]), c2w[:3, :3] @ [0, -1, 0], atol=1e-9)
    np.testing.assert_allclose(rotate(node["rotation"], [1, 0, 0]), c2w[:3, :3] @ [1, 0, 0], atol=1e-9)
    assert "principal_point_offset_px" not in doc["cameras"][0]["extras"]  # the simulator's is centred


def test_an_off_centre_principal_point_is_noted_and_a_bad_pose_refused(take_dir, tmp_path):
    p = load_products(take_dir)
    p.meta = json.loads(json.dumps(p.meta))
    p.meta["scene_camera"]["intrinsics"]["cx"] += 3.0
    _, doc = export_dir(take_dir, tmp_path, products=p)
    assert doc["cameras"][0]["extras"]["principal_point_offset_px"] == pytest.approx([3.0, 0.0])
    m = np.array(p.meta["scene_camera"]["camera_to_world"])
    m[:3, :3] *= 2.0  # a scale, not a rotation
    p.meta["scene_camera"]["camera_to_world"] = m.tolist()
    (tmp_path / "bad").mkdir()
    with pytest.raises(InputError, match="rigid transform"):
        gltf.export(p, tmp_path / "bad")


def test_export_time(sun_dir, tmp_path):
    p = load_products(sun_dir)
    times = []
    for i in range(3):
        (tmp_path / str(i)).mkdir()
        t0 = time.perf_counter()
        gltf.export(p, tmp_path / str(i))
        times.append(time.perf_counter() - t0)
    print(f"glTF export of a 128-row products set: median {statistics.median(times):.3f} s over 3 runs")
    assert statistics.median(times) < 30.0


def test_missing_end_levels_come_from_the_radiance_and_irradiance_maps(spot_dir, tmp_path):
    p = load_products(spot_dir)
    p.specular = [(r, img) for r, img in p.specular if 0 < r < 1]  # 0.25, 0.5, 0.75 only
    p.sh_irradiance_over_pi = None  # no sh.json: the irradiance map (E / pi) is projected instead
    out, doc = export_dir(spot_dir, tmp_path, products=p)
    light = ibl(doc)
    assert light["extras"]["mip_roughness"] == [0.0, 0.25, 0.5, 0.75, 1.0]
    for k, want_map in ((0, image_files.read_exr(p.radiance_path)), (4, p.irradiance)):  # the mirror; GGX at 1 is E / pi
        got, bound = mip_faces(out, doc, k)
        assert (np.abs(got - expected_faces(want_map, got.shape[1])) <= bound + 1e-6 * light["intensity"]).all()
    got = np.array(light["irradianceCoefficients"]) * light["intensity"]
    a = np.array(json.loads((spot_dir / "sh.json").read_text())["irradiance_over_pi"])
    np.testing.assert_allclose(got, np.pi * a * np.array([1, -1, -1, -1, 1, 1, 1, 1, 1])[:, None], atol=0.01 * got[0].max())
