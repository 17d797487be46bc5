"""``lightrig bench`` output: plain rows on a pipe, one progress line per stage, a Pareto plot that explains itself.

The command runs once (module fixture) on the two cheapest stages, ``sh`` and ``lights`` (about 2 s
together with --quick), with stdout and stderr piped, as ``lightrig bench | ...`` would run it.
"""
from __future__ import annotations

import io
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

from processing.errors import InputError
from rig.bench import COLUMNS, print_rows, run_bench
from rig.benchmarks.pareto_plot import (
    FRONT_COLOUR,
    MARGIN_L,
    MARGIN_R,
    MARGIN_T,
    PANEL_W,
    PLOT_H,
    pareto_figure,
    pareto_front,
    pareto_plot,
    render_figure,
    series_colour,
)

STAGES = ("sh", "lights")
ROOT = Path(__file__).resolve().parents[1]


def _env() -> dict:
    """The test's environment without what makes rich treat a pipe as a terminal."""
    env = {k: v for k, v in os.environ.items() if k not in ("FORCE_COLOR", "TTY_COMPATIBLE", "TTY_INTERACTIVE")}
    env["COLUMNS"] = "80"  # the width the table wrapped at before
    return env


@pytest.fixture(scope="module")
def piped(tmp_path_factory):
    """One piped run of ``python -m rig.cli bench --quick`` on ``STAGES``: the process, its JSON rows and the plot."""
    d = tmp_path_factory.mktemp("bench")
    cmd = [sys.executable, "-m", "rig.cli", "bench", "--quick", "--json", str(d / "rows.json"), "--plot", str(d / "plot.png")]
    for st in STAGES:
        cmd += ["--stage", st]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=_env(), timeout=120)
    assert proc.returncode == 0, proc.stderr
    return proc, json.loads((d / "rows.json").read_text())["rows"], d / "plot.png"


def test_piped_rows_are_one_line_each(piped):
    proc, rows, _ = piped
    lines = proc.stdout.splitlines()
    assert len(rows) > 1
    assert len(lines) == 1 + len(rows)
    assert lines[0].split("\t") == list(COLUMNS)
    for line, r in zip(lines[1:], rows):
        cells = line.split("\t")
        assert len(cells) == len(COLUMNS), line
        assert cells[0] == r["stage"] and cells[1].startswith(r["method"])
    # Rows past 80 columns: a table at the pipe's default width would have wrapped them.
    assert max(len(line) for line in lines) > 80


def test_piped_progress_is_one_stderr_line_per_stage(piped):
    proc, rows, plot = piped
    lines = proc.stderr.splitlines()
    assert len(lines) == len(STAGES) + 2, proc.stderr  # the stages, then the JSON and plot written
    for st, line in zip(STAGES, lines):
        m = re.fullmatch(rf"  {st} (\d+\.\d\d) s \((\d+) rows?\)", line)
        assert m, line
        assert int(m.group(2)) == sum(r["stage"] == st for r in rows)
    assert lines[-2].endswith(f"({len(rows)} rows)") and lines[-1] == f"wrote {plot}"


def test_cli_plot_is_the_figure_of_its_rows(piped):
    _, rows, plot = piped
    img = cv2.imread(str(plot))
    assert img is not None and img.shape == render_figure(pareto_figure(rows)).shape


def test_plot_panels_name_methods_metric_and_front(piped):
    _, rows, _ = piped
    panels = {p.title: p for p in pareto_figure(rows)}
    assert set(panels) == set(STAGES)
    p = panels["lights"]
    plotted = [r for r in rows if r["stage"] == "lights" and r["error"]]
    assert {s.method for s in p.series} == {r["method"] for r in plotted}
    assert all(s.method in s.label for s in p.series)
    assert "rel_rms_luminance" in p.y_label and p.note  # the metric, named and described
    # The front: faster and better by turns, and no plotted point beats any of it on both counts.
    assert p.front and all(t0 < t1 and e0 > e1 for (t0, e0), (t1, e1) in zip(p.front, p.front[1:]))
    for r in plotted:
        assert not any(r["seconds"] <= t and r["error"] < e for t, e in p.front if (r["seconds"], r["error"]) != (t, e))


def _row(method, seconds, error, stage="irradiance", metric="rel_rms_luminance", peer=None, **params):
    return {"stage": stage, "method": method, "params": params, "seconds": seconds, "error": error,
            "error_metric": metric, "peer": peer}


SYNTHETIC = [
    _row("ours", 1e-3, 1e-3, map="a"), _row("ours", 1e-2, 1e-4, map="b"),
    _row("peer", 2e-3, 5e-3, peer="someone", map="a"), _row("peer", 5e-4, 2e-2, peer="someone", map="b"),
    _row("SH9 window=auto", 1e-3, 0.7, map="sun1e5"),
    _row("brute force", 0.3, None, metric=None, peer="reference"),  # no error: not plotted
    _row("unnamed", 1e-3, 0.1, stage="other", metric=None),
]


def test_pareto_front_keeps_only_non_dominated_points():
    pts = [(1e-3, 1e-3), (1e-2, 1e-4), (2e-3, 5e-3), (5e-4, 2e-2), (1e-3, 0.7), (1e-2, 1e-4)]
    assert pareto_front(pts) == [(5e-4, 2e-2), (1e-3, 1e-3), (1e-2, 1e-4)]


def test_outliers_are_named_with_their_params():
    irr, other = pareto_figure(SYNTHETIC)
    assert [s.label for s in irr.series] == ["ours", "peer [someone]", "SH9 window=auto"]
    assert [(o.seconds, o.error) for o in irr.outliers] == [(1e-3, 0.7)]  # median 5e-3: only 0.7 is over 10x
    assert "SH9 window=auto" in irr.outliers[0].text and "map=sun1e5" in irr.outliers[0].text
    assert other.y_label == "error: metric not named (log)" and not other.outliers


def test_render_draws_every_series_and_the_front():
    panels = pareto_figure(SYNTHETIC)
    img = render_figure(panels)  # RGB
    plot_area = img[MARGIN_T : MARGIN_T + PLOT_H + 1, MARGIN_L : PANEL_W - MARGIN_R + 1]  # the first panel's, no legend

    def drawn(colour) -> bool:
        return bool((plot_area == colour).all(axis=-1).any())

    assert drawn(FRONT_COLOUR)  # drawn in no other mark's colour, without antialiasing
    assert all(drawn(series_colour(i)) for i in range(len(panels[0].series)))


def test_plot_of_rows_without_errors_is_refused(tmp_path):
    with pytest.raises(InputError, match="no rows with both a run time and an error"):
        pareto_plot([SYNTHETIC[5]], tmp_path / "p.png")
    assert not (tmp_path / "p.png").exists()


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_terminal_gets_the_table_and_a_pipe_plain_lines(monkeypatch):
    for k in ("FORCE_COLOR", "TTY_COMPATIBLE", "NO_COLOR"):
        monkeypatch.delenv(k, raising=False)
    rows = [{**SYNTHETIC[0], "method": "tab\there\nand a line break"}]
    tty, pipe = _Terminal(), io.StringIO()
    print_rows(rows, tty)
    print_rows(rows, pipe)
    assert "┏" in tty.getvalue() and "lightrig bench:" in tty.getvalue()  # the rich table
    lines = pipe.getvalue().splitlines()
    assert len(lines) == 2 and lines[1].split("\t")[1] == "tab here and a line break"


def test_plot_name_is_checked_before_any_stage_runs(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "rig.cli", "bench", "--quick", "--stage", "sh", "--plot",
                           str(tmp_path / "plot.jpg")], capture_output=True, text=True, cwd=ROOT, env=_env(), timeout=60)
    assert proc.returncode != 0 and proc.stdout == ""
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()]  # one line
    assert "--plot" in proc.stderr and ".png" in proc.stderr


def test_unknown_stage_is_refused_in_one_line_before_any_runs():
    out, err = io.StringIO(), io.StringIO()
    with pytest.raises(InputError, match=r"unknown bench stage\(s\) nope \(known: merge, ") as exc:
        run_bench(True, ["sh", "nope"], out=out, err=err)
    assert "\n" not in str(exc.value) and out.getvalue() == err.getvalue() == ""


def test_a_benchmark_piped_to_a_reader_that_stops_early_ends_quietly():
    # `python -m benchmarks.X | head -1`: the reader closes the pipe after a line; the benchmark must not
    # end with a BrokenPipeError traceback (nor the interpreter's own at exit), and reports SIGPIPE's 141
    code = ("import sys\nfrom rig.benchmarks.common import run_main\n"
            "def main():\n    for i in range(200000):\n        print('row', i)\n    return 0\n"
            "sys.exit(run_main(main))\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout.readline() == b"row 0\n"
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 141
    assert err == ""
