"""EXIF exposure tags of JPEG, TIFF, PNG and RAW frames, read without decoding a pixel.

Only the three tags a bracket needs, from the Exif sub-IFD (pointer tag 0x8769 in IFD0; CIPA
DC-008, the Exif standard): ExposureTime (0x829A, RATIONAL seconds), FNumber (0x829D, RATIONAL)
and PhotographicSensitivity (0x8827, formerly ISOSpeedRatings, SHORT). Some TIFF writers put them
in IFD0 itself; that is read as a fallback.

The file's size and declared pixel count are checked first (``processing.formats.limits``), then
Pillow parses the header only: ``Image.open`` is lazy, and JPEG's APP1 segment and TIFF's IFDs are
read at open. A PNG's ``eXIf`` chunk may follow the image data, and Pillow would decode the pixels
to reach it, so PNG chunks are walked here by their lengths instead and only ``eXIf`` is read.

RAW files (a RAW suffix, ``processing.formats.raw_frames``): the TIFF-based ones (DNG, CR2, NEF,
ARW) have the same tags in IFD0 or its Exif sub-IFD, read here exactly by walking those two IFDs
(``_tiff_exposure``, bounded entry counts, offsets inside the file); others (CR3) and files without
the tags get LibRaw's metadata (float32 seconds, taken as the nearest fraction with a denominator
up to 100000, which recovers every nominal shutter speed).
"""
from __future__ import annotations

import io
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


_TIFF_TYPES = {3: ("H", 2), 4: ("I", 4), 5: ("II", 8)}  # SHORT, LONG, RATIONAL
_MAX_IFD_ENTRIES = 4096


def _ifd_tags(fh, bo: str, offset: int, size: int, wanted: set[int]) -> dict[int, object]:
    """The wanted SHORT, LONG and RATIONAL tags (first value) of one TIFF IFD."""
    if not 8 <= offset <= size - 2:
        return {}
    fh.seek(offset)
    (n,) = struct.unpack(bo + "H", fh.read(2))
    if n > _MAX_IFD_ENTRIES:
        return {}
    entries = fh.read(12 * n)
    out: dict[int, object] = {}
    for k in range(len(entries) // 12):
        tag, typ, count = struct.unpack(bo + "HHI", entries[12 * k: 12 * k + 8])
        if tag not in wanted or typ not in _TIFF_TYPES or count < 1:
            continue
        fmt, nbytes = _TIFF_TYPES[typ]
        field = entries[12 * k + 8: 12 * k + 12]
        if nbytes > 4:
            (off,) = struct.unpack(bo + "I", field)
            if off + nbytes > size:
                continue
            fh.seek(off)
            field = fh.read(nbytes)
        vals = struct.unpack(bo + fmt, field[:nbytes])
        out[tag] = vals if typ == 5 else vals[0]
    return out


def _tiff_exposure(fh, size: int) -> ExposureExif | None:
    """ExposureTime, FNumber and ISO of a TIFF-based file from IFD0 and its Exif IFD (None: not a TIFF)."""
    fh.seek(0)
    head = fh.read(8)
    if len(head) < 8 or head[:4] not in limits.TIFF_MAGICS:
        return None
    bo = "<" if head[:2] == b"II" else ">"
    wanted = {EXPOSURE_TIME, F_NUMBER, ISO, EXIF_IFD}
    tags = _ifd_tags(fh, bo, struct.unpack(bo + "I", head[4:8])[0], size, wanted)
    if isinstance(tags.get(EXIF_IFD), int):
        tags = {**tags, **_ifd_tags(fh, bo, tags[EXIF_IFD], size, wanted - {EXIF_IFD})}
    return ExposureExif(_rational(tags.get(EXPOSURE_TIME)), _rational(tags.get(F_NUMBER)), _iso(tags.get(ISO)))


def _libraw_exposure(src, name) -> ExposureExif:
    """LibRaw's metadata of a RAW file (a path, or an open binary file), nothing unpacked."""
    from processing.hdr.raw import _rawpy

    rawpy = _rawpy()
    raw = rawpy.RawPy()
    try:
        if isinstance(src, Path):
            raw.open_file(str(src))
        else:
            src.seek(0)
            raw.open_buffer(src)
        o = raw.other
        t, n, iso = float(o.shutter_speed), float(o.aperture), float(o.iso_speed)
    except (rawpy.LibRawError, OSError) as exc:
        raise InputError(f"{name}: not a RAW file LibRaw reads ({type(exc).__name__})") from None
    finally:
        raw.close()

    def frac(x):
        return Fraction(x).limit_denominator(100_000) if 0 < x < 1e7 else None

    return ExposureExif(frac(t), frac(n), iso if 0 < iso < 1e7 else None)


def _raw_tags(fh, size: int, name, libraw_src) -> ExposureExif:
    """Exact tags from the TIFF IFDs where the file has them, else (or for what they lack) LibRaw's."""
    tiff = _tiff_exposure(fh, size)
    if tiff is not None and tiff.exposure_s is not None:
        return tiff
    lr = _libraw_exposure(libraw_src, name)
    if tiff is None:
        return lr
    return ExposureExif(lr.exposure_s, tiff.f_number or lr.f_number, tiff.iso or lr.iso)


def _raw_exposure(p: Path) -> ExposureExif:
    """A RAW file's exposure tags (``_raw_tags``), its size checked first."""
    with open(p, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        if size > limits.MAX_FRAME_BYTES:
            raise InputError(f"{p}: {size / 2**20:.0f} MB, over the {limits.MAX_FRAME_BYTES >> 20} MB a frame file may be")
        return _raw_tags(fh, size, p, p)


def read_raw_exposure(data: bytes, name: str = "RAW data") -> ExposureExif:
    """The exposure tags of a RAW file's bytes (a camera's download), as ``read_exposure_exif`` reads a file.

    Raises
    ------
    InputError
        Over the frame limits, or not a RAW file LibRaw reads.
    """
    if len(data) > limits.MAX_FRAME_BYTES:
        raise InputError(f"{name}: {len(data) / 2**20:.0f} MB, over the {limits.MAX_FRAME_BYTES >> 20} MB a frame "
                         "file may be")
    fh = io.BytesIO(data)
    try:
        return _raw_tags(fh, len(data), name, fh)
    except struct.error:
        raise InputError(f"{name}: unreadable EXIF (truncated)") from None


def read_exposure_exif(path: str | os.PathLike) -> ExposureExif:
    """The exposure tags of a PNG, JPEG, TIFF or RAW file (all None when it has no EXIF).

    Raises
    ------
    InputError
        A missing or unreadable file, one over the frame limits, or EXIF that cannot be parsed.
    """
    from PIL import Image, UnidentifiedImageError

    from processing.formats.raw_frames import is_raw_name

    p = Path(path)
    try:
        if is_raw_name(p):
            return _raw_exposure(p)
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
