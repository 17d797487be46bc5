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


def test_output_sizes_and_values_that_would_overflow_are_refused_before_work(tmp_path, capsys):
    huge = np.full((8, 16, 3), 3e38, np.float32)  # finite, but its integrals are not in float32
    image_files.write_exr(tmp_path / "huge.exr", huge)
    rc = main(["bake", str(tmp_path / "huge.exr"), "--out", str(tmp_path / "o1")])
    err = capsys.readouterr().err
    assert rc == 2 and "beyond" in err and err.count("\n") == 1 and not (tmp_path / "o1").exists()
    small = np.full((8, 16, 3), 0.5, np.float32)
    image_files.write_exr(tmp_path / "m.exr", small)
    levels = ",".join(f"{i / 40:.3f}" for i in range(40))
    rc = main(["bake", str(tmp_path / "m.exr"), "--out", str(tmp_path / "o2"), "--roughness", levels])
    err = capsys.readouterr().err
    assert rc == 2 and "at most 16" in err and not (tmp_path / "o2").exists()
    cfg = tmp_path / "p.toml"
    cfg.write_text("[output]\nenv_height = 4096\n")
    rc = main(["bake", str(tmp_path / "m.exr"), "--out", str(tmp_path / "o3"), "--config", str(cfg)])
    err = capsys.readouterr().err
    assert rc == 2 and "env_height" in err and not (tmp_path / "o3").exists()


def test_process_and_hdr_merge_take_names_of_any_bytes(tmp_path, capsys):
    import os
    import shutil

    from tests.test_daemon_takes import base_take

    take = base_take(tmp_path / "src")
    odd = tmp_path / os.fsdecode(b"take\xff\xfe")
    shutil.copytree(take, odd, ignore=shutil.ignore_patterns("truth"))
    out = tmp_path / os.fsdecode(b"out\xfd")
    assert main(["process", str(odd), "--out", str(out)]) == 0, capsys.readouterr().err
    assert (out / "maps.json").is_file()
    frames = sorted(p for p in odd.iterdir() if p.name.startswith("probe_"))
    m = json.loads((odd / "manifest.json").read_text())
    us = ",".join(str(f["exposure_us"]) for f in m["frames"] if f["role"] == "probe")
    renamed = []
    for i, f in enumerate(frames):
        r = odd / os.fsdecode(b"f\xff%d.png" % i)
        f.rename(r)
        renamed.append(str(r))
    merged = tmp_path / os.fsdecode(b"merged\xfe.exr")
    assert main(["hdr", "merge", *renamed, "--exposure-us", us, "--out", str(merged)]) == 0, capsys.readouterr().err
    assert image_files.read_exr(merged).shape[:2] == (64, 64)
