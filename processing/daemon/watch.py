"""Wake the daemon when something arrives in its watch folder (Linux inotify), else poll.

A take renamed into IN should be picked up at once, not at the next scan: with the default
``poll_s`` of 0.25 s a polling daemon adds 125 ms on average to every update's latency. On Linux
the folder is watched with inotify (inotify(7), through libc by ctypes: no dependency) for entries
created or moved in; the scan still runs every ``poll_s`` as a safety net (events can overflow, and
a take written in place is noticed through its settle time). Elsewhere, or when inotify is refused
(no instances left), ``wait`` is a plain timed wait and the daemon polls as before.

``wake`` (from a signal handler or another thread) ends a wait at once, through a self-pipe.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import select
import sys
import threading
from pathlib import Path

log = logging.getLogger(__name__)

# inotify(7) constants (linux/inotify.h)
_IN_CREATE, _IN_MOVED_TO, _IN_ATTRIB = 0x100, 0x80, 0x4
_IN_CLOEXEC, _IN_NONBLOCK = 0o2000000, 0o4000


class DirWatcher:
    """``wait(timeout)`` returns True early when entries appear in ``path`` (or ``wake`` is called)."""

    def __init__(self, path: str | os.PathLike | None):
        self._event = threading.Event()
        self._fd = -1
        self._pipe: tuple[int, int] | None = None
        self.kind = "poll"
        if path is not None and sys.platform.startswith("linux"):
            self._open(Path(path))

    def _open(self, path: Path) -> None:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
            fd = libc.inotify_init1(_IN_NONBLOCK | _IN_CLOEXEC)
            if fd < 0:
                raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
            wd = libc.inotify_add_watch(fd, os.fsencode(path), _IN_CREATE | _IN_MOVED_TO | _IN_ATTRIB)
            if wd < 0:
                err = ctypes.get_errno()
                os.close(fd)
                raise OSError(err, os.strerror(err))
        except (OSError, AttributeError) as exc:  # no inotify (old libc, limits reached): poll instead
            log.info("watching %s by polling (inotify unavailable: %s)", path, exc)
            return
        self._fd = fd
        r, w = os.pipe()
        os.set_blocking(r, False)
        os.set_blocking(w, False)
        self._pipe = (r, w)
        self.kind = "inotify"

    def wait(self, timeout: float) -> bool:
        """Block up to ``timeout`` s; True if woken by an arrival or ``wake``."""
        if self._fd < 0:
            woken = self._event.wait(timeout)
            self._event.clear()
            return woken
        try:
            ready, _, _ = select.select([self._fd, self._pipe[0]], [], [], max(0.0, timeout))
        except (OSError, ValueError):  # closed under us
            return True
        for fd in ready:
            _drain(fd)
        return bool(ready)

    def wake(self) -> None:
        self._event.set()
        if self._pipe is not None:
            try:
                os.write(self._pipe[1], b"x")
            except OSError:  # the pipe is full (already woken) or closed
                pass

    def close(self) -> None:
        for fd in ([self._fd] if self._fd >= 0 else []) + list(self._pipe or ()):
            try:
                os.close(fd)
            except OSError:
                pass
        self._fd, self._pipe = -1, None


def _drain(fd: int) -> None:
    try:
        while os.read(fd, 65536):
            pass
    except (BlockingIOError, OSError):
        pass
