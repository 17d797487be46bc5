"""Issue #16: the ``cube`` (six-face and cross EXRs) and ``ktx2`` (KTX 2.0 cube maps) exports.

The KTX 2.0 files are read back with npm's ktx-parse under node (tests/node/read_ktx2.mjs); the
faces are checked against a resampling written here from the specifications: the OpenGL/Vulkan
major-axis table and KTX's left-handed cube frame (+Y up, +Z forward, +X right), which is
lightrig's world with z mirrored.
"""
from __future__ import annotations

import json
import math
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest

from processing.bake.baker import Products
from processing.errors import InputError
from processing.export import cube, ktx2
from processing.formats import image_files
from processing.formats.products import load_products, write_products
from processing.pipeline import bake_env
from processing.sphere import envmap, equirect

NODE_DIR = Path(__file__).parent / "node"
READER_JS = NODE_DIR / "read_ktx2.mjs"
FACES = ("px", "nx", "py", "ny", "pz", "nz")
SUN = np.array([0.45, 0.6, -0.66]) / np.linalg.norm([0.45, 0.6, -0.66])


# ------------------------------------------------------------------------------ the reference
def table(face: int, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Cube-frame direction of face coordinates (s, t): the OpenGL/Vulkan major-axis table, t = -1 the top row."""
    one = np.ones_like(s)
    x, y, z = [(one, -t, -s), (-one, -t, s), (s, one, t), (s, -one, -t), (s, -t, one), (-s, -t, -one)][face]
    d = np.stack([x, y, z], -1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def world(c: np.ndarray) -> np.ndarray:
    """World direction of cube-frame direction c: KTX's frame is left-handed with +Z forward, lightrig's -Z forward."""
    return c * np.array([1.0, 1.0, -1.0])


def pixel_solid_angle(m: int) -> np.ndarray:
    """Solid angle (m, m) of the squares of an m x m grid on the face plane z = 1, |x|, |y| <= 1:
    the rectangle [0, x] x [0, y] subtends atan(x y / sqrt(1 + x^2 + y^2)) (Girard's theorem)."""
    e = np.linspace(-1.0, 1.0, m + 1)
    x, y = np.meshgrid(e, e)
    a = np.arctan(x * y / np.sqrt(1.0 + x * x + y * y))
    return a[1:, 1:] - a[1:, :-1] - a[:-1, 1:] + a[:-1, :-1]


def reference_faces(img: np.ndarray, n: int) -> np.ndarray:
    """Each texel the mean of ss x ss bilinear sub-samples weighted by their solid angle, after an
    area reduction of maps taller than 8 n rows (the export's documented rule)."""
    if img.shape[0] > 8 * n:
        img = equirect.resample_area(img, 8 * n)
    ss = int(np.clip(math.ceil(img.shape[0] / n), 2, 8))
    m = n * ss
    c = (2.0 * np.arange(m) + 1.0) / m - 1.0
    s, t = np.meshgrid(c, c)
    w = pixel_solid_angle(m)
    out = []
    for f in range(6):
        v = equirect.sample(img.astype(np.float64), world(table(f, s, t)))
        num = (v * w[..., None]).reshape(n, ss, n, ss, -1).sum(axis=(1, 3))
        out.append(num / w.reshape(n, ss, n, ss).sum(axis=(1, 3))[..., None])
    return np.stack(out)


def reference_halve(faces: np.ndarray) -> np.ndarray:
    n = faces.shape[1]
    w = pixel_solid_angle(n).reshape(n // 2, 2, n // 2, 2)[None, ..., None]
    x = faces.reshape(6, n // 2, 2, n // 2, 2, -1)
    return (x * w).sum(axis=(2, 4)) / w.sum(axis=(2, 4))


def assert_close(got, ref, rtol, what):
    """Within rtol of each texel's value or of the map's typical level (its median), whichever is larger."""
    got, ref = np.asarray(got, np.float64), np.asarray(ref, np.float64)
    assert got.shape == ref.shape, (what, got.shape, ref.shape)
    scale = np.maximum(np.abs(ref), np.median(np.abs(ref)))
    err = float(np.max(np.abs(got - ref) / scale))
    assert err < rtol, f"{what}: max relative error {err:.2e}"


def face_size(h: int) -> int:
    """The documented rule: the smallest power of two >= h / 2."""
    n = 1
    while n < h / 2:
        n *= 2
    return n


# ------------------------------------------------------------------------------ ktx-parse under node
def read_ktx2(paths: list[Path], bins: Path) -> dict:
    """ktx-parse's view of each file: header, levels, DFD, key/value; level bytes as float16 arrays."""
    if shutil.which("node") is None:
        pytest.fail("node is not installed: run `make test` (its set-up installs Node.js and the test readers)")
    if not (NODE_DIR / "node_modules" / "ktx-parse").is_dir():
        pytest.fail("tests/node/node_modules/ktx-parse is missing: run `make test` (npm ci --prefix tests/node)")
    bins.mkdir(parents=True, exist_ok=True)
    run = subprocess.run(["node", str(READER_JS), str(bins), *map(str, paths)], cwd=NODE_DIR,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    report = json.loads(run.stdout)
    for name, doc in report.items():
        n = doc["pixelWidth"]
        doc["faces"] = [np.fromfile(bins / f"{name}.level{k}.bin", dtype="<f2").astype(np.float32)
                        .reshape(6, max(1, n >> k), max(1, n >> k), 4) for k in range(len(doc["levels"]))]
    return report


# ------------------------------------------------------------------------------ fixtures
def sky_with_sun(h: int) -> np.ndarray:
    d = equirect.directions(h)
    sky = np.stack([0.4 + 0.3 * d[..., 1], 0.5 + 0.35 * d[..., 1] + 0.1 * d[..., 0], 0.8 + 0.4 * d[..., 1]], -1)
    disc = (d @ SUN) > np.cos(np.radians(3.0))
    return (np.maximum(sky, 0.05) + disc[..., None] * np.array([1.0, 0.95, 0.85]) * 3000.0).astype(np.float32)


@pytest.fixture(scope="module")
def baked(tmp_path_factory):
    root = tmp_path_factory.mktemp("cube_ktx2")
    p = load_products(write_products(bake_env(envmap.from_array(sky_with_sun(64), "sky")), root / "p"))
    for name, mod in (("cube", cube), ("ktx2", ktx2)):
        (root / name).mkdir()
        mod.export(p, root / name)
    return p, root


@pytest.fixture(scope="module")
def ktx(baked):
    _, root = baked
    return read_ktx2(sorted((root / "ktx2").glob("*.ktx2")), root / "bins")


def maps_of(p: Products) -> dict[str, np.ndarray]:
    return {"radiance": image_files.read_exr(p.radiance_path), "radiance_residual": image_files.read_exr(p.residual_path),
            "irradiance": p.irradiance, **{f"specular_r{round(r * 1000):04d}": img for r, img in p.specular}}


def spot_products(tmp_path: Path, spots, h: int = 64, peak: float = 1000.0) -> Products:
    """Products in memory around a radiance file of narrow bright spots on a dim background."""
    d = equirect.directions(h)
    img = np.full((h, 2 * h, 3), 0.01)
    for sd in spots:
        sd = np.asarray(sd, float) / np.linalg.norm(sd)
        img += peak * np.exp((d @ sd - 1.0) / (1.0 - np.cos(np.radians(2.0))))[..., None]
    path = image_files.write_exr(tmp_path / "radiance.exr", img.astype(np.float32))
    small = np.full((8, 16, 3), 0.5, np.float32)
    return Products(irradiance=small, specular=[(0.0, img.astype(np.float32)), (1.0, small)], radiance_path=path,
                    residual_path=path)


# ------------------------------------------------------------------------------ ktx2: the container
def test_the_reference_solid_angles_cover_the_sphere():
    assert abs(6 * pixel_solid_angle(7).sum() - 4 * np.pi) < 1e-12


def test_ktx2_header_dfd_and_key_values_follow_the_specification(baked, ktx):
    p, root = baked
    assert sorted(ktx) == ["irradiance.ktx2", "radiance.ktx2", "radiance_residual.ktx2", "specular.ktx2"]
    n_rad = face_size(image_files.read_exr(p.radiance_path).shape[0])
    expect = {"radiance.ktx2": (n_rad, n_rad.bit_length()), "radiance_residual.ktx2": (n_rad, n_rad.bit_length()),
              "specular.ktx2": (face_size(p.specular[0][1].shape[0]), len(p.specular)),
              "irradiance.ktx2": (face_size(p.irradiance.shape[0]), 1)}
    minus_one, one = struct.unpack("<ii", struct.pack("<ff", -1.0, 1.0))
    for name, doc in ktx.items():
        n, levels = expect[name]
        assert (doc["vkFormat"], doc["typeSize"], doc["pixelWidth"], doc["pixelHeight"], doc["pixelDepth"],
                doc["layerCount"], doc["faceCount"], doc["supercompressionScheme"]) == (97, 2, n, n, 0, 0, 6, 0), name
        assert len(doc["levels"]) == levels, name
        for k, lv in enumerate(doc["levels"]):  # levels halve; uncompressed bytes of 6 faces of RGBA16F
            nk = max(1, n >> k)
            assert lv["byteLength"] == lv["uncompressedByteLength"] == 6 * nk * nk * 8, (name, k)
            assert lv["byteOffset"] % 8 == 0, (name, k)  # mipPadding: lcm(texel block size 8, 4)
        offsets = [lv["byteOffset"] for lv in doc["levels"]]
        assert offsets == sorted(offsets, reverse=True), name  # the smallest level first in the file
        for k in range(levels - 1):  # nothing between levels but fewer than 8 bytes of padding
            assert 0 <= offsets[k] - (offsets[k + 1] + doc["levels"][k + 1]["byteLength"]) < 8
        assert offsets[0] + doc["levels"][0]["byteLength"] == doc["fileLength"], name
        dfd = doc["dfd"]
        assert (dfd["vendorId"], dfd["descriptorType"], dfd["versionNumber"]) == (0, 0, 2)
        assert (dfd["colorModel"], dfd["colorPrimaries"], dfd["transferFunction"], dfd["flags"]) == (1, 1, 1, 0)
        assert dfd["texelBlockDimension"] == [0, 0, 0, 0] and dfd["bytesPlane"] == [8, 0, 0, 0, 0, 0, 0, 0]
        assert [(sm["bitOffset"], sm["bitLength"], sm["channelType"], sm["sampleLower"], sm["sampleUpper"])
                for sm in dfd["samples"]] == [(16 * i, 15, ch | 0xC0, minus_one, one) for i, ch in enumerate((0, 1, 2, 15))]
        kv = doc["keyValue"]
        assert kv["KTXorientation"] == "rd" and kv["KTXwriter"].startswith("lightrig")
        meta = json.loads(kv["lightrig.map"])
        assert meta["map"] == name[:-5] and meta["clamped_values"] == 0
        for faces in doc["faces"]:
            assert np.all(faces[..., 3] == 1.0) and np.isfinite(faces).all()
    assert json.loads(ktx["specular.ktx2"]["keyValue"]["lightrig.roughness"]) == [r for r, _ in p.specular]


def test_ktx2_index_and_key_value_sizes_add_up(baked):
    """Rules of the specification's Index and Key/Value Data sections, from the file's own bytes."""
    _, root = baked
    for path in (root / "ktx2").glob("*.ktx2"):
        blob = path.read_bytes()
        assert blob[:12] == bytes([0xAB, 0x4B, 0x54, 0x58, 0x20, 0x32, 0x30, 0xBB, 0x0D, 0x0A, 0x1A, 0x0A])
        level_count = struct.unpack_from("<I", blob, 40)[0]
        dfd_off, dfd_len, kvd_off, kvd_len, sgd_off, sgd_len = struct.unpack_from("<4I2Q", blob, 48)
        assert dfd_off == 80 + 24 * level_count and struct.unpack_from("<I", blob, dfd_off)[0] == dfd_len
        assert dfd_len == kvd_off - dfd_off and (sgd_off, sgd_len) == (0, 0)
        pos, keys = kvd_off, []
        while pos < kvd_off + kvd_len:
            size = struct.unpack_from("<I", blob, pos)[0]
            keys.append(blob[pos + 4:pos + 4 + size].split(b"\0")[0].decode())
            pos += 4 + size + (-size % 4)
        assert pos == kvd_off + kvd_len and keys == sorted(keys)
        first_level = min(struct.unpack_from("<Q", blob, 80 + 24 * k)[0] for k in range(level_count))
        assert 0 <= first_level - pos < 8  # the mip data follows, after its padding


# ------------------------------------------------------------------------------ ktx2 and cube: the texels
def test_ktx2_faces_and_levels_are_the_cube_resampling_of_the_products(baked, ktx):
    p, _ = baked
    maps = maps_of(p)
    for name in ("radiance", "radiance_residual"):
        doc = ktx[f"{name}.ktx2"]
        ref = reference_faces(maps[name], doc["pixelWidth"])
        for k, faces in enumerate(doc["faces"]):
            assert_close(faces[..., :3], ref, 1e-3, f"{name} mip {k}")
            if k + 1 < len(doc["faces"]):
                ref = reference_halve(ref)
    doc = ktx["specular.ktx2"]
    for k, (r, img) in enumerate(p.specular):
        assert_close(doc["faces"][k][..., :3], reference_faces(img, doc["pixelWidth"] >> k), 1e-3, f"specular r={r}")
    assert_close(ktx["irradiance.ktx2"]["faces"][0][..., :3], reference_faces(p.irradiance, face_size(p.irradiance.shape[0])),
                 1e-3, "irradiance")


def test_cube_exrs_are_the_resampling_and_the_cross_holds_the_same_faces(baked):
    p, root = baked
    out = root / "cube"
    maps = maps_of(p)
    names = {f.name for f in out.iterdir()}
    assert names == {f"{m}_cube_{f}.exr" for m in maps for f in FACES} | {f"{m}_cross.exr" for m in maps}
    for name, img in maps.items():
        faces = np.stack([image_files.read_exr(out / f"{name}_cube_{f}.exr") for f in FACES])
        assert faces.shape[1] == faces.shape[2] == face_size(img.shape[0]), name
        assert_close(faces, reference_faces(img, faces.shape[1]), 1e-5, name)
        # area-correct: the faces carry the map's flux (exactly for smooth maps; a 3-pixel sun aliases a little)
        flux = (faces * pixel_solid_angle(faces.shape[1])[None, ..., None]).sum(axis=(0, 1, 2))
        total = (img * equirect.solid_angle(img.shape[0])[..., None]).sum(axis=(0, 1))
        assert np.max(np.abs(flux / total - 1)) < (0.02 if name in ("radiance", "specular_r0000") else 1e-4), name
        cross = image_files.read_exr(out / f"{name}_cross.exr")
        n = faces.shape[1]
        assert cross.shape == (3 * n, 4 * n, 3)
        cell = {(r, c): cross[r * n:(r + 1) * n, c * n:(c + 1) * n] for r in range(3) for c in range(4)}
        layout = {(0, 1): "py", (1, 0): "nx", (1, 1): "pz", (1, 2): "px", (1, 3): "nz", (2, 1): "ny"}
        for rc, block in cell.items():
            if rc in layout:
                assert np.array_equal(block, faces[FACES.index(layout[rc])]), (name, rc)
            else:
                assert not block.any(), (name, rc)


def test_the_cross_cells_share_their_edges():
    """Neighbouring cells of the cross meet along the same directions: the texel centres on either
    side of each shared edge are one texel apart on the sphere."""
    n = 16
    c = (2.0 * np.arange(n) + 1.0) / n - 1.0
    s, t = np.meshgrid(c, c)
    dirs = np.stack([world(table(f, s, t)) for f in range(6)])
    cross = cube.horizontal_cross(dirs)
    step = 2.0 / n
    for r0, c0, r1, c1 in ((0, 1, 1, 1), (1, 1, 2, 1), (1, 0, 1, 1), (1, 1, 1, 2), (1, 2, 1, 3)):
        if r0 == r1:  # left cell's last column against the right cell's first
            a, b = cross[r0 * n:(r0 + 1) * n, (c0 + 1) * n - 1], cross[r1 * n:(r1 + 1) * n, c1 * n]
        else:  # upper cell's last row against the lower cell's first
            a, b = cross[(r0 + 1) * n - 1, c0 * n:(c0 + 1) * n], cross[r1 * n, c1 * n:(c1 + 1) * n]
        angle = np.arccos(np.clip((a * b).sum(-1), -1, 1))
        assert np.all(angle < 1.01 * step), ((r0, c0), (r1, c1), angle.max())


@pytest.mark.parametrize("spot, face, where", [
    ((1, 0, 0), "px", "centre"), ((-1, 0, 0), "nx", "centre"), ((0, 1, 0), "py", "centre"),
    ((0, -1, 0), "ny", "centre"), ((0, 0, -1), "pz", "centre"), ((0, 0, 1), "nz", "centre"),
    ((1, 0.3, 0), "px", "upper"),   # looking right (+X), up is up
    ((1, 0, -0.3), "px", "left"),   # looking right, forward (-Z) is on the left
    ((0.3, 0, -1), "pz", "right"),  # looking forward, +X is on the right: not a mirror image
    ((0, 1, -0.3), "py", "lower"),  # looking up, forward is at the bottom (the edge shared with pz)
])
def test_a_spot_shows_on_the_face_and_side_it_is_seen_from_inside(tmp_path, spot, face, where):
    p = spot_products(tmp_path, [spot])
    (tmp_path / "k").mkdir()
    (tmp_path / "c").mkdir()
    ktx2.export(p, tmp_path / "k")
    cube.export(p, tmp_path / "c")
    level0 = read_ktx2([tmp_path / "k" / "radiance.ktx2"], tmp_path / "bins")["radiance.ktx2"]["faces"][0][..., 0]
    from_exrs = np.stack([image_files.read_exr(tmp_path / "c" / f"radiance_cube_{f}.exr")[..., 0] for f in FACES])
    for faces in (level0, from_exrs):
        f, i, j = np.unravel_index(np.argmax(faces), faces.shape)
        n = faces.shape[1]
        assert FACES[f] == face
        centre = abs(i + 0.5 - n / 2) <= 1 and abs(j + 0.5 - n / 2) <= 1
        assert {"centre": centre, "upper": i < n / 2 - 1 and abs(j + 0.5 - n / 2) <= 1,
                "lower": i > n / 2 and abs(j + 0.5 - n / 2) <= 1,
                "left": j < n / 2 - 1 and abs(i + 0.5 - n / 2) <= 1,
                "right": j > n / 2 and abs(i + 0.5 - n / 2) <= 1}[where], (i, j)


# ------------------------------------------------------------------------------ edges
def test_half_floats_clamp_at_65504_and_say_so(tmp_path):
    p = spot_products(tmp_path, [(0, 0, -1)], peak=1e6)
    (tmp_path / "k").mkdir()
    ktx2.export(p, tmp_path / "k")
    doc = read_ktx2([tmp_path / "k" / "radiance.ktx2"], tmp_path / "bins")["radiance.ktx2"]
    assert np.isfinite(doc["faces"][0]).all() and doc["faces"][0].max() == 65504.0
    assert json.loads(doc["keyValue"]["lightrig.map"])["clamped_values"] > 0


def test_older_products_without_a_residual_export_the_radiance_in_its_place(tmp_path):
    p = spot_products(tmp_path, [(1, 0, 0)], peak=10.0)
    p.residual_path = None
    (tmp_path / "c").mkdir()
    cube.export(p, tmp_path / "c")
    for f in FACES:
        assert np.array_equal(image_files.read_exr(tmp_path / "c" / f"radiance_residual_cube_{f}.exr"),
                              image_files.read_exr(tmp_path / "c" / f"radiance_cube_{f}.exr"))


def test_products_without_a_radiance_map_are_refused_in_one_line(tmp_path):
    p = spot_products(tmp_path, [(1, 0, 0)], peak=10.0)
    p.radiance_path = None
    for mod in (cube, ktx2):
        with pytest.raises(InputError, match="no radiance map") as exc:
            mod.export(p, tmp_path)
        assert "\n" not in str(exc.value)


def test_encode_cube_refuses_levels_that_do_not_halve():
    faces = np.zeros((6, 8, 8, 3), np.float32)
    with pytest.raises(ValueError, match="mip 1"):
        ktx2.encode_cube([faces, np.zeros((6, 8, 8, 3), np.float32)], {})
    with pytest.raises(ValueError, match="key"):
        ktx2.encode_cube([faces], {"KTXmine": "x"})
