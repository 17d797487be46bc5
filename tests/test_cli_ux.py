"""The command line as a newcomer meets it (issue #15): no wrong picture, checks before work, one
line per problem, progress on long work. Behaviour that is the CLI's runs it as a subprocess."""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from processing.formats import image_files
from rig.cli.main import build_parser, main

ROOT = Path(__file__).resolve().parents[1]
MEMORIAL = ROOT.parent / "shared" / "data" / "memorial"
# The true exposures of memorial0061..0064 are 32, 16, 8 and 4 s (longest first).
MEMORIAL_US = [32_000_000, 16_000_000, 8_000_000, 4_000_000]


def cli(*args, cwd=None, stdin=None, env=None):
    """``lightrig ARGS`` as its own process, piped (not a terminal)."""
    return subprocess.run([sys.executable, "-m", "rig.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, stdin=stdin, env=env, timeout=300)


PROGRESS_LINE = re.compile(r"^  \S.* \d+\.\d\d s( \(.*\))?$")  # "  merge 0.41 s": a finished stage


def one_error_line(r) -> str:
    """The one line a refused command prints (beside the progress lines of the stages it finished)."""
    assert r.returncode != 0, r.stdout + r.stderr
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not PROGRESS_LINE.match(ln)]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    return lines[0]


@pytest.fixture(scope="module")
def small_take(tmp_path_factory) -> Path:
    from rig.capture.record import record_sim_take

    return record_sim_take(tmp_path_factory.mktemp("take") / "t", seed=3, probe_size=64, scene_size=(48, 32))


def _walk(parser, path=("lightrig",)):
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                yield from _walk(sub, (*path, name))
        elif not isinstance(a, argparse._HelpAction):
            yield " ".join(path), a


# ----------------------------------------------------------------------------- wrong results
def test_an_object_is_seen_by_the_take_scene_camera(tmp_path):
    """`render --object` and `--scene` without [camera] render from the take's scene camera, like
    the default scene: the sphere lands where the take's camera projects it."""
    from processing.formats.products import load_products
    from processing.render import render_composite
    from processing.render.scene import Scene, SceneObject
    from rig.capture.record import record_sim_take

    text = (ROOT / "config" / "sim_rig.toml").read_text()
    text = text.replace('world = "world.toml"', f'world = "{ROOT / "config" / "world.toml"}"')
    text = text.replace("position = [0.0, 1.0, 3.0]", "position = [2.5, 1.2, 1.5]")
    (tmp_path / "rig.toml").write_text(text)
    take = record_sim_take(tmp_path / "t", seed=2, rig=tmp_path / "rig.toml", probe_size=64, scene_size=(160, 90))
    assert main(["process", str(take), "--out", str(tmp_path / "p")]) == 0
    bg = take / "scene_000.png"
    sphere = "sphere radius=0.5 position=0,0.5,0"
    scene_file = tmp_path / "s.toml"
    scene_file.write_text('[[objects]]\ntype = "sphere"\nradius = 0.5\nposition = [0, 0.5, 0]\n')
    outs = {}
    for name, extra in (("default", []), ("object", ["--object", sphere]), ("scene", ["--scene", str(scene_file)])):
        outs[name] = tmp_path / f"{name}.png"
        assert main(["render", str(tmp_path / "p"), "--background", str(bg), "--out", str(outs[name]), *extra]) == 0
    ref = image_files.read_ldr_image(outs["default"])
    assert np.array_equal(ref, image_files.read_ldr_image(outs["object"]))
    assert np.array_equal(ref, image_files.read_ldr_image(outs["scene"]))
    # Independent truth: the take's own camera (manifest intrinsics and pose) projects the sphere's centre.
    m = json.loads((take / "manifest.json").read_text())["cameras"]["scene"]
    k, c2w = m["intrinsics"], np.asarray(m["camera_to_world"], float)
    x = np.linalg.inv(c2w) @ np.array([0.0, 0.5, 0.0, 1.0])
    u, v = k["fx"] * x[0] / x[2] + k["cx"], k["fy"] * x[1] / x[2] + k["cy"]
    res = render_composite(load_products(tmp_path / "p"), bg, Scene(objects=[SceneObject("sphere", radius=0.5,
                                                                                       position=(0, 0.5, 0))]))
    mask = res.object_mask
    ys, xs = np.nonzero(mask > 0.5)
    assert abs(xs.mean() - u) < 2.0 and abs(ys.mean() - v) < 2.0
    assert not (abs(u - 80) < 5 and abs(v - 45) < 5)  # the take's camera really is elsewhere than the default


def _take_frames(take: Path) -> tuple[list[Path], list[int]]:
    frames = json.loads((take / "manifest.json").read_text())["frames"]
    probe = [f for f in frames if f["role"] == "probe"]
    return [take / f["file"] for f in probe], [int(f["exposure_us"]) for f in probe]


def test_hdr_merge_refuses_reversed_exposures_as_process_does(small_take, tmp_path):
    paths, us = _take_frames(small_take)
    r = cli("hdr", "merge", *paths, "--exposure-us", ",".join(map(str, us[::-1])), "--out", tmp_path / "m.exr")
    line = one_error_line(r)
    assert "contradicts their exposure times" in line and "--exposure-us" in line
    assert list(tmp_path.iterdir()) == []
    r = cli("hdr", "calibrate", *paths, "--exposure-us", ",".join(map(str, us[::-1])), "--out", tmp_path / "r.json")
    assert "contradicts their exposure times" in one_error_line(r)
    assert cli("hdr", "merge", *paths, "--exposure-us", ",".join(map(str, us)), "--out", tmp_path / "ok.exr").returncode == 0


@pytest.mark.skipif(not MEMORIAL.is_dir(), reason="../shared/data/memorial is absent")
def test_hdr_merge_refuses_memorial_with_its_exposures_reversed(tmp_path):
    paths = [MEMORIAL / f"memorial006{i}.png" for i in (1, 2, 3, 4)]
    r = cli("hdr", "merge", *paths, "--exposure-us", "100,200,400,800", "--out", tmp_path / "m.exr")
    assert "contradicts their exposure times" in one_error_line(r)
    assert not (tmp_path / "m.exr").exists()
    # in their true order (longest first) they merge, with no word about the order
    r = cli("hdr", "merge", *paths, "--exposure-us", ",".join(map(str, MEMORIAL_US)), "--out", tmp_path / "ok.exr")
    assert r.returncode == 0, r.stderr
    assert "order" not in r.stdout + r.stderr


def test_a_duplicated_frame_is_not_a_bracket(small_take, tmp_path):
    paths, _ = _take_frames(small_take)
    r = cli("hdr", "calibrate", paths[2], paths[2], "--exposure-us", "100,200", "--out", tmp_path / "r.json")
    line = one_error_line(r)
    assert "frames 0 and 1 are the same image" in line
    assert not (tmp_path / "r.json").exists()


@pytest.mark.skipif(not MEMORIAL.is_dir(), reason="../shared/data/memorial is absent")
def test_calibration_residuals_come_with_what_to_expect(tmp_path):
    one_stop = [MEMORIAL / f"memorial00{i}.png" for i in range(61, 70)]
    us = [32_000_000 >> k for k in range(9)]
    r = cli("hdr", "calibrate", *one_stop, "--exposure-us", ",".join(map(str, us)), "--out", tmp_path / "a.json")
    assert r.returncode == 0 and "under 0.3" in r.stdout and "warning" not in r.stderr, r.stdout + r.stderr
    rms = json.loads((tmp_path / "a.json").read_text())["residual_rms"]
    assert max(rms) <= 0.3
    # two stops apart, the nominal shutter times of this film bracket disagree with the frames
    two_stop = [MEMORIAL / f"memorial00{i}.png" for i in (61, 63, 65, 67, 69, 71, 73, 75)]
    us = [32_000_000 >> (2 * k) for k in range(8)]
    r = cli("hdr", "calibrate", *two_stop, "--exposure-us", ",".join(map(str, us)), "--out", tmp_path / "b.json")
    assert r.returncode == 0, r.stderr
    rms = json.loads((tmp_path / "b.json").read_text())["residual_rms"]
    assert (max(rms) > 0.5) == ("residuals are high" in r.stderr)


# ----------------------------------------------------------------------------- checks before work
def _forbid(monkeypatch, *targets):
    def boom(*a, **k):
        raise AssertionError("work started before the arguments were checked")

    for mod, name in targets:
        monkeypatch.setattr(mod, name, boom)


def test_outputs_are_checked_before_any_work(small_take, tmp_path, monkeypatch, capsys):
    import processing.formats.image_files as imf
    import processing.formats.take as take_mod
    import processing.render as render_mod

    assert main(["process", str(small_take), "--out", str(tmp_path / "p")]) == 0
    capsys.readouterr()
    _forbid(monkeypatch, (take_mod, "read_take"), (imf, "read_hdr_image"), (render_mod, "render_composite"))
    bg = small_take / "scene_000.png"
    image_files.write_exr(tmp_path / "env.exr", np.ones((16, 32, 3), np.float32))
    (tmp_path / "c.exr").write_bytes(b"user data")
    (tmp_path / "c.png").write_bytes(b"user png")
    cases = [
        (["process", str(small_take), "--out", str(tmp_path / "p")], "already exists"),
        (["bake", str(tmp_path / "env.exr"), "--out", str(tmp_path / "p")], "already exists"),
        (["render", str(tmp_path / "p"), "--background", str(bg), "--out", str(tmp_path / "c.jpg")], ".png or .exr"),
        (["render", str(tmp_path / "p"), "--background", str(bg), "--out", str(tmp_path / "c.png")], "already exists"),
        (["render", str(tmp_path / "p"), "--background", str(bg), "--out", str(tmp_path / "n.png"), "--exr"], None),
        (["render", str(tmp_path / "p"), "--background", str(bg), "--out", str(tmp_path / "d.png"), "--exr"], None),
        (["render", str(tmp_path / "p"), "--background", str(tmp_path), "--out", str(tmp_path / "e.png")],
         "is a directory"),
    ]
    (tmp_path / "n.exr").write_bytes(b"theirs")  # --exr's own name exists: refused too, not overwritten
    (tmp_path / "d.exr").mkdir()
    for argv, message in cases:
        rc = main(argv)
        err = capsys.readouterr().err
        assert rc != 0 and err.count("\n") == 1 and err.startswith("error: "), (argv, err)
        if message:
            assert message in err, (argv, err)
    assert (tmp_path / "c.exr").read_bytes() == b"user data" and (tmp_path / "c.png").read_bytes() == b"user png"
    assert (tmp_path / "n.exr").read_bytes() == b"theirs" and not (tmp_path / "n.png").exists()


def test_numeric_options_have_ranges_and_one_line_errors(small_take, tmp_path):
    for value in ("-5", "0", "100000", "abc"):
        r = cli("process", small_take, "--out", tmp_path / "p", "--env-height", value)
        line = one_error_line(r)
        assert "--env-height" in line and "lightrig process --help" in line
        assert r.returncode == 2
    assert not (tmp_path / "p").exists()
    # every numeric option of every command states its range in its help
    numeric = [(cmd, a) for cmd, a in _walk(build_parser())
               if a.type in (int, float) or getattr(a.type, "__name__", "") in ("integer", "number")]
    assert len(numeric) > 20
    stated = re.compile(r"\d\.\.[\d-]|in [\[(]-?[\d.]+, |\d or more")
    silent = [f"{cmd} {a.option_strings}" for cmd, a in numeric if not stated.search(a.help or "")]
    assert not silent, f"numeric options whose help states no range: {silent}"


def test_a_map_too_big_for_the_machine_is_refused_before_work(tmp_path, monkeypatch, capsys):
    from processing.formats import limits

    image_files.write_exr(tmp_path / "env.exr", np.ones((512, 1024, 3), np.float32))
    monkeypatch.setattr(limits, "memory_budget", lambda max_memory_mb=0: 64 << 20)  # a 64 MB machine
    rc = main(["bake", str(tmp_path / "env.exr"), "--out", str(tmp_path / "p")])
    err = capsys.readouterr().err
    assert rc != 0 and "would need about" in err and err.count("\n") == 1
    assert not (tmp_path / "p").exists()


def test_every_option_has_help():
    missing = [f"{cmd} {a.option_strings or a.dest}" for cmd, a in _walk(build_parser()) if not a.help]
    assert not missing, f"options without help: {missing}"


def test_the_daemon_never_writes_into_a_take_or_a_foreign_folder(small_take, tmp_path):
    inbox = tmp_path / "in"
    inbox.mkdir()
    take = tmp_path / "take1"
    shutil.copytree(small_take, take)
    before = sorted(p.name for p in take.iterdir())
    line = one_error_line(cli("daemon", "--watch", inbox, "--out", take, "--once"))
    assert "is a take" in line
    assert sorted(p.name for p in take.iterdir()) == before
    other = tmp_path / "docs"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    assert "not empty" in one_error_line(cli("daemon", "--watch", inbox, "--out", other, "--once"))
    assert sorted(p.name for p in other.iterdir()) == ["notes.txt"]
    # a new folder, then the same folder again (an earlier daemon's OUT), are accepted
    for _ in range(2):
        r = cli("daemon", "--watch", inbox, "--out", tmp_path / "out", "--once")
        assert r.returncode == 0, r.stderr


# ----------------------------------------------------------------------------- one line per problem
def test_each_warning_is_printed_once(small_take, tmp_path):
    take = tmp_path / "dup"
    shutil.copytree(small_take, take)
    mp = take / "manifest.json"
    m = json.loads(mp.read_text())
    probe = [f for f in m["frames"] if f["role"] == "probe"]
    extra = dict(probe[2], file="probe_copy.png")  # the same exposure twice: averaged, with a warning
    shutil.copy(take / probe[2]["file"], take / "probe_copy.png")
    m["frames"].append(extra)
    mp.write_text(json.dumps(m))
    r = cli("process", take, "--out", tmp_path / "p")
    assert r.returncode == 0, r.stderr
    text = r.stdout + r.stderr
    assert text.count("have the same exposure x gain") == 1, text
    assert "WARNING" not in text


def test_a_refused_process_prints_only_its_error(small_take, tmp_path):
    take = tmp_path / "rev"
    shutil.copytree(small_take, take)
    mp = take / "manifest.json"
    m = json.loads(mp.read_text())
    probe = [f for f in m["frames"] if f["role"] == "probe"]
    for f, us in zip(probe, [f["exposure_us"] for f in probe][::-1]):
        f["exposure_us"] = us
    mp.write_text(json.dumps(m))
    r = cli("process", take, "--out", tmp_path / "p")
    assert "contradicts their exposure times" in one_error_line(r)
    assert r.stdout == ""


def test_opencv_log_lines_do_not_leak(tmp_path):
    import cv2

    cv2.imwrite(str(tmp_path / "full.hdr"), np.ones((64, 128, 3), np.float32))
    data = (tmp_path / "full.hdr").read_bytes()
    (tmp_path / "cut.hdr").write_bytes(data[: len(data) // 3])
    env = {k: v for k, v in os.environ.items() if k != "OPENCV_LOG_LEVEL"}
    line = one_error_line(cli("bake", tmp_path / "cut.hdr", "--out", tmp_path / "p", env=env))
    assert "cut.hdr" in line and "[ERROR" not in line


def test_a_directory_where_a_file_is_expected_is_named_so(small_take, tmp_path):
    r = cli("hdr", "merge", tmp_path, "--exposure-us", "100", "--out", tmp_path / "m.exr")
    assert "is a directory" in one_error_line(r)
    r = cli("bake", tmp_path, "--out", tmp_path / "p")
    assert "is a directory" in one_error_line(r)


def test_negative_values_get_the_real_message(small_take, tmp_path):
    paths, us = _take_frames(small_take)
    r = cli("hdr", "merge", *paths, "--exposure-us", ",".join(["-100"] + list(map(str, us[1:]))),
            "--out", tmp_path / "m.exr")
    assert "positive" in one_error_line(r)


# ----------------------------------------------------------------------------- progress
def test_long_commands_report_one_line_per_stage_when_piped(small_take, tmp_path):
    r = cli("sim", "record", "--out", tmp_path / "t")
    assert r.returncode == 0, r.stderr
    stages = [ln.split()[0:2] for ln in r.stderr.splitlines()]
    assert ["probe", "bracket"] in stages and ["scene", "frame"] in stages
    r = cli("process", small_take, "--out", tmp_path / "p")
    assert r.returncode == 0, r.stderr
    named = {ln.split()[0] for ln in r.stderr.splitlines()}
    assert {"read", "merge", "unwrap", "specular", "write"} <= named, r.stderr
    assert all(ln.rstrip().endswith("s") or ")" in ln for ln in r.stderr.splitlines())
    assert r.stdout.startswith("wrote ")  # the result on stdout, the progress on stderr


class _Tty:
    def __init__(self):
        self.parts: list[str] = []

    def write(self, s):
        self.parts.append(s)
        return len(s)

    def flush(self):
        pass

    def isatty(self):
        return True


@pytest.mark.parametrize("verbose", [0, 1])
def test_on_a_terminal_stage_lines_stay_only_with_v(verbose):
    from rig.cli.progress import Progress

    tty = _Tty()
    with Progress("baking", verbose, stream=tty) as p:
        t = p.timings()
        t["merge"] = 0.25
        t.update({"unwrap": 0.5})
        p.step("probe bracket", 1, 2)
        p.step("probe bracket", 2, 2)
    text = "".join(tty.parts)
    assert ("merge 0.25 s" in text and "unwrap 0.50 s" in text and "probe bracket" in text) == bool(verbose)
    assert dict(t) == {"merge": 0.25, "unwrap": 0.5}


def test_objects_are_counted_from_one_in_every_message(small_take, tmp_path, capsys):
    assert main(["process", str(small_take), "--out", str(tmp_path / "p")]) == 0
    bg = str(small_take / "scene_000.png")
    base = ["render", str(tmp_path / "p"), "--background", bg, "--out", str(tmp_path / "c.png")]
    scene = tmp_path / "s.toml"
    scene.write_text('[[objects]]\ntype = "sphere"\n[[objects]]\ntype = "sphere"\n[objects.material]\nroughness = 3\n')
    capsys.readouterr()
    for extra in (["--object", "sphere radius=0.5", "--object", "sphere radius=-1"],
                  ["--object", "sphere", "--object", "sphere roughness=2"], ["--scene", str(scene)]):
        assert main(base + extra) != 0
        err = capsys.readouterr().err
        assert "object 2" in err and "object 1" not in err and "objects[" not in err, err
    assert not (tmp_path / "c.png").exists()


def test_a_radiance_map_declaring_a_huge_size_is_refused_before_decoding(tmp_path, capsys):
    import cv2

    from processing.formats import limits

    cv2.imwrite(str(tmp_path / "ok.hdr"), np.ones((64, 128, 3), np.float32))
    with open(tmp_path / "ok.hdr", "rb") as f:
        assert limits.declared_size(f.fileno()) == (128, 64, 12)  # as cv2 wrote it: 64 rows of 128
    (tmp_path / "huge.hdr").write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 200000 +X 400000\n" + bytes(64))
    rc = main(["bake", str(tmp_path / "huge.hdr"), "--out", str(tmp_path / "p")])
    err = capsys.readouterr().err
    assert rc != 0 and "400000 x 200000" in err and err.count("\n") == 1 and not (tmp_path / "p").exists()
