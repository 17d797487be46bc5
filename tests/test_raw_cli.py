"""`lightrig hdr merge` on RAW frames: simulated DNGs, exposures from the files, against the truth."""
import json
from fractions import Fraction

import numpy as np
import pytest

from processing.formats import image_files
from processing.hdr.raw import merge_raw
from rig.cli.main import main
from sim.dng import dng_bytes
from sim.raw_sensor import RawSensor
from sim.sensor import SensorModel

pytest.importorskip("rawpy")
pytest.importorskip("tifffile")
TIMES = (Fraction(1, 4000), Fraction(1, 500), Fraction(1, 60), Fraction(1, 8))


def _scene(h=48, w=64):
    yy, xx = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
    return (10.0 ** (-0.5 + 3.5 * xx + 0.3 * np.sin(3 * yy)))[..., None] * np.array([1.0, 0.8, 0.6])


@pytest.fixture
def dngs(tmp_path):
    cam = RawSensor(SensorModel(k_electrons=12000.0, full_well_e=12000.0, read_noise_e=4.0))
    rad, rng, paths = _scene(), np.random.default_rng(3), []
    for i, t in enumerate(TIMES):
        p = tmp_path / f"IMG_{i}.DNG"
        p.write_bytes(dng_bytes(cam.expose(rad, float(t), 1.0, rng), cam.black, cam.white, t))
        paths.append(str(p))
    return rad, paths


def _lum(a):
    return a @ np.array([0.2126, 0.7152, 0.0722])


def test_hdr_merge_of_raw_frames_reads_their_exposures_and_matches_the_truth(dngs, tmp_path, capsys):
    rad, paths = dngs
    out = tmp_path / "m.exr"
    assert main(["hdr", "merge", *paths, "--out", str(out)]) == 0, capsys.readouterr().err
    meta = json.loads((tmp_path / "m.json").read_text())
    assert meta["exposures"]["source"] == "exif" and meta["exposures"]["seconds_exact"] == ["1/4000", "1/500", "1/60", "1/8"]
    assert meta["response"] == {"source": "RAW (linear)"} and meta["domain"].startswith("mosaic")
    got = image_files.read_exr(out)
    assert np.array_equal(got, merge_raw(paths).radiance)  # the library's merge, nothing else
    inner = np.s_[4:-4, 4:-4]
    err = np.sqrt(np.mean(np.log10(_lum(got[inner]) / _lum(rad[inner])) ** 2))
    assert err < 0.02, err
    # exposures given by hand (the same, as fractions) give the same merge; ACEScg on request
    out2 = tmp_path / "m2.exr"
    assert main(["hdr", "merge", *paths, "--exposure-s", "1/4000,1/500,1/60,1/8", "--space", "acescg",
                 "--out", str(out2)]) == 0, capsys.readouterr().err
    assert json.loads((tmp_path / "m2.json").read_text())["space"] == "ACEScg"
    # the body's noise, for the weights: given in electrons, recorded in full-scale units
    out3 = tmp_path / "m3.exr"
    assert main(["hdr", "merge", *paths, "--full-well-e", "12000", "--read-noise-e", "4", "--out", str(out3)]) == 0
    noise = json.loads((tmp_path / "m3.json").read_text())["noise"]
    assert noise["shot"] == pytest.approx(1 / 12000) and noise["read"] == pytest.approx((4 / 12000) ** 2)
    assert np.allclose(_lum(image_files.read_exr(out2)), _lum(got), rtol=0.05)


@pytest.mark.parametrize("case", ["garbage", "mixed", "calibrate", "response", "raw_option"])
def test_bad_raw_input_is_one_line_and_writes_nothing(dngs, tmp_path, capsys, case):
    _, paths = dngs
    out = tmp_path / "bad.exr"
    if case == "garbage":
        (tmp_path / "IMG_1.DNG").write_bytes(b"II*\x00" + bytes(300))
        argv, words = ["hdr", "merge", *paths, "--exposure-s", "1,2,3,4", "--out", str(out)], "not a RAW file"
    elif case == "mixed":
        png = tmp_path / "x.png"
        image_files.write_png(png, np.zeros((48, 64, 3), np.uint8))
        argv, words = ["hdr", "merge", *paths[:3], str(png), "--exposure-s", "1,2,3,4", "--out", str(out)], "not mixed"
    elif case == "calibrate":
        argv, words = ["hdr", "calibrate", *paths, "--out", str(tmp_path / "r.json")], "no response to calibrate"
    elif case == "raw_option":
        png = [tmp_path / f"x{i}.png" for i in range(2)]
        for p in png:
            image_files.write_png(p, np.full((48, 64, 3), 100, np.uint8))
        argv = ["hdr", "merge", *map(str, png), "--exposure-s", "1,2", "--full-well-e", "9000", "--out", str(out)]
        words = "--full-well-e is for RAW frames"
    else:
        resp = tmp_path / "r.json"
        resp.write_text("{}")
        argv, words = ["hdr", "merge", *paths, "--response", str(resp), "--out", str(out)], "linear"
    assert main(argv) != 0
    err = capsys.readouterr().err
    assert words in err and err.count("\n") == 1, err
    assert not out.exists() and not (tmp_path / "bad.json").exists() and not (tmp_path / "bad.clipped.png").exists()


def test_raw_frames_that_contradict_their_exposures_are_found(dngs, tmp_path, capsys):
    rad, paths = dngs
    secs = [float(t) for t in TIMES]
    # one frame whose stated time is 4x what it got (a body that ignored a setting): left out, said
    m = merge_raw(paths, [secs[0], secs[1], 4 * secs[2], secs[3]])
    assert m.meta["frames_used"] == [0, 1, 3] and abs(m.meta["exposure_factors"][2] - 0.25) < 0.01
    assert any("frame 2" in w and "left out" in w for w in m.warnings)
    inner = np.s_[4:-4, 4:-4]
    assert np.sqrt(np.mean(np.log10(_lum(m.radiance[inner]) / _lum(rad[inner])) ** 2)) < 0.02
    # the exposure list reversed: refused in one line, nothing written
    out = tmp_path / "rev.exr"
    assert main(["hdr", "merge", *paths, "--exposure-s", "1/8,1/60,1/500,1/4000", "--out", str(out)]) != 0
    err = capsys.readouterr().err
    assert "contradicts their exposure times" in err and err.count("\n") == 1 and not out.exists()
