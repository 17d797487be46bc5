"""One small thread pool for the compiled kernels and OpenCV calls that release the GIL.

The merge, the unwrap's block means and the specular light sums split their rows into one band
per worker; the caller's thread takes the first band, so a 2-core machine runs two bands at once.
"""
from __future__ import annotations

import os

_POOL = None


def workers() -> int:
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(4, cpus))


def pool():
    global _POOL
    if _POOL is None:
        from concurrent.futures import ThreadPoolExecutor

        _POOL = ThreadPoolExecutor(max_workers=workers(), thread_name_prefix="lightrig-kernel")
    return _POOL


def run_bands(kernel, rows: int, *args, out, min_rows: int = 8) -> list:
    """Run ``kernel(*args, r0, r1, *out)`` over bands of ``rows`` (``out``: an array or a tuple of
    them, written by the kernel); return the kernels' results."""
    outs = out if isinstance(out, tuple) else (out,)
    n = min(workers(), max(1, rows // min_rows))
    cuts = [rows * k // n for k in range(n + 1)]
    futures = [pool().submit(kernel, *args, cuts[k], cuts[k + 1], *outs) for k in range(1, n)]
    first = kernel(*args, cuts[0], cuts[1], *outs)
    return [first] + [f.result() for f in futures]
