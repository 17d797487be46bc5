"""The takes of a batch: from directories, globs and list files, each with its name in ``DIR``.

An argument is a take directory, a shoot directory (one without a manifest whose sub-directories
are takes: each of them), a glob (``shoot/day1/take_*``), or ``@list.txt``: a text file of such
arguments, one a line (blank lines and lines starting with ``#`` are ignored; relative paths are
relative to the current directory, as ``find shoot -name 'take_*' > list.txt`` writes them).
A path that does not exist, a file given as a take, a glob that matches nothing and two takes of
the same name are refused before any work (``InputError``): they are the command line's mistakes,
not a take's. A take that is damaged in any other way is processed and quarantined.
"""
from __future__ import annotations

import glob
import os
from pathlib import Path

from processing.errors import InputError

RESERVED = frozenset({"quarantine", "batch.json", "exports"})  # DIR's own entries: no take may be called so
MAX_LIST_BYTES = 64 << 20
_GLOB = set("*?[")


def _is_take(d: Path) -> bool:
    return (d / "manifest.json").is_file()


def _expand_dir(d: Path) -> list[Path]:
    """``d`` itself, or the takes in it when ``d`` is a shoot folder (no manifest, takes below)."""
    if _is_take(d):
        return [d]
    try:
        subs = sorted(e for e in d.iterdir() if e.is_dir() and not e.is_symlink() and not e.name.startswith("."))
    except OSError as exc:
        raise InputError(f"{d}: cannot be listed ({exc.strerror or exc})") from None
    takes = [s for s in subs if _is_take(s)]
    return takes or [d]  # no takes below: ``d`` is a take, damaged; it will be quarantined


def _list_file(arg: str) -> list[str]:
    path = Path(arg)
    try:
        if path.stat().st_size > MAX_LIST_BYTES:
            raise InputError(f"list {path}: over {MAX_LIST_BYTES >> 20} MB; is it a list of takes?")
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"list {path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"list {path}: cannot be read ({getattr(exc, 'strerror', None) or exc})") from None
    return [s for line in text.splitlines() if (s := line.strip()) and not s.startswith("#")]


def _paths(arg: str) -> list[Path]:
    """The take directories one argument names."""
    if _GLOB & set(arg) and not os.path.lexists(arg):
        hits = sorted(glob.glob(arg))
        if not hits:
            raise InputError(f"{arg}: the pattern matches nothing")
        # a file the pattern matches (a README beside the takes) is not a take: left out
        return [t for hit in hits if Path(hit).is_dir() for t in _expand_dir(Path(hit))]
    p = Path(arg)
    if p.is_symlink() and not p.exists():
        raise InputError(f"{arg}: a broken symbolic link")
    if not p.exists():
        raise InputError(f"{arg}: no such take directory")
    if not p.is_dir():
        raise InputError(f"{arg}: not a directory (give take directories, globs or @list.txt)")
    return _expand_dir(p)


def resolve_takes(args: list[str], from_files: list[str] = ()) -> list[tuple[str, Path]]:
    """``(name, absolute path)`` of every take the arguments name, in their order, each once.

    ``from_files``: list files (as ``@list.txt`` arguments). Raises ``InputError`` for the
    mistakes the module docstring lists, and when no take is named at all.
    """
    items: list[str] = []
    for arg in [*args, *(f"@{f}" for f in from_files)]:
        items.extend(_list_file(arg[1:]) if arg.startswith("@") else [arg])
    seen: dict[str, Path] = {}
    for item in items:
        for p in _paths(item):
            path = Path(os.path.abspath(p))  # the workers may run elsewhere: no relative paths
            name = path.name
            if name in seen:
                if seen[name] == path:
                    continue  # named twice (a glob and a list): one take
                raise InputError(f"two takes are called {name}: {seen[name]} and {path}; their products would "
                                 f"share DIR/{name} (give them distinct names)")
            if name in RESERVED or name.startswith("."):
                raise InputError(f"take {path}: its name {name!r} is one of the batch's own in DIR; rename the take")
            seen[name] = path
    if not seen:
        raise InputError("no takes given (directories, globs or @list.txt)")
    return list(seen.items())
