"""One pipeline through every door: each probe model x frame format, and a RAW (DNG) take, gives
the same products from ``lightrig process`` and from the daemon (maps equal, ``maps.json`` equal
but for times and paths), and a fisheye calibration applied to a manifest validates and processes."""
from __future__ import annotations

import importlib.util
import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from processing.daemon.service import Daemon, load_config
from processing.formats.image_files import read_exr
from processing.formats.take import parse_manifest, read_take
from processing.probe.geometry import EquidistantFisheye, OpenCVFisheye, probe_from_json
from rig.cli.main import main

MODELS = ("mirror_ball", "equidistant", "opencv_fisheye", "omnidir")
FORMATS = ("png8", "png16", "tiff8", "tiff16")
PROFILE = "[change]\nenabled = false\n[output]\nenv_height = 32\nspecular_max_height = 32\n"
# what may differ between the doors: when and by whom the products were made, and where the take lay
VOLATILE = ("timings_s", "daemon", "change")
RAW_TAKE = "mirror_ball-dng"  # merged per photosite, through the same doors


def _recorded(root: Path, probe: str) -> Path:
    from rig.capture.record import record_sim_take

    return record_sim_take(root / f"rec-{probe}", seed=5, probe=probe, probe_size=64, scene_size=(48, 32))


def _with_geometry(take: Path, model: str) -> None:
    """Describe the recorded equidistant fisheye in another lens model (the same lens for
    opencv_fisheye with D = 0; for omnidir a unified lens with the same image circle)."""
    m = json.loads((take / "manifest.json").read_text())
    lens = probe_from_json(m["probe"])
    assert isinstance(lens, EquidistantFisheye)
    (cu, cv), f, fov = lens.center_px, lens.focal_px, lens.fov_deg
    if model == "opencv_fisheye":
        m["probe"] = OpenCVFisheye(f, f, cu, cv, 0.0, (0.0, 0.0, 0.0, 0.0), fov).to_json()
    elif model == "omnidir":
        # xi = 1: r = f' tan(theta / 2); f' puts the rim of the field of view where the circle is
        radius = f * math.radians(fov) / 2
        fp = radius / math.tan(math.radians(fov) / 4)
        m["probe"] = {"type": "fisheye", "model": "omnidir", "K": {"fx": fp, "fy": fp, "cx": cu, "cy": cv},
                      "D": [0.0, 0.0, 0.0, 0.0], "xi": 1.0, "fov_deg": fov}
    (take / "manifest.json").write_text(json.dumps(m))


def _with_format(take: Path, fmt: str) -> None:
    """Rewrite every frame as PNG or uncompressed TIFF, 8- or 16-bit (16-bit: the same picture, x 257)."""
    m = json.loads((take / "manifest.json").read_text())
    ext, params = (".png", []) if fmt.startswith("png") else (".tif", [cv2.IMWRITE_TIFF_COMPRESSION, 1])
    for f in m["frames"]:
        src = take / f["file"]
        img = cv2.imread(str(src), cv2.IMREAD_UNCHANGED)
        if fmt.endswith("16"):
            img = img.astype(np.uint16) * 257
        src.unlink()
        f["file"] = Path(f["file"]).stem + ext
        assert cv2.imwrite(str(take / f["file"]), img, params)
    (take / "manifest.json").write_text(json.dumps(m))


@pytest.fixture(scope="module")
def matrix(tmp_path_factory):
    root = tmp_path_factory.mktemp("matrix")
    recorded = {"mirror_ball": _recorded(root, "mirror_ball"), "fisheye": _recorded(root, "fisheye")}
    inbox = root / "in"
    inbox.mkdir()
    for model in MODELS:
        for fmt in FORMATS:
            take = inbox / f"{model}-{fmt}"
            shutil.copytree(recorded["mirror_ball" if model == "mirror_ball" else "fisheye"], take,
                            ignore=shutil.ignore_patterns("truth"))
            if model != "mirror_ball":
                _with_geometry(take, model)
            if fmt != "png8":
                _with_format(take, fmt)
    if importlib.util.find_spec("rawpy") and importlib.util.find_spec("tifffile"):
        from sim.raw_take import record_raw_take

        record_raw_take(inbox / RAW_TAKE, seed=5, probe_size=64, scene_size=(48, 32))
        shutil.rmtree(inbox / RAW_TAKE / "truth")
    profile = root / "profile.toml"
    profile.write_text(PROFILE)
    return inbox, profile


def _maps(d: Path) -> dict:
    maps = json.loads((d / "maps.json").read_text())
    for key in VOLATILE:
        maps.pop(key, None)
    maps["source"].pop("take")
    return maps


def _same_products(a: Path, b: Path) -> None:
    assert _maps(a) == _maps(b)
    names = sorted(p.name for p in a.iterdir())
    assert names == sorted(p.name for p in b.iterdir())
    for name in names:
        if name.endswith(".exr"):
            assert np.array_equal(read_exr(a / name), read_exr(b / name)), name
        elif name != "maps.json":
            assert (a / name).read_bytes() == (b / name).read_bytes(), name


def test_every_model_and_format_gives_the_same_products_through_process_and_the_daemon(matrix, tmp_path, capsys):
    inbox, profile = matrix
    cli = tmp_path / "cli"
    for take in sorted(inbox.iterdir()):
        assert main(["process", str(take), "--out", str(cli / take.name), "--config", str(profile)]) == 0, \
            capsys.readouterr().err
    scene, cfg = load_config(profile)
    with Daemon(inbox, tmp_path / "daemon", scene, cfg) as d:
        d.run(until_idle=True)
        assert d.status["counts"] == {"products": len(list(inbox.iterdir())), "unchanged": 0, "quarantined": 0}, \
            d.status["last_error"]
    for take in sorted(inbox.iterdir()):
        _same_products(cli / take.name, tmp_path / "daemon" / take.name)
        maps = json.loads((cli / take.name / "maps.json").read_text())
        assert maps["source"]["probe"] == ("mirror_ball" if take.name.startswith("mirror_ball") else "fisheye")
        assert maps["merge"].get("domain", "").startswith("mosaic") == (take.name == RAW_TAKE)
    # the formats carry the same picture: within a model, 8- and 16-bit, PNG and TIFF agree
    for model in MODELS:
        ref = read_exr(cli / f"{model}-png8" / "radiance.exr")
        for fmt in FORMATS[1:]:
            got = read_exr(cli / f"{model}-{fmt}" / "radiance.exr")
            assert np.allclose(got, ref, rtol=0.02, atol=1e-3 * float(ref.max())), (model, fmt)


def test_a_fisheye_calibration_applied_to_a_manifest_validates_and_processes(tmp_path, capsys):
    from rig import calibration as wiz
    from sim.calibration_views import write_calibration_set
    from tests.test_calib_wizard import COUNTS, SPEC

    views = write_calibration_set(tmp_path / "set", SPEC, seed=21, probe="fisheye", scale=0.8, counts=COUNTS)
    outcome = wiz.run_calibration(wiz.load_set(views), steps=("probe_intrinsics", "ball"))
    cal = outcome.calibration
    lens = probe_from_json(cal["probe"])
    assert isinstance(lens, OpenCVFisheye)
    # the calibrated lens sees the simulator's true equidistant lens's directions where it does
    truth = probe_from_json(json.loads((views / "truth.json").read_text())["probe"]["probe"])
    rng = np.random.default_rng(2)
    th = np.radians(rng.uniform(0, 90, 500))
    ph = rng.uniform(0, 2 * np.pi, 500)
    d = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
    (u0, v0, _), (u1, v1, _) = truth.project(d), lens.project(d)
    err = np.hypot(u1 - u0, v1 - v0)
    assert np.median(err) < 1.5 and err.max() < 4.0  # the small set: about 1 px of centre, 0.4% of focal

    # a take through the same lens as the views (the simulator's fisheye rig at their size and focal)
    from rig.capture.record import record_sim_take

    rig = tmp_path / "rig.toml"
    rig.write_text(f"[probe]\ntype = \"fisheye\"\nwidth = 512\nheight = 512\nsupersample = 1\n[probe.fisheye]\n"
                   f"fov_deg = 190.0\ncircle_fill = {truth.focal_px * math.radians(95.0) / 256.0}\n")
    take = record_sim_take(tmp_path / "take", seed=5, rig=rig, scene_size=(48, 32))
    fish = tmp_path / "fish"
    shutil.copytree(take, fish, ignore=shutil.ignore_patterns("truth"))
    m = wiz.apply_to_manifest(json.loads((fish / "manifest.json").read_text()), cal)
    assert m["probe"]["K"] == cal["probe"]["K"] and m["probe"]["D"] == cal["probe"]["D"]
    parse_manifest(fish, m)  # validates: K and D are kept
    (fish / "manifest.json").write_text(json.dumps(m))
    assert read_take(fish).probe == lens
    for name, src in (("calibrated", fish), ("recorded", take)):
        assert main(["process", str(src), "--out", str(tmp_path / name)]) == 0, capsys.readouterr().err
    # the calibrated lens's products agree with those of the take's own (true) lens
    got, ref = (read_exr(tmp_path / name / "irradiance.exr") for name in ("calibrated", "recorded"))
    assert np.sqrt(np.mean((got - ref) ** 2)) < 0.02 * np.sqrt(np.mean(ref ** 2))
    inbox = tmp_path / "in"
    inbox.mkdir()
    shutil.copytree(fish, inbox / "fish")
    with Daemon(inbox, tmp_path / "out") as d:
        assert d.run(until_idle=True) == 0 and d.status["counts"]["products"] == 1, d.status["last_error"]
