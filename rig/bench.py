"""Benchmarks of every stage: run time against error, beside peers, as a table, JSON and a Pareto plot.

Stage modules live in benchmarks/ (importable as rig.benchmarks); ``run_bench`` runs the chosen
stages and reports them. The command line is ``lightrig bench`` (``rig.cli.bench``).

Output follows the streams: results go to stdout (a rich table on a terminal, one tab-separated
line per row otherwise, never wrapped), progress and notes to stderr (``run_bench``: a line per
finished stage; the command line reports stages through ``rig.cli.progress``). The Pareto plot is
``rig.benchmarks.pareto_plot``.
"""
from __future__ import annotations

import importlib
import logging
import os
import platform
import re
import sys
import time
from pathlib import Path
from typing import TextIO

from processing.errors import InputError
from processing.formats.jsonio import write_json

log = logging.getLogger(__name__)

# stage -> (module, function taking quick and returning rows)
STAGE_MODULES = {
    "merge": ("rig.benchmarks.hdr_bench", "run"),
    "raw_merge": ("rig.benchmarks.raw_bench", "run"),
    "unwrap": ("rig.benchmarks.processing_bench", "bench_unwrap"),
    "sh": ("rig.benchmarks.processing_bench", "bench_sh"),
    "irradiance": ("rig.benchmarks.processing_bench", "bench_irradiance"),
    "specular": ("rig.benchmarks.processing_bench", "bench_specular"),
    "lights": ("rig.benchmarks.processing_bench", "bench_lights"),
    "render": ("rig.benchmarks.render_bench", "run"),
    "end_to_end": ("rig.benchmarks.processing_bench", "bench_end_to_end"),
    "scaling": ("rig.benchmarks.processing_bench", "bench_scaling"),
    "ball": ("rig.benchmarks.ball_hazards", "bench_rows"),
}

COLUMNS = ("stage", "method", "params", "time", "error", "metric")


def run_stages(stages: list[str], quick: bool, on_start=None, on_done=None) -> tuple[list[dict], dict]:
    """Run the stages' benchmarks in order.

    Parameters
    ----------
    stages : list of str
        Names from ``STAGE_MODULES``.
    quick : bool
        Small sizes and few repeats.
    on_start : callable, optional
        ``on_start(stage, index, count)``, called before each stage.
    on_done : callable, optional
        ``on_done(stage, rows, seconds, skipped)``, called after each stage with its row count, its
        wall time and why it was skipped (None when it ran).

    Returns
    -------
    rows : list of dict
        Every stage's rows, each with its ``stage``.
    skipped : dict
        Stage name to why it was skipped (its benchmark module could not be imported).
    """
    rows: list[dict] = []
    skipped: dict[str, str] = {}
    for i, st in enumerate(stages):
        if on_start:
            on_start(st, i, len(stages))
        t0 = time.perf_counter()
        mod_name, fn_name = STAGE_MODULES[st]
        try:
            fn = getattr(importlib.import_module(mod_name), fn_name)
        except (ImportError, AttributeError) as exc:
            skipped[st] = f"benchmark module unavailable ({exc})"
            stage_rows = []
        else:
            stage_rows = list(fn(quick))
        for r in stage_rows:
            r.setdefault("stage", st)
        rows += stage_rows
        if on_done:
            on_done(st, len(stage_rows), time.perf_counter() - t0, skipped.get(st))
    return rows, skipped


def _isatty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed file
        return False


def stage_detail(rows: int, skipped: str | None = None) -> str:
    """What a finished stage gave: ``15 rows``, or why it was skipped."""
    return f"skipped: {skipped}" if skipped else f"{rows} row{'' if rows == 1 else 's'}"


def stage_line(stage: str, rows: int, seconds: float, skipped: str | None = None) -> str:
    """The line reporting a finished stage, as rig.cli.progress writes one: ``  lights 0.73 s (15 rows)``."""
    return f"  {stage} {seconds:.2f} s ({stage_detail(rows, skipped)})"


def _fmt_s(s: float) -> str:
    return f"{s * 1e3:.2f} ms" if s < 1 else f"{s:.2f} s"


def _cells(r: dict) -> list[str]:
    """A row's cells under ``COLUMNS``, as text."""
    p = ", ".join(f"{k}={v}" for k, v in r.get("params", {}).items())
    err = "" if r.get("error") is None else f"{r['error']:.4g}"
    if "exponent" in r:
        err = f"exponent {r['exponent']:.2f}"
    method = r["method"] + (f" [{r['peer']}]" if r.get("peer") else "")
    return [r["stage"], method, p, _fmt_s(r["seconds"]) if r["seconds"] else "", err, r.get("error_metric") or ""]


def print_table(rows: list[dict], console) -> None:
    """The rows as a rich table (for a terminal: it wraps cells to the console's width)."""
    from rich.table import Table

    t = Table(title="lightrig bench: median run time and error (peer rows in italics)")
    for c in COLUMNS:
        t.add_column(c, overflow="fold")
    for r in rows:
        t.add_row(*_cells(r), style="italic dim" if r.get("peer") else None)
    console.print(t)


def print_plain(rows: list[dict], out: TextIO) -> None:
    """The rows as tab-separated lines under a header: one line per row, never wrapped (for pipes and files)."""
    for cells in [list(COLUMNS)] + [_cells(r) for r in rows]:
        # Tabs and line breaks inside a cell would split it or its line.
        print("\t".join(re.sub(r"[^\S ]+", " ", c) for c in cells), file=out)


def print_rows(rows: list[dict], out: TextIO) -> None:
    """The table on a terminal, plain lines otherwise."""
    if _isatty(out):
        from rich.console import Console

        print_table(rows, Console(file=out))
    else:
        print_plain(rows, out)


def pareto_plot(rows: list[dict], path: Path):
    """Write the Pareto plot of the rows as PNG and return its panels (``rig.benchmarks.pareto_plot``)."""
    from rig.benchmarks.pareto_plot import pareto_plot as plot  # OpenCV loads only when a plot is asked for

    return plot(rows, path)


def report_bench(rows: list[dict], skipped: dict, quick: bool, json_path: str | None = None,
                 plot_path: str | None = None, out: TextIO | None = None, err: TextIO | None = None) -> None:
    """Print the rows on ``out``; write the JSON and the plot where asked, each noted on ``err``.

    Parameters
    ----------
    rows, skipped : list of dict, dict
        What ``run_stages`` returned.
    quick : bool
        Whether the run was quick (recorded in the JSON's meta).
    json_path, plot_path : str, optional
        Where to write the rows as JSON, and the Pareto plot as PNG.
    out, err : text stream, optional
        Results (default stdout) and notes (default stderr).
    """
    out, err = out or sys.stdout, err or sys.stderr
    print_rows(rows, out)
    if json_path:
        meta = {"quick": quick, "machine": platform.machine(), "python": platform.python_version(),
                "cpus": os.cpu_count(), "skipped": skipped}
        write_json(json_path, {"meta": meta, "rows": rows})
        print(f"wrote {json_path} ({len(rows)} rows)", file=err)
    if plot_path:
        pareto_plot(rows, Path(plot_path))
        print(f"wrote {plot_path}", file=err)


def run_bench(quick: bool = False, stages: list[str] | None = None, json_path: str | None = None,
              plot_path: str | None = None, out: TextIO | None = None, err: TextIO | None = None) -> int:
    """Run the stages and report them: rows on ``out``; a line per finished stage and notes on ``err``.

    Parameters
    ----------
    quick : bool
        Small sizes and few repeats (a smoke test).
    stages : list of str, optional
        Names from ``STAGE_MODULES`` (default: all of them, in that order).
    json_path, plot_path : str, optional
        Where to write the rows as JSON, and the Pareto plot as PNG.
    out, err : text stream, optional
        Results (default stdout) and progress and notes (default stderr).

    Returns
    -------
    int
        The exit code, 0.

    Raises
    ------
    InputError
        A stage name not in ``STAGE_MODULES``.
    """
    err = err or sys.stderr
    stages = stages or list(STAGE_MODULES)
    unknown = [s for s in stages if s not in STAGE_MODULES]
    if unknown:
        raise InputError(f"unknown bench stage(s) {', '.join(unknown)} (known: {', '.join(STAGE_MODULES)})")

    def done(*stage):
        print(stage_line(*stage), file=err, flush=True)  # flushed: a pipe would hold it until the end

    rows, skipped = run_stages(stages, quick, on_done=done)
    report_bench(rows, skipped, quick, json_path, plot_path, out, err)
    return 0
