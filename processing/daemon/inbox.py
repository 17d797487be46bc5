"""The daemon's view of IN: which takes are ready, which are still arriving, which changed.

A take is best renamed into IN whole (``lightrig capture`` and ``sim record`` write them so); one
copied in place (``cp``/``rsync`` writing the manifest first, a slow frame) may be incomplete when
first seen. The daemon tells the cases apart by the take's *snapshot*: the names, types, sizes and
modification times of everything it holds (walked without following links, bounded):

- a directory without ``manifest.json`` is waited for until it has not changed for ``settle_s``;
- a take that fails in a way an unfinished copy explains (a frame missing or truncated, a manifest
  cut short) while its snapshot is younger than ``settle_s`` is retried later, not quarantined
  (``Inbox.later``), until ``incomplete_timeout_s`` after it was first seen;
- a take that is done (published or quarantined) is offered again if its snapshot changes: a copy
  that completes after its take was quarantined is processed, and a new take that reuses the name
  of one that left IN is seen (and refused by name if its products would overwrite the old ones).

Names of temporaries (hidden, ``~``, ``.tmp``/``.part``/``.partial``/``.incomplete``/
``.crdownload``, our own ``.tmp-``) are never takes.
"""
from __future__ import annotations

import hashlib
import os
import re
import stat
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

# Names of directories still being written: hidden, editor/rsync/our own temporaries.
_TEMP_NAME = re.compile(r"(^[.~])|(\.(tmp|part|partial|incomplete|crdownload)$)|(~$)|(\.tmp-)", re.IGNORECASE)
SNAPSHOT_ENTRIES = 2000  # entries a snapshot looks at; a take holding more is judged on these
SNAPSHOT_DEPTH = 8


@dataclass
class Pending:
    """A take waiting in IN: its directory name, path, and when it was first seen (time.time())."""

    name: str
    path: Path
    arrived: float


@dataclass(frozen=True)
class Snapshot:
    """What a take holds now: a digest of its entries' names, types, sizes and mtimes, and the
    newest modification (or status change) time among them, in seconds."""

    digest: str
    newest: float


def snapshot(path: Path) -> Snapshot:
    """The take's snapshot (an empty digest if it cannot be read). Never follows a link."""
    h = hashlib.sha256()
    newest = 0.0
    root = os.fsencode(path)
    stack: list[tuple[bytes, int]] = [(b"", 0)]
    seen = 0
    try:
        st = os.lstat(root)
    except OSError:
        return Snapshot("", 0.0)
    newest = max(st.st_mtime, st.st_ctime)
    if not stat.S_ISDIR(st.st_mode):
        return Snapshot(hashlib.sha256(f"{st.st_mode}:{st.st_size}:{st.st_mtime_ns}".encode()).hexdigest(), newest)
    while stack and seen < SNAPSHOT_ENTRIES:
        rel, depth = stack.pop()
        entries = []
        try:
            with os.scandir(os.path.join(root, rel) if rel else root) as it:
                for e in it:  # at most what the snapshot looks at, however large the directory
                    entries.append(e)
                    if len(entries) >= SNAPSHOT_ENTRIES - seen:
                        break
        except OSError:
            continue
        entries.sort(key=lambda e: e.name)
        for e in entries:
            seen += 1
            try:
                st = e.stat(follow_symlinks=False)
            except OSError:
                continue
            name = os.path.join(rel, e.name) if rel else e.name
            h.update(b"%s\0%o\0%d\0%d\n" % (name, stat.S_IFMT(st.st_mode), st.st_size, st.st_mtime_ns))
            newest = max(newest, st.st_mtime, st.st_ctime)
            if stat.S_ISDIR(st.st_mode) and depth + 1 < SNAPSHOT_DEPTH:
                stack.append((name, depth + 1))
    return Snapshot(h.hexdigest(), newest)


class Inbox:
    """IN, scanned: remembers the takes done (with their snapshots), the takes to retry later and
    when each pending one was first seen, for the takes present only (memory follows IN, not
    history, so a daemon running for days stays small)."""

    def __init__(self, watch: Path):
        self.watch = watch
        self._done: dict[str, tuple[str, float]] = {}  # name -> (snapshot digest, when last checked)
        self._seen: dict[str, float] = {}
        self._later: dict[str, float] = {}  # name -> time.time() before which it is not offered

    def done(self, name: str, digest: str | None = None) -> None:
        """``name`` has an outcome: not offered again while it stays in IN as it is (``digest``: its
        snapshot then; None takes it now)."""
        if digest is None:
            digest = snapshot(self.watch / name).digest
        self._done[name] = (digest, time.time())
        self._seen.pop(name, None)
        self._later.pop(name, None)

    def later(self, name: str, delay_s: float) -> None:
        """Offer ``name`` again no sooner than ``delay_s`` from now (it is still arriving)."""
        self._later[name] = time.time() + delay_s

    def waiting(self) -> bool:
        """Some take is to be offered again later (it is still arriving)."""
        return bool(self._later)

    def _still_done(self, name: str, now: float, recheck_s: float) -> bool:
        digest, checked = self._done[name]
        if now - checked < recheck_s:
            return True
        current = snapshot(self.watch / name)
        if current.digest == digest or now - current.newest < recheck_s:
            # unchanged, or still changing: judged again once it has settled (a side file being
            # written into a done take must not have it redone on every change)
            self._done[name] = (digest, now)
            return True
        del self._done[name]  # it changed since its outcome: a completed copy, or a new take of that name
        return False

    def scan(self, outcome_on_disk: Callable[[str, Path], bool], settle_s: float) -> list[Pending]:
        """The pending takes, oldest arrival (ctime) first.

        ``outcome_on_disk(name, path)``: whether OUT already holds this take's outcome (from an
        earlier run, for the take as it is now); ``settle_s``: how long a directory without a
        manifest is waited for, and how often a done take is checked for changes. Raises OSError if
        IN cannot be listed.
        """
        entries = list(os.scandir(self.watch))
        now = time.time()
        present = {entry.name for entry in entries}
        for memory in (self._done, self._seen, self._later):
            for gone in [n for n in memory if n not in present]:
                del memory[gone]
        found = []
        for entry in entries:
            name = entry.name
            if _TEMP_NAME.search(name) or self._later.get(name, 0.0) > now:
                continue
            if name in self._done and self._still_done(name, now, max(settle_s, 0.5)):
                continue
            try:
                link = entry.is_symlink()
                if not (link or entry.is_dir(follow_symlinks=False)):
                    continue  # a plain file, a device: not a take
                st = entry.stat(follow_symlinks=False)
            except OSError:
                continue
            path = Path(entry.path)
            try:
                if outcome_on_disk(name, path):
                    self.done(name)
                    continue
                if not link and not (path / "manifest.json").exists() and now - snapshot(path).newest < settle_s:
                    continue  # maybe still being written in place; handed over once it has settled
            except OSError:
                pass  # unreadable (permissions): handed over, to be quarantined with the reason
            arrived = self._seen.setdefault(name, now)
            found.append((st.st_ctime, name, Pending(name, path, arrived)))
        found.sort(key=lambda t: (t[0], t[1]))
        return [t[2] for t in found]
