"""RAW takes end to end: the simulator writes the probe bracket as DNG mosaics, `lightrig process`
reads them (size-checked before decoding, developed to linear 16-bit), and the products are judged
against the simulator's ground truth."""
import json
import os

import numpy as np
import pytest

from processing.errors import TakeError
from processing.formats.image_files import read_exr
from processing.formats.take import read_take
from processing.sphere import equirect
from rig.cli.main import main

pytest.importorskip("rawpy")
pytest.importorskip("tifffile")


def _small_rig(tmp_path):
    rig = tmp_path / "rig.toml"
    rig.write_text("[probe]\nwidth = 256\nheight = 256\n[scene]\nwidth = 160\nheight = 90\n")
    return rig


def _angle_deg(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def test_a_simulated_raw_take_processes_to_the_truth(tmp_path, capsys):
    take, out = tmp_path / "take", tmp_path / "products"
    assert main(["sim", "record", "--raw", "--seed", "5", "--rig", str(_small_rig(tmp_path)), "--out", str(take)]) == 0
    assert "probe bracket" in capsys.readouterr().err  # one progress line per stage, as for PNG takes
    m = json.loads((take / "manifest.json").read_text())
    probe = [f for f in m["frames"] if f["role"] == "probe"]
    assert all(f["file"].endswith(".dng") for f in probe) and m["cameras"]["probe"]["response"] == {"model": "linear"}
    assert main(["process", str(take), "--out", str(out)]) == 0, capsys.readouterr().err
    maps = json.loads((out / "maps.json").read_text())
    env = read_exr(out / maps["radiance"]).astype(np.float64)
    truth = equirect.resample_area(read_exr(take / "truth" / "environment.exr"), env.shape[0]).astype(np.float64)
    lum, lum_t = equirect.luminance(env), equirect.luminance(truth)
    ok = (lum_t < 50) & (lum_t > 0)  # away from the lights, which the unwrap spreads
    ratio = lum[ok] / lum_t[ok]
    assert abs(np.median(ratio) - 1) < 0.02, np.median(ratio)  # the absolute scale from the RAW levels and manifest
    assert np.isfinite(env).all()
    sun = max(json.loads((take / "truth" / "lights.json").read_text()), key=lambda L: L["irradiance"][1])
    lights = json.loads((out / maps["lights"]).read_text())
    first = lights[0] if isinstance(lights, list) else lights["lights"][0]
    assert _angle_deg(first["direction"], sun["direction"]) < 1.0


def test_raw_frames_are_checked_before_decoding(tmp_path):
    from sim.raw_take import record_raw_take

    take = record_raw_take(tmp_path / "take", seed=1, probe_size=64, scene_size=(32, 18))
    img = read_take(take).image(read_take(take, load_images=False).role("probe")[0])
    assert img.shape == (64, 64, 3) and img.dtype == np.uint16
    # a hostile DNG: garbage under a RAW name, refused in one line before any decoding
    (take / "probe_001.dng").write_bytes(b"II*\x00" + os.urandom(200))
    with pytest.raises(TakeError) as exc:
        read_take(take)
    assert exc.value.kind == "unreadable_image" and "not a RAW file LibRaw reads" in str(exc.value)
    assert "\n" not in str(exc.value)


def test_a_raw_frame_declaring_too_many_photosites_is_refused_unread(tmp_path, monkeypatch):
    from processing.formats import limits
    from sim.raw_take import record_raw_take

    take = record_raw_take(tmp_path / "take", seed=1, probe_size=64, scene_size=(32, 18))
    monkeypatch.setattr(limits, "MAX_FRAME_PIXELS", 64 * 64 - 1)
    with pytest.raises(TakeError) as exc:
        read_take(take)
    assert exc.value.kind == "too_large" and "photosites" in str(exc.value)


def test_sim_record_raw_without_tifffile_says_what_to_install(tmp_path, monkeypatch, capsys):
    import sys

    monkeypatch.setitem(sys.modules, "tifffile", None)
    assert main(["sim", "record", "--raw", "--rig", str(_small_rig(tmp_path)), "--out", str(tmp_path / "t")]) != 0
    err = capsys.readouterr().err
    assert "pip install tifffile" in err and err.count("\n") == 1 and not (tmp_path / "t").exists()
