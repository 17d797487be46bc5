"""Atomic writes: temporary names beside the destination, renamed into place when complete.

A reader never sees a half-written file or directory, and a crash leaves only a hidden temporary
(``.<name>.tmp-XXXXXXXX``) that the next run may remove.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def temp_path_beside(path: Path) -> Path:
    """A temporary file name in the same directory as ``path`` (rename it onto ``path`` when done)."""
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.tmp-", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    os.chmod(name, 0o666 & ~_umask())  # mkstemp makes 0600; the final file gets ordinary permissions
    return Path(name)


def temp_dir_beside(path: Path) -> Path:
    """A hidden temporary directory next to ``path`` (same filesystem, so a rename is atomic)."""
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
    os.chmod(tmp, 0o777 & ~_umask())
    return tmp


def publish_dir(tmp: Path, out: Path) -> Path:
    """Move a finished temporary directory to ``out``; an existing ``out`` is swapped out only then."""
    if out.exists():
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        os.rename(out, old)
        os.rename(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(tmp, out)
    return out


@contextmanager
def atomic_dir(dest: str | os.PathLike, replace: bool = False) -> Iterator[Path]:
    """A directory written whole or not at all.

    Yields a hidden temporary directory beside ``dest``; when the block ends normally it becomes
    ``dest`` by one rename (an existing ``dest`` is swapped out only with ``replace``, and only then;
    without it an existing non-empty ``dest`` makes the rename fail). On any exception, a signal's
    KeyboardInterrupt included, the temporary is removed and the exception goes on.
    """
    dest = Path(dest)
    tmp = temp_dir_beside(dest)
    try:
        yield tmp
        if replace:
            publish_dir(tmp, dest)
        else:
            os.rename(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


@contextmanager
def atomic_file(dest: str | os.PathLike) -> Iterator[Path]:
    """A file written whole or not at all: yields a temporary name beside ``dest`` to write, renamed
    onto ``dest`` when the block ends normally and removed on any exception."""
    dest = Path(dest)
    tmp = temp_path_beside(dest)
    try:
        yield tmp
        os.replace(tmp, dest)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
