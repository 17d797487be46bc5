"""The daemon's view of IN: which take directories are complete and not yet done, oldest first.

A take counts as arrived when its directory appears (renamed in whole, as ``lightrig capture``
and ``sim record`` write them); a directory without ``manifest.json`` may still be being written
in place and is waited for ``settle_s`` (then handed over, to be quarantined). Names of
temporaries (hidden, ``~``, ``.tmp``/``.part``/``.partial``/``.incomplete``/``.crdownload``, our
own ``.tmp-``) are never takes.
"""
from __future__ import annotations

import os
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

# Names of directories still being written: hidden, editor/rsync/our own temporaries.
_TEMP_NAME = re.compile(r"(^[.~])|(\.(tmp|part|partial|incomplete|crdownload)$)|(~$)|(\.tmp-)", re.IGNORECASE)


@dataclass
class Pending:
    """A take waiting in IN: its directory name, path, and when it was first seen (time.time())."""

    name: str
    path: Path
    arrived: float


class Inbox:
    """IN, scanned: remembers the takes done and when each pending one was first seen, for the
    takes present only (memory follows IN, not history, so a daemon running for days stays small)."""

    def __init__(self, watch: Path):
        self.watch = watch
        self._done: set[str] = set()
        self._seen: dict[str, float] = {}

    def done(self, name: str) -> None:
        """``name`` has an outcome: never offer it again while it stays in IN."""
        self._done.add(name)
        self._seen.pop(name, None)

    def scan(self, finished_on_disk: Callable[[str], bool], settle_s: float) -> list[Pending]:
        """The pending takes, oldest arrival (ctime) first. ``finished_on_disk(name)``: whether OUT
        already holds its outcome (from an earlier run); ``settle_s``: how long a directory without
        a manifest is waited for. Raises OSError if IN cannot be listed."""
        entries = list(os.scandir(self.watch))
        now = time.time()
        present = {entry.name for entry in entries}
        self._done &= present
        for gone in [n for n in self._seen if n not in present]:
            del self._seen[gone]
        found = []
        for entry in entries:
            name = entry.name
            if _TEMP_NAME.search(name) or name in self._done:
                continue
            try:
                if not entry.is_dir():
                    continue
                st = entry.stat()
            except OSError:
                continue
            if finished_on_disk(name):
                self._done.add(name)
                continue
            path = Path(entry.path)
            if not (path / "manifest.json").exists() and now - max(st.st_mtime, st.st_ctime) < settle_s:
                continue  # maybe still being written in place; quarantined once it has settled
            arrived = self._seen.setdefault(name, now)
            found.append((st.st_ctime, name, Pending(name, path, arrived)))
        found.sort(key=lambda t: (t[0], t[1]))
        return [t[2] for t in found]
