"""`lightrig calibrate`, `calibrate board` and `sim calibration` as an operator meets them (issue #15):
outputs refused before any work, no traceback without a terminal, progress on long work, a board
caption inside the page, and every option documented with its range."""
import argparse
import json
import os
import re
import select
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

from rig.calibration.board import (
    BoardSpec,
    CalibrationError,
    board_caption,
    board_image,
    caption_box,
    caption_layout,
    write_board,
)
from rig.calibration.calibration_set import load_set
from rig.calibration.interactive import interactive
from sim.calibration_views import write_calibration_set

ROOT = Path(__file__).resolve().parents[1]
TINY = dict(n_scene=3, n_probe=3, n_shared=3, n_ball=2, n_response=3, supersample=1)
# rich reads these to force (or forbid) a terminal: the tests choose for themselves
_RICH_ENV = ("FORCE_COLOR", "NO_COLOR", "TTY_COMPATIBLE", "TTY_INTERACTIVE", "COLUMNS", "LINES")


def _env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in _RICH_ENV}
    return {**env, **extra}


def cli(*argv, stdin=subprocess.DEVNULL, timeout=120) -> subprocess.CompletedProcess:
    """``python -m rig.cli ARGV`` as an operator runs it, with its output captured."""
    return subprocess.run([sys.executable, "-m", "rig.cli", *map(str, argv)], cwd=ROOT, stdin=stdin,
                          capture_output=True, text=True, timeout=timeout, env=_env())


def one_line_error(r: subprocess.CompletedProcess, *words: str) -> None:
    assert r.returncode != 0, r.stdout + r.stderr
    assert r.stderr.startswith("error: ") and r.stderr.count("\n") == 1, r.stderr
    assert "Traceback" not in r.stderr
    for w in words:
        assert w in r.stderr, r.stderr


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A small rendered set, and the progress it reported while being written."""
    events = []
    path = write_calibration_set(tmp_path_factory.mktemp("ux") / "set", seed=3, scale=0.1, counts=TINY,
                                 progress=lambda *e: events.append(e))
    return path, events


# ------------------------------------------------------------------ 1. outputs checked first
def _occupy(out: Path, case: str) -> dict[Path, bytes]:
    """Put something of the user's at ``out``; returns what must survive, byte for byte."""
    if case == "dir":
        out.mkdir()
        (out / "keep.txt").write_bytes(b"mine")
        return {out / "keep.txt": b"mine"}
    if case == "file":
        out.write_bytes(b"mine")
        return {out: b"mine"}
    if case == "views":  # an earlier wizard output: the captured views are never replaced
        (out / "views").mkdir(parents=True)
        (out / "calibration.json").write_text("{}")
        (out / "views" / "000.png").write_bytes(b"frame")
        return {out / "views" / "000.png": b"frame"}
    return {}


@pytest.mark.parametrize("case, overwrite, words", [
    ("dir", False, "already exists"),
    ("dir", True, "not a calibration output"),
    ("file", False, "not a directory"),
    ("file", True, "not a directory"),
    ("views", True, "captured views"),
    ("no_parent", False, "no such directory"),
])
def test_non_interactive_refuses_the_output_before_running_a_step(tiny, tmp_path, case, overwrite, words):
    out = tmp_path / ("missing/cal" if case == "no_parent" else "cal")
    kept = _occupy(out, case)
    r = cli("calibrate", "--non-interactive", tiny[0], "--out", out, *(["--overwrite"] if overwrite else []))
    one_line_error(r, words)
    assert r.stdout == ""  # no step ran (each prints its "step N:" line as it starts)
    assert {p: p.read_bytes() for p in kept} == kept
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_overwrite_replaces_an_earlier_calibration_and_verbose_times_each_step(tiny, tmp_path):
    out = tmp_path / "cal"
    first = cli("calibrate", "--non-interactive", tiny[0], "--out", out)
    assert (out / "calibration.json").is_file(), first.stderr
    assert not re.search(r"\d\.\d\d s ", first.stdout)  # the plain summary has no times
    (out / "report.json").write_text("stale")
    again = cli("-v", "calibrate", "--non-interactive", tiny[0], "--out", out, "--overwrite")
    rep = json.loads((out / "report.json").read_text())
    assert set(rep["steps"]) == {"scene_intrinsics", "probe_intrinsics", "ball", "probe_to_scene", "response"}
    for name, step in rep["steps"].items():
        assert step["seconds"] >= 0
        assert re.search(rf"^  {name}\s+\w+\s+\d+\.\d\d s ", again.stdout, re.M), again.stdout


def test_interactive_refuses_the_output_before_opening_cameras(tmp_path):
    kept = _occupy(tmp_path / "cal", "dir")
    # a rig file that is not there: the output is refused before the rig is even read
    r = cli("calibrate", "--out", tmp_path / "cal", "--config", tmp_path / "no-rig.toml")
    one_line_error(r, "already exists")
    assert {p: p.read_bytes() for p in kept} == kept


# ------------------------------------------------------------------ 2. no terminal
def test_interactive_without_a_terminal_is_one_line_naming_the_way_out(tmp_path):
    r = cli("calibrate", "--out", tmp_path / "cal", stdin=subprocess.DEVNULL)
    one_line_error(r, "needs a terminal", "--non-interactive DIR")
    assert list(tmp_path.iterdir()) == []  # no output, no views folder, no temporary


class _Camera:
    """Serves saved views in order, as a camera would."""

    def __init__(self, images):
        from processing.formats.take import Frame, FrameMetadata

        self.frames = [Frame(im, FrameMetadata(1000, 1.0, i, i)) for i, im in enumerate(images)]
        self.i = 0

    def capture(self, timeout_s=2.0):
        self.i += 1
        return self.frames[(self.i - 1) % len(self.frames)]


def test_end_of_input_mid_session_abandons_and_keeps_the_views(tiny, tmp_path):
    cs = load_set(tiny[0])
    cams = {role: _Camera([cs.image(f) for f in cs.views[f"{role}_intrinsics"]]) for role in ("scene", "probe")}
    keys = ["", ""]  # two captures, then Ctrl-D (or the input closes)

    def keyboard(_prompt):
        if not keys:
            raise EOFError
        return keys.pop()

    with pytest.raises(CalibrationError, match="standard input closed") as e:
        interactive(tmp_path / "cal", cs.board, cams, input_fn=keyboard, say=lambda s: None)
    assert "\n" not in str(e.value)
    assert not (tmp_path / "cal").exists()
    kept = [p for p in tmp_path.iterdir() if p.name.startswith("cal-views-")]
    assert len(kept) == 1 and len(list((kept[0] / "scene_intrinsics").glob("*.png"))) == 2


# ------------------------------------------------------------------ 3. progress
STAGES = ["scene camera board views", "probe camera board views", "shared board views (both cameras)",
          "mirror ball views", "response bracket"]


def test_write_calibration_set_reports_every_view_of_every_stage(tiny):
    _, events = tiny
    assert [s for s, done, _ in events if done == 0] == STAGES
    totals = dict(zip(STAGES, (TINY["n_scene"], TINY["n_probe"], TINY["n_shared"], TINY["n_ball"], TINY["n_response"])))
    for stage, n in totals.items():
        assert [(d, t) for s, d, t in events if s == stage] == [(k, n) for k in range(n + 1)]


def test_sim_calibration_off_a_terminal_prints_a_line_per_stage(tmp_path):
    r = cli("sim", "calibration", "--out", tmp_path / "set", "--scale", 0.1, "--views", 3)
    assert r.returncode == 0, r.stderr
    lines = r.stderr.splitlines()
    assert len(lines) == len(STAGES), r.stderr
    for line, stage, n in zip(lines, STAGES, (3, 3, 3, 3, 7)):
        assert re.fullmatch(rf"  {re.escape(stage)}: {n} rendered in \d+\.\d s", line), line
    assert r.stdout.startswith(f"wrote calibration set {tmp_path / 'set'}")


def _run_on_a_terminal(argv, timeout=120) -> tuple[int, str, str]:
    """Run the CLI with standard error on a pseudo-terminal; returns (rc, stdout, terminal output)."""
    import pty

    master, slave = pty.openpty()
    p = subprocess.Popen([sys.executable, "-m", "rig.cli", *map(str, argv)], cwd=ROOT, stdin=subprocess.DEVNULL,
                         stdout=subprocess.PIPE, stderr=slave, env=_env(TERM="xterm", COLUMNS="120"))
    os.close(slave)
    seen, deadline = b"", time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            if select.select([master], [], [], 1.0)[0]:
                try:
                    chunk = os.read(master, 65536)
                except OSError:  # the child closed the terminal
                    break
                if not chunk:
                    break
                seen += chunk
        out = p.communicate(timeout=max(1.0, deadline - time.monotonic()))[0]
    finally:
        os.close(master)
        if p.poll() is None:
            p.kill()
    return p.returncode, out.decode(), seen.decode(errors="replace")


def test_sim_calibration_on_a_terminal_shows_progress_bars(tmp_path):
    rc, out, tty = _run_on_a_terminal(["sim", "calibration", "--out", tmp_path / "set", "--scale", 0.1, "--views", 3])
    assert rc == 0, tty
    plain = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", tty)
    for stage, n in zip(STAGES, (3, 3, 3, 3, 7)):
        assert re.search(rf"{re.escape(stage)}\s+\S*\s*{n}/{n}", plain), plain[-2000:]
    assert "rendered in" not in plain  # the bars replace the log lines
    assert out.startswith("wrote calibration set")


# ------------------------------------------------------------------ sim and board outputs
@pytest.mark.parametrize("case", ["empty_dir", "dir", "file", "no_parent"])
def test_sim_calibration_never_renders_over_anything(tmp_path, case):
    out = tmp_path / ("missing/set" if case == "no_parent" else "set")
    if case == "empty_dir":
        out.mkdir()
    kept = _occupy(out, {"dir": "dir", "file": "file"}.get(case, ""))
    r = cli("sim", "calibration", "--out", out)  # full size: rendering would take over a minute
    one_line_error(r, "no such directory" if case == "no_parent" else "never overwritten")
    assert {p: p.read_bytes() for p in kept} == kept
    assert sorted(p.name for p in tmp_path.iterdir()) == ([] if case == "no_parent" else ["set"])


@pytest.mark.parametrize("name, setup, extra, words", [
    ("b.pdf", "file", [], "already exists"),
    ("b.pdf", "dir", ["--overwrite"], "not a file"),
    ("b.svg", "", [], "choose a .png or .pdf"),
    ("missing/b.png", "", [], "no such directory"),
    ("b.pdf", "file", ["--paper", "a4", "--squares-x", 12, "--squares-y", 9, "--square-length-m", 0.04],
     "already exists"),
])
def test_board_output_is_refused_before_it_is_drawn(tmp_path, name, setup, extra, words):
    out = tmp_path / name
    kept = _occupy(out, setup)
    one_line_error(cli("calibrate", "board", "--out", out, *extra), words)
    assert {p: p.read_bytes() for p in kept} == kept


def test_board_overwrite_replaces_a_file(tmp_path):
    (tmp_path / "b.png").write_bytes(b"old")
    r = cli("calibrate", "board", "--out", tmp_path / "b.png", "--overwrite", "--dpi", 100)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "b.png").read_bytes().startswith(b"\x89PNG")


# ------------------------------------------------------------------ 4. the caption fits
def _pdf_image(data: bytes) -> tuple[np.ndarray, list[float], list[float]]:
    """The grey image, the MediaBox and the image's placement (a, d, x0, y0) of a board PDF."""
    media = [float(v) for v in re.search(rb"/MediaBox \[([^\]]+)\]", data).group(1).split()]
    a, _, _, d, x0, y0 = (float(v) for v in re.search(rb"q ([-\d. ]+) cm", data).group(1).split())
    w, h = (int(re.search(rb"/%s (\d+)" % k, data).group(1)) for k in (b"Width", b"Height"))
    stream = re.search(rb"/Length (\d+) >>\nstream\n", data)
    raw = zlib.decompress(data[stream.end():stream.end() + int(stream.group(1))])
    return np.frombuffer(raw, np.uint8).reshape(h, w), media, [a, d, x0, y0]


BOARDS = {"default": BoardSpec.from_toml(None), "3x3": BoardSpec(3, 3, 0.03, 0.022),
          "3x3 small": BoardSpec(3, 3, 0.012, 0.009), "5x4": BoardSpec(5, 4, 0.02, 0.015)}


@pytest.mark.parametrize("paper", ["fit", "a4", "a3", "letter"])
@pytest.mark.parametrize("board", list(BOARDS))
@pytest.mark.parametrize("dpi, margin_mm", [(300, 10), (150, 5)])
def test_board_caption_lies_inside_the_page(tmp_path, board, paper, dpi, margin_mm):
    import cv2

    spec = BOARDS[board]
    data = write_board(spec, tmp_path / "b.pdf", dpi=dpi, paper=paper, margin_mm=margin_mm).read_bytes()
    img, media, (a, d, x0, y0) = _pdf_image(data)
    # the image is drawn whole on the page
    assert 0 <= x0 and x0 + a <= media[2] + 1e-6 and 0 <= y0 and y0 + d <= media[3] + 1e-6
    # the caption as laid out, drawn on a canvas larger than the image: any ink past the edge shows
    H, W = img.shape
    m = round(margin_mm * 1e-3 * dpi / 0.0254)
    bw, bh = W - 2 * m, H - 2 * m
    cap = caption_layout(board_caption(spec), caption_box(bw, bh, m))
    assert cap is not None and len(cap.lines) <= 4
    pad = 400
    canvas = np.full((H + 2 * pad, W + 2 * pad), 255, np.uint8)
    for line, (x, y) in zip(cap.lines, cap.origins):
        cv2.putText(canvas, line, (x + pad, y + pad), 0, cap.scale, 0, cap.thickness, cv2.LINE_AA)
    ys, xs = np.nonzero(canvas < 255)
    assert xs.min() >= pad and xs.max() < pad + W and ys.max() < pad + H, (cap, xs.max() - pad, W)
    assert ys.min() >= pad + m + bh  # under the board, not on it
    # and that is exactly the ink the PDF holds outside the board
    plain = board_image(spec, dpi, margin_mm, label=False)
    assert np.array_equal(img != plain, canvas[pad:pad + H, pad:pad + W] < 255)
    for x0_, y0_, x1, y1 in cap.boxes:  # OpenCV's own measure agrees
        assert 0 <= x0_ and x1 <= W and m + bh <= y0_ and y1 <= H


def test_caption_of_a_three_by_three_board_fits_from_the_command_line(tmp_path):
    r = cli("calibrate", "board", "--out", tmp_path / "b.pdf", "--squares-x", 3, "--squares-y", 3)
    assert r.returncode == 0, r.stderr
    img, _, _ = _pdf_image((tmp_path / "b.pdf").read_bytes())
    m = round(10e-3 * 300 / 0.0254)
    assert (img[-m:, :] < 255).any()  # a caption is there
    assert (img[-m:, -m // 2:] == 255).all() and (img[-3:, :] == 255).all()  # and nowhere near the edges


# ------------------------------------------------------------------ 5. help and ranges
COMMANDS = {"calibrate": ("calibrate",), "calibrate board": ("calibrate", "board"),
            "sim calibration": ("sim", "calibration")}


def _subparser(path: tuple[str, ...]) -> argparse.ArgumentParser:
    from rig.cli.main import build_parser

    p = build_parser()
    for name in path:
        sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
        p = sub.choices[name]
    return p


@pytest.mark.parametrize("command", list(COMMANDS))
def test_every_option_has_help_and_every_number_its_range(command):
    from rig.cli.calibrate import RANGES

    p = _subparser(COMMANDS[command])
    options = [a for a in p._actions if a.option_strings and a.dest != "help"]
    assert options
    for a in options:
        assert a.help and len(a.help) > 15, f"{command} {a.option_strings[0]} has no help"
        if a.type in (int, float):
            lo, hi, lo_open = RANGES[a.dest]
            assert re.search(r"in [\[(]" + re.escape(f"{lo:g}, "), a.help), a.help
    r = cli(*COMMANDS[command], "--help")
    assert r.returncode == 0
    for a in options:
        assert a.option_strings[0] in r.stdout


BAD_NUMBERS = [
    ("board", "--dpi", v) for v in ("0", "-300", "1e6", "nan", "inf")] + [
    ("board", "--margin-mm", v) for v in ("-1", "500")] + [
    ("board", "--squares-x", v) for v in ("2", "0", "1000")] + [
    ("board", "--squares-y", "-3"), ("board", "--square-length-m", "0"), ("board", "--square-length-m", "-0.03"),
    ("board", "--square-length-m", "50"), ("board", "--marker-length-m", "0"),
    ("sim", "--scale", "0"), ("sim", "--scale", "5"), ("sim", "--views", "2"), ("sim", "--views", "100000"),
    ("sim", "--seed", "-1"), ("sim", "--seed", str(2 ** 40)),
    ("calibrate", "--max-reprojection", "0"), ("calibrate", "--max-reprojection", "-1"),
    ("calibrate", "--max-reprojection", "1e9"),
]


def _bad_number_argv(cmd: str, flag: str, value: str, tmp_path: Path, tiny_set: Path) -> list[str]:
    base = {"board": ["calibrate", "board", "--out", tmp_path / "b.pdf"],
            "sim": ["sim", "calibration", "--out", tmp_path / "set"],
            "calibrate": ["calibrate", "--non-interactive", tiny_set, "--out", tmp_path / "cal"]}[cmd]
    return [*map(str, base), f"{flag}={value}"]


@pytest.mark.parametrize("cmd, flag, value", BAD_NUMBERS)
def test_numbers_outside_their_range_are_one_line_errors_before_any_work(tiny, tmp_path, capsys, cmd, flag, value):
    from rig.cli.main import main

    rc = main(_bad_number_argv(cmd, flag, value, tmp_path, tiny[0]))
    cap = capsys.readouterr()
    one_line_error(subprocess.CompletedProcess([], rc, cap.out, cap.err), f"error: {flag} must be in ")
    assert cap.out == "" and list(tmp_path.iterdir()) == []


def test_out_of_range_numbers_from_a_real_command_line(tiny, tmp_path):
    cases = [("board", "--dpi", "-300"), ("board", "--squares-x", "1000"), ("sim", "--seed", "-1"),
             ("sim", "--scale", "nan"), ("calibrate", "--max-reprojection", "0")]
    # all at once: each costs a Python start-up, not a render
    procs = [subprocess.Popen([sys.executable, "-m", "rig.cli", *_bad_number_argv(*c, tmp_path, tiny[0])], cwd=ROOT,
                              stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=_env()) for c in cases]
    for (_, flag, _), p in zip(cases, procs):
        out, err = p.communicate(timeout=120)
        one_line_error(subprocess.CompletedProcess(p.args, p.returncode, out, err), f"error: {flag} must be in ")
        assert out == ""
    assert list(tmp_path.iterdir()) == []
