"""Shared pieces of the benchmarks: timing (median of repeats), rows, test scenes."""
from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def run_main(main: Callable[[], int | None]) -> int:
    """A benchmark's command line: its exit status, and a reader that stops early (``| head``) ends it
    quietly (status 141, as a shell reports SIGPIPE) instead of with a traceback."""
    try:
        status = main()
        sys.stdout.flush()
    except BrokenPipeError:
        # the interpreter flushes stdout again at exit: point it at nothing so that flush cannot fail too
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    return int(status or 0)


def timed(fn: Callable[[], object], repeats: int = 5, warmup: int = 1) -> tuple[float, object]:
    """Median wall time (s) over ``repeats`` calls after ``warmup`` untimed ones, and the last result."""
    out = None
    for _ in range(warmup):
        out = fn()
    ts = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), out


def row(stage: str, method: str, params: dict, seconds: float, error: float | None, error_metric: str | None,
        peer: str | None = None, **extra) -> dict:
    r = {"stage": stage, "method": method, "params": params, "seconds": float(seconds),
         "error": None if error is None else float(error), "error_metric": error_metric, "peer": peer}
    r.update(extra)
    return r


def real_probes() -> dict[str, np.ndarray]:
    """The real probes in ../shared/data (empty when absent)."""
    from processing.formats.image_files import read_hdr_image

    d = SHARED_DATA / "probes"
    if not d.is_dir():
        return {}
    return {p.stem: read_hdr_image(p) for p in sorted(d.glob("*.hdr"))}


def sun_sky(h: int, ratio: float, seed: int = 0, radius_deg: float = 0.8) -> np.ndarray:
    """A synthetic sky (gradient over ground) with a sun disc of radiance ``ratio`` x the sky's."""
    from sim.world import World

    w = World.from_dict({
        "sky": {"zenith": [0.6, 0.9, 1.8], "horizon": [1.5, 1.6, 1.8]},
        "ground": {"radiance": [0.35, 0.3, 0.25]},
        "sun": [{"azimuth_deg": 40.0 + 17.0 * seed, "elevation_deg": 35.0, "angular_radius_deg": radius_deg,
                 "radiance": [ratio * 1.5] * 3}],
    })
    return w.render_equirect(h, supersample=2)
