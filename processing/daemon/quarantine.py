"""Quarantine: a bad take is copied to ``OUT/quarantine/<take>/`` with ``reason.txt`` (inputs are
never moved or deleted), under the kind of the error that refused it (``processing.errors.KINDS``)."""
from __future__ import annotations

import errno
import shutil
from pathlib import Path

from processing.formats.atomic import atomic_dir


def copy_take(src: Path, dst: Path) -> list[str]:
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


def write_quarantine(dest: Path, source: Path | None, kind: str, reason: str, when: str) -> None:
    """``dest`` (``OUT/quarantine/<take>``) made whole by one rename: a copy of the take (when it
    came from a directory) and ``reason.txt`` with the reason, its kind, the time and the source."""
    with atomic_dir(dest) as tmp:
        problems = copy_take(source, tmp / "take") if source is not None and source.is_dir() else []
        text = [reason, "", f"kind: {kind}", f"time: {when}", f"source: {source or 'live capture'}"]
        if problems:
            text += ["", "not copied:"] + [f"  {p}" for p in problems[:50]]
        # a name or path of any bytes is written escaped, never refused
        (tmp / "reason.txt").write_text("\n".join(text) + "\n", encoding="utf-8", errors="backslashreplace")
