"""A fast reader for the uncompressed TIFF frames a latency-bound rig writes (TIFF 6.0 baseline).

libtiff through OpenCV takes about 1.7 ms to decode a 1024^2 RGB frame; an uncompressed frame is
its header plus the pixels, which numpy reads in about 0.3 ms. This reader takes exactly that case:
classic TIFF (either byte order), first image only, no compression, chunky 8- or 16-bit unsigned
samples, RGB (3 samples) or grey (1 sample, expanded to 3), top-left orientation, no predictor
and no extra samples. For anything else it answers None and the caller decodes with OpenCV, so it
never has to be right about a file it does not fully understand.

Reference: Adobe, "TIFF Revision 6.0" (1992), sections 2 (structure) and 3-6 (baseline images).
"""
from __future__ import annotations

import os
import struct

import numpy as np

# tag numbers (TIFF 6.0, section 8)
_WIDTH, _LENGTH, _BITS, _COMPRESSION, _PHOTOMETRIC = 256, 257, 258, 259, 262
_STRIP_OFFSETS, _ORIENTATION, _SAMPLES, _ROWS_PER_STRIP, _STRIP_COUNTS = 273, 274, 277, 278, 279
_PLANAR, _PREDICTOR, _EXTRA_SAMPLES, _SAMPLE_FORMAT = 284, 317, 338, 339
_TILE_WIDTH = 322
# field types: BYTE, ASCII, SHORT, LONG, RATIONAL and their sizes
_TYPE_SIZE = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 6: 1, 7: 1, 8: 2, 9: 4, 10: 8, 11: 4, 12: 8}
_INT_FMT = {1: "B", 3: "H", 4: "I"}


def read_uncompressed(path: str | os.PathLike) -> np.ndarray | None:
    """The first image of an uncompressed baseline TIFF as (H, W, 3) uint8/uint16 RGB, or None."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
            if len(head) < 8 or head[:4] not in (b"II*\x00", b"MM\x00*"):
                return None
            bo = "<" if head[:2] == b"II" else ">"
            (ifd,) = struct.unpack(bo + "I", head[4:8])
            tags = _read_ifd(fh, bo, ifd)
            if tags is None:
                return None
            layout = _layout(tags, bo)
            if layout is None:
                return None
            h, w, spp, dtype = layout
            offsets, counts = tags[_STRIP_OFFSETS], tags[_STRIP_COUNTS]
            row_bytes = w * spp * dtype.itemsize
            if len(offsets) != len(counts) or sum(counts) < h * row_bytes:
                return None
            if all(offsets[i] + counts[i] == offsets[i + 1] for i in range(len(offsets) - 1)):
                fh.seek(offsets[0])
                data = np.fromfile(fh, dtype=np.uint8, count=h * row_bytes)
            else:
                parts = []
                for off, n in zip(offsets, counts):
                    fh.seek(off)
                    parts.append(np.fromfile(fh, dtype=np.uint8, count=n))
                data = np.concatenate(parts)[: h * row_bytes]
    except (OSError, struct.error, ValueError):
        return None
    if data.size != h * row_bytes:
        return None  # truncated
    img = data.view(dtype).reshape(h, w, spp)
    if not dtype.isnative:
        img = img.astype(dtype.newbyteorder("="))
    if spp == 1:
        return np.repeat(img, 3, axis=2)
    return img


def _read_ifd(fh, bo: str, offset: int) -> dict | None:
    """The first IFD's integer-valued tags, each as a list of ints."""
    fh.seek(offset)
    raw = fh.read(2)
    if len(raw) < 2:
        return None
    (n,) = struct.unpack(bo + "H", raw)
    entries = fh.read(12 * n)
    if len(entries) < 12 * n:
        return None
    tags: dict[int, list[int]] = {}
    for k in range(n):
        tag, typ, count = struct.unpack(bo + "HHI", entries[12 * k: 12 * k + 8])
        if typ not in _INT_FMT:
            continue  # rationals, ASCII ...: nothing this reader needs
        size = _TYPE_SIZE[typ] * count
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
