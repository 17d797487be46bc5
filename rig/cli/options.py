"""The command line's argument parsing: one-line usage errors, numeric options with ranges, and
checks of output paths made before any work.

Every numeric option is parsed by ``int_in`` or ``float_in``, so its range is stated in its help
and a value outside it is refused by argparse in one line, before the command runs.
"""
from __future__ import annotations

import argparse
import math
import os
import re
import sys
from pathlib import Path

from processing.errors import InputError

# Values such as "-100,200" or "-5e3" are values, not options: argparse's own matcher only
# recognises plain negative numbers, so `--exposure-us -100,200` was "expected one argument".
_NEGATIVE_VALUE = re.compile(r"^-(\d|\.\d|inf|nan)", re.IGNORECASE)


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are one line naming the command and its ``--help``."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = _NEGATIVE_VALUE  # private in argparse; read when parsing

    def error(self, message: str):  # noqa: D401 - argparse's hook
        print(f"error: {message} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(2)


def _number(text: str, kind: type, what: str):
    try:
        v = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if kind is float and not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def _bound_text(lo, hi, lo_open: bool) -> str:
    if hi is None:
        return f"{'>' if lo_open else '>='} {lo:g}"
    return f"in {'(' if lo_open else '['}{lo:g}, {hi:g}]"


def int_in(lo: int, hi: int | None = None):
    """An argparse type: an integer in [lo, hi] (``hi`` None: no upper bound)."""
    def parse(text: str) -> int:
        v = _number(text, int, "an integer")
        if v < lo or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"must be an integer {_bound_text(lo, hi, False)}, got {v}")
        return v

    parse.__name__ = "integer"
    return parse


def float_in(lo: float, hi: float | None = None, *, lo_open: bool = False):
    """An argparse type: a finite number in [lo, hi], or (lo, hi] with ``lo_open``."""
    def parse(text: str) -> float:
        v = _number(text, float, "a number")
        if (v <= lo if lo_open else v < lo) or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"must be a number {_bound_text(lo, hi, lo_open)}, got {text}")
        return v

    parse.__name__ = "number"
    return parse


def float_list(lo: float, hi: float, most: int, distinct: bool = True):
    """An argparse type: comma-separated numbers, each in [lo, hi], at most ``most`` of them,
    ``distinct`` (unless told otherwise); an empty text is the empty list."""
    def parse(text: str) -> tuple[float, ...]:
        vals = tuple(_number(v.strip(), float, "comma-separated numbers") for v in text.split(",") if v.strip())
        bad = [v for v in vals if not lo <= v <= hi]
        if bad:
            raise argparse.ArgumentTypeError(f"each value must be in [{lo:g}, {hi:g}], got {bad[0]:g}")
        if len(vals) > most:
            raise argparse.ArgumentTypeError(f"at most {most} values, got {len(vals)}")
        if distinct and len(set(vals)) != len(vals):
            raise argparse.ArgumentTypeError("values must be distinct")
        return vals

    parse.__name__ = "list"
    return parse


def _kind_of(path: Path) -> str:
    """What a path that exists is, in a word or two, for messages."""
    if path.is_symlink() and not path.exists():
        return "a broken symbolic link"
    if path.is_dir():
        return "a directory"
    if path.is_file():
        return "a file"
    return "not a regular file (a device, FIFO or socket)"


def input_file(path: str | os.PathLike, what: str = "input") -> Path:
    """``path`` as a readable regular file, or a one-line ``InputError`` saying what it is instead."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{what} {p}: no such file" + (" (a broken symbolic link)" if p.is_symlink() else ""))
    if not p.is_file():
        raise InputError(f"{what} {p}: is {_kind_of(p)}, not a file")
    if not os.access(p, os.R_OK):
        raise InputError(f"{what} {p}: permission denied")
    return p


def _writable_ancestor(p: Path, what: str, make_parents: bool) -> None:
    """The directory ``p`` will be written in exists (or, with ``make_parents``, can be made) and is writable."""
    from processing.formats.atomic import existing_ancestor

    if not make_parents and not p.parent.is_dir():
        raise InputError(f"{what} {p}: the directory {p.parent} does not exist")
    parent = existing_ancestor(p.parent)
    if not parent.is_dir():
        raise InputError(f"{what} {p}: {parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"{what} {p}: the directory {parent} is not writable")


def products_directory(path: str | os.PathLike) -> Path:
    """``path`` as an existing directory to read products from, or a one-line ``InputError``."""
    p = Path(path)
    if not p.is_dir():
        raise InputError(f"products {path}: " + ("no such directory" if not p.exists()
                                                 else "not a directory (give a products directory)"))
    return p


def output_file(path: str | os.PathLike, overwrite: bool, *, suffixes: tuple[str, ...] | None = None,
                what: str = "--out", inputs: tuple = (), make_parents: bool = True) -> Path:
    """Check an output file before any work: a known suffix, a writable directory to hold it (made
    when missing, with ``make_parents``), not an input, and not an existing file unless
    ``overwrite`` (never a directory)."""
    p = Path(path)
    if suffixes is not None and p.suffix.lower() not in suffixes:
        raise InputError(f"{what} {p}: the name must end in {' or '.join(suffixes)}")
    _writable_ancestor(p, what, make_parents)
    resolved = p.resolve()
    for i in inputs:
        if Path(i).resolve() == resolved:
            raise InputError(f"{what} {p} is one of the inputs; choose another name")
    if p.exists() or p.is_symlink():
        if not (p.is_file() and not p.is_symlink()):
            raise InputError(f"{what} {p}: is {_kind_of(p)}; give a file name")
        if not overwrite:
            raise InputError(f"{what} {p} already exists (choose another name, or pass --overwrite)")
    return p


def output_directory(path: str | os.PathLike, overwrite: bool, *, marker: str | None = None,
                     what: str = "--out") -> Path:
    """Check an output directory before any work: it can be made (its missing parents too), and it
    is either absent, or (with ``overwrite``) a directory this program wrote, recognised by its
    ``marker`` file."""
    p = Path(path)
    _writable_ancestor(p, what, True)
    if p.exists() or p.is_symlink():
        if not p.is_dir() or p.is_symlink():
            raise InputError(f"{what} {p}: is {_kind_of(p)}; give a directory name")
        if not overwrite:
            raise InputError(f"{what} {p} already exists (choose another --out, or pass --overwrite)")
        if marker is not None and not (p / marker).is_file():
            raise InputError(f"{what} {p} exists and was not written by lightrig (no {marker} in it); "
                             "it is never replaced: choose another --out")
    return p
