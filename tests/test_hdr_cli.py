"""`lightrig hdr calibrate` / `lightrig hdr merge` end to end on files written by the simulator."""
import json

import cv2
import numpy as np
import pytest

from processing.formats import image_files
from processing.hdr import response
from rig.cli.main import main
from sim.sensor import Response, SensorModel


def _scene(h=48, w=64):
    yy, xx = np.mgrid[0:h, 0:w]
    f = 0.5 + 0.5 * np.sin(xx / 9.0) * np.cos(yy / 7.0)
    L = np.exp(np.log(3.0) + f * np.log(1500.0))[..., None] * np.array([1.0, 0.85, 0.7])
    L[5:7, 5:7] = 1e7  # a lamp clipped in every frame
    return L


US = [50, 200, 800, 3200]


@pytest.fixture
def bracket(tmp_path):
    s = SensorModel(response=Response("filmic", 2.2, 1.5))
    L = _scene()
    rng = np.random.default_rng(4)
    paths = []
    for t in US:
        p = tmp_path / f"f{t}.png"
        image_files.write_png(p, s.expose(L, t, 1.0, rng))
        paths.append(str(p))
    return s, L, paths


def test_calibrate_then_merge_with_the_response(bracket, tmp_path, capsys):
    s, L, paths = bracket
    resp = tmp_path / "response.json"
    assert main(["hdr", "calibrate", *paths, "--exposure-us", ",".join(map(str, US)), "--out", str(resp),
                 "--camera", "probe"]) == 0
    spec = json.loads(resp.read_text())
    assert spec["camera"] == "probe" and spec["model"] == "table"
    assert response.is_monotonic(response.inverse_table(spec), strict=True)
    out = tmp_path / "merged.exr"
    assert main(["hdr", "merge", *paths, "--exposure-us", ",".join(map(str, US)), "--response", str(resp),
                 "--out", str(out)]) == 0
    rad = image_files.read_exr(out)
    mask = cv2.imread(str(tmp_path / "merged.clipped.png"), cv2.IMREAD_GRAYSCALE)
    meta = json.loads((tmp_path / "merged.json").read_text())
    assert mask[5, 5] == 255 and mask[20, 20] == 0 and meta["response"]["source"] == "file"
    ok = mask == 0
    d = np.log(rad[ok]) - np.log(L[ok])
    assert np.sqrt(np.mean((d - d.mean()) ** 2)) < 0.03
    # the lamp: at least the saturation level over the shortest exposure, in the curve's own scale
    scale = np.exp(d.mean())
    physical = s.radiance_per_unit / (US[0] * 1e-6) * scale
    assert (rad[5, 5] >= 0.95 * physical).all()


def test_merge_without_response_calibrates_from_the_images(bracket, tmp_path):
    _, L, paths = bracket
    out = tmp_path / "m.exr"
    assert main(["hdr", "merge", *paths, "--exposure-us", ",".join(map(str, US)), "--out", str(out)]) == 0
    meta = json.loads((tmp_path / "m.json").read_text())
    assert meta["response"]["source"] == "calibrated from these images"
    assert np.isfinite(image_files.read_exr(out)).all()


@pytest.mark.parametrize("args, message", [
    (["--exposure-us", "50,200,800"], "4 images but 3 exposures"),
    (["--exposure-us", "50,200,0,3200"], "positive"),
    (["--exposure-us", "50,200,-8,3200"], "positive"),
    (["--exposure-us", "-50,200,800,3200"], "positive"),  # a leading minus is a value, not an option
    (["--exposure-us", "50,2x0,800,3200"], "integer microseconds"),
])
def test_bad_exposure_lists_are_one_line_errors(bracket, tmp_path, capsys, args, message):
    _, _, paths = bracket
    rc = main(["hdr", "merge", *paths, *args, "--out", str(tmp_path / "x.exr")])
    assert rc == 2  # a usage error (argparse's, for a list that is not numbers) or an input error
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and err.count("\n") == 1
    assert not (tmp_path / "x.exr").exists()


def test_existing_outputs_are_kept_and_mismatched_sizes_refused(bracket, tmp_path, capsys):
    _, _, paths = bracket
    out = tmp_path / "keep.exr"
    out.write_bytes(b"user data")
    lst = ",".join(map(str, US))
    assert main(["hdr", "merge", *paths, "--exposure-us", lst, "--out", str(out)]) != 0
    assert out.read_bytes() == b"user data"
    assert main(["hdr", "calibrate", *paths, "--exposure-us", lst, "--out", paths[0]]) != 0
    small = tmp_path / "small.png"
    image_files.write_png(small, np.zeros((10, 10, 3), np.uint8))
    assert main(["hdr", "merge", *paths[:3], str(small), "--exposure-us", lst, "--out", str(tmp_path / "y.exr")]) != 0
    err = capsys.readouterr().err
    assert "already exists" in err and "one of the inputs" in err and "differ in size" in err


def test_a_16_bit_bracket_merges(tmp_path):
    s = SensorModel(response=Response("gamma", 2.2), bit_depth=16)
    L = _scene(24, 32)
    paths = []
    for t in US:
        p = tmp_path / f"g{t}.png"
        image_files.write_png(p, s.expose(L, t, 1.0, np.random.default_rng(t)))
        paths.append(str(p))
    out = tmp_path / "h.exr"
    assert main(["hdr", "merge", *paths, "--exposure-us", ",".join(map(str, US)), "--out", str(out)]) == 0
    rad = image_files.read_exr(out)
    ok = cv2.imread(str(tmp_path / "h.clipped.png"), cv2.IMREAD_GRAYSCALE) == 0
    d = np.log(rad[ok]) - np.log(L[ok])
    assert np.sqrt(np.mean((d - d.mean()) ** 2)) < 0.03
