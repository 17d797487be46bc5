"""EXIF exposure tags of JPEG, TIFF and PNG frames, read without decoding a pixel.

Only the three tags a bracket needs, from the Exif sub-IFD (pointer tag 0x8769 in IFD0; CIPA
DC-008, the Exif standard): ExposureTime (0x829A, RATIONAL seconds), FNumber (0x829D, RATIONAL)
and PhotographicSensitivity (0x8827, formerly ISOSpeedRatings, SHORT). Some TIFF writers put them
in IFD0 itself; that is read as a fallback.

The file's size and declared pixel count are checked first (``processing.formats.limits``), then
Pillow parses the header only: ``Image.open`` is lazy, and JPEG's APP1 segment and TIFF's IFDs are
read at open. A PNG's ``eXIf`` chunk may follow the image data, and Pillow would decode the pixels
to reach it, so PNG chunks are walked here by their lengths instead and only ``eXIf`` is read.
"""
from __future__ import annotations

import os
import struct
import warnings
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

from processing.errors import InputError
from processing.formats import limits

EXIF_IFD = 0x8769
EXPOSURE_TIME, F_NUMBER, ISO = 0x829A, 0x829D, 0x8827
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
MAX_PNG_CHUNKS = 1 << 16  # a PNG holds tens of chunks; IDAT may be split into thousands
MAX_EXIF_BYTES = 1 << 16  # an eXIf chunk the size of a JPEG APP1 segment at most (64 KiB)


@dataclass(frozen=True)
class ExposureExif:
    """One frame's exposure tags: seconds and f-number exact, ISO a number; None where absent."""

    exposure_s: Fraction | None
    f_number: Fraction | None
    iso: float | None


def _rational(v) -> Fraction | None:
    """A positive EXIF RATIONAL (Pillow's ``IFDRational``, or a (num, den) pair) as a Fraction."""
    if isinstance(v, tuple) and len(v) == 2 and all(isinstance(x, int) for x in v):
        num, den = v
    else:
        num, den = getattr(v, "numerator", None), getattr(v, "denominator", None)
    if not isinstance(num, int) or not isinstance(den, int) or den <= 0 or num <= 0:
        return None
    return Fraction(num, den)


def _iso(v) -> float | None:
    if isinstance(v, (tuple, list)):  # a SHORT array: the first value is the sensitivity used
        v = v[0] if v else None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if 0 < f < 1e7 else None


def _png_exif(fh) -> bytes | None:
    """The ``eXIf`` chunk's bytes of an open PNG, found by skipping chunks (no pixel data read)."""
    pos = 8
    for _ in range(MAX_PNG_CHUNKS):
        fh.seek(pos)
        head = fh.read(8)
        if len(head) < 8:
            return None
        length, kind = struct.unpack(">I4s", head)
        if kind == b"eXIf":
            if length > MAX_EXIF_BYTES:
                raise InputError(f"{fh.name}: its eXIf chunk is {length} bytes, over the {MAX_EXIF_BYTES} read")
            return fh.read(length)
        if kind == b"IEND":
            return None
        pos += 12 + length  # length, type, data, CRC
    return None


def _tags(exif) -> ExposureExif:
    sub = exif.get_ifd(EXIF_IFD)

    def tag(code):
        return sub.get(code, exif.get(code))

    return ExposureExif(_rational(tag(EXPOSURE_TIME)), _rational(tag(F_NUMBER)), _iso(tag(ISO)))


def _check_limits(fh, path: Path) -> None:
    fd = fh.fileno()
    size = os.fstat(fd).st_size
    if size > limits.MAX_FRAME_BYTES:
        raise InputError(f"{path}: {size / 2**20:.0f} MB, over the {limits.MAX_FRAME_BYTES >> 20} MB a frame file may be")
    declared = limits.declared_size(fd)
    if declared is None:
        raise InputError(f"{path}: not a PNG, JPEG or TIFF file whose header can be read, so it has no EXIF to read")
    w, h, _ = declared
    if w * h > limits.MAX_FRAME_PIXELS:
        raise InputError(f"{path}: declares {w} x {h} pixels, over the {limits.MAX_FRAME_PIXELS / 1e6:.0f} MP a "
                         "frame may have")


def read_exposure_exif(path: str | os.PathLike) -> ExposureExif:
    """The exposure tags of a PNG, JPEG or TIFF file (all None when it has no EXIF).

    Raises
    ------
    InputError
        A missing or unreadable file, one over the frame limits, or EXIF that cannot be parsed.
    """
    from PIL import Image, UnidentifiedImageError

    p = Path(path)
    try:
        with open(p, "rb") as fh:
            _check_limits(fh, p)
            fh.seek(0)  # the header checks read through a duplicate of this descriptor and moved it
            if fh.read(8) == PNG_MAGIC:
                data = _png_exif(fh)
                exif = Image.Exif()
                if data:
                    exif.load(data)
                return _tags(exif)
            fh.seek(0)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # Pillow's decompression-bomb warning: the limits above rule
                with Image.open(fh) as im:
                    return _tags(im.getexif())
    except InputError:
        raise
    except OSError as exc:
        raise InputError(f"{p}: {exc.strerror or exc}") from None
    except (UnidentifiedImageError, SyntaxError, ValueError, struct.error, KeyError, TypeError) as exc:
        raise InputError(f"{p}: unreadable EXIF ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None
