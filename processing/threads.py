"""Long-lived thread pools, one per kind of work, for code that releases the GIL.

``pool()`` serves the compiled kernels and OpenCV calls: the merge, the unwrap's resampling and
the specular light sums split their rows into one band per worker, the caller's thread taking the
first band, so a 2-core machine runs two bands at once. Other work gets its own named pool
(``pool("decode", n)`` for frame decoding, ``pool("write", 2)`` for the products writer), so that
background writes never queue in front of a kernel's bands.
"""
from __future__ import annotations

import os
import threading

_POOLS: dict[str, object] = {}
_LOCK = threading.Lock()


def workers() -> int:
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(4, cpus))


def pool(name: str = "kernel", max_workers: int | None = None):
    """The pool ``name`` (created on first use with ``max_workers``, default ``workers()``)."""
    with _LOCK:
        hit = _POOLS.get(name)
        if hit is None:
            from concurrent.futures import ThreadPoolExecutor

            hit = ThreadPoolExecutor(max_workers=max_workers or workers(), thread_name_prefix=f"lightrig-{name}")
            _POOLS[name] = hit
        return hit


def run_bands(kernel, rows: int, *args, out, min_rows: int = 8) -> list:
    """Run ``kernel(*args, r0, r1, *out)`` over bands of ``rows`` (``out``: an array or a tuple of
    them, written by the kernel); return the kernels' results."""
    outs = out if isinstance(out, tuple) else (out,)
    n = min(workers(), max(1, rows // min_rows))
    cuts = [rows * k // n for k in range(n + 1)]
    futures = [pool().submit(kernel, *args, cuts[k], cuts[k + 1], *outs) for k in range(1, n)]
    first = kernel(*args, cuts[0], cuts[1], *outs)
    return [first] + [f.result() for f in futures]


_LIMITS = None


def one_thread_per_library() -> None:
    """Limit BLAS (OpenBLAS) and OpenCV to one thread each, for the whole process.

    The kernels here split their own work over the cores (``run_bands``); BLAS and OpenCV pools on
    top of that oversubscribe a small machine, and OpenBLAS's idle threads spin-wait on a core a
    band needs. On 2 cores this took the daemon's diffuse + lights update from 51-64 ms to 45-47 ms.
    Process-wide, so it is for entry points (``lightrig daemon``), not for library calls.
    """
    global _LIMITS
    import cv2
    from threadpoolctl import threadpool_limits

    _LIMITS = threadpool_limits(1, user_api="blas")  # kept: the limit holds for the process's life
    cv2.setNumThreads(1)
