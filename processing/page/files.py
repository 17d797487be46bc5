"""Files the page reads, opened so that nothing outside the directory it serves can be reached.

Every file is opened relative to its directory's descriptor with ``O_NOFOLLOW`` (a link is never
followed, whatever it points at), checked to be a regular file under a size cap, and read or decoded
from that descriptor: what was checked is what is read. Names come from the page's own listing,
never from a request's path.
"""
from __future__ import annotations

import json
import os
import stat
import struct
from pathlib import Path

import numpy as np

MAX_JSON_BYTES = 4 << 20  # maps.json, lights.json, status.json are kilobytes
MAX_TEXT_BYTES = 64 << 10  # reason.txt
MAX_MAP_BYTES = 1 << 30  # one EXR map
MAX_MAP_PIXELS = 16 << 20  # the largest map lightrig writes (2048 rows) is 8 MP; anything far past that is not ours
# What one map may decode to (every channel of every part as float32, then the RGB image): a
# 16 MP RGB map's 24 bytes a pixel. An EXR declaring 40 channels or 10 parts is refused unread.
MAX_MAP_DECODED_BYTES = MAX_MAP_PIXELS * 24
_RDONLY = os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0)


class SafeDir:
    """A directory opened without following links; its files read without following links.

    Use as a context manager (the descriptor is closed on exit). ``open_dir`` returns None instead
    of raising where the directory is missing, a link, or not a directory.
    """

    def __init__(self, fd: int, label: str):
        self.fd, self.label = fd, label

    def __enter__(self) -> SafeDir:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1

    def subdir(self, name: str) -> SafeDir | None:
        return open_dir(name, self.fd, f"{self.label}/{name}")

    def _open(self, name: str, limit: int) -> tuple[int, os.stat_result] | None:
        if not isinstance(name, str) or not name or "/" in name or name in (".", ".."):
            return None
        try:
            fd = os.open(name, _RDONLY, dir_fd=self.fd)
        except (OSError, ValueError):  # ValueError: a NUL, or a surrogate no file name can hold
            return None
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_size > limit:
            os.close(fd)
            return None
        return fd, st

    def open_file(self, name: str, limit: int) -> tuple[int, int] | None:
        """An open descriptor on the regular file ``name`` and its size, for the caller to read in
        pieces and close (a big file is never held in memory whole); None as ``read_bytes``."""
        opened = self._open(name, limit)
        return None if opened is None else (opened[0], opened[1].st_size)

    def stat(self, name: str) -> os.stat_result | None:
        """The file's own stat (a link is not followed: None for a link or a non-regular file)."""
        try:
            st = os.stat(name, dir_fd=self.fd, follow_symlinks=False)
        except (OSError, ValueError):
            return None
        return st if stat.S_ISREG(st.st_mode) else None

    def read_bytes(self, name: str, limit: int = MAX_JSON_BYTES) -> bytes | None:
        """The whole file, or None (missing, a link, not regular, over ``limit`` bytes)."""
        opened = self._open(name, limit)
        if opened is None:
            return None
        fd, st = opened
        try:
            chunks, left = [], min(st.st_size, limit) + 1
            while left > 0:
                chunk = os.read(fd, min(left, 1 << 20))
                if not chunk:
                    break
                chunks.append(chunk)
                left -= len(chunk)
            data = b"".join(chunks)
            return data if len(data) <= limit else None
        except OSError:
            return None
        finally:
            os.close(fd)

    def read_json(self, name: str, limit: int = MAX_JSON_BYTES) -> dict | None:
        """A JSON object, or None (unreadable, not JSON, not an object)."""
        data = self.read_bytes(name, limit)
        if data is None:
            return None
        try:
            value = json.loads(data.decode("utf-8", errors="replace"))
        except (ValueError, RecursionError):  # RecursionError: nested past the decoder's depth
            return None
        return value if isinstance(value, dict) else None

    def read_text(self, name: str, limit: int = MAX_TEXT_BYTES) -> str | None:
        data = self.read_bytes(name, limit)
        return None if data is None else data.decode("utf-8", errors="replace")

    def read_map(self, name: str) -> np.ndarray | None:
        """An EXR map as float32 (H, W, 3), its declared size checked before decoding; None if it
        cannot be read."""
        from processing.errors import InputError
        from processing.formats.image_files import read_exr
        from processing.formats.limits import EXR_MAGIC, declared_size

        opened = self._open(name, MAX_MAP_BYTES)
        if opened is None:
            return None
        fd, _ = opened
        try:
            if os.pread(fd, 4, 0) != EXR_MAGIC:
                return None
            size = declared_size(fd)
            if size is None or size[0] * size[1] > MAX_MAP_PIXELS or size[0] * size[1] * size[2] > MAX_MAP_DECODED_BYTES:
                return None
            # The descriptor's own name: the decoder reads exactly the file that was checked.
            img = read_exr(f"/proc/self/fd/{fd}")
        except (OSError, InputError, ValueError):
            return None
        finally:
            os.close(fd)
        return img if img.ndim == 3 and img.shape[2] == 3 else None

    def read_png_mask(self, name: str) -> np.ndarray | None:
        """A single-channel 8-bit PNG (masks.png), its declared size checked first; None if not."""
        import cv2

        data = self.read_bytes(name, 64 << 20)
        if data is None or data[:8] != b"\x89PNG\r\n\x1a\n" or len(data) < 26 or data[12:16] != b"IHDR":
            return None
        w, h, depth, colour = struct.unpack(">IIBB", data[16:26])
        # The masks are 8-bit grey: any other kind (16-bit RGBA decodes to 8x the bytes) is not ours.
        if depth != 8 or colour != 0 or w * h > MAX_MAP_PIXELS:
            return None
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        return img if img is not None and img.ndim == 2 and img.dtype == np.uint8 else None

    def entries(self, limit: int = 4096) -> list[os.DirEntry]:
        """Up to ``limit`` entries (unsorted)."""
        out = []
        try:
            with os.scandir(self.fd) as it:
                for e in it:
                    out.append(e)
                    if len(out) >= limit:
                        break
        except OSError:
            pass
        return out


def open_dir(path: str | os.PathLike, dir_fd: int | None = None, label: str | None = None) -> SafeDir | None:
    """``path`` (relative to ``dir_fd`` if given) opened as a directory without following a link."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0), dir_fd=dir_fd)
    except (OSError, ValueError):
        return None
    return SafeDir(fd, label or str(Path(os.fsdecode(path))))
