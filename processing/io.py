"""File I/O at the edge: HDR maps (Radiance .hdr, OpenEXR), JSON, PNG; every write is atomic.

Writes go to a temporary name in the destination directory and are renamed into place, so a reader
never sees a half-written file.
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from processing.errors import InputError

HDR_SUFFIXES = (".hdr", ".exr", ".pic")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _tmp_path(path: Path) -> Path:
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.tmp-", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    os.chmod(name, 0o666 & ~_umask())  # mkstemp makes 0600; the final file gets ordinary permissions
    return Path(name)


def temp_dir_beside(path: Path) -> Path:
    """A hidden temporary directory next to ``path`` (same filesystem, so a rename is atomic)."""
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
    os.chmod(tmp, 0o777 & ~_umask())
    return tmp


def read_exr(path: Path) -> np.ndarray:
    import OpenEXR

    try:
        with OpenEXR.File(str(path)) as f:
            ch = f.channels()
            if "RGB" in ch:
                img = np.asarray(ch["RGB"].pixels)
            elif "RGBA" in ch:
                img = np.asarray(ch["RGBA"].pixels)[..., :3]
            elif all(c in ch for c in ("R", "G", "B")):
                img = np.stack([np.asarray(ch[c].pixels) for c in ("R", "G", "B")], axis=-1)
            elif len(ch) == 1:
                img = np.asarray(next(iter(ch.values())).pixels)
                img = np.repeat(img[..., None], 3, axis=-1) if img.ndim == 2 else img
            else:
                raise InputError(f"{path}: EXR has no RGB channels (has {', '.join(sorted(ch))})")
    except InputError:
        raise
    except Exception as exc:  # OpenEXR raises plain exceptions for truncated or foreign files
        raise InputError(f"{path}: not a readable OpenEXR file ({exc})") from None
    return np.ascontiguousarray(img, dtype=np.float32)


def read_hdr_image(path: str | os.PathLike) -> np.ndarray:
    """Read an HDR image (.hdr/.pic Radiance RGBE or .exr) as float32 RGB (H, W, 3). No validation."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    if p.suffix.lower() == ".exr":
        return read_exr(p)
    if p.suffix.lower() not in HDR_SUFFIXES:
        raise InputError(f"{p}: unsupported map format {p.suffix!r} (use .hdr or .exr)")
    import cv2

    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 3:
        raise InputError(f"{p}: not a readable Radiance HDR image")
    return np.ascontiguousarray(img[..., 2::-1], dtype=np.float32)


def write_exr(path: str | os.PathLike, img: np.ndarray) -> Path:
    """Write float32 RGB (H, W, 3) as ZIP-compressed OpenEXR, atomically."""
    import OpenEXR

    p = Path(path)
    arr = np.ascontiguousarray(img, dtype=np.float32)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"write_exr expects H x W x 3, got {arr.shape}")
    tmp = _tmp_path(p)
    try:
        hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        with OpenEXR.File(hdr, {"RGB": arr}) as f:
            f.write(str(tmp))
        os.replace(tmp, p)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return p


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    p = Path(path)
    tmp = _tmp_path(p)
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(obj, fh, indent=1, default=_json_default)
            fh.write("\n")
        os.replace(tmp, p)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return p


def _json_default(o: Any):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_png(path: str | os.PathLike, rgb: np.ndarray) -> Path:
    """Write an RGB uint8/uint16 image as PNG, atomically."""
    import cv2

    p = Path(path)
    tmp = _tmp_path(p)
    try:
        arr = np.ascontiguousarray(np.asarray(rgb)[..., ::-1])
        if not cv2.imwrite(str(tmp), arr):
            raise InputError(f"could not write {p}")
        os.replace(tmp, p)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return p


def read_ldr_image(path: str | os.PathLike) -> np.ndarray:
    """Read an 8- or 16-bit image as RGB. Raises InputError if missing or unreadable."""
    import cv2

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise InputError(f"{p}: unreadable or not an image")
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    return np.ascontiguousarray(img[..., 2::-1])
