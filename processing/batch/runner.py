"""``run_batch``: many takes through the one pipeline on Dask distributed, resumable and exactly once.

The client (this process) checks DIR, starts a ``LocalCluster`` (worker processes, one thread
each: lightrig's kernels split their rows over the cores themselves, processing.threads) or
connects to a running scheduler, submits one ``processing.batch.task.bake_take`` per take, reports
progress on a stream as results come in, and writes ``DIR/batch.json``. A worker that dies
mid-take has its task re-run by Dask on another worker (up to the scheduler's
``distributed.scheduler.allowed-failures``); a take that kills workers that often is quarantined
here, as ``crashed_worker``. Dask: https://distributed.dask.org/en/stable/ (Client, LocalCluster,
as_completed, KilledWorker).
"""
from __future__ import annotations

import logging
import os
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from processing.batch.keys import options_digest, options_record
from processing.batch.task import STATE, TakeJob, quarantine_take
from processing.daemon.publish import QUARANTINE, remove_stale_temporaries
from processing.daemon.status import now_iso
from processing.errors import InputError
from processing.formats.jsonio import write_json

log = logging.getLogger(__name__)
BATCH_FORMAT, BATCH_VERSION = "lightrig-batch", 1
INSTALL = "pip install 'lightrig[batch]' (or: pip install 'dask[distributed]')"
OUTCOMES = ("published", "quarantined", "done", "done_quarantined")


def _distributed():
    """The ``distributed`` module, or a one-line error saying how to install it."""
    try:
        import distributed
    except ImportError:
        raise InputError(f"lightrig batch needs Dask distributed: {INSTALL}") from None
    return distributed


def machine_workers() -> int:
    """Workers a LocalCluster gets by default: one per core this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def check_batch_out(out: Path) -> None:
    """Refuse a DIR a batch must not write into: not a folder, or a folder with things in it that
    no batch made (no ``.lightrig-batch/``). DIR may be absent, empty or an earlier batch's."""
    from processing.daemon.publish import check_out_dir

    check_out_dir(out, marker=STATE, owner="batch")


@dataclass
class BatchReport:
    """What a batch did: one record per take (``batch.json``'s ``takes``), the counts, the time."""

    records: list[dict] = field(default_factory=list)
    seconds: float = 0.0
    workers: int = 0
    dashboard: str | None = None
    interrupted: bool = False

    def counts(self) -> dict[str, int]:
        c = dict.fromkeys(OUTCOMES, 0)
        for r in self.records:
            c[r["outcome"]] += 1
        return c

    @property
    def ok(self) -> bool:
        """Every take has products (now or from an earlier run with the same key)."""
        return not self.interrupted and all(r["outcome"] in ("published", "done") for r in self.records)


class ProgressLine:
    """``done / failed / remaining``, throughput and time left, on ``stream`` as results come in:
    rewritten in place on a terminal, a line at most every ``every`` seconds otherwise."""

    def __init__(self, total: int, stream, every: float = 2.0):
        self.total, self.stream, self.every = total, stream, every
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self.last = -1e9
        self.c = dict.fromkeys(OUTCOMES, 0)

    def add(self, outcome: str) -> None:
        self.c[outcome] += 1
        self.show(final=sum(self.c.values()) == self.total)

    def text(self) -> str:
        c, elapsed = self.c, time.perf_counter() - self.t0
        finished = sum(c.values())
        worked = c["published"] + c["quarantined"]
        rate = worked / elapsed if elapsed > 0 else 0.0
        left = self.total - finished
        eta = f"{left / rate:.0f} s left" if rate > 0 and left else ("done" if not left else "time left unknown")
        return (f"batch: {c['published'] + c['done']} done ({c['done']} earlier), "
                f"{c['quarantined'] + c['done_quarantined']} failed, {left} remaining of {self.total}; "
                f"{rate * 60:.1f} takes/min, {eta}")

    def show(self, final: bool = False) -> None:
        if self.stream is None:
            return
        now = time.perf_counter()
        if not final and now - self.last < (0.2 if self.tty else self.every):
            return
        self.last = now
        if self.tty:
            self.stream.write("\r\033[K" + self.text() + ("\n" if final else ""))
        else:
            self.stream.write(self.text() + "\n")
        self.stream.flush()


def _client(distributed, workers: int | None, scheduler: str | None, stream):
    """A Dask client: to ``scheduler``, or to a LocalCluster of ``workers`` processes started here."""
    if scheduler:
        try:
            client = distributed.Client(scheduler, timeout="20s")
        except (OSError, TimeoutError, ValueError) as exc:  # unreachable, or not an address
            raise InputError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
        if stream is not None:
            n = len(client.scheduler_info().get("workers", {}))
            print(f"dask: scheduler {scheduler}, {n} workers; dashboard: {client.dashboard_link or 'none'}",
                  file=stream, flush=True)
        return client, None
    if not log.isEnabledFor(logging.DEBUG):  # Dask's INFO lines (each worker's start and stop) only with -vv
        logging.getLogger("distributed").setLevel(logging.WARNING)
    try:
        import bokeh  # noqa: F401 (Dask's dashboard needs it)
        dashboard = ":0"  # any free port
    except ImportError:
        dashboard = None
    cluster = distributed.LocalCluster(n_workers=workers or machine_workers(), threads_per_worker=1, processes=True,
                                       dashboard_address=dashboard, silence_logs=logging.ERROR)
    client = distributed.Client(cluster)
    if stream is not None:
        link = client.dashboard_link if dashboard else "none (install bokeh>=3.1 for Dask's dashboard)"
        print(f"dask: {len(cluster.workers)} worker processes, 1 thread each; dashboard: {link}", file=stream, flush=True)
    return client, cluster


def run_batch(takes: list[tuple[str, Path]], out: str | os.PathLike, profile, options, *, exports: tuple[str, ...] = (),
              workers: int | None = None, scheduler: str | None = None, redo_quarantined: bool = False,
              stream=sys.stderr, client=None) -> BatchReport:
    """Process ``takes`` (``processing.batch.takes.resolve_takes``) into ``out``, each exactly once.

    Parameters
    ----------
    profile, options : the scene profile and bake options, as ``lightrig process`` builds them.
    exports : formats also written into ``out/<take>/exports/<format>/`` (docs/interop.md).
    workers : LocalCluster worker processes (default: one per core); ignored with ``scheduler``.
    scheduler : address of a running Dask scheduler (``tcp://host:8786``) whose workers see
        the takes and ``out`` at the same paths.
    redo_quarantined : process again takes quarantined earlier with the same key.
    stream : where progress goes (None: nowhere).
    client : an existing ``distributed.Client`` to use (tests); it is left open.

    Returns the report; ``out/batch.json`` holds it too.
    """
    distributed = _distributed()
    out = Path(os.path.abspath(out))
    check_batch_out(out)
    (out / STATE).mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries([d for d in (out, out / QUARANTINE) if d.is_dir()])  # from workers killed earlier
    record = options_record(profile, options, exports)
    digest = options_digest(record)
    jobs = [TakeJob(name, str(path), str(out), profile, options, digest, tuple(exports), redo_quarantined)
            for name, path in takes]
    report = BatchReport()
    started = now_iso()
    t0 = time.perf_counter()
    own, cluster = (client, None) if client is not None else _client(distributed, workers, scheduler, stream)
    try:
        report.workers = len(own.nthreads())
        report.dashboard = own.dashboard_link if cluster is not None and cluster.dashboard_link else None
        _run(distributed, own, jobs, report, ProgressLine(len(jobs), stream))
    except KeyboardInterrupt:
        report.interrupted = True
        raise
    finally:
        report.seconds = time.perf_counter() - t0
        if client is None:
            own.close()
            if cluster is not None:
                cluster.close()
        _write_report(out, report, record, digest, started, scheduler)
    return report


def _run(distributed, client, jobs: list[TakeJob], report: BatchReport, progress: ProgressLine) -> None:
    """Submit every job, collect each result as it comes (a take whose workers kept dying is
    quarantined here)."""
    from processing.batch.task import bake_take

    futures = {client.submit(bake_take, job, key=f"lightrig-bake-{job.name}-{uuid.uuid4().hex[:8]}", pure=False,
                             retries=1): job for job in jobs}
    try:
        for fut in distributed.as_completed(futures):
            job = futures[fut]
            try:
                rec = fut.result()
            except distributed.KilledWorker as exc:
                rec = quarantine_take(job, "crashed_worker", f"take {job.name}: the workers processing it died "
                                                             f"repeatedly ({exc}); quarantined so it cannot stop the batch")
            except OSError as exc:  # DIR could not be written (disk full): the take stays to do, the batch goes on
                rec = {"take": job.name, "path": job.path, "outcome": "quarantined", "kind": "unreadable",
                       "error": f"take {job.name}: could not be written ({exc}); run the batch again", "seconds": 0.0}
            rec["finished"] = now_iso()
            report.records.append(rec)
            progress.add(rec["outcome"])
    except BaseException:
        client.cancel(list(futures))
        raise


def _write_report(out: Path, report: BatchReport, record: dict, digest: str, started: str, scheduler: str | None) -> None:
    write_json(out / "batch.json", {
        "format": BATCH_FORMAT, "version": BATCH_VERSION, "started": started, "finished": now_iso(),
        "seconds": report.seconds, "interrupted": report.interrupted, "workers": report.workers,
        "scheduler": scheduler, "options": record, "options_digest": digest, "counts": report.counts(),
        "takes": sorted(report.records, key=lambda r: r["take"])})


def summary_table(report: BatchReport, limit: int = 50) -> str:
    """A table of the takes that were not published (the reason of each), and the counts."""
    c = report.counts()
    lines = [f"{'take':<32} {'outcome':<17} {'seconds':>8}  reason"]
    shown = sorted(report.records, key=lambda r: (r["outcome"] in ("published", "done"), r["take"]))
    for r in shown[:limit]:
        reason = f"{r.get('kind', '')}: {r['error']}" if r.get("error") else ""
        lines.append(f"{r['take'][:32]:<32} {r['outcome']:<17} {r.get('seconds', 0.0):>8.2f}  {reason}")
    if len(shown) > limit:
        lines.append(f"... and {len(shown) - limit} more (batch.json has them all)")
    worked = c["published"] + c["quarantined"]
    rate = worked / report.seconds * 60 if report.seconds > 0 else 0.0
    lines.append(f"{len(report.records)} takes: {c['published']} published, {c['done']} already done, "
                 f"{c['quarantined']} quarantined, {c['done_quarantined']} quarantined earlier; "
                 f"{report.seconds:.1f} s on {report.workers} workers ({rate:.1f} takes/min)")
    return "\n".join(lines)
