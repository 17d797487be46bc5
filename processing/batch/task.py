"""One take of a batch, as a worker runs it: processed once, published or quarantined once.

``bake_take`` is what the Dask client submits per take. It holds the take's lock
(``DIR/.lightrig-batch/locks/<take>.lock``, an ``flock``: the kernel drops it when the holder dies,
so a worker killed mid-take never leaves it held) from the look at what is published to the
publish itself, so two attempts at the same take (Dask retrying a task whose worker died, or a
second batch on the same DIR) never both publish:

1. the take's key (``processing.batch.keys``) is computed; products in ``DIR/<take>/`` with the
   same key, or a quarantine in ``DIR/quarantine/<take>/`` recorded with it, mean the take is done;
2. otherwise it is read (``read_take``), processed (``process_take``) and written
   (``write_products``) into a hidden temporary directory in DIR together with the key (and the
   exports asked for), which becomes ``DIR/<take>/`` by one rename; products of other options are
   swapped out only then (``processing.formats.atomic.publish_dir``);
3. a bad take is copied to ``DIR/quarantine/<take>/`` with its reason and kind
   (``processing.daemon.quarantine.write_quarantine``; the key is its recorded snapshot).

Every publish is appended to ``DIR/.lightrig-batch/published.log`` (one line: take, key, pid), the
record that shows no take was published twice.
"""
from __future__ import annotations

import fcntl
import logging
import os
import shutil
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from processing.batch.keys import KEY_FILE, batch_key, recorded_key, recorded_quarantine_key
from processing.daemon.publish import QUARANTINE
from processing.daemon.quarantine import write_quarantine
from processing.daemon.status import now_iso
from processing.errors import LightrigError
from processing.formats.atomic import publish_dir, temp_dir_beside
from processing.formats.jsonio import write_json

log = logging.getLogger(__name__)
STATE = ".lightrig-batch"  # DIR's own state: locks and the publish log
PUBLISHED_LOG = "published.log"


@dataclass(frozen=True)
class TakeJob:
    """One take of a batch and everything a worker needs to process it (pickled to the worker).

    ``profile`` and ``options``: the scene profile and bake options (as ``lightrig process``
    builds them); ``options_digest``: their digest (``keys.options_digest``); ``exports``: formats
    written into ``DIR/<take>/exports/<format>/``; ``redo_quarantined``: process a take again even
    when it was quarantined with the same key.
    """

    name: str
    path: str
    out: str
    profile: object
    options: object
    options_digest: str
    exports: tuple[str, ...] = ()
    redo_quarantined: bool = False
    quarantine_budget: int = 256 << 20


@contextmanager
def take_lock(out: Path, name: str):
    """Hold the take's lock for the block (waits for another holder)."""
    locks = out / STATE / "locks"
    locks.mkdir(parents=True, exist_ok=True)
    fd = os.open(locks / f"{name}.lock", os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing releases the flock


_WORKER_READY = False


def _worker_setup() -> None:
    """Once per worker process: BLAS gets back the threads a plain process has (one per core).

    Dask starts its workers with ``OPENBLAS_NUM_THREADS=1`` (``distributed.nanny.pre-spawn-environ``),
    and the BLAS thread count changes the rounding of the specular prefilter's matrix products (a
    few 1e-5 relative in a mid-roughness level): restored, a batch's products equal ``lightrig
    process``'s on the same machine, bit for bit. The kernels' own threads are processing.threads'.
    """
    global _WORKER_READY
    if not _WORKER_READY:
        from threadpoolctl import threadpool_limits

        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        threadpool_limits(cores, user_api="blas")
        _WORKER_READY = True


def bake_take(job: TakeJob) -> dict:
    """Process one take and publish or quarantine it, exactly once; never raises for a bad take.

    Returns the take's record for ``batch.json``: ``outcome`` (``published``, ``quarantined``,
    ``done`` (published earlier with the same key), ``done_quarantined``), ``kind`` and ``error``
    for a quarantine, ``seconds``, ``key``, ``pid``.
    """
    _worker_setup()
    t0 = time.perf_counter()
    out, src = Path(job.out), Path(job.path)
    rec = {"take": job.name, "path": job.path, "pid": os.getpid()}
    with take_lock(out, job.name):
        key = batch_key(src, job.options_digest)
        rec["key"] = key
        dest, qdest = out / job.name, out / QUARANTINE / job.name
        if recorded_key(dest) == key:
            return {**rec, "outcome": "done", "seconds": time.perf_counter() - t0}
        if not job.redo_quarantined and recorded_quarantine_key(qdest) == key:
            return {**rec, **_earlier_reason(qdest), "outcome": "done_quarantined", "seconds": time.perf_counter() - t0}
        try:
            _publish(job, key, dest, qdest)
            rec["outcome"] = "published"
        except _Refused as bad:
            _quarantine(job, key, bad.kind, bad.reason)
            rec.update(outcome="quarantined", kind=bad.kind, error=bad.reason)
    rec["seconds"] = time.perf_counter() - t0
    return rec


def _quarantine(job: TakeJob, key: str, kind: str, reason: str) -> None:
    """Copy the take to ``DIR/quarantine/<take>/`` with its reason (the caller holds the lock)."""
    qdest = Path(job.out) / QUARANTINE / job.name
    qdest.parent.mkdir(exist_ok=True)
    log.warning("quarantined %s: %s", job.name, reason)
    write_quarantine(qdest, Path(job.path), kind, reason, now_iso(), job.quarantine_budget, key,
                     replace=(qdest / "reason.txt").is_file())
    _log_publish(Path(job.out), job.name, key, "quarantined")


def quarantine_take(job: TakeJob, kind: str, reason: str) -> dict:
    """Quarantine a take from the client (one whose workers kept dying); its ``batch.json`` record."""
    t0 = time.perf_counter()
    with take_lock(Path(job.out), job.name):
        key = batch_key(Path(job.path), job.options_digest)
        _quarantine(job, key, kind, reason)
    return {"take": job.name, "path": job.path, "pid": os.getpid(), "key": key, "outcome": "quarantined",
            "kind": kind, "error": reason, "seconds": time.perf_counter() - t0}


def _earlier_reason(qdest: Path) -> dict:
    """The kind and reason an earlier quarantine recorded (reason.txt: the reason, then ``kind: ...``)."""
    try:
        lines = (qdest / "reason.txt").read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return {}
    kind = next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("kind:")), "")
    return {"kind": kind, "error": lines[0] if lines else ""}


class _Refused(Exception):
    """The take is bad: ``kind`` (processing.errors.KINDS) and a one-line reason."""

    def __init__(self, kind: str, reason: str):
        super().__init__(reason)
        self.kind, self.reason = kind, reason


def _products(job: TakeJob):
    """The take's products from the one pipeline, or ``_Refused`` with why not."""
    from processing.formats.take import read_take
    from processing.pipeline import check_products, process_take

    try:
        with read_take(job.path) as take:
            products = process_take(take, job.profile, options=job.options)
        if products is None:
            raise _Refused("bad_products", f"take {job.name}: no products came out")
        check_products(products, job.name)
        return products
    except LightrigError as exc:
        raise _Refused(exc.kind, str(exc)) from None
    except MemoryError:
        raise _Refused("too_large", f"take {job.name}: too large to process in this worker's memory") from None
    except OSError as exc:
        raise _Refused("unreadable", f"take {job.name}: cannot read input ({exc})") from None
    except Exception as exc:  # a bug must not stop the batch: the take is kept with the error
        log.exception("internal error on take %s", job.name)
        raise _Refused("internal", f"take {job.name}: internal error {type(exc).__name__}: {exc}") from None


def _publish(job: TakeJob, key: str, dest: Path, qdest: Path) -> None:
    """Write the products, their key and exports into a temporary directory, then rename it to
    ``dest``; an earlier quarantine of the take is removed once the products are in place."""
    from processing.formats.products import write_products

    products = _products(job)
    if (dest.exists() or dest.is_symlink()) and not (dest.is_dir() and (dest / KEY_FILE).is_file()):
        raise _Refused("output_occupied", f"take {job.name}: {dest} exists and is not a batch's products; "
                                          "it is left alone")
    staging = temp_dir_beside(dest)
    try:
        tmp = write_products(products, staging / "products")
        if job.exports:
            from processing.export.exporter import export_products
            from processing.formats.products import load_products

            export_products(load_products(tmp), tmp / "exports", job.exports)
        write_json(tmp / KEY_FILE, {"key": key, "take": job.path, "options_digest": job.options_digest,
                                    "written": now_iso(), "pid": os.getpid()})
        publish_dir(tmp, dest, replace=dest.exists())
        _log_publish(Path(job.out), job.name, key, "published")
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    if (qdest / "reason.txt").is_file():
        shutil.rmtree(qdest, ignore_errors=True)  # the take is good now: its old quarantine is stale


def _log_publish(out: Path, name: str, key: str, what: str) -> None:
    line = f"{what}\t{name}\t{key}\t{os.getpid()}\t{now_iso()}\n"
    fd = os.open(out / STATE / PUBLISHED_LOG, os.O_WRONLY | os.O_APPEND | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
    try:
        os.write(fd, line.encode("utf-8", "backslashreplace"))  # one write: lines never interleave
    finally:
        os.close(fd)
