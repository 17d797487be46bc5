"""Opening a take's files as what they are, once: no symlink followed, no FIFO waited on.

Checking a path and then opening it leaves a gap in which another program may swap the file for a
symlink out of the take or a FIFO that never answers. So a member of a take is opened component by
component from the take's directory, each with ``O_NOFOLLOW`` (the last also ``O_NONBLOCK``), and
everything after is done on that descriptor: ``fstat`` says whether it is a regular file, reads are
bounded, decoders get its bytes or ``/proc/self/fd/N``.
"""
from __future__ import annotations

import errno
import os
import stat
from pathlib import Path, PurePosixPath

from processing.errors import TakeError

_FLAGS = os.O_RDONLY | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOFOLLOW", 0)


def open_member(root: Path, rel: str, what: str, kind: str = "unreadable_image") -> int:
    """A descriptor of the regular file ``rel`` inside ``root`` (the caller closes it).

    Raises TakeError: ``missing_frame`` if it is not there, ``path_escape`` if a component is a
    symlink, ``kind`` if it is not a regular file (a FIFO, a device, a directory) or cannot be read.
    """
    parts = PurePosixPath(rel).parts
    if not parts or any(p in ("..", "/") for p in parts):
        raise TakeError(f"{what}: {rel!r} leaves the take directory", kind="path_escape")
    dirfd = os.open(root, os.O_RDONLY | os.O_DIRECTORY | getattr(os, "O_CLOEXEC", 0))
    try:
        for part in parts[:-1]:
            nxt = _open(part, dirfd, os.O_DIRECTORY, what, rel, kind)
            os.close(dirfd)
            dirfd = nxt
        fd = _open(parts[-1], dirfd, os.O_NONBLOCK, what, rel, kind)
    finally:
        os.close(dirfd)
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise TakeError(f"{what}: {rel!r} is not a regular file", kind=kind)
    except BaseException:
        os.close(fd)
        raise
    return fd


def _open(name: str, dirfd: int, extra: int, what: str, rel: str, kind: str) -> int:
    try:
        return os.open(name, _FLAGS | extra, dir_fd=dirfd)
    except FileNotFoundError:
        raise TakeError(f"{what}: {rel!r} is missing", kind="missing_frame") from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:  # O_NOFOLLOW met a symlink
            raise TakeError(f"{what}: {rel!r} is or passes through a symlink; lightrig reads only the take's own "
                            "files", kind="path_escape") from None
        if exc.errno == errno.ENOTDIR:
            raise TakeError(f"{what}: {rel!r} is missing", kind="missing_frame") from None
        raise TakeError(f"{what}: {rel!r} cannot be read ({exc.strerror})", kind=kind) from None


def read_fd(fd: int, limit: int, what: str) -> bytes:
    """All of a regular file's bytes, at most ``limit`` (more: ``too_large``, also for a file that
    grows while it is read)."""
    size = os.fstat(fd).st_size
    if size > limit:
        raise TakeError(f"{what}: {size / 2**20:.0f} MB, over the {limit / 2**20:.0f} MB allowed", kind="too_large")
    chunks, got = [], 0
    while True:
        chunk = os.pread(fd, min(1 << 22, limit + 1 - got), got)
        if not chunk:
            break
        chunks.append(chunk)
        got += len(chunk)
        if got > limit:
            raise TakeError(f"{what}: grew past the {limit / 2**20:.0f} MB allowed while it was read", kind="too_large")
    return b"".join(chunks)
