"""Atomic writes: temporary names beside the destination, renamed into place when complete.

A reader never sees a half-written file or directory, and a crash leaves only a hidden temporary
(``.<name>.tmp-XXXXXXXX``) that the next run may remove. Any name works, whatever its bytes and
length: where ``.<name>.tmp-XXXXXXXX`` would not be a safe name (over ``NAME_MAX``, or bytes that
are not UTF-8), the temporary is named by a hash of the name instead. A rename never replaces what
is already there unless asked to (``rename_noreplace``), so nothing another program put at the
destination meanwhile is lost.
"""
from __future__ import annotations

import ctypes
import errno
import hashlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

_SAFE_NAME_BYTES = 160  # a name up to this long keeps its readable temporary (NAME_MAX is 255 bytes)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def temp_prefix(name: str) -> str:
    """The hidden prefix of a temporary for ``name``: ``.<name>.tmp-`` when that is a safe name
    (short enough, UTF-8), else ``.<hash of the name's bytes>.tmp-``."""
    raw = os.fsencode(name)
    try:
        raw.decode("utf-8")
        readable = len(raw) <= _SAFE_NAME_BYTES
    except UnicodeDecodeError:
        readable = False
    return f".{name}.tmp-" if readable else f".{hashlib.sha256(raw).hexdigest()[:24]}.tmp-"


def existing_ancestor(path: Path) -> Path:
    """``path`` itself, or its nearest parent that exists: where the directories an output needs
    will be made (what must be a writable directory before any work starts)."""
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def temp_path_beside(path: Path) -> Path:
    """A temporary file name in the same directory as ``path`` (rename it onto ``path`` when done)."""
    fd, name = tempfile.mkstemp(prefix=temp_prefix(path.name), suffix=path.suffix, dir=path.parent)
    os.close(fd)
    os.chmod(name, 0o666 & ~_umask())  # mkstemp makes 0600; the final file gets ordinary permissions
    return Path(name)


def temp_dir_beside(path: Path) -> Path:
    """A hidden temporary directory next to ``path`` (same filesystem, so a rename is atomic)."""
    tmp = Path(tempfile.mkdtemp(prefix=temp_prefix(path.name), dir=path.parent))
    os.chmod(tmp, 0o777 & ~_umask())
    return tmp


_RENAME_NOREPLACE = 1
_libc = None


def rename_noreplace(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Rename ``src`` to ``dst``, failing with FileExistsError if ``dst`` exists (even as an empty
    directory, which a plain rename would replace). Linux's renameat2 makes it atomic; elsewhere an
    existence check comes first."""
    global _libc
    src_b, dst_b = os.fsencode(src), os.fsencode(dst)
    if _libc is None:
        try:
            _libc = ctypes.CDLL(None, use_errno=True)
            _libc.renameat2  # noqa: B018 (present since glibc 2.28)
        except (OSError, AttributeError):
            _libc = False
    if _libc:
        at_fdcwd = -100
        if _libc.renameat2(at_fdcwd, src_b, at_fdcwd, dst_b, _RENAME_NOREPLACE) == 0:
            return
        err = ctypes.get_errno()
        if err not in (errno.ENOSYS, errno.EINVAL):  # not supported here: fall back
            raise OSError(err, os.strerror(err), os.fsdecode(dst_b))
    if os.path.lexists(dst_b):
        raise FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), os.fsdecode(dst_b))
    os.rename(src_b, dst_b)


def publish_dir(tmp: Path, out: Path, replace: bool = False) -> Path:
    """Move a finished temporary directory to ``out``. An existing ``out`` is refused
    (FileExistsError) unless ``replace``; then it is swapped out only now, and removed."""
    if replace and os.path.lexists(out):
        old = Path(tempfile.mkdtemp(prefix=temp_prefix(out.name).replace(".tmp-", ".old-"), dir=out.parent))
        os.rename(out, old / "replaced")
        try:
            rename_noreplace(tmp, out)
        except BaseException:
            os.rename(old / "replaced", out)  # put the old one back: nothing is lost
            os.rmdir(old)
            raise
        shutil.rmtree(old, ignore_errors=True)
    else:
        rename_noreplace(tmp, out)
    return out


@contextmanager
def atomic_dir(dest: str | os.PathLike, replace: bool = False) -> Iterator[Path]:
    """A directory written whole or not at all.

    Yields a hidden temporary directory beside ``dest``; when the block ends normally it becomes
    ``dest`` by one rename (an existing ``dest`` is swapped out only with ``replace``, and only then;
    without it an existing ``dest`` makes it fail with FileExistsError). On any exception, a signal's
    KeyboardInterrupt included, the temporary is removed and the exception goes on.
    """
    dest = Path(dest)
    tmp = temp_dir_beside(dest)
    try:
        yield tmp
        publish_dir(tmp, dest, replace)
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
