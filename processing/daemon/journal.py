"""The daemon's journal: append-only JSON lines of every attempt and outcome, fsynced.

It counts the attempts on a take (a take the daemon died on ``max_attempts`` times is a poison
take) and orders the updates; whether a take is finished is read from OUT itself. Only a death is
a death: an attempt that ends deferred (disk full, a take still arriving) records ``deferred``, and
a daemon that stops cleanly records ``exit``, so neither counts against the take. The file keeps a
few kilobytes allocated beyond its end, so those records can still be written on a full disk.
"""
from __future__ import annotations

import ctypes
import json
import os
import time
import uuid
from pathlib import Path
from typing import Any

BOOT = uuid.uuid4().hex[:12]  # tells this process from an earlier one that had the same pid
RESERVE = 32 << 10  # bytes kept allocated past the journal's end (about a hundred events)
_FALLOC_FL_KEEP_SIZE = 1
_libc = None


def _reserve(fd: int, end: int) -> None:
    """Keep [end, end + RESERVE) allocated without changing the file's size (fallocate KEEP_SIZE);
    silently nothing where the filesystem or the platform cannot (or the disk is already full)."""
    global _libc
    if _libc is None:
        try:
            _libc = ctypes.CDLL(None, use_errno=True)
            _libc.fallocate.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_longlong, ctypes.c_longlong]
        except (OSError, AttributeError):
            _libc = False
    if _libc:
        _libc.fallocate(fd, _FALLOC_FL_KEEP_SIZE, end, RESERVE)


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
        self._exited: set[tuple] = set()  # (pid, boot) of daemons that stopped cleanly
        self._last_published: str | None = None
        for ev in read_journal(path):
            self._note(ev)
        self._fh = None

    def _note(self, ev: dict) -> None:
        take, kind = ev["take"], ev.get("event")
        if kind == "exit":
            self._exited.add((ev.get("pid"), ev.get("boot")))
        elif kind in ("published", "quarantined"):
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
        return sum(1 for (p, b), ev in last.items()
                   if ev == "start" and (p, b) != (pid, BOOT) and (p, b) not in self._exited)

    def last_published(self) -> str | None:
        return self._last_published

    def unfinished(self) -> list[str]:
        """The takes with events but no recorded outcome, in the order they were first seen."""
        return list(self._open)

    def append(self, event: dict) -> None:
        event = {"time": round(time.time(), 6), "pid": os.getpid(), "boot": BOOT, **event}
        line = json.dumps(event, default=str) + "\n"
        if self._fh is None:
            self._fh = open(self.path, "a", encoding="utf-8")
        self._fh.write(line)
        self._fh.flush()
        os.fsync(self._fh.fileno())
        _reserve(self._fh.fileno(), self._fh.tell())
        self._note(event)

    def close(self) -> None:
        """Record a clean exit (what this process left unfinished was not its death) and close."""
        try:
            self.append({"event": "exit", "take": ""})
        except OSError:
            pass
        if self._fh is not None:
            fh, self._fh = self._fh, None
            try:
                fh.close()
            except OSError:  # a flush the full disk refused: what was written is on disk already
                pass
