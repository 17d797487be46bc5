"""Quarantine: a bad take is kept in ``OUT/quarantine/<take>/`` with why it was refused.

Inputs are never moved or deleted: the quarantine holds a copy, made so that no take can turn it
against its host:

- ``reason.txt``: the reason, its kind (``processing.errors.KINDS``), the time and the source;
  names of any bytes are written escaped;
- ``inventory.json``: a bounded list of what the take held (relative names, types, sizes, modes,
  SHA-256 of the files copied, symlink targets as text), walked without recursion and without
  following any symlink, the take's own path included;
- ``take/``: copies of its regular files only, up to a size budget, each written fresh with mode
  0644 (no setuid, setgid or world-writable bit survives). Symlinks, devices, FIFOs and sockets
  are listed, never opened; files over the budget are listed, not copied.
"""
from __future__ import annotations

import errno
import hashlib
import os
import stat
from dataclasses import dataclass, field
from pathlib import Path

from processing.formats.atomic import atomic_dir
from processing.formats.jsonio import write_json

MAX_ENTRIES = 5000  # entries listed in the inventory; the rest are counted
MAX_DEPTH = 32  # directory levels walked below the take
DEFAULT_BUDGET = 256 << 20  # bytes of regular files copied per take
_CHUNK = 1 << 20
_DISK_FULL = {errno.ENOSPC, errno.EDQUOT}
_TYPES = ((stat.S_ISDIR, "dir"), (stat.S_ISREG, "file"), (stat.S_ISLNK, "symlink"), (stat.S_ISFIFO, "fifo"),
          (stat.S_ISCHR, "char_device"), (stat.S_ISBLK, "block_device"), (stat.S_ISSOCK, "socket"))


def _type(mode: int) -> str:
    return next((name for test, name in _TYPES if test(mode)), "other")


@dataclass
class Inventory:
    """What a take held, and what of it was copied."""

    entries: list[dict] = field(default_factory=list)
    not_listed: int = 0  # entries past MAX_ENTRIES or below MAX_DEPTH
    copied_bytes: int = 0

    def add(self, entry: dict) -> bool:
        if len(self.entries) >= MAX_ENTRIES:
            self.not_listed += 1
            return False
        self.entries.append(entry)
        return True


_DIR = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0)


def _open_dir(base: int, rel: bytes) -> int:
    """The directory ``rel`` below the directory ``base``, opened one component at a time without
    following a symlink (a directory swapped for one since it was listed is not entered)."""
    fd = os.open(b".", _DIR, dir_fd=base)
    for part in rel.split(b"/") if rel else ():
        try:
            nxt = os.open(part, _DIR, dir_fd=fd)
        finally:
            os.close(fd)
        fd = nxt
    return fd


def _copy_file(src_dir: int, name: bytes, dst_dir: int, size: int) -> str:
    """Copy a regular file (opened without following a link, at most ``size`` bytes read) to a new
    0644 file; its SHA-256."""
    digest = hashlib.sha256()
    fd = os.open(name, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0), dir_fd=src_dir)
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):  # replaced since it was listed
            raise OSError(errno.EINVAL, "not a regular file")
        out = os.open(name, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o644, dir_fd=dst_dir)
        try:
            os.fchmod(out, 0o644)
            left = size
            while left > 0:
                chunk = os.read(fd, min(_CHUNK, left))
                if not chunk:
                    break
                digest.update(chunk)
                os.write(out, chunk)
                left -= len(chunk)
        finally:
            os.close(out)
    finally:
        os.close(fd)
    return digest.hexdigest()


def copy_take(src: Path, dst: Path, budget: int = DEFAULT_BUDGET) -> Inventory:
    """List ``src`` and copy its regular files into ``dst`` as the module docstring says.

    Every directory is opened from the take's own, one component at a time without following a
    link, and the copies are made relative to the destination's descriptors, so neither a symlink
    swapped in meanwhile nor a path longer than PATH_MAX can lead the walk astray. Errors are
    listed, never raised, but for a full disk (OSError ENOSPC), so the daemon defers the take.
    """
    inv = Inventory()
    try:
        root = os.open(os.fsencode(src), _DIR)
    except OSError as exc:
        try:
            st = os.lstat(src)
            entry = {"name": ".", "type": _type(st.st_mode), "size": st.st_size}
            if stat.S_ISLNK(st.st_mode):
                entry["target"] = os.fsdecode(os.readlink(src))
        except OSError:
            entry = {"name": ".", "error": exc.strerror or str(exc)}
        inv.add(entry)
        return inv
    try:
        os.makedirs(dst, mode=0o755)
        out = os.open(dst, _DIR)
        try:
            _walk(root, out, inv, budget)
        finally:
            os.close(out)
    finally:
        os.close(root)
    return inv


def _walk(root: int, out: int, inv: Inventory, budget: int) -> None:
    stack: list[tuple[bytes, int]] = [(b"", 0)]  # relative directory, depth
    while stack:
        rel, depth = stack.pop()
        try:
            src_dir = _open_dir(root, rel)
        except OSError as exc:
            inv.add({"name": os.fsdecode(rel) or ".", "type": "dir", "error": exc.strerror or str(exc)})
            continue
        try:
            dst_dir = _open_dir(out, rel)
        except OSError as exc:
            os.close(src_dir)
            if exc.errno in _DISK_FULL:
                raise
            inv.add({"name": os.fsdecode(rel), "type": "dir", "error": exc.strerror or str(exc)})
            continue
        try:
            with os.scandir(src_dir) as it:
                names = [os.fsencode(e.name) for e in it]
            for name in sorted(names):
                if len(inv.entries) >= MAX_ENTRIES:  # the walk itself is bounded too
                    inv.not_listed += 1
                    continue
                _visit(src_dir, dst_dir, rel, name, depth, inv, stack, budget)
        except OSError as exc:
            if exc.errno in _DISK_FULL:
                raise
            inv.add({"name": os.fsdecode(rel) or ".", "type": "dir", "error": exc.strerror or str(exc)})
        finally:
            os.close(src_dir)
            os.close(dst_dir)
        if len(inv.entries) >= MAX_ENTRIES:
            inv.not_listed += len(stack)  # directories left unwalked (counted, not entered)
            break


def _visit(src_dir: int, dst_dir: int, rel: bytes, name: bytes, depth: int, inv: Inventory, stack: list,
           budget: int) -> None:
    """One entry of the walk: listed, and copied, descended into or left alone by its type."""
    path = os.path.join(rel, name) if rel else name
    try:
        st = os.stat(name, dir_fd=src_dir, follow_symlinks=False)
    except OSError as exc:
        inv.add({"name": os.fsdecode(path), "error": exc.strerror or str(exc)})
        return
    kind = _type(st.st_mode)
    entry = {"name": os.fsdecode(path), "type": kind, "size": st.st_size, "mode": f"{stat.S_IMODE(st.st_mode):04o}"}
    if not inv.add(entry):
        return
    try:
        if kind == "symlink":
            entry["target"] = os.fsdecode(os.readlink(name, dir_fd=src_dir))
        elif kind == "dir":
            if depth + 1 >= MAX_DEPTH:
                entry["note"] = f"not walked: deeper than {MAX_DEPTH} levels"
                return
            os.mkdir(name, 0o755, dir_fd=dst_dir)
            stack.append((path, depth + 1))
        elif kind == "file":
            if inv.copied_bytes + st.st_size > budget:
                entry["note"] = "not copied: over the quarantine's size budget"
                return
            entry["sha256"] = _copy_file(src_dir, name, dst_dir, st.st_size)
            inv.copied_bytes += st.st_size
    except OSError as exc:
        if exc.errno in _DISK_FULL:
            raise
        entry["error"] = exc.strerror or str(exc)  # listed, never blocking the takes behind


def write_quarantine(dest: Path, source: Path | None, kind: str, reason: str, when: str,
                     budget: int = DEFAULT_BUDGET, snapshot: str | None = None, replace: bool = False) -> None:
    """``dest`` (``OUT/quarantine/<take>``) made whole by one rename: ``reason.txt``,
    ``inventory.json`` and ``take/`` (when the take came from IN, not from a live capture).
    ``snapshot``: the take's snapshot digest (``processing.daemon.inbox``), recorded so that a take
    that changes afterwards is offered again; ``replace``: an earlier quarantine of the daemon's
    is replaced (once this one is complete)."""
    with atomic_dir(dest, replace=replace) as tmp:
        text = [reason, "", f"kind: {kind}", f"time: {when}", f"source: {source or 'live capture'}"]
        if source is not None:
            inv = copy_take(source, tmp / "take", budget)
            write_json(tmp / "inventory.json", {"snapshot": snapshot, "entries": inv.entries, "not_listed": inv.not_listed,
                                                "copied_bytes": inv.copied_bytes, "budget_bytes": budget})
            skipped = [e for e in inv.entries if "note" in e or "error" in e or e.get("type") not in ("file", "dir")]
            if skipped or inv.not_listed:
                text += ["", "not copied (see inventory.json):"]
                text += [f"  {e['name']}: {e.get('error') or e.get('note') or e.get('type')}" for e in skipped[:50]]
                if inv.not_listed:
                    text.append(f"  and {inv.not_listed} entries not listed")
        # a name or path of any bytes is written escaped, never refused
        (tmp / "reason.txt").write_text("\n".join(text) + "\n", encoding="utf-8", errors="backslashreplace")
