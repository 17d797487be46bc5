"""The daemon's ``status.json``: its format, the clock it is stamped with, and the delayed
"take in hand" report."""
from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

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
        "errors": {"quarantined": {}, "disk_full": 0, "output": 0, "internal": 0},
        "last_update": None, "last_error": None, "last_quarantined": None, "http": None,
        "profile": {"roughness": list(profile.roughness), "shadows": profile.shadows, "casters": profile.casters},
    }
