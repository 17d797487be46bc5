"""A fast reader for the uncompressed TIFF frames a latency-bound rig writes (TIFF 6.0 baseline).

libtiff through OpenCV takes about 1.7 ms to decode a 1024^2 RGB frame; an uncompressed frame is
its header plus the pixels, which numpy reads in about 0.3 ms. This reader takes exactly that case:
classic TIFF (either byte order), first image only, no compression, chunky 8- or 16-bit unsigned
samples, RGB (3 samples) or grey (1 sample, expanded to 3), top-left orientation, no predictor,
no extra samples, and strips that hold exactly their rows. For anything else it answers None and
the caller decodes with OpenCV, so it never has to be right about a file it does not fully
understand. ``map_uncompressed`` goes one step further for the daemon: an RGB frame in native byte
order whose strips are one run is mapped from the file under a read lease, not read at all.

Reference: Adobe, "TIFF Revision 6.0" (1992), sections 2 (structure) and 3-6 (baseline images).
"""
from __future__ import annotations

import io
import mmap
import os
import signal
import struct

try:
    import fcntl
except ImportError:  # not a POSIX system: frames are read, never mapped
    fcntl = None

import numpy as np

# tag numbers (TIFF 6.0, section 8)
_WIDTH, _LENGTH, _BITS, _COMPRESSION, _PHOTOMETRIC = 256, 257, 258, 259, 262
_STRIP_OFFSETS, _ORIENTATION, _SAMPLES, _ROWS_PER_STRIP, _STRIP_COUNTS = 273, 274, 277, 278, 279
_PLANAR, _PREDICTOR, _EXTRA_SAMPLES, _SAMPLE_FORMAT = 284, 317, 338, 339
_TILE_WIDTH = 322
_TAGS_USED = {_WIDTH, _LENGTH, _BITS, _COMPRESSION, _PHOTOMETRIC, _STRIP_OFFSETS, _ORIENTATION, _SAMPLES,
              _ROWS_PER_STRIP, _STRIP_COUNTS, _PLANAR, _PREDICTOR, _EXTRA_SAMPLES, _SAMPLE_FORMAT, _TILE_WIDTH}
_MAX_ENTRIES = 1024  # entries in one IFD
_MAX_TAG_BYTES = 1 << 20  # values of all the tags read, together
# field types: BYTE, ASCII, SHORT, LONG, RATIONAL and their sizes
_TYPE_SIZE = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 6: 1, 7: 1, 8: 2, 9: 4, 10: 8, 11: 4, 12: 8}
_INT_FMT = {1: "B", 3: "H", 4: "I"}


def read_uncompressed(src: str | os.PathLike | bytes) -> np.ndarray | None:
    """The first image of an uncompressed baseline TIFF (a file, or its bytes) as (H, W, 3)
    uint8/uint16 RGB, or None."""
    try:
        with (io.BytesIO(src) if isinstance(src, bytes) else open(src, "rb")) as fh:
            parsed = _parse(fh)
            if parsed is None:
                return None
            tags, (h, w, spp, dtype) = parsed
            offsets, counts = tags[_STRIP_OFFSETS], tags[_STRIP_COUNTS]
            row_bytes = w * spp * dtype.itemsize
            if not _strips_exact(tags, h, row_bytes):
                return None  # padded or odd strips: libtiff knows what to make of them
            if _one_run(tags):
                fh.seek(offsets[0])
                data = np.frombuffer(fh.read(h * row_bytes), dtype=np.uint8)
            else:
                parts = []
                for off, n in zip(offsets, counts):
                    fh.seek(off)
                    parts.append(np.frombuffer(fh.read(n), dtype=np.uint8))
                data = np.concatenate(parts)[: h * row_bytes]
    except (OSError, struct.error, ValueError, MemoryError, OverflowError):
        return None
    if data.size != h * row_bytes:
        return None  # truncated
    img = data.view(dtype).reshape(h, w, spp)
    if not dtype.isnative:
        img = img.astype(dtype.newbyteorder("="))
    if spp == 1:
        return np.repeat(img, 3, axis=2)
    return img


class MappedFrame:
    """A frame's pixels mapped read-only from its file, under a read lease (``map_uncompressed``).

    ``pixels`` reads the page cache directly: no copy. A mapping of a file that someone truncates
    crashes the reader (SIGBUS) at its next access, so the file is mapped only under a read lease
    (fcntl(2) F_SETLEASE): until ``release``, a program that opens the file for writing or truncates
    it waits (up to /proc/sys/fs/lease-break-time, 45 s by default) instead. Lease breaks are
    signalled with SIGURG, which is ignored by default. After ``release`` the array stays readable,
    unprotected; release once done with it.
    """

    def __init__(self, pixels: np.ndarray, fd: int):
        self.pixels = pixels
        self._fd = fd

    def release(self) -> None:
        """Give the lease up (never raises: a lease the kernel already broke is gone anyway)."""
        fd, self._fd = self._fd, -1
        if fd >= 0:
            # Explicitly: the mapping keeps the open file (and with it the lease) alive past close.
            try:
                fcntl.fcntl(fd, fcntl.F_SETLEASE, fcntl.F_UNLCK)
            except OSError:  # broken after lease-break-time (EAGAIN): nothing left to give up
                pass
            finally:
                os.close(fd)

    def __del__(self):
        try:
            self.release()
        except Exception:  # at interpreter exit the modules may be gone; the kernel drops the lease anyway
            pass


def map_uncompressed(path: str | os.PathLike | None, fd: int | None = None) -> MappedFrame | None:
    """An uncompressed 3-sample TIFF in native byte order with its pixels in one run, mapped (see
    ``MappedFrame``); None for anything else, or where no lease can be had (another program has the
    file open for writing, the file is not ours, the filesystem has no leases, not Linux): the
    caller reads it instead. ``fd``: the file already open (the mapping takes a duplicate of it)."""
    if fcntl is None or not (hasattr(fcntl, "F_SETLEASE") and hasattr(fcntl, "F_SETSIG")):
        return None
    try:
        fd = os.dup(fd) if fd is not None else os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
    except OSError:
        return None
    try:
        # The lease first: from then on the size checked below cannot change under the mapping.
        fcntl.fcntl(fd, fcntl.F_SETSIG, signal.SIGURG)
        fcntl.fcntl(fd, fcntl.F_SETLEASE, fcntl.F_RDLCK)
        with os.fdopen(os.dup(fd), "rb") as fh:
            place = _pixel_run(fh)
        if place is None:
            raise ValueError("not a layout this reader maps")
        offset, (h, w, spp, dtype) = place
        if spp != 3 or not dtype.isnative or offset % dtype.itemsize:
            raise ValueError("not mappable as it is (byte order, samples or alignment)")
        if os.fstat(fd).st_size < offset + h * w * spp * dtype.itemsize:
            raise ValueError("truncated: the reader names it")
        mapped = mmap.mmap(fd, 0, access=mmap.ACCESS_READ)
        pixels = np.frombuffer(mapped, dtype=dtype, count=h * w * spp, offset=offset).reshape(h, w, spp)
    except (OSError, ValueError, struct.error, MemoryError, OverflowError):
        os.close(fd)  # closing the only descriptor drops the lease
        return None
    except BaseException:
        os.close(fd)
        raise
    return MappedFrame(pixels, fd)


def declared_size(src: str | os.PathLike | int) -> tuple[int, int, int] | None:
    """(width, height, bytes per pixel) the first image of any TIFF (a path or an open descriptor)
    declares, read from its header only (for the limits checked before decoding); None if the
    header cannot be read, or declares a size twice."""
    try:
        with (os.fdopen(os.dup(src), "rb") if isinstance(src, int) else open(src, "rb")) as fh:
            fh.seek(0)
            head = fh.read(8)
            if len(head) < 8 or head[:4] not in (b"II*\x00", b"MM\x00*"):
                return None
            bo = "<" if head[:2] == b"II" else ">"
            tags = _read_ifd(fh, bo, struct.unpack(bo + "I", head[4:8])[0])
    except (OSError, struct.error, ValueError):
        return None
    if not tags or not tags.get(_WIDTH) or not tags.get(_LENGTH):
        return None
    bits = max(tags.get(_BITS, [8]) or [8])
    samples = max(3, (tags.get(_SAMPLES) or [1])[0])
    return tags[_WIDTH][0], tags[_LENGTH][0], samples * max(1, -(-bits // 8))


def _parse(fh) -> tuple[dict, tuple] | None:
    """(tags, layout) of the first image of a TIFF this reader takes, else None."""
    fh.seek(0)  # a duplicated descriptor shares its offset with whoever read it before
    head = fh.read(8)
    if len(head) < 8 or head[:4] not in (b"II*\x00", b"MM\x00*"):
        return None
    bo = "<" if head[:2] == b"II" else ">"
    (ifd,) = struct.unpack(bo + "I", head[4:8])
    tags = _read_ifd(fh, bo, ifd)
    layout = _layout(tags, bo) if tags is not None else None
    return None if layout is None else (tags, layout)


def _pixel_run(fh) -> tuple[int, tuple] | None:
    """(offset of the pixels, layout) of an uncompressed TIFF whose strips are one run, else None."""
    parsed = _parse(fh)
    if parsed is None:
        return None
    tags, layout = parsed
    h, w, spp, dtype = layout
    if not (_strips_exact(tags, h, w * spp * dtype.itemsize) and _one_run(tags)):
        return None
    return tags[_STRIP_OFFSETS][0], layout


def _one_run(tags: dict) -> bool:
    """Whether each strip starts where the one before ends (the pixels are one run of bytes)."""
    offsets, counts = tags[_STRIP_OFFSETS], tags[_STRIP_COUNTS]
    return all(offsets[i] + counts[i] == offsets[i + 1] for i in range(len(offsets) - 1))


def _strips_exact(tags: dict, h: int, row_bytes: int) -> bool:
    """Whether every strip holds exactly its rows (RowsPerStrip, the last one the rest), no padding:
    only then are the pixels the strips' bytes laid end to end."""
    offsets, counts = tags[_STRIP_OFFSETS], tags[_STRIP_COUNTS]
    rps = tags.get(_ROWS_PER_STRIP, [h])
    rps = min(h, rps[0]) if len(rps) == 1 and rps[0] > 0 else 0
    if not rps or len(offsets) != len(counts) or len(counts) != -(-h // rps):
        return False
    return all(n == min(rps, h - i * rps) * row_bytes for i, n in enumerate(counts))


def _read_ifd(fh, bo: str, offset: int) -> dict | None:
    """The first IFD's integer-valued tags, each as a list of ints."""
    fh.seek(offset)
    raw = fh.read(2)
    if len(raw) < 2:
        return None
    (n,) = struct.unpack(bo + "H", raw)
    if n > _MAX_ENTRIES:
        return None  # a frame's first IFD has a few dozen entries
    entries = fh.read(12 * n)
    if len(entries) < 12 * n:
        return None
    tags: dict[int, list[int]] = {}
    budget = _MAX_TAG_BYTES
    for k in range(n):
        tag, typ, count = struct.unpack(bo + "HHI", entries[12 * k: 12 * k + 8])
        if tag in tags or (tag in (_WIDTH, _LENGTH) and typ not in _INT_FMT):
            return None  # a size declared twice, or as a type libtiff reads and this reader does not
        if typ not in _INT_FMT or tag not in _TAGS_USED:
            continue  # rationals, ASCII, tags nothing here needs
        size = _TYPE_SIZE[typ] * count
        budget -= size
        if budget < 0:
            return None  # a megabyte of tag values: not a frame this reader takes
        field = entries[12 * k + 8: 12 * k + 12]
        if size > 4:
            (off,) = struct.unpack(bo + "I", field)
            here = fh.tell()
            fh.seek(off)
            field = fh.read(size)
            fh.seek(here)
            if len(field) < size:
                return None
        tags[tag] = list(struct.unpack(bo + _INT_FMT[typ] * count, field[:size]))
    return tags


def _layout(tags: dict, bo: str) -> tuple[int, int, int, np.dtype] | None:
    """(height, width, samples per pixel, sample dtype) when this reader can take the image."""
    def one(tag, default=None):
        v = tags.get(tag)
        return default if v is None else (v[0] if len(v) == 1 else None)

    w, h = one(_WIDTH), one(_LENGTH)
    spp = one(_SAMPLES, 1)
    if not (w and h) or spp not in (1, 3) or _STRIP_OFFSETS not in tags or _STRIP_COUNTS not in tags:
        return None
    if _TILE_WIDTH in tags or _EXTRA_SAMPLES in tags:
        return None
    if one(_COMPRESSION, 1) != 1 or one(_PLANAR, 1) != 1 or one(_PREDICTOR, 1) != 1 or one(_ORIENTATION, 1) != 1:
        return None
    if one(_PHOTOMETRIC) != (2 if spp == 3 else 1):  # RGB, or grey with black at 0
        return None
    bits = tags.get(_BITS, [1])
    if len(set(bits)) != 1 or bits[0] not in (8, 16) or len(bits) not in (1, spp):
        return None
    fmt = tags.get(_SAMPLE_FORMAT, [1])
    if set(fmt) != {1}:  # unsigned integers only
        return None
    return h, w, spp, np.dtype(bo + ("u1" if bits[0] == 8 else "u2"))
