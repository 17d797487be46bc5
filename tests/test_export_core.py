"""Issue #16's core: the residual environment (the sun counted once), level sizes within
specular_max_height, Radiance .hdr exports, `lightrig export`, `bake --yaw/--rotate` and the
daemon's [export] formats."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from processing.bake import reference
from processing.errors import InputError
from processing.formats import image_files
from processing.formats.products import load_products, write_products
from processing.pipeline import bake_env
from processing.sphere import envmap, equirect
from rig.cli.main import main

SUN = np.array([0.45, 0.6, -0.66])
SUN = SUN / np.linalg.norm(SUN)


def sky_with_sun(h: int = 64, sun=SUN, radius_deg: float = 2.5, sun_radiance: float = 4000.0) -> np.ndarray:
    """A smooth sky (brighter up, bluish) with a small disc sun: an analytic test map."""
    d = equirect.directions(h)
    sky = np.stack([0.4 + 0.3 * d[..., 1], 0.5 + 0.35 * d[..., 1], 0.8 + 0.4 * d[..., 1]], -1)
    disc = (d @ sun) > np.cos(np.radians(radius_deg))
    img = np.maximum(sky, 0.05) + disc[..., None] * np.array([1.0, 0.95, 0.85]) * sun_radiance
    return img.astype(np.float32)


@pytest.fixture(scope="module")
def products_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("products")
    p = bake_env(envmap.from_array(sky_with_sun(128), "sky"))
    return write_products(p, root / "p")


def test_the_residual_and_the_lights_count_the_sun_once(products_dir):
    p = load_products(products_dir)
    assert p.meta["radiance_residual"] == "radiance_residual.exr" and p.residual_path.is_file()
    residual = image_files.read_exr(p.residual_path).astype(np.float64)
    full = image_files.read_exr(p.radiance_path).astype(np.float64)
    assert len(p.lights) >= 1 and abs(float(p.lights[0].direction @ SUN)) > 0.9995
    # the sun is gone from the residual: its brightest pixel is sky, not sun
    assert residual.max() < 0.01 * full.max()
    # brute-force irradiance of (residual + lights as directional sources) against the irradiance map (E/pi)
    n = reference.fibonacci_sphere(300)
    e = reference.irradiance(residual, n)
    for L in p.lights:
        e += np.maximum(n @ L.direction, 0.0)[:, None] * np.asarray(L.irradiance)[None, :]
    got = equirect.sample(p.irradiance.astype(np.float64), n) * np.pi
    assert reference.rel_rms(got, e) < 0.005
    # and the same total as the full map's own irradiance (nothing lost, nothing doubled)
    assert reference.rel_rms(e, reference.irradiance(full, n)) < 0.005


def test_no_lights_means_the_residual_is_the_map_itself(tmp_path):
    img = sky_with_sun(32, sun_radiance=0.0)  # no sun: nothing to extract
    p = write_products(bake_env(envmap.from_array(img, "plain")), tmp_path / "p")
    loaded = load_products(p)
    assert loaded.lights == []
    assert (p / "radiance_residual.exr").stat().st_ino == (p / "radiance.exr").stat().st_ino  # one file, two names


@pytest.mark.parametrize("max_h", [32, 64, 128, 256])
def test_specular_max_height_holds_for_every_level(tmp_path, max_h):
    from dataclasses import replace

    from processing.bake.plan import SceneProfile

    profile = replace(SceneProfile(), specular_max_height=max_h)
    p = bake_env(envmap.from_array(sky_with_sun(128), "sky"), profile)
    heights = [lvl.shape[0] for _, lvl in p.specular]
    assert max(heights) <= max_h, heights
    # the mirror level still reflects the sun where it is
    r0 = p.specular[0][1]
    d = equirect.directions(r0.shape[0])
    assert float(d[np.unravel_index(np.argmax(r0[..., 1]), r0.shape[:2])] @ SUN) > np.cos(np.radians(360 / r0.shape[1] * 2))


def test_radiance_hdr_exports_read_back_as_the_exr_maps(products_dir, tmp_path):
    import cv2

    from processing.export.exporter import export_products

    written = export_products(products_dir, tmp_path / "x", ["hdr"])
    names = sorted(f.name for f in written["hdr"])
    assert names == ["irradiance.hdr", "radiance.hdr", "radiance_residual.hdr"]
    p = load_products(products_dir)
    for name, ref in (("radiance.hdr", image_files.read_exr(p.radiance_path)),
                      ("radiance_residual.hdr", image_files.read_exr(p.residual_path)), ("irradiance.hdr", p.irradiance)):
        back = cv2.imread(str(tmp_path / "x" / "hdr" / name), cv2.IMREAD_UNCHANGED)[..., ::-1]
        assert back.shape == ref.shape
        rel = np.abs(back - ref) / np.maximum(ref.max(axis=-1, keepdims=True), 1e-6)
        assert rel.max() < 1.0 / 128  # RGBE: an 8-bit mantissa on the pixel's largest channel
    marker = json.loads((tmp_path / "x" / "hdr" / "export.json").read_text())
    assert marker["format"] == "hdr" and sorted(marker["files"]) == names


def test_export_command_checks_first_and_never_replaces_what_it_did_not_write(products_dir, tmp_path, capsys):
    out = tmp_path / "e"
    assert main(["export", str(products_dir), "--format", "hdr", "--out", str(out)]) == 0
    capsys.readouterr()
    rc = main(["export", str(products_dir), "--format", "hdr", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc != 0 and "already exists" in err and err.count("\n") == 1
    assert main(["export", str(products_dir), "--format", "hdr", "--out", str(out), "--overwrite"]) == 0
    other = tmp_path / "other"
    (other / "hdr").mkdir(parents=True)
    (other / "hdr" / "mine.txt").write_text("x")
    capsys.readouterr()
    rc = main(["export", str(products_dir), "--format", "hdr", "--out", str(other), "--overwrite"])
    assert rc != 0 and "not a lightrig export" in capsys.readouterr().err
    assert (other / "hdr" / "mine.txt").read_text() == "x"
    rc = main(["export", str(products_dir), "--format", "obj", "--out", str(out)])
    assert rc == 2 and "invalid choice" in capsys.readouterr().err
    rc = main(["export", str(tmp_path / "none"), "--format", "hdr", "--out", str(out)])
    assert rc != 0 and "no such directory" in capsys.readouterr().err
    (tmp_path / "afile").write_text("x")
    rc = main(["export", str(products_dir), "--format", "hdr", "--out", str(tmp_path / "afile" / "x")])
    err = capsys.readouterr().err
    assert rc != 0 and "not a writable directory" in err and err.count("\n") == 1


@pytest.mark.parametrize("yaw", [90.0, 33.0])
def test_bake_yaw_turns_an_external_map(tmp_path, yaw, capsys):
    image_files.write_exr(tmp_path / "ext.exr", sky_with_sun(64, sun=np.array([0.0, 0.0, -1.0])))
    assert main(["bake", str(tmp_path / "ext.exr"), "--out", str(tmp_path / "p"), "--yaw", str(yaw), "--roughness", ""]) == 0
    lights = json.loads((tmp_path / "p" / "lights.json").read_text())["lights"]
    a = np.radians(yaw)
    want = np.array([-np.sin(a), 0.0, -np.cos(a)])  # -Z turned right-handedly about +Y
    assert float(np.asarray(lights[0]["direction"]) @ want) > np.cos(np.radians(1.0))
    meta = json.loads((tmp_path / "p" / "maps.json").read_text())
    assert meta["source"]["rotation"]["yaw_deg"] == yaw


def test_bake_rotate_applies_rz_ry_rx(tmp_path):
    from processing.sphere.rotate import euler_deg

    image_files.write_exr(tmp_path / "ext.exr", sky_with_sun(64, sun=np.array([0.0, 0.0, -1.0])))
    assert main(["bake", str(tmp_path / "ext.exr"), "--out", str(tmp_path / "p"), "--rotate", "30,0,20",
                 "--roughness", ""]) == 0
    lights = json.loads((tmp_path / "p" / "lights.json").read_text())["lights"]
    rx, rz = np.radians(30), np.radians(20)
    r_x = np.array([[1, 0, 0], [0, np.cos(rx), -np.sin(rx)], [0, np.sin(rx), np.cos(rx)]])
    r_z = np.array([[np.cos(rz), -np.sin(rz), 0], [np.sin(rz), np.cos(rz), 0], [0, 0, 1]])
    want = r_z @ r_x @ np.array([0.0, 0.0, -1.0])
    assert np.allclose(euler_deg(30, 0, 20), r_z @ r_x)
    assert float(np.asarray(lights[0]["direction"]) @ want) > np.cos(np.radians(1.0))


def test_a_profile_names_only_known_export_formats():
    from processing.bake.plan import SceneProfile

    assert SceneProfile.from_dict({"export": {"formats": ["hdr", "gltf"]}}).export_formats == ("hdr", "gltf")
    with pytest.raises(InputError, match=r"\[export\] formats"):
        SceneProfile.from_dict({"export": {"formats": ["hdr", "hdr"]}})
    with pytest.raises(InputError, match=r"\[export\] formats"):
        SceneProfile.from_dict({"export": {"formats": ["fbx"]}})


def test_the_daemon_keeps_the_exports_current(tmp_path):
    from processing.daemon.service import Daemon, load_config
    from rig.capture.record import record_sim_take

    cfg = tmp_path / "scene.toml"
    cfg.write_text('[materials]\nroughness = [0.0, 0.5]\n[export]\nformats = ["hdr"]\n')
    profile, config = load_config(cfg)
    (tmp_path / "in").mkdir()
    record_sim_take(tmp_path / "in" / "a", seed=3, probe_size=64, scene_size=(48, 32))
    d = Daemon(tmp_path / "in", tmp_path / "out", profile, config)
    with d:
        d.run(until_idle=True)
    ex = tmp_path / "out" / "exports" / "a" / "hdr"
    assert (ex / "radiance.hdr").is_file() and (ex / "export.json").is_file()
    assert json.loads((ex / "export.json").read_text())["products"] == str(tmp_path / "out" / "a")
    assert d.status["errors"]["export"] == 0
    # the daemon's products carry the residual too (written early, beside the radiance)
    loaded = load_products(tmp_path / "out" / "a")
    assert loaded.residual_path is not None and loaded.residual_path.is_file()
    if loaded.lights:
        assert image_files.read_exr(loaded.residual_path).max() < image_files.read_exr(loaded.radiance_path).max()


def test_median_cut_products_carry_no_residual(tmp_path):
    from processing.bake.baker import BakeOptions

    opts = BakeOptions(lights_method="median_cut", median_cut_iterations=3)
    p = write_products(bake_env(envmap.from_array(sky_with_sun(32), "sky"), options=opts), tmp_path / "p")
    assert "radiance_residual" not in json.loads((p / "maps.json").read_text())
    assert not (p / "radiance_residual.exr").exists() and load_products(p).residual_path is None


def test_export_all_writes_every_format_from_a_takes_products(tmp_path):
    import subprocess
    import sys

    from processing.export import FORMATS
    from rig.capture.record import record_sim_take

    take = record_sim_take(tmp_path / "t", seed=3, probe_size=64, scene_size=(48, 32))
    assert main(["process", str(take), "--out", str(tmp_path / "p")]) == 0
    r = subprocess.run([sys.executable, "-m", "rig.cli", "export", str(tmp_path / "p"), "--format", "all",
                        "--out", str(tmp_path / "x")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (tmp_path / "x").iterdir()) == sorted(FORMATS)
    for name in FORMATS:
        marker = json.loads((tmp_path / "x" / name / "export.json").read_text())
        assert marker["files"] and all((tmp_path / "x" / name / f).is_file() for f in marker["files"])
    assert {ln.split()[0] for ln in r.stderr.splitlines() if ln.startswith("  ")} == set(FORMATS)  # a line per format


def test_a_profile_can_ask_for_the_levels_as_a_mip_chain():
    from dataclasses import replace

    from processing.bake.plan import SceneProfile

    env = envmap.from_array(sky_with_sun(128), "sky")
    chain = bake_env(env, replace(SceneProfile.from_dict({"output": {"specular_mip_chain": True}}), specular_max_height=128))
    assert [lvl.shape[0] for _, lvl in chain.specular] == [128, 64, 32, 16, 8]
    free = bake_env(env, replace(SceneProfile(), specular_max_height=128))
    for (r, a), (_, b) in zip(chain.specular, free.specular):
        # area averaging keeps each level's integral over the sphere (its flux)
        fa = float((a.astype(np.float64) * equirect.solid_angle(a.shape[0])[..., None]).sum())
        fb = float((b.astype(np.float64) * equirect.solid_angle(b.shape[0])[..., None]).sum())
        assert abs(fa - fb) <= 2e-3 * fb, r
    # against brute-force GGX integrals of the map (an independent truth): the chain's price is the
    # coarse grid of its last levels (measured: roughness 1 on 8 rows about 7%, against 0.2% on its
    # own 64 rows); a bound that a chain built from unfiltered levels would fail by far
    n = reference.fibonacci_sphere(60)
    r, lvl = chain.specular[-1]
    got = equirect.sample(lvl.astype(np.float64), n)
    assert reference.rel_rms(got, reference.ggx_prefilter(env.radiance.astype(np.float64), n, r)) < 0.12
