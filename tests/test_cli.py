"""Bad input at the command line: one line on stderr, a non-zero exit, no partial output."""
import json
import subprocess
import sys

import numpy as np
import pytest

from processing.formats import image_files
from processing.formats.take import FrameRecord, write_take
from rig.cli.main import main


def _run(capsys, *argv):
    rc = main(list(argv))
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _map(tmp_path, name="env.exr", value=1.0, nan=False):
    img = np.full((16, 32, 3), value, np.float32)
    if nan:
        img[3, 4, 1] = np.nan
    return image_files.write_exr(tmp_path / name, img)


def test_bake_writes_complete_products(tmp_path, capsys):
    rc, out, err = _run(capsys, "bake", str(_map(tmp_path)), "--out", str(tmp_path / "p"), "--roughness", "0,0.5")
    assert rc == 0, err
    maps = json.loads((tmp_path / "p" / "maps.json").read_text())
    assert [s["roughness"] for s in maps["specular"]] == [0.0, 0.5]
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


@pytest.mark.parametrize("case", ["missing", "nan", "png", "odd_aspect", "exists", "bad_roughness"])
def test_bake_bad_input(tmp_path, capsys, case):
    src = str(_map(tmp_path, nan=(case == "nan")))
    out = tmp_path / "p"
    args = ["bake", src, "--out", str(out)]
    if case == "missing":
        args[1] = str(tmp_path / "nope.hdr")
    if case == "png":
        (tmp_path / "x.png").write_bytes(b"")
        args[1] = str(tmp_path / "x.png")
    if case == "odd_aspect":
        image_files.write_exr(tmp_path / "sq.exr", np.ones((16, 16, 3), np.float32))
        args[1] = str(tmp_path / "sq.exr")
    if case == "exists":
        out.mkdir()
        (out / "keep.txt").write_text("user data")
    if case == "bad_roughness":
        args += ["--roughness", "0,1.5"]
    rc, _, err = _run(capsys, *args)
    assert rc != 0
    assert err.startswith("error: ") and err.count("\n") == 1
    if case == "exists":
        assert (out / "keep.txt").read_text() == "user data"
    else:
        assert not out.exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_process_rejects_unknown_take_version(tmp_path, capsys):
    probe = {"type": "mirror_ball", "center_px": [8.0, 8.0], "radius_px": 7.0, "distance": 12.0}
    frames = [(FrameRecord("probe", "p.png", 100, 1.0, 0, 0), np.zeros((16, 16, 3), np.uint8))]
    write_take(tmp_path / "t", {"probe": probe, "probe_to_world": np.eye(3).tolist()}, frames)
    m = json.loads((tmp_path / "t" / "manifest.json").read_text())
    m["version"] = 7
    (tmp_path / "t" / "manifest.json").write_text(json.dumps(m))
    rc, _, err = _run(capsys, "process", str(tmp_path / "t"), "--out", str(tmp_path / "p"))
    assert rc != 0 and "version 7" in err and err.count("\n") == 1
    assert not (tmp_path / "p").exists()


def test_no_traceback_from_the_installed_command(tmp_path):
    r = subprocess.run([sys.executable, "-m", "rig.cli", "process", str(tmp_path / "none"), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert r.returncode != 0
    assert "Traceback" not in r.stderr and r.stderr.startswith("error: ")


def test_bake_median_cut_and_phong_options(tmp_path, capsys):
    src = str(_map(tmp_path, value=2.0))
    rc, out, err = _run(capsys, "bake", src, "--out", str(tmp_path / "p"), "--median-cut", "8",
                        "--specular-method", "phong", "--roughness", "0.5", "--sh-window", "hanning")
    assert rc == 0, err
    lights = json.loads((tmp_path / "p" / "lights.json").read_text())
    assert lights["method"] == "median_cut" and len(lights["lights"]) == 8
    maps = json.loads((tmp_path / "p" / "maps.json").read_text())
    assert maps["specular_method"] == "phong" and maps["sh_window"]["kind"] == "hanning"
    rc, _, err = _run(capsys, "bake", src, "--out", str(tmp_path / "q"), "--median-cut", "12")
    assert rc != 0 and "power of two" in err
