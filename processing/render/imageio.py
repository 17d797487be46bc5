"""Image I/O for the renderer: EXR and PNG reading/writing, sRGB and tabulated camera responses."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from processing.errors import InputError
from processing.formats import image_files
from processing.sphere.colour import linear_to_srgb, srgb_to_linear


def read_exr(path: str | Path) -> np.ndarray:
    """Read an EXR as float32 (H, W, 3), refusing NaN or Inf (one-line InputError)."""
    return image_files.read_exr(path, require_finite=True)


read_ldr = image_files.read_ldr_image
write_exr = image_files.write_exr
write_png = image_files.write_png


# ---------------------------------------------------------------- camera responses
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
    def from_json(cls, obj) -> Response:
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
