"""Benchmarks of every stage: run time against error, beside peers, as a table, JSON and a Pareto plot.

Stage modules live in benchmarks/ (importable as rig.benchmarks); ``run_bench`` runs the chosen
stages and reports them. The command line is ``lightrig bench`` (``rig.cli.bench``).
"""
from __future__ import annotations

import importlib
import logging
import math
import platform
from pathlib import Path

import numpy as np

from processing.errors import InputError
from processing.formats.image_files import write_png
from processing.formats.jsonio import write_json

log = logging.getLogger(__name__)

# stage -> (module, function taking quick and returning rows)
STAGE_MODULES = {
    "merge": ("rig.benchmarks.hdr_bench", "run"),
    "unwrap": ("rig.benchmarks.processing_bench", "bench_unwrap"),
    "sh": ("rig.benchmarks.processing_bench", "bench_sh"),
    "irradiance": ("rig.benchmarks.processing_bench", "bench_irradiance"),
    "specular": ("rig.benchmarks.processing_bench", "bench_specular"),
    "lights": ("rig.benchmarks.processing_bench", "bench_lights"),
    "render": ("rig.benchmarks.render_bench", "run"),
    "end_to_end": ("rig.benchmarks.processing_bench", "bench_end_to_end"),
    "scaling": ("rig.benchmarks.processing_bench", "bench_scaling"),
}


def run_stages(stages: list[str], quick: bool, progress=None) -> tuple[list[dict], dict]:
    rows: list[dict] = []
    skipped: dict[str, str] = {}
    for i, st in enumerate(stages):
        if progress:
            progress(st, i, len(stages))
        mod_name, fn_name = STAGE_MODULES[st]
        try:
            fn = getattr(importlib.import_module(mod_name), fn_name)
        except (ImportError, AttributeError) as exc:
            skipped[st] = f"benchmark module unavailable ({exc})"
            continue
        for r in fn(quick):
            r.setdefault("stage", st)
            rows.append(r)
    return rows, skipped


def _fmt_s(s: float) -> str:
    return f"{s * 1e3:.2f} ms" if s < 1 else f"{s:.2f} s"


def print_table(rows: list[dict], console) -> None:
    from rich.table import Table

    t = Table(title="lightrig bench: median run time and error (peer rows in italics)")
    for c in ("stage", "method", "params", "time", "error", "metric"):
        t.add_column(c, overflow="fold")
    for r in rows:
        p = ", ".join(f"{k}={v}" for k, v in r.get("params", {}).items())
        err = "" if r.get("error") is None else f"{r['error']:.4g}"
        if "exponent" in r:
            err = f"exponent {r['exponent']:.2f}"
        style = "italic dim" if r.get("peer") else None
        t.add_row(r["stage"], r["method"] + (f" [{r['peer']}]" if r.get("peer") else ""), p,
                  _fmt_s(r["seconds"]) if r["seconds"] else "", err, r.get("error_metric") or "", style=style)
    console.print(t)


def pareto_plot(rows: list[dict], path: Path) -> None:
    """Time against error per stage (log-log), lightrig's methods in green, peers in orange.

    Each panel pools every scene and parameter of its stage; the table and JSON keep them apart.
    """
    import cv2

    stages = [s for s in dict.fromkeys(r["stage"] for r in rows)
              if any(r["stage"] == s and r.get("error") and r["seconds"] > 0 for r in rows)]
    if not stages:
        raise InputError("no rows with both time and error to plot")
    cols = min(3, len(stages))
    nrow = math.ceil(len(stages) / cols)
    W, H, m = 480, 360, 60
    img = np.full((nrow * H, cols * W, 3), 255, np.uint8)
    for k, st in enumerate(stages):
        pts = [r for r in rows if r["stage"] == st and r.get("error") and r["seconds"] > 0]
        x0, y0 = (k % cols) * W, (k // cols) * H
        lx = np.log10([r["seconds"] for r in pts])
        ly = np.log10([max(r["error"], 1e-9) for r in pts])
        xa, xb = math.floor(lx.min()), math.ceil(lx.max() + 1e-9)
        ya, yb = math.floor(ly.min()), math.ceil(ly.max() + 1e-9)
        xb, yb = max(xb, xa + 1), max(yb, ya + 1)

        def px(x, y):
            return (int(x0 + m + (x - xa) / (xb - xa) * (W - 1.5 * m)), int(y0 + H - m - (y - ya) / (yb - ya) * (H - 1.7 * m)))

        cv2.rectangle(img, px(xa, ya), px(xb, yb), (0, 0, 0), 1)
        for e in range(xa, xb + 1):
            p = px(e, ya)
            cv2.putText(img, f"1e{e}s", (p[0] - 14, p[1] + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
        for e in range(ya, yb + 1):
            p = px(xa, e)
            cv2.putText(img, f"1e{e}", (p[0] - 40, p[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, f"{st}: time (x) vs error (y)", (x0 + m, y0 + 22), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1,
                    cv2.LINE_AA)
        for r, a, b in zip(pts, lx, ly):
            colour = (230, 120, 20) if r.get("peer") else (40, 160, 40)  # RGB
            cv2.circle(img, px(a, b), 4, colour, -1, cv2.LINE_AA)
        cv2.putText(img, "green: lightrig   orange: peers and baselines", (x0 + m, y0 + 40),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.38, (90, 90, 90), 1, cv2.LINE_AA)
    write_png(path, img)


def run_bench(quick: bool = False, stages: list[str] | None = None, json_path: str | None = None,
              plot_path: str | None = None, console=None) -> int:
    from rich.console import Console

    console = console or Console()
    stages = stages or list(STAGE_MODULES)
    unknown = [s for s in stages if s not in STAGE_MODULES]
    if unknown:
        raise InputError(f"unknown bench stage(s) {', '.join(unknown)} (known: {', '.join(STAGE_MODULES)})")
    with console.status("benchmarking...") as status:
        rows, skipped = run_stages(stages, quick, lambda st, i, n: status.update(f"benchmarking {st} ({i + 1}/{n})..."))
    print_table(rows, console)
    for st, why in skipped.items():
        console.print(f"skipped {st}: {why}")
    if json_path:
        meta = {"quick": quick, "machine": platform.machine(), "python": platform.python_version(),
                "cpus": __import__("os").cpu_count(), "skipped": skipped}
        write_json(json_path, {"meta": meta, "rows": rows})
        console.print(f"wrote {json_path} ({len(rows)} rows)")
    if plot_path:
        pareto_plot(rows, Path(plot_path))
        console.print(f"wrote {plot_path}")
    return 0

