"""The daemon's ``status.json``: its format, the clock it is stamped with, and the delayed
"take in hand" report."""
from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from processing.formats.jsonio import write_json

log = logging.getLogger(__name__)


STATUS_FORMAT = "lightrig-daemon-status"


class DelayedCall:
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


def now_iso() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def initial_status(watch: Path | None, out: Path, profile) -> dict[str, Any]:
    """A new daemon's status: starting, nothing done yet (``profile``: its scene profile)."""
    return {
        "format": STATUS_FORMAT, "version": 1, "state": "starting", "pid": os.getpid(),
        "started": now_iso(), "updated": now_iso(), "watch": str(watch) if watch else None,
        "out": str(out), "queue_length": 0, "queue": [], "in_hand": None, "latest": None,
        "counts": {"products": 0, "unchanged": 0, "quarantined": 0},
        "errors": {"quarantined": {}, "disk_full": 0, "output": 0, "internal": 0, "export": 0},
        "last_update": None, "last_error": None, "last_quarantined": None, "http": None,
        "profile": {"roughness": list(profile.roughness), "shadows": profile.shadows, "casters": profile.casters},
    }


class StatusFile:
    """``status.json``: the daemon's ``status`` dict (and ``extra``, what callers add), written
    atomically. Written from the daemon's thread and from the delayed in-hand report's: a lock keeps
    two writes from racing for the file, another keeps a copy from racing a change."""

    def __init__(self, path: Path, status: dict[str, Any]):
        self.path, self.status = path, status
        self.extra: dict[str, Any] = {}
        self._copy_lock = threading.Lock()
        self._write_lock = threading.Lock()
        self._last_write = 0.0
        self.on_write: Callable[[], None] | None = None  # told after every write (the page's event streams)

    def snapshot(self) -> dict:
        with self._copy_lock:
            return json.loads(json.dumps({**self.status, **self.extra}, default=str))

    def write(self) -> None:
        """Write it now; a write that fails (a full disk) is logged, and the next one says what happened."""
        with self._write_lock:
            self.status["updated"] = now_iso()
            self._last_write = time.monotonic()
            try:
                snap = self.snapshot()
            except RuntimeError:  # a counter added while another thread copied: the next write has it
                return
            try:
                write_json(self.path, snap)
            except OSError as exc:
                log.warning("could not write %s: %s", self.path, exc)
        if self.on_write is not None:
            self.on_write()

    def set_state(self, state: str, force_write: bool = False) -> None:
        changed = self.status["state"] != state
        self.status["state"] = state
        if changed or force_write:
            self.write()

    def heartbeat(self, every_s: float) -> None:
        if time.monotonic() - self._last_write >= every_s:
            self.write()
