"""The processing daemon: watch a folder of takes, publish products for each exactly once.

Layout of ``OUT`` (see docs/daemon.md)::

    OUT/<take>/maps.json ...       products, published by renaming a finished temporary directory
    OUT/latest -> <take>           symlink to the newest full products, replaced by rename
    OUT/latest.json                the same pointer as a small JSON file, written atomically
    OUT/status.json                state, queue, per-stage latency of the last update, error counts
    OUT/quarantine/<take>/         a copy of each bad take, with reason.txt
    OUT/.lightrig-daemon/journal.jsonl   append-only, fsynced journal of attempts and outcomes
    OUT/.lightrig-daemon/lock      held (flock) while a daemon runs on OUT

Inputs are only read: every take stays in ``IN`` as it arrived (IN may be read-only). A take
counts as finished when its output exists (``OUT/<take>/maps.json`` or
``OUT/quarantine/<take>/reason.txt``); both appear by one rename, so a SIGKILL at any moment
leaves either no output (the take is redone on restart) or a complete one (it is not).

This module never imports ``rig`` or ``drivers``: the live mode (``rig.capture.live``) feeds
``Daemon.handle_take`` with takes built in memory.
"""
from __future__ import annotations

import errno
import fcntl
import logging
import os
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from processing.bake import plan
from processing.daemon import change
from processing.daemon.config import DaemonConfig, load_config  # noqa: F401 (load_config: the daemon's API)
from processing.daemon.hooks import DaemonHooks
from processing.daemon.http import start_http
from processing.daemon.inbox import Inbox, Pending, snapshot
from processing.daemon.journal import Journal, read_journal  # noqa: F401 (read_journal: the daemon's API)
from processing.daemon.layout import JOURNAL
from processing.daemon.publish import (
    DISK_FULL,
    EXPORTS,
    QUARANTINE,
    RESERVED,
    STATE_DIR,
    check_out_dir,
    is_products_name,
    outcome_on_disk,
    point_latest,
    publish_unchanged,
    recorded_snapshot,
    remove_stale_temporaries,
    unchanged_maps,
)
from processing.daemon.quarantine import write_quarantine
from processing.daemon.status import DelayedCall, StatusFile, initial_status, now_iso
from processing.errors import InputError, LightrigError
from processing.formats.products import write_products
from processing.formats.take import Take, read_take
from processing.pipeline import FrameChecks, process_take

log = logging.getLogger(__name__)

# Errors an unfinished copy would also give: such a take is retried while it is still changing.
ARRIVING_KINDS = frozenset({"missing_frame", "unreadable_image", "manifest", "path_escape"})
STATUS_IN_HAND_S = 0.25  # a take still in hand after this long is named in status.json


@dataclass
class Outcome:
    """What became of one take: ``products``, ``unchanged``, ``quarantined`` or ``deferred``."""

    take: str
    outcome: str
    detail: str = ""
    stages_s: dict = field(default_factory=dict)


class Daemon:
    """Processes takes from ``watch`` (or from ``handle_take`` callers) into ``out``.

    Parameters
    ----------
    watch : directory where takes arrive (renamed in whole); None for a feed-only daemon (live mode).
    out : products directory (created if needed).
    profile : the scene profile (what to compute).
    config : how to run.
    """

    def __init__(self, watch: str | os.PathLike | None, out: str | os.PathLike, profile: plan.SceneProfile | None = None,
                 config: DaemonConfig | None = None):
        self.watch = Path(watch) if watch is not None else None
        self.out = Path(out)
        self.profile = profile or plan.SceneProfile()
        self.config = config or DaemonConfig()
        self.plan = plan.plan_stages(self.profile)
        if self.watch is not None:
            if not self.watch.is_dir():
                raise InputError(f"--watch {self.watch}: no such directory")
            w, o = self.watch.resolve(), self.out.resolve()
            if w == o or w in o.parents or o in w.parents:
                raise InputError(f"--out {self.out} and --watch {self.watch} must not contain one another")
        self.stop_event = threading.Event()
        self._watcher = None
        self._lock_fh = None
        self.journal: Journal | None = None
        self.reference: change.Signature | None = None
        self.inbox = Inbox(self.watch) if self.watch is not None else None
        self._blocked_until = 0.0
        self._backoff = 0.0
        self._status_later = DelayedCall(self.write_status)
        self.http_server = None
        self.status: dict[str, Any] = initial_status(self.watch, self.out, self.profile)
        self.board = StatusFile(self.out / "status.json", self.status)
        self.extra_status = self.board.extra  # what a caller adds to the status (live mode: the camera)

    # ----------------------------------------------------------------- start-up and shutdown
    def start(self) -> None:
        """Take the lock on OUT, recover from an earlier kill, start the HTTP endpoint if configured."""
        check_out_dir(self.out)
        try:
            self.out.mkdir(parents=True, exist_ok=True)
            state = self.out / STATE_DIR
            state.mkdir(exist_ok=True)
            (self.out / QUARANTINE).mkdir(exist_ok=True)
            self._lock_fh = open(state / "lock", "a+")
        except OSError as exc:
            raise InputError(f"cannot prepare --out {self.out}: {exc.strerror or exc}") from None
        try:
            fcntl.flock(self._lock_fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise LightrigError(f"another lightrig daemon is already running on {self.out}") from None
        self.journal = Journal(state / JOURNAL)
        remove_stale_temporaries((self.out, self.out / QUARANTINE))
        self._journal_finished_outcomes()
        self._repair_latest()
        if self._watcher is None:
            from processing.daemon.watch import DirWatcher

            self._watcher = DirWatcher(self.watch)
            self.status["watch_mode"] = self._watcher.kind  # inotify: woken by arrivals; poll: scans only
        if self.config.http_enabled:
            self._start_http()
        self._set_state("idle")

    def _start_http(self) -> None:
        from processing.page.access import resolve_token

        cfg = self.config
        token, generated = resolve_token(cfg.http_address, cfg.http_token)
        try:
            self.http_server = start_http(self, cfg.http_port, cfg.http_max_connections, cfg.http_timeout_s,
                                          host=cfg.http_address, token=token)
        except OSError as exc:
            raise InputError(f"cannot serve the operator page on {cfg.http_address}:{cfg.http_port}: "
                             f"{exc.strerror or exc}") from None
        url = self.http_server.url
        self.status["http"] = {"url": url, "port": self.http_server.port, "address": cfg.http_address,
                               "token_required": token is not None}
        if generated:  # said once, here; never written to status.json
            log.warning("operator page on %s?token=%s (an access token was generated: off loopback every "
                        "request must carry it)", url, token)

    def _journal_finished_outcomes(self) -> None:
        # A kill between an outcome's rename into OUT and its journal line leaves a finished take
        # with no recorded outcome. The output says it is finished (the scan will not offer it
        # again: ``outcome_on_disk``), so its outcome is recorded now, once, from the output.
        for name in self.journal.unfinished():
            source = self.watch / name if self.watch is not None else None
            if source is None or not source.is_dir() or not outcome_on_disk(self.out, name, source):
                continue  # redone, or not the take now in IN: its next outcome is journaled as usual
            maps = self.out / name / "maps.json"
            reason = self.out / QUARANTINE / name / "reason.txt"
            if is_products_name(self.out, name):
                unchanged = recorded_snapshot(maps, ("unchanged", "products_of")) is not None
                self.journal.append({"event": "published", "take": name, "outcome": "unchanged" if unchanged else "products",
                                     "run_id": recorded_snapshot(maps, ("daemon", "run_id")), "recovered": True})
            elif reason.is_file() and not reason.parent.is_symlink():
                self.journal.append({"event": "quarantined", "take": name, "kind": _recorded_kind(reason),
                                     "recovered": True})

    def _repair_latest(self) -> None:
        # A kill between publishing and repointing leaves `latest` one take behind: finish the job.
        # `latest` is trusted only as what the daemon writes: one name of a products directory in
        # OUT. Anything else there (an absolute link, a path out of OUT) is never served or followed.
        last = self.journal.last_published()
        link = self.out / "latest"
        current = os.readlink(link) if link.is_symlink() else None
        if current is not None and not is_products_name(self.out, current):
            log.warning("OUT/latest pointed at %r, not at products of this daemon: ignored", current)
            current = None
        if last and is_products_name(self.out, last) and current != last:
            self._point_latest(last)
        elif current:
            self.status["latest"] = current
        if self.status["latest"]:
            self.reference = change.Signature.from_products_dir(self.out / self.status["latest"])

    def close(self) -> None:
        if self.journal is not None and self.status["state"] != "stopped":
            self._set_state("stopped")
        if self.http_server is not None:
            self.http_server.close()
            self.http_server = None
        if self.journal is not None:
            self.journal.close()
        if self._watcher is not None:
            self._watcher.close()
            self._watcher = None
        self._status_later.close()
        if self._lock_fh is not None:
            self._lock_fh.close()
            self._lock_fh = None

    def __enter__(self) -> Daemon:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def request_stop(self) -> None:
        """Finish the take in hand, then return from ``run``."""
        self.stop_event.set()
        if self._watcher is not None:
            self._watcher.wake()

    # ----------------------------------------------------------------- the loop
    def run(self, max_takes: int | None = None, until_idle: bool = False) -> int:
        """Watch until ``request_stop`` (or, for tests, ``max_takes`` handled / the queue drained)."""
        if self.journal is None:
            self.start()
        handled = 0
        try:
            while not self.stop_event.is_set():
                now = time.monotonic()
                if now < self._blocked_until:
                    self._heartbeat()
                    self.stop_event.wait(min(self.config.poll_s or 0.05, self._blocked_until - now))
                    continue
                queue = self.discover()
                self.status["queue_length"] = len(queue)
                self.status["queue"] = [p.name for p in queue[:20]]
                if not queue:
                    if self.status["state"] not in ("idle",) and not self._blocked():
                        self._set_state("idle")
                    self._heartbeat()
                    if until_idle and not (self.inbox is not None and self.inbox.waiting()):
                        break  # (takes still arriving are waited for)
                    # woken at once by an arrival (inotify), else the next scan in poll_s
                    (self._watcher.wait if self._watcher else self.stop_event.wait)(self.config.poll_s)
                    continue
                for i, item in enumerate(queue):
                    if self.stop_event.is_set() or self._blocked():
                        break
                    self.status["queue_length"] = len(queue) - i - 1
                    self.status["queue"] = [p.name for p in queue[i + 1 : i + 21]]
                    self._handle_safely(item)
                    handled += 1
                    if max_takes is not None and handled >= max_takes:
                        return 0
        finally:
            self._set_state("stopped")
        return 0

    def _blocked(self) -> bool:
        return time.monotonic() < self._blocked_until

    def discover(self) -> list[Pending]:
        """Complete takes in ``watch`` not finished yet, oldest arrival first."""
        if self.inbox is None:
            return []
        try:
            return self.inbox.scan(lambda name, path: outcome_on_disk(self.out, name, path), self.config.settle_s)
        except OSError as exc:
            self._error("input", None, f"cannot list --watch {self.watch}: {exc}")
            return []

    # ----------------------------------------------------------------- one take
    def _handle_safely(self, item: Pending) -> None:
        """``handle_path``, and a bug or a race outside a take's handling (an entry gone from IN
        while it was looked at) is logged and counted, never the end of the daemon."""
        try:
            self.handle_path(item)
        except Exception as exc:
            log.exception("internal error around take %s", item.name)
            self.status["errors"]["internal"] += 1
            self._error("internal", item.name, f"take {item.name}: internal error {type(exc).__name__}: {exc}")
            if self.inbox is not None:
                self.inbox.later(item.name, max(self.config.retry_max_s, 1.0))

    def handle_path(self, item: Pending) -> Outcome:
        """Process (or quarantine) one take directory from IN."""
        name = item.name
        if name in RESERVED:
            return self._quarantine(name, item.path, "reserved_name",
                                    f"take name {name!r} is reserved for the daemon's own files in OUT; rename the take")
        if not self.journal:
            self.start()
        deaths = self.journal.deaths(name, os.getpid())
        if deaths >= self.config.max_attempts:
            return self._quarantine(name, item.path, "crashed_daemon",
                                    f"take {name}: the daemon stopped {deaths} times while processing it (killed or "
                                    "crashed); quarantined so it cannot stop the daemon again")
        if item.path.is_symlink():
            try:
                target = os.fsdecode(os.readlink(item.path))
            except OSError:  # gone again (or replaced) since it was seen
                target = "?"
            return self._quarantine(name, item.path, "not_a_take", f"take {name}: a symlink (to {target}); lightrig never "
                                    "follows links in IN: copy or rename the take itself into IN")
        dest = self.out / name
        if (dest / "maps.json").is_file() and not dest.is_symlink():
            return self._quarantine(name, item.path, "output_occupied", f"take {name}: {dest} holds the products of an "
                                    "earlier take of this name, and the take now in IN differs; rename the take")
        if dest.exists() or dest.is_symlink():
            return self._quarantine(name, item.path, "output_occupied", f"take {name}: {dest} exists and is not a products "
                                    "directory; move it away or rename the take")
        digest = snapshot(item.path).digest  # what the outcome is recorded against
        return self.handle_take(name, lambda: read_take(item.path, map_frames=self.config.map_frames,
                                                             max_memory_mb=self.config.max_memory_mb,
                                                             follow_root=False), item.arrived,
                                source_path=item.path, digest=digest)

    def handle_take(self, name: str, load: Callable[[], Take] | Take, arrived: float | None = None,
                    source_path: Path | None = None, digest: str | None = None) -> Outcome:
        """Process one take into ``OUT/<name>/`` (or quarantine it); never raises for a bad take.

        ``load`` is a Take or a callable that reads it (so reading errors are the take's fault).
        Returns the outcome; ``deferred`` when OUT could not be written (the take stays pending).
        """
        if self.journal is None:
            self.start()
        arrived = time.time() if arrived is None else arrived
        t_start = time.time()
        attempt = self.journal.starts(name) + 1
        try:
            self.journal.append({"event": "start", "take": name, "attempt": attempt})
        except OSError as exc:
            return self._defer(name, exc)
        self.status["in_hand"] = name
        # status.json names the take in hand only if it is still in hand after STATUS_IN_HAND_S: a
        # write costs about a millisecond of the take's latency, and most takes finish sooner.
        self.status["state"] = "processing"
        self._status_later.arm(STATUS_IN_HAND_S)
        stages: dict[str, float] = {}
        loaded: list[Take] = []

        def load_tracked() -> Take:  # loads, and keeps the take to release it whatever happens
            take = load() if callable(load) else load
            loaded.append(take)
            return take

        try:
            try:
                result = self._compute(name, load_tracked, stages)
            except LightrigError as exc:
                if exc.kind in ARRIVING_KINDS and source_path is not None:
                    waiting = self._arriving(name, source_path, arrived, exc)
                    if waiting is not None:
                        return waiting
                return self._quarantine(name, source_path, exc.kind, str(exc), digest)
            except MemoryError:
                return self._quarantine(name, source_path, "too_large", f"take {name}: too large to process in memory")
            except OSError as exc:
                return self._quarantine(name, source_path, "unreadable", f"take {name}: cannot read input ({exc})")
            except Exception as exc:  # a bug or a decoder failure must never take the daemon down
                log.exception("internal error on take %s", name)
                self.status["errors"]["internal"] += 1
                return self._quarantine(name, source_path, "internal", f"take {name}: internal error {type(exc).__name__}: {exc}")
            run_id = uuid.uuid4().hex
            result["digest"] = digest
            try:
                outcome = self._publish(name, result, stages, run_id, attempt)
            except OSError as exc:
                return self._defer(name, exc)
            except Exception as exc:  # a bug while writing: the temporary is gone, the daemon goes on
                log.exception("internal error publishing take %s", name)
                self.status["errors"]["internal"] += 1
                return self._quarantine(name, source_path, "internal", f"take {name}: internal error while publishing "
                                                                       f"{type(exc).__name__}: {exc}")
        finally:
            self._status_later.disarm()
            self.status["in_hand"] = None
            for take in loaded:
                take.release()  # mapped frames: their files may be rewritten again
        total = time.time() - t_start
        stages["total"] = total
        if self.inbox is not None:
            self.inbox.done(name, digest)
        self._backoff = 0.0
        self.status["counts"][outcome.outcome] += 1
        self.status["last_update"] = {
            "take": name, "outcome": outcome.outcome, "detail": outcome.detail,
            "stages_ms": {k: round(1e3 * v, 3) for k, v in stages.items()},
            "arrival_to_publish_ms": round(1e3 * (time.time() - arrived), 3), "finished": now_iso(),
        }
        outcome.stages_s = stages
        log.info("%s: %s in %.0f ms (%s)", name, outcome.outcome, 1e3 * total, outcome.detail)
        self._set_state("processing", force_write=True)
        return outcome

    def _export(self, name: str, dest: Path, stages: dict) -> None:
        """The profile's [export] formats of newly published products, into OUT/exports/<take>/.
        A failed export is logged and counted; the products stay published."""
        if not self.profile.export_formats:
            return
        from processing.export.exporter import export_products

        t0 = time.perf_counter()
        try:
            export_products(dest, self.out / EXPORTS / name, self.profile.export_formats, overwrite=True)
        except (LightrigError, OSError) as exc:
            self.status["errors"]["export"] += 1
            log.error("%s: export failed: %s", name, exc)
        stages["export"] = time.perf_counter() - t0

    def _compute(self, name: str, load, stages: dict) -> dict:
        """The pipeline on one take, with the daemon's hooks: the frames are released once unwrapped,
        the lighting is compared with the last products after the lights, and the products
        directory is started while the rest is baked."""
        t0 = time.perf_counter()
        take = load()
        stages["read"] = time.perf_counter() - t0
        if self.reference is not None and not (self.out / self.reference.take / "maps.json").is_file():
            self.reference = None  # the reference products were removed: compute in full
        hooks = DaemonHooks(self, name, take, stages)
        checks = FrameChecks(self.config.dark_fraction, self.config.saturated_fraction, self.config.max_memory_mb)
        try:
            products = process_take(take, self.profile, hooks=hooks, frame_checks=checks, timings=stages)
        except BaseException:
            if hooks.writer is not None:
                hooks.writer.abort()
            raise
        if products is None:
            return {"take": take, "comparison": hooks.comparison}
        cmp = hooks.comparison
        products.meta["change"] = cmp.to_json() if cmp is not None else {
            "changed": True,
            "reason": "no earlier products to compare with" if self.profile.change.enabled else "change detection disabled"}
        return {"take": take, "comparison": cmp, "products": products, "writer": hooks.writer}

    def _publish(self, name: str, result: dict, stages: dict, run_id: str, attempt: int) -> Outcome:
        dest = self.out / name
        writer = result.get("writer")
        if dest.exists() or dest.is_symlink():
            if writer is not None:
                writer.abort()
            raise _occupied(dest)  # someone wrote there while we worked: wait for them, never replace it
        daemon_meta = {"take": name, "run_id": run_id, "attempt": attempt, "pid": os.getpid(), "processed_at": now_iso()}
        if result.get("digest"):
            daemon_meta["snapshot"] = result["digest"]  # the take as processed: a changed take is seen
        t0 = time.perf_counter()
        if "products" in result:
            p = result["products"]
            p.meta["daemon"] = daemon_meta
            if writer is not None:
                writer.finish(p)  # publishes (or removes its temporary on failure)
            else:
                write_products(p, dest, overwrite=False)
            stages["write"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            self.journal.append({"event": "published", "take": name, "outcome": "products", "run_id": run_id,
                                 "stages_ms": {k: round(1e3 * v, 3) for k, v in stages.items()}})
            self._point_latest(name)
            self.reference = change.Signature.from_products_dir(dest)
            stages["publish"] = time.perf_counter() - t0
            for note in p.meta.get("warnings", []):  # the stages return their warnings; the log shows them once
                log.warning("%s: %s", name, note)
            self._export(name, dest, stages)
            return Outcome(name, "products", f"{len(p.specular)} specular levels, {len(p.extraction.lights)} lights")
        cmp: change.Comparison = result["comparison"]
        self._publish_unchanged(dest, result["take"], cmp, daemon_meta, stages)
        stages["write"] = time.perf_counter() - t0
        self.journal.append({"event": "published", "take": name, "outcome": "unchanged", "run_id": run_id,
                             "reference": self.reference.take, "stages_ms": {k: round(1e3 * v, 3) for k, v in stages.items()}})
        return Outcome(name, "unchanged", cmp.reason)

    def _publish_unchanged(self, dest: Path, take: Take, cmp: change.Comparison, daemon_meta: dict, stages: dict) -> None:
        ref = self.reference.take
        maps = unchanged_maps(self.out / ref, take, cmp, ref)
        maps["timings_s"] = {k: round(v, 6) for k, v in stages.items()}  # this take's stages, not the reference's
        maps["daemon"] = daemon_meta
        publish_unchanged(self.out / ref, dest, maps)

    def _point_latest(self, name: str) -> None:
        point_latest(self.out, name)
        self.status["latest"] = name

    # ----------------------------------------------------------------- failures
    def _quarantine(self, name: str, source: Path | None, kind: str, reason: str, digest: str | None = None) -> Outcome:
        """Copy the take to OUT/quarantine/<name>/ with reason.txt (inputs are never moved or deleted).

        An earlier quarantine of the same name (the daemon's own: it has reason.txt) is replaced,
        once the new one is complete; anything else there is left alone."""
        dest = self.out / QUARANTINE / name
        log.warning("quarantined %s: %s", name, reason)
        if digest is None and source is not None:
            digest = snapshot(source).digest
        try:
            ours = (dest / "reason.txt").is_file() and not dest.is_symlink()
            if ours or not (dest.exists() or dest.is_symlink()):
                write_quarantine(dest, source, kind, reason, now_iso(), self.config.quarantine_copy_mb << 20, digest,
                                 replace=ours)
            self.journal.append({"event": "quarantined", "take": name, "kind": kind, "reason": reason})
        except OSError as exc:
            return self._defer(name, exc)
        if self.inbox is not None:
            self.inbox.done(name, digest)
        q = self.status["errors"]["quarantined"]
        q[kind] = q.get(kind, 0) + 1
        self.status["counts"]["quarantined"] += 1
        self.status["last_error"] = {"time": now_iso(), "take": name, "kind": kind, "message": reason}
        # last_update stays the last published products (with their stage latencies): a quarantine
        # is an error, reported in last_error and here.
        self.status["last_quarantined"] = {"take": name, "kind": kind, "detail": reason, "finished": now_iso()}
        self._set_state("processing", force_write=True)
        return Outcome(name, "quarantined", reason)

    def _arriving(self, name: str, path: Path, arrived: float, exc: LightrigError) -> Outcome | None:
        """A take that failed as an unfinished copy would, while it is still changing: retried in
        ``settle_s`` (None: it has settled, or waited past ``incomplete_timeout_s``, and is judged)."""
        now = time.time()
        if now - snapshot(path).newest >= self.config.settle_s:
            return None  # unchanged for settle_s: the take is what it is
        if now - arrived >= self.config.incomplete_timeout_s:
            return self._quarantine(name, path, "incomplete", f"take {name}: still changing "
                                    f"{now - arrived:.0f} s after it appeared ({exc})")
        try:
            self.journal.append({"event": "deferred", "take": name, "why": "arriving"})
        except OSError:
            pass
        if self.inbox is not None:
            self.inbox.later(name, max(self.config.settle_s / 2, 0.05))
        log.info("%s: still arriving (%s); retried once it has settled", name, exc)
        return Outcome(name, "deferred", f"still arriving: {exc}")

    def _defer(self, name: str, exc: OSError) -> Outcome:
        """OUT cannot be written: keep the take pending, report, retry with exponential backoff."""
        try:  # this attempt ends here: not a death of the daemon (best effort on a full disk)
            self.journal.append({"event": "deferred", "take": name, "why": exc.strerror or str(exc)})
        except OSError:
            pass
        disk_full = exc.errno in DISK_FULL
        self._backoff = min(self.config.retry_max_s, max(self.config.retry_initial_s, 2 * self._backoff))
        self._blocked_until = time.monotonic() + self._backoff
        key = "disk_full" if disk_full else "output"
        self.status["errors"][key] += 1
        msg = f"cannot write to {self.out}: {exc.strerror or exc}; take {name} kept pending, retry in {self._backoff:g} s"
        self.status["last_error"] = {"time": now_iso(), "take": name, "kind": key, "message": msg}
        log.error("%s", msg)
        self._set_state("disk_full" if disk_full else "output_error", force_write=True)
        return Outcome(name, "deferred", msg)

    def _error(self, key: str, take: str | None, msg: str) -> None:
        self.status["last_error"] = {"time": now_iso(), "take": take, "kind": key, "message": msg}
        log.error("%s", msg)

    # ----------------------------------------------------------------- status
    def _set_state(self, state: str, force_write: bool = False) -> None:
        self.board.set_state(state, force_write)

    def _heartbeat(self) -> None:
        self.board.heartbeat(self.config.heartbeat_s)

    def snapshot(self) -> dict:
        return self.board.snapshot()

    def write_status(self) -> None:
        self.board.write()


def _occupied(dest: Path) -> OSError:
    return FileExistsError(errno.EEXIST, f"{dest} exists and was not published by this daemon")


def _recorded_kind(reason_txt: Path) -> str | None:
    """The ``kind:`` a quarantine's reason.txt recorded (None: unreadable or none)."""
    try:
        if reason_txt.stat().st_size > 1 << 20:
            return None
        for line in reason_txt.read_text(encoding="utf-8", errors="replace").splitlines():
            if line.startswith("kind: "):
                return line[len("kind: "):].strip()
    except OSError:
        return None
    return None
