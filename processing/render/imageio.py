"""Image I/O for the renderer: EXR and PNG reading/writing, sRGB and tabulated camera responses."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from processing.errors import InputError


def read_exr(path: str | Path) -> np.ndarray:
    """Read an RGB(A) or R,G,B EXR as float32 (H, W, 3); one-line InputError on failure."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise InputError(f"missing image file: {path}")
    try:
        with OpenEXR.File(str(path)) as f:
            ch = f.channels()
            if "RGB" in ch:
                img = np.asarray(ch["RGB"].pixels, dtype=np.float32)
            elif "RGBA" in ch:
                img = np.asarray(ch["RGBA"].pixels, dtype=np.float32)[..., :3]
            elif all(c in ch for c in ("R", "G", "B")):
                img = np.stack([np.asarray(ch[c].pixels, dtype=np.float32) for c in ("R", "G", "B")], axis=-1)
            elif "R" in ch and "G" in ch:  # two-channel data such as a DFG LUT
                r, g = (np.asarray(ch[c].pixels, dtype=np.float32) for c in ("R", "G"))
                img = np.stack([r, g, np.zeros_like(r)], axis=-1)
            elif "RG" in ch:
                rg = np.asarray(ch["RG"].pixels, dtype=np.float32)
                img = np.concatenate([rg, np.zeros_like(rg[..., :1])], axis=-1)
            elif "Y" in ch:
                y = np.asarray(ch["Y"].pixels, dtype=np.float32)
                img = np.stack([y, y, y], axis=-1)
            else:
                raise InputError(f"{path}: no RGB channels (found {sorted(ch)})")
    except InputError:
        raise
    except Exception as exc:  # OpenEXR raises plain RuntimeError/ValueError
        raise InputError(f"cannot read EXR {path}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
    if img.ndim != 3 or img.shape[2] != 3:
        raise InputError(f"{path}: expected an H x W x 3 image, got shape {img.shape}")
    if not np.isfinite(img).all():
        raise InputError(f"{path}: contains NaN or Inf values")
    return np.ascontiguousarray(img)


def _atomic_write(out_path: Path, write) -> None:
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out_path.stem}.", suffix=out_path.suffix, dir=out_path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, out_path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_exr(path: str | Path, img: np.ndarray) -> None:
    """Write float32 RGB EXR (ZIP) via a temporary name then rename."""
    import OpenEXR

    arr = np.ascontiguousarray(img, dtype=np.float32)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise InputError(f"write_exr: expected H x W x 3, got {arr.shape}")
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}

    def w(tmp: str) -> None:
        with OpenEXR.File(hdr, {"RGB": arr}) as f:
            f.write(tmp)

    _atomic_write(Path(path), w)


def write_png(path: str | Path, rgb8: np.ndarray) -> None:
    import cv2

    arr = np.ascontiguousarray(rgb8[..., ::-1])

    def w(tmp: str) -> None:
        if not cv2.imwrite(tmp, arr):
            raise InputError(f"cannot write PNG {path}")

    _atomic_write(Path(path), w)


def read_ldr(path: str | Path) -> np.ndarray:
    """Read an 8- or 16-bit image as RGB integer codes (H, W, 3)."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError(f"missing image file: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"cannot decode image {path}")
    if img.ndim == 2:
        img = np.stack([img] * 3, axis=-1)
    elif img.shape[2] == 4:
        img = img[..., :3]
    if img.dtype not in (np.uint8, np.uint16):
        raise InputError(f"{path}: unsupported pixel type {img.dtype}")
    return np.ascontiguousarray(img[..., ::-1])


# ---------------------------------------------------------------- transfer curves
def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


class Response:
    """A camera response: 8-bit code <-> normalised linear value, per channel.

    ``inverse`` is (3, 256): code -> linear. The forward curve (linear -> code) interpolates it.
    ``None`` means the sRGB curve.
    """

    def __init__(self, inverse: np.ndarray | None = None):
        if inverse is None:
            codes = np.arange(256) / 255.0
            inverse = np.stack([srgb_to_linear(codes)] * 3)
            self.model = "srgb"
        else:
            self.model = "table"
        inv = np.asarray(inverse, dtype=np.float64)
        if inv.shape == (256, 3):
            inv = inv.T
        if inv.shape != (3, 256) or not np.isfinite(inv).all():
            raise InputError(f"response inverse table must be 3 x 256 finite values, got shape {inv.shape}")
        # A response is monotonic; enforce it so the forward interpolation is well defined.
        self.inverse = np.maximum.accumulate(inv, axis=1)

    @classmethod
    def from_json(cls, obj) -> "Response":
        if obj is None:
            return cls()
        if not isinstance(obj, dict):
            raise InputError("scene_exposure.response must be a table")
        model = obj.get("model")
        if model == "srgb":
            return cls()
        if model != "table":
            raise InputError(f"unsupported response model {model!r} (expected 'table' or 'srgb')")
        if "inverse" not in obj:
            raise InputError("scene_exposure.response: missing 'inverse'")
        return cls(obj["inverse"])

    def decode(self, codes: np.ndarray) -> np.ndarray:
        """8-bit codes (H, W, 3) -> linear float32."""
        c = np.asarray(codes)
        if c.dtype == np.uint16:  # 16-bit input: interpolate the 8-bit table
            x = c.astype(np.float64) / 257.0
            out = np.empty(c.shape, dtype=np.float64)
            for k in range(3):
                out[..., k] = np.interp(x[..., k], np.arange(256), self.inverse[k])
            return out.astype(np.float32)
        c = c.astype(np.intp)
        return np.stack([self.inverse[k][c[..., k]] for k in range(3)], axis=-1).astype(np.float32)

    def encode(self, lin: np.ndarray) -> np.ndarray:
        """Linear (H, W, 3) -> 8-bit codes by inverting the table with interpolation."""
        x = np.asarray(lin, dtype=np.float64)
        if self.model == "srgb":
            return np.round(linear_to_srgb(x) * 255.0).astype(np.uint8)
        out = np.empty(x.shape, dtype=np.uint8)
        codes = np.arange(256, dtype=np.float64)
        for k in range(3):
            inv = self.inverse[k]
            # np.interp needs increasing xp: keep the first code of every flat run.
            keep = np.concatenate([[True], np.diff(inv) > 0])
            c = np.interp(x[..., k], inv[keep], codes[keep])
            c = np.where(x[..., k] >= inv[-1], 255.0, np.where(x[..., k] <= inv[0], 0.0, c))
            out[..., k] = np.round(c).astype(np.uint8)
        return out
