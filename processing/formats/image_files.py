"""Image files at the edge: HDR maps (Radiance .hdr, OpenEXR) and 8/16-bit PNG, JPEG, TIFF.

Every write is atomic (``processing.formats.atomic``): a temporary name in the destination
directory, renamed into place, so a reader never sees a half-written file.
"""
from __future__ import annotations

import errno
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from processing.errors import InputError
from processing.formats.atomic import atomic_file

HDR_SUFFIXES = (".hdr", ".exr", ".pic")


def _utf8(path: str) -> bool:
    try:
        path.encode("utf-8")
    except UnicodeEncodeError:  # bytes that are not UTF-8, kept as surrogates
        return False
    return "\x00" not in path


@contextmanager
def native_path(path: str | os.PathLike, for_writing: bool = False) -> Iterator[str]:
    """A name for ``path`` that a C library taking UTF-8 file names can open, whatever bytes the real
    name holds: the path itself when it is UTF-8, else the file (for reading) or its directory (for
    writing a file whose own name is UTF-8) through ``/proc/self/fd``."""
    s = os.fspath(path)
    if _utf8(s):
        yield s
        return
    p = Path(s)
    if for_writing:
        fd = os.open(os.fsencode(p.parent), os.O_RDONLY | os.O_DIRECTORY)
        target = f"/proc/self/fd/{fd}/{p.name}"
    else:
        fd = os.open(os.fsencode(p), os.O_RDONLY)
        target = f"/proc/self/fd/{fd}"
    try:
        yield target
    finally:
        os.close(fd)


def _read_bytes(path: Path) -> np.ndarray:
    """A file's bytes for ``cv2.imdecode`` (OpenCV's own file reading cannot take every name)."""
    with open(path, "rb") as fh:
        return np.frombuffer(fh.read(), dtype=np.uint8)


def read_exr(path: str | os.PathLike, require_finite: bool = False) -> np.ndarray:
    """Read an EXR as float32 (H, W, 3): RGB, RGBA, R/G/B, two-channel RG (as R, G, 0) or Y (grey)."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        with native_path(path) as name, OpenEXR.File(name) as f:
            ch = f.channels()

            def px(name: str) -> np.ndarray:
                return np.asarray(ch[name].pixels, dtype=np.float32)

            if "RGB" in ch:
                img = px("RGB")
            elif "RGBA" in ch:
                img = px("RGBA")[..., :3]
            elif all(c in ch for c in ("R", "G", "B")):
                img = np.stack([px(c) for c in ("R", "G", "B")], axis=-1)
            elif "R" in ch and "G" in ch:  # two-channel data such as a DFG table
                r, g = px("R"), px("G")
                img = np.stack([r, g, np.zeros_like(r)], axis=-1)
            elif "RG" in ch:
                rg = px("RG")
                img = np.concatenate([rg, np.zeros_like(rg[..., :1])], axis=-1)
            elif len(ch) == 1:
                y = px(next(iter(ch)))
                img = np.repeat(y[..., None], 3, axis=-1) if y.ndim == 2 else y
            else:
                raise InputError(f"{path}: EXR has no RGB channels (has {', '.join(sorted(ch))})")
    except InputError:
        raise
    except Exception as exc:  # OpenEXR raises plain exceptions for truncated or foreign files
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(f"{path}: not a readable OpenEXR file ({msg})") from None
    if img.ndim != 3 or img.shape[2] != 3:
        raise InputError(f"{path}: expected an H x W x 3 image, got shape {img.shape}")
    if require_finite and not np.isfinite(img).all():
        raise InputError(f"{path}: contains NaN or Inf values")
    return np.ascontiguousarray(img, dtype=np.float32)


def read_hdr_image(path: str | os.PathLike) -> np.ndarray:
    """Read an HDR image (.hdr/.pic Radiance RGBE or .exr) as float32 RGB (H, W, 3). No validation."""
    p = Path(path)
    if p.is_dir():
        raise InputError(f"{p} is a directory, not a map file (.hdr or .exr)")
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    if p.suffix.lower() == ".exr":
        return read_exr(p)
    if p.suffix.lower() not in HDR_SUFFIXES:
        raise InputError(f"{p}: unsupported map format {p.suffix!r} (use .hdr or .exr)")
    import cv2

    img = cv2.imdecode(_read_bytes(p), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 3:
        raise InputError(f"{p}: not a readable Radiance HDR image")
    return swap_red_blue(img.astype(np.float32, copy=False))


HALF_MAX = 65504.0


def to_half(img: np.ndarray) -> tuple[np.ndarray, int]:
    """float16 copy of an image, values past float16's 65504 clamped (never Inf); and how many were."""
    a = np.asarray(img, dtype=np.float32)
    over = int(np.count_nonzero(a > HALF_MAX))
    return np.minimum(a, HALF_MAX).astype(np.float16), over


EXR_COMPRESSION = ("zip", "none", "rle", "piz")


def write_exr(path: str | os.PathLike, img: np.ndarray, half: bool = False, compression: str = "zip") -> Path:
    """Write RGB (H, W, 3) as OpenEXR, atomically: float32, or float16 with ``half`` (values past
    65504 clamped there, so a half-float file never holds Inf). ``compression``: zip (default,
    lossless, smallest), none (fastest: for a latency-bound daemon), rle or piz."""
    import OpenEXR

    if compression not in EXR_COMPRESSION:
        raise InputError(f"unknown EXR compression {compression!r} (known: {', '.join(EXR_COMPRESSION)})")
    comp = {"zip": OpenEXR.ZIP_COMPRESSION, "none": OpenEXR.NO_COMPRESSION, "rle": OpenEXR.RLE_COMPRESSION,
            "piz": OpenEXR.PIZ_COMPRESSION}[compression]

    p = Path(path)
    arr = np.ascontiguousarray(to_half(img)[0] if half else np.asarray(img, dtype=np.float32))
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"write_exr expects H x W x 3, got {arr.shape}")
    header = {"compression": comp, "type": OpenEXR.scanlineimage}
    with atomic_file(p) as tmp, native_path(tmp, for_writing=True) as name, OpenEXR.File(header, {"RGB": arr}) as f:
        try:
            f.write(name)
        except OSError:
            raise
        except Exception as exc:  # OpenEXR reports a full disk (and other I/O failures) as RuntimeError
            raise write_error(p, exc) from None
    return p


def write_error(path: Path, exc: BaseException) -> OSError:
    """An I/O failure a library reported as some other exception, as the OSError it is: ENOSPC
    when the disk (or quota) is full, so the daemon defers rather than blaming the take."""
    text = str(exc)
    full = "No space left" in text or "Disk quota" in text
    if not full:
        try:
            full = os.statvfs(path.parent).f_bavail == 0
        except OSError:
            pass
    code = errno.ENOSPC if full else errno.EIO
    return OSError(code, f"{os.strerror(code)} (writing {path.name}: {text.splitlines()[0] if text else type(exc).__name__})")


def write_encoded(path: str | os.PathLike, rgb: np.ndarray, ext: str, params: list[int]) -> Path:
    """Encode an RGB image with OpenCV (``ext``: ".png", ".jpg", ".tif" ...; ``params`` its
    ``cv2.IMWRITE_*`` flags) and write it atomically."""
    import cv2

    p = Path(path)
    arr = np.asarray(rgb)
    arr = swap_red_blue(arr) if arr.ndim == 3 else arr
    ok, buf = cv2.imencode(ext, arr, params)
    if not ok:
        raise InputError(f"could not write {p}")
    with atomic_file(p) as tmp:
        tmp.write_bytes(buf.tobytes())
    return p


def write_jpeg(path: str | os.PathLike, rgb: np.ndarray, quality: int = 92) -> Path:
    """Write an RGB uint8 image as JPEG, atomically (the preview: about 15x faster to encode than PNG)."""
    import cv2

    return write_encoded(path, rgb, ".jpg", [cv2.IMWRITE_JPEG_QUALITY, int(quality)])


def write_png(path: str | os.PathLike, rgb: np.ndarray) -> Path:
    """Write an RGB uint8/uint16 image as PNG, atomically."""
    import cv2

    # Fast deflate: PNGs are written often (calibration views, masks); the size difference is small.
    return write_encoded(path, rgb, ".png", [cv2.IMWRITE_PNG_COMPRESSION, 1])


def swap_red_blue(img: np.ndarray) -> np.ndarray:
    """OpenCV's BGR(A) order to RGB (or back), as a new contiguous (H, W, 3) array; alpha dropped.

    ``cv2.cvtColor`` where it applies (about 10x faster than a numpy channel reversal, which matters
    on the daemon's read path), numpy otherwise.
    """
    import cv2

    if img.ndim == 3 and img.shape[2] in (3, 4) and img.dtype in (np.uint8, np.uint16, np.float32):
        code = cv2.COLOR_BGR2RGB if img.shape[2] == 3 else cv2.COLOR_BGRA2RGB
        return cv2.cvtColor(np.ascontiguousarray(img), code)
    return np.ascontiguousarray(img[..., 2::-1])


def decode_image(path: str | os.PathLike) -> np.ndarray | None:
    """Decode any image OpenCV reads as RGB (grey expanded, alpha dropped); None if it cannot."""
    try:
        data = _read_bytes(Path(path))
    except OSError:
        return None
    return decode_bytes(data.tobytes() if data.size else b"")


def decode_bytes(data: bytes) -> np.ndarray | None:
    """An encoded image's RGB pixels (uint8/uint16; grey expanded, alpha dropped); None if OpenCV
    cannot decode it. Uncompressed TIFF is read straight into numpy (about 5x faster than libtiff)."""
    import cv2

    if data[:4] in (b"II*\x00", b"MM\x00*"):
        from processing.formats.tiff import read_uncompressed

        img = read_uncompressed(data)
        if img is not None:
            return img
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if img is None or img.size == 0:
        return None
    if img.ndim == 2:
        return np.repeat(img[..., None], 3, axis=2)
    return swap_red_blue(img)


JPEG_MAGIC = b"\xff\xd8\xff"
# The JPEG policy (docs/hdr.md): `hdr merge`/`calibrate` refuse JPEG frames unless told
# (--allow-jpeg); then they are decoded as 8-bit codes and the response is calibrated from the
# bracket like a PNG's. Measured on the simulator's bracket at quality 95, against its PNG frames:
# the colour balance moved by up to 1.7x, per-pixel log errors 0.06 at the 90th percentile.
JPEG_REFUSAL = ("JPEG is lossy (8x8 blocks, subsampled colour) and a camera's JPEG has its tone curve and "
                "sharpening baked in, so a response calibrated from it is wrong (the colour balance by up to 2x); "
                "use the RAW, TIFF or PNG frames, or pass --allow-jpeg to merge them anyway")
JPEG_WARNING = ("JPEG frames (allowed by --allow-jpeg): lossy, so expect the colour balance off by up to 2x and "
                "per-pixel errors near 6%, against PNG/TIFF or RAW frames of the same shots")


def is_jpeg(path: str | os.PathLike) -> bool:
    """Whether a file is a JPEG, told by its magic bytes (SOI then a marker), never by its name."""
    try:
        with open(path, "rb") as fh:
            return fh.read(3) == JPEG_MAGIC
    except OSError:
        return False


def read_ldr_image(path: str | os.PathLike) -> np.ndarray:
    """Read an 8- or 16-bit image (PNG, TIFF, JPEG: baseline or progressive, 8-bit, decoded as
    stored, EXIF orientation not applied so a bracket's frames stay aligned) as RGB codes.
    Raises InputError if missing, unreadable or float."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    img = decode_image(p)
    if img is None:
        raise InputError(f"{p}: unreadable or not an image")
    if img.dtype not in (np.uint8, np.uint16):
        raise InputError(f"{p}: unsupported pixel type {img.dtype} (expected 8- or 16-bit)")
    return img


