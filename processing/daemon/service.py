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
import http.server
import json
import logging
import math
import os
import re
import shutil
import threading
import time
import tomllib
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from processing.bake import plan
from processing.daemon import change
from processing.errors import InputError, LightrigError
from processing.formats.atomic import temp_dir_beside
from processing.formats.jsonio import write_json
from processing.formats.products import ProductsWriter, write_products
from processing.formats.take import Take, read_take
from processing.pipeline import FrameChecks, Hooks, Unwrapped, process_take, scene_exposure, take_source

log = logging.getLogger(__name__)

STATE_DIR = ".lightrig-daemon"
STATUS_IN_HAND_S = 0.25  # a take still in hand after this long is named in status.json
QUARANTINE = "quarantine"
RESERVED = frozenset({QUARANTINE, "latest", "latest.json", "status.json", STATE_DIR})
STATUS_FORMAT = "lightrig-daemon-status"
_BOOT = uuid.uuid4().hex[:12]  # tells this process from an earlier one that had the same pid
_DISK_FULL = {errno.ENOSPC, errno.EDQUOT}
# Names of directories still being written: hidden, editor/rsync/our own temporaries.
_TEMP_NAME = re.compile(r"(^[.~])|(\.(tmp|part|partial|incomplete|crdownload)$)|(~$)|(\.tmp-)", re.IGNORECASE)

_DAEMON_TYPES: dict[str, dict[str, type | tuple[type, ...]]] = {
    "daemon": {"poll_s": (int, float), "settle_s": (int, float), "max_attempts": int, "retry_initial_s": (int, float),
               "retry_max_s": (int, float), "heartbeat_s": (int, float), "dark_fraction": (int, float),
               "saturated_fraction": (int, float), "map_frames": bool},
    "http": {"enabled": bool, "port": int},
}


@dataclass(frozen=True)
class DaemonConfig:
    """How the daemon runs (sections [daemon] and [http] of the profile file).

    poll_s: seconds between scans of IN. settle_s: a take directory without ``manifest.json`` is
    waited for this long (in case it is being written in place) before it is quarantined.
    max_attempts: a take on which the daemon died this many times is quarantined (a poison take
    must not keep killing it). retry_initial_s / retry_max_s: backoff after a failed write (disk
    full). heartbeat_s: status refresh while idle. dark_fraction / saturated_fraction: share of the
    probe's footprint that, dark in the longest exposure / saturated in the shortest, makes a
    bracket all-black / all-white. map_frames: uncompressed TIFF frames are mapped under a read
    lease instead of read (``processing.formats.tiff.map_uncompressed``); false reads them, for IN on a
    network or removable filesystem. http: a JSON/preview endpoint on 127.0.0.1:port when enabled
    (port 0 picks a free port; the one used is in the status).
    """

    poll_s: float = 0.25
    settle_s: float = 2.0
    max_attempts: int = 3
    retry_initial_s: float = 1.0
    retry_max_s: float = 60.0
    heartbeat_s: float = 5.0
    dark_fraction: float = 0.99
    saturated_fraction: float = 0.98
    map_frames: bool = True
    http_enabled: bool = False
    http_port: int = 8765

    @classmethod
    def from_dict(cls, doc: dict, source: str = "daemon config") -> DaemonConfig:
        kw: dict[str, Any] = {}
        for section, values in doc.items():
            if not isinstance(values, dict):
                raise InputError(f"{source}: [{section}] must be a table")
            for key, v in values.items():
                if key not in _DAEMON_TYPES[section]:
                    raise InputError(f"{source}: unknown key '{key}' in [{section}] (known: {', '.join(_DAEMON_TYPES[section])})")
                want = _DAEMON_TYPES[section][key]
                if (isinstance(v, bool) and want is not bool) or not isinstance(v, want):
                    raise InputError(f"{source}: [{section}] {key} = {v!r} has the wrong type")
                kw[("http_" + key) if section == "http" else key] = v
        cfg = cls(**kw)
        for name in ("poll_s", "settle_s", "retry_initial_s", "retry_max_s", "heartbeat_s"):
            v = getattr(cfg, name)
            if not (math.isfinite(v) and v >= 0):
                raise InputError(f"{source}: [daemon] {name} must be a finite number >= 0")
        if cfg.max_attempts < 1:
            raise InputError(f"{source}: [daemon] max_attempts must be >= 1")
        for name in ("dark_fraction", "saturated_fraction"):
            if not 0.0 < getattr(cfg, name) <= 1.0:
                raise InputError(f"{source}: [daemon] {name} must be in (0, 1]")
        if not 0 <= cfg.http_port <= 65535:
            raise InputError(f"{source}: [http] port must be in 0..65535")
        return cfg


def load_config(path: str | os.PathLike | None) -> tuple[plan.SceneProfile, DaemonConfig]:
    """Read a profile file (scene sections and [daemon]/[http]); None gives the defaults."""
    doc: dict = {}
    name = "defaults"
    if path is not None:
        p = Path(path)
        name = str(p)
        if not p.is_file():
            raise InputError(f"{p}: no such scene profile")
        try:
            doc = tomllib.loads(p.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"{p}: not valid TOML ({exc})") from None
    known = plan.SCENE_SECTIONS + tuple(_DAEMON_TYPES)
    for section in doc:
        if section not in known:
            raise InputError(f"{name}: unknown section [{section}] (known: {', '.join(known)})")
    scene = {k: v for k, v in doc.items() if k in plan.SCENE_SECTIONS}
    daemon = {k: v for k, v in doc.items() if k in _DAEMON_TYPES}
    return plan.SceneProfile.from_dict(scene, name), DaemonConfig.from_dict(daemon, name)


class OutputBlocked(Exception):
    """Writing to OUT failed for a reason of the environment (disk full, permissions)."""

    def __init__(self, exc: OSError):
        super().__init__(str(exc))
        self.errno = exc.errno
        self.disk_full = exc.errno in _DISK_FULL


def classify(message: str) -> str:
    """An error kind for the counts, from a TakeError/InputError message."""
    m = message.lower()
    for kind, words in (
        ("version", ("version",)),
        ("path_escape", ("leaves the take",)),
        ("missing_frame", ("is missing", "no probe frames", "no 'frames'")),
        ("non_finite", ("nan", "inf")),
        ("unreadable_image", ("unreadable", "not an image", "8- or 16-bit", "differ in size", "differ in bit depth")),
        ("manifest", ("manifest", "frame ", "probe", "rotation", "format", "camera", "radiance_per_unit")),
    ):
        if any(w in m for w in words):
            return kind
    return "other"


def read_journal(path: Path):
    """The journal's events in order (lines cut short by a kill, or not about a take, skipped)."""
    if not path.is_file():
        return
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            ev = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(ev, dict) and isinstance(ev.get("take"), str):
            yield ev


class Journal:
    """Append-only JSON lines, fsynced: the attempts and outcomes of every take.

    A line cut short by a kill is ignored on reading. The filesystem, not the journal, says
    whether a take is finished; the journal counts attempts (for poison takes) and orders updates.
    In memory it keeps only the takes without a recorded outcome and the last one published, so a
    daemon running for days neither grows nor slows with the number of takes it has done.
    """

    def __init__(self, path: Path):
        self.path = path
        self._open: dict[str, list[tuple]] = {}  # take -> [(pid, boot, event)] until its outcome
        self._last_published: str | None = None
        for ev in read_journal(path):
            self._note(ev)
        self._fh = None

    def _note(self, ev: dict) -> None:
        take, kind = ev["take"], ev.get("event")
        if kind in ("published", "quarantined"):
            self._open.pop(take, None)
            if kind == "published" and ev.get("outcome") == "products":
                self._last_published = take
        else:
            self._open.setdefault(take, []).append((ev.get("pid"), ev.get("boot"), kind or ""))

    def starts(self, take: str) -> int:
        return sum(1 for _, _, kind in self._open.get(take, ()) if kind == "start")

    def deaths(self, take: str, pid: int) -> int:
        """Earlier processes that started ``take`` and never recorded an outcome for it (killed or crashed)."""
        last: dict[Any, str] = {}
        for p, boot, kind in self._open.get(take, ()):
            if p is not None:
                last[p, boot] = kind
        return sum(1 for (p, b), ev in last.items() if ev == "start" and (p, b) != (pid, _BOOT))

    def last_published(self) -> str | None:
        return self._last_published

    def append(self, event: dict) -> None:
        event = {"time": round(time.time(), 6), "pid": os.getpid(), "boot": _BOOT, **event}
        line = json.dumps(event, default=str) + "\n"
        if self._fh is None:
            self._fh = open(self.path, "a", encoding="utf-8")
        self._fh.write(line)
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._note(event)

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


class _DelayedCall:
    """Calls ``fn`` on a helper thread once ``arm(delay)``'s delay has passed, unless ``disarm`` came
    first. One long-lived thread (started on first use), so arming costs no thread start per take."""

    def __init__(self, fn: Callable[[], None]):
        self._fn = fn
        self._cv = threading.Condition()
        self._due: float | None = None
        self._closed = False
        self._thread: threading.Thread | None = None

    def arm(self, delay: float) -> None:
        with self._cv:
            self._due = time.monotonic() + delay
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="lightrig-status", daemon=True)
                self._thread.start()
            self._cv.notify()

    def disarm(self) -> None:
        with self._cv:
            self._due = None

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._due = None
            self._cv.notify()
        if self._thread is not None:
            self._thread.join(5)
            self._thread = None

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._closed and (self._due is None or self._due > time.monotonic()):
                    self._cv.wait(None if self._due is None else self._due - time.monotonic())
                if self._closed:
                    return
                self._due = None
            try:
                self._fn()
            except Exception:  # a status write must never take the daemon down
                log.exception("delayed status write failed")


@dataclass
class _Pending:
    name: str
    path: Path
    arrived: float  # time.time() when first seen


@dataclass
class Outcome:
    """What became of one take: ``products``, ``unchanged``, ``quarantined`` or ``deferred``."""

    take: str
    outcome: str
    detail: str = ""
    stages_s: dict = field(default_factory=dict)


class _DaemonHooks(Hooks):
    """What the daemon does between the pipeline's stages (``processing.pipeline.Hooks``)."""

    def __init__(self, daemon: Daemon, name: str, take: Take, stages: dict):
        self.daemon, self.name, self.take, self.stages = daemon, name, take, stages
        self.unwrapped_result: Unwrapped | None = None
        self.comparison: change.Comparison | None = None
        self.writer: ProductsWriter | None = None

    def unwrapped(self, u: Unwrapped) -> None:
        self.unwrapped_result = u
        self.take.release()  # mapped frames: their files may be rewritten again (the preview has copies)

    def lights(self, env, extraction) -> bool:
        d = self.daemon
        if d.profile.change.enabled and d.reference is not None:
            # Lights and SH first: if the lighting has not changed, nothing else is computed.
            t0 = time.perf_counter()
            sig = change.Signature.from_lights(plan.sh_irradiance(env), extraction.lights, self.name)
            self.comparison = change.compare(d.reference, sig, d.profile.change)
            self.stages["change"] = time.perf_counter() - t0
            if not self.comparison.changed:
                return False
        self.writer = d._early_writer(self.name, self.unwrapped_result)
        return True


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
        self._lock = threading.Lock()
        self._status_write_lock = threading.Lock()
        self._lock_fh = None
        self.journal: Journal | None = None
        self.reference: change.Signature | None = None
        self._finished: set[str] = set()
        self._seen: dict[str, float] = {}
        self._blocked_until = 0.0
        self._backoff = 0.0
        self._last_status_write = 0.0
        self._status_later = _DelayedCall(self.write_status)
        self.http_server = None
        self.extra_status: dict[str, Any] = {}
        self.status: dict[str, Any] = {
            "format": STATUS_FORMAT, "version": 1, "state": "starting", "pid": os.getpid(),
            "started": _now_iso(), "updated": _now_iso(), "watch": str(self.watch) if self.watch else None,
            "out": str(self.out), "queue_length": 0, "queue": [], "in_hand": None, "latest": None,
            "counts": {"products": 0, "unchanged": 0, "quarantined": 0},
            "errors": {"quarantined": {}, "disk_full": 0, "output": 0, "internal": 0},
            "last_update": None, "last_error": None, "last_quarantined": None, "http": None,
            "profile": {"roughness": list(self.profile.roughness), "shadows": self.profile.shadows,
                        "casters": self.profile.casters},
        }

    # ----------------------------------------------------------------- start-up and shutdown
    def start(self) -> None:
        """Take the lock on OUT, recover from an earlier kill, start the HTTP endpoint if configured."""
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
        self.journal = Journal(state / "journal.jsonl")
        self._remove_stale_temporaries()
        self._repair_latest()
        if self._watcher is None:
            from processing.daemon.watch import DirWatcher

            self._watcher = DirWatcher(self.watch)
            self.status["watch_mode"] = self._watcher.kind  # inotify: woken by arrivals; poll: scans only
        if self.config.http_enabled:
            self.http_server = start_http(self, self.config.http_port)
            host, port = self.http_server.server_address[:2]
            self.status["http"] = {"url": f"http://{host}:{port}/", "port": port}
        self._set_state("idle")

    def _remove_stale_temporaries(self) -> None:
        # Our own unpublished temporaries from a run that was killed; never a user's file.
        for parent in (self.out, self.out / QUARANTINE):
            for entry in os.scandir(parent):
                if entry.name.startswith(".") and ".tmp-" in entry.name:
                    if entry.is_dir(follow_symlinks=False):
                        shutil.rmtree(entry.path, ignore_errors=True)
                    else:
                        os.unlink(entry.path)
                    log.info("removed the unpublished temporary %s left by an earlier run", entry.path)

    def _repair_latest(self) -> None:
        # A kill between publishing and repointing leaves `latest` one take behind: finish the job.
        last = self.journal.last_published()
        link = self.out / "latest"
        current = os.readlink(link) if link.is_symlink() else None
        if last and (self.out / last / "maps.json").is_file() and current != last:
            self._point_latest(last)
        elif current:
            self.status["latest"] = current
        if self.status["latest"]:
            self.reference = change.Signature.from_products_dir(self.out / self.status["latest"])

    def close(self) -> None:
        if self.journal is not None and self.status["state"] != "stopped":
            self._set_state("stopped")
        if self.http_server is not None:
            self.http_server.shutdown()
            self.http_server.server_close()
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
                    if until_idle:
                        break
                    # woken at once by an arrival (inotify), else the next scan in poll_s
                    (self._watcher.wait if self._watcher else self.stop_event.wait)(self.config.poll_s)
                    continue
                for i, item in enumerate(queue):
                    if self.stop_event.is_set() or self._blocked():
                        break
                    self.status["queue_length"] = len(queue) - i - 1
                    self.status["queue"] = [p.name for p in queue[i + 1 : i + 21]]
                    self.handle_path(item)
                    handled += 1
                    if max_takes is not None and handled >= max_takes:
                        return 0
        finally:
            self._set_state("stopped")
        return 0

    def _blocked(self) -> bool:
        return time.monotonic() < self._blocked_until

    def discover(self) -> list[_Pending]:
        """Complete takes in ``watch`` not finished yet, oldest arrival first."""
        if self.watch is None:
            return []
        found = []
        try:
            entries = list(os.scandir(self.watch))
        except OSError as exc:
            self._error("input", None, f"cannot list --watch {self.watch}: {exc}")
            return []
        now = time.time()
        # Forget takes that have left IN (moved away by the user): memory follows IN, not history.
        present = {entry.name for entry in entries}
        self._finished &= present
        for gone in [n for n in self._seen if n not in present]:
            del self._seen[gone]
        for entry in entries:
            name = entry.name
            if _TEMP_NAME.search(name) or name in self._finished:
                continue
            try:
                if not entry.is_dir():
                    continue
                st = entry.stat()
            except OSError:
                continue
            if self._finished_on_disk(name):
                self._finished.add(name)
                continue
            path = Path(entry.path)
            if not (path / "manifest.json").exists() and now - max(st.st_mtime, st.st_ctime) < self.config.settle_s:
                continue  # maybe still being written in place; quarantined once it has settled
            arrived = self._seen.setdefault(name, now)
            found.append((st.st_ctime, name, _Pending(name, path, arrived)))
        found.sort(key=lambda t: (t[0], t[1]))
        return [t[2] for t in found]

    def _finished_on_disk(self, name: str) -> bool:
        return (self.out / name / "maps.json").is_file() or (self.out / QUARANTINE / name / "reason.txt").is_file()

    # ----------------------------------------------------------------- one take
    def handle_path(self, item: _Pending) -> Outcome:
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
        dest = self.out / name
        if dest.exists() or dest.is_symlink():
            return self._quarantine(name, item.path, "output_occupied",
                                    f"take {name}: {dest} exists and is not a products directory; move it away or rename the take")

        return self.handle_take(name, lambda: read_take(item.path, map_frames=self.config.map_frames), item.arrived,
                                source_path=item.path)

    def handle_take(self, name: str, load: Callable[[], Take] | Take, arrived: float | None = None,
                    source_path: Path | None = None) -> Outcome:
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
                kind = getattr(exc, "kind", None) or classify(str(exc))
                return self._quarantine(name, source_path, kind, str(exc))
            except MemoryError:
                return self._quarantine(name, source_path, "too_large", f"take {name}: too large to process in memory")
            except OSError as exc:
                return self._quarantine(name, source_path, "unreadable_image", f"take {name}: cannot read input ({exc})")
            except Exception as exc:  # a bug or a decoder failure must never take the daemon down
                log.exception("internal error on take %s", name)
                self.status["errors"]["internal"] += 1
                return self._quarantine(name, source_path, "internal", f"take {name}: internal error {type(exc).__name__}: {exc}")
            run_id = uuid.uuid4().hex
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
        self._finished.add(name)
        self._seen.pop(name, None)
        self._backoff = 0.0
        self.status["counts"][outcome.outcome] += 1
        self.status["last_update"] = {
            "take": name, "outcome": outcome.outcome, "detail": outcome.detail,
            "stages_ms": {k: round(1e3 * v, 3) for k, v in stages.items()},
            "arrival_to_publish_ms": round(1e3 * (time.time() - arrived), 3), "finished": _now_iso(),
        }
        outcome.stages_s = stages
        log.info("%s: %s in %.0f ms (%s)", name, outcome.outcome, 1e3 * total, outcome.detail)
        self._set_state("processing", force_write=True)
        return outcome

    def _compute(self, name: str, load, stages: dict) -> dict:
        """The pipeline on one take, with the daemon's hooks: the frames are released once unwrapped,
        the lighting is compared with the last products after the lights, and the products
        directory is started while the rest is baked."""
        t0 = time.perf_counter()
        take = load()
        stages["read"] = time.perf_counter() - t0
        if self.reference is not None and not (self.out / self.reference.take / "maps.json").is_file():
            self.reference = None  # the reference products were removed: compute in full
        hooks = _DaemonHooks(self, name, take, stages)
        checks = FrameChecks(self.config.dark_fraction, self.config.saturated_fraction)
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

    def _early_writer(self, name: str, u: Unwrapped) -> ProductsWriter | None:
        """Start the products directory now: the radiance map is final and the preview's first row
        needs only the brackets' thumbnails, so both are written while the other maps are baked.
        None when OUT cannot take it yet (the publish step then reports why, and defers)."""
        dest = self.out / name
        if dest.exists() or dest.is_symlink():
            return None
        try:
            writer = ProductsWriter(dest)
        except (OSError, LightrigError):
            return None
        o = self.plan.options
        writer.write_map("radiance.exr", u.env.radiance, half=o.half_float, compression=o.exr_compression)
        writer.start_preview(u.preview, u.env.radiance)
        return writer

    def _publish(self, name: str, result: dict, stages: dict, run_id: str, attempt: int) -> Outcome:
        dest = self.out / name
        writer = result.get("writer")
        if dest.exists() or dest.is_symlink():
            if writer is not None:
                writer.abort()
            raise _occupied(dest)  # someone wrote there while we worked: wait for them, never replace it
        daemon_meta = {"take": name, "run_id": run_id, "attempt": attempt, "pid": os.getpid(), "processed_at": _now_iso()}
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
            self.journal.append({"event": "published", "take": name, "outcome": "products", "run_id": run_id})
            self._point_latest(name)
            self.reference = change.Signature.from_products_dir(dest)
            stages["publish"] = time.perf_counter() - t0
            return Outcome(name, "products", f"{len(p.specular)} specular levels, {len(p.extraction.lights)} lights")
        cmp: change.Comparison = result["comparison"]
        self._publish_unchanged(dest, result["take"], cmp, daemon_meta, stages)
        stages["write"] = time.perf_counter() - t0
        self.journal.append({"event": "published", "take": name, "outcome": "unchanged", "run_id": run_id,
                             "reference": self.reference.take})
        return Outcome(name, "unchanged", cmp.reason)

    def _publish_unchanged(self, dest: Path, take: Take, cmp: change.Comparison, daemon_meta: dict, stages: dict) -> None:
        """A complete products directory holding the reference's files (hard links) and a new maps.json."""
        ref_dir = self.out / self.reference.take
        maps = json.loads((ref_dir / "maps.json").read_text(encoding="utf-8"))
        tmp = temp_dir_beside(dest)
        try:
            for entry in os.scandir(ref_dir):
                if entry.name == "maps.json" or not entry.is_file(follow_symlinks=False):
                    continue
                try:
                    os.link(entry.path, tmp / entry.name)
                except OSError as exc:
                    if exc.errno in _DISK_FULL:
                        raise
                    shutil.copy2(entry.path, tmp / entry.name)  # filesystems without hard links
            maps["source"] = take_source(take)
            se = scene_exposure(take)
            if se is not None:
                maps["scene_exposure"] = se
            maps["unchanged"] = {"products_of": self.reference.take, **cmp.to_json()}
            maps["skipped"] = {**maps.get("skipped", {}),
                               "reprocessing": f"lighting {cmp.reason} (SH irradiance {100 * cmp.sh_rel:.3g}%, main lights "
                                               f"{cmp.light_angle_deg:.3g} deg / {100 * cmp.light_rel:.3g}%); the product "
                                               f"files are those of {self.reference.take}"}
            maps["timings_s"] = {k: round(v, 6) for k, v in stages.items()}  # this take's stages, not the reference's
            maps["daemon"] = daemon_meta
            write_json(tmp / "maps.json", maps)
            os.rename(tmp, dest)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise

    def _point_latest(self, name: str) -> None:
        """Repoint ``latest`` (symlink, replaced by rename) and ``latest.json`` (written atomically)."""
        link = self.out / "latest"
        tmp = self.out / f".latest.tmp-{os.getpid()}"
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        os.symlink(name, tmp)
        os.replace(tmp, link)
        write_json(self.out / "latest.json", {"take": name, "path": name, "maps": f"{name}/maps.json", "updated": _now_iso()})
        self.status["latest"] = name

    # ----------------------------------------------------------------- failures
    def _quarantine(self, name: str, source: Path | None, kind: str, reason: str) -> Outcome:
        """Copy the take to OUT/quarantine/<name>/ with reason.txt (inputs are never moved or deleted)."""
        dest = self.out / QUARANTINE / name
        log.warning("quarantined %s: %s", name, reason)
        try:
            if not dest.exists():
                tmp = temp_dir_beside(dest)
                try:
                    problems = []
                    if source is not None and source.is_dir():
                        problems = _copy_take(source, tmp / "take")
                    text = [reason, "", f"kind: {kind}", f"time: {_now_iso()}", f"source: {source or 'live capture'}"]
                    if problems:
                        text += ["", "not copied:"] + [f"  {p}" for p in problems[:50]]
                    with open(tmp / "reason.txt", "w", encoding="utf-8") as fh:
                        fh.write("\n".join(text) + "\n")
                    os.rename(tmp, dest)
                except BaseException:
                    shutil.rmtree(tmp, ignore_errors=True)
                    raise
            self.journal.append({"event": "quarantined", "take": name, "kind": kind, "reason": reason})
        except OSError as exc:
            return self._defer(name, exc)
        self._finished.add(name)
        self._seen.pop(name, None)
        q = self.status["errors"]["quarantined"]
        q[kind] = q.get(kind, 0) + 1
        self.status["counts"]["quarantined"] += 1
        self.status["last_error"] = {"time": _now_iso(), "take": name, "kind": kind, "message": reason}
        # last_update stays the last published products (with their stage latencies): a quarantine
        # is an error, reported in last_error and here.
        self.status["last_quarantined"] = {"take": name, "kind": kind, "detail": reason, "finished": _now_iso()}
        self._set_state("processing", force_write=True)
        return Outcome(name, "quarantined", reason)

    def _defer(self, name: str, exc: OSError) -> Outcome:
        """OUT cannot be written: keep the take pending, report, retry with exponential backoff."""
        disk_full = exc.errno in _DISK_FULL
        self._backoff = min(self.config.retry_max_s, max(self.config.retry_initial_s, 2 * self._backoff))
        self._blocked_until = time.monotonic() + self._backoff
        key = "disk_full" if disk_full else "output"
        self.status["errors"][key] += 1
        msg = f"cannot write to {self.out}: {exc.strerror or exc}; take {name} kept pending, retry in {self._backoff:g} s"
        self.status["last_error"] = {"time": _now_iso(), "take": name, "kind": key, "message": msg}
        log.error("%s", msg)
        self._set_state("disk_full" if disk_full else "output_error", force_write=True)
        return Outcome(name, "deferred", msg)

    def _error(self, key: str, take: str | None, msg: str) -> None:
        self.status["last_error"] = {"time": _now_iso(), "take": take, "kind": key, "message": msg}
        log.error("%s", msg)

    # ----------------------------------------------------------------- status
    def _set_state(self, state: str, force_write: bool = False) -> None:
        changed = self.status["state"] != state
        self.status["state"] = state
        if changed or force_write:
            self.write_status()

    def _heartbeat(self) -> None:
        if time.monotonic() - self._last_status_write >= self.config.heartbeat_s:
            self.write_status()

    def snapshot(self) -> dict:
        with self._lock:
            s = json.loads(json.dumps({**self.status, **self.extra_status}, default=str))
        return s

    def write_status(self) -> None:
        """Write status.json atomically; a full disk is reported in the status itself when it clears.

        Called from the daemon's thread and from the delayed in-hand report's: the lock keeps two
        writes from racing for the same file."""
        with self._status_write_lock:
            self.status["updated"] = _now_iso()
            self._last_status_write = time.monotonic()
            try:
                snap = self.snapshot()
            except RuntimeError:  # a counter added while another thread copied: the next write has it
                return
            try:
                write_json(self.out / "status.json", snap)
            except OSError as exc:
                log.warning("could not write %s/status.json: %s", self.out, exc)


def _occupied(dest: Path) -> OSError:
    return FileExistsError(errno.EEXIST, f"{dest} exists and was not published by this daemon")


def _copy_take(src: Path, dst: Path) -> list[str]:
    """Copy a take without following symlinks; return what could not be copied (never raises for it)."""
    try:
        shutil.copytree(src, dst, symlinks=True)
        return []
    except shutil.Error as exc:
        out = []
        for item in exc.args[0] if exc.args and isinstance(exc.args[0], list) else []:
            errs = [e for e in (item if isinstance(item, tuple) else ())]
            if errs and isinstance(errs[-1], str) and _disk_full_text(errs[-1]):
                raise OSError(errno.ENOSPC, errs[-1]) from None
            out.append(" ".join(str(e) for e in errs))
        return out


def _disk_full_text(msg: str) -> bool:
    return "No space left" in msg or "Disk quota" in msg


def _now_iso() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


# --------------------------------------------------------------------- HTTP endpoint
_PAGE = """<!doctype html><html><head><meta charset="utf-8"><title>lightrig daemon</title>
<meta http-equiv="refresh" content="3"><style>body{{font-family:sans-serif;background:#222;color:#ddd}}
img{{max-width:100%}} pre{{background:#111;padding:8px}}</style></head><body>
<h2>lightrig daemon: {state}</h2><p>latest: {latest}</p>
<img src="/latest/preview.jpg" alt="no products yet"><pre>{status}</pre></body></html>"""

_TYPES = {".json": "application/json", ".png": "image/png", ".jpg": "image/jpeg", ".exr": "image/x-exr", ".html": "text/html"}


def start_http(daemon: Daemon, port: int):
    """Serve GET /status, /latest/maps.json (and every product file), and / (a preview page) on 127.0.0.1."""
    import html

    class Handler(http.server.BaseHTTPRequestHandler):
        def log_message(self, fmt, *args):  # route the server's access log through logging
            log.debug("http: " + fmt, *args)

        def _send(self, code: int, body: bytes, ctype: str) -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self):  # noqa: N802 (the stdlib's name)
            path = self.path.split("?", 1)[0]
            try:
                if path in ("/status", "/status.json"):
                    return self._send(200, json.dumps(daemon.snapshot(), indent=1).encode(), "application/json")
                if path == "/":
                    s = daemon.snapshot()
                    page = _PAGE.format(state=html.escape(str(s["state"])), latest=html.escape(str(s["latest"])),
                                        status=html.escape(json.dumps(s, indent=1)))
                    return self._send(200, page.encode(), "text/html; charset=utf-8")
                if path.startswith("/latest/"):
                    fname = path[len("/latest/"):]
                    latest = daemon.status.get("latest")
                    # One file name straight inside the products directory: no traversal possible.
                    if latest and re.fullmatch(r"[A-Za-z0-9_.-]+", fname) and not fname.startswith("."):
                        f = daemon.out / latest / fname
                        if f.is_file():
                            return self._send(200, f.read_bytes(), _TYPES.get(f.suffix, "application/octet-stream"))
                return self._send(404, b'{"error": "not found"}', "application/json")
            except OSError as exc:
                return self._send(503, json.dumps({"error": str(exc)}).encode(), "application/json")

    server = http.server.ThreadingHTTPServer(("127.0.0.1", port), Handler)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, name="lightrig-http", daemon=True).start()
    log.info("status endpoint on http://127.0.0.1:%d/", server.server_address[1])
    return server
