"""Camera response curves: code value -> normalised linear exposure, as per-channel tables.

A response is stored in a take's manifest under ``cameras.<role>.response``:

- ``{"model": "table", "inverse": [[v0 .. v255] x 3]}``: per channel R, G, B, the normalised linear
  value of each code (monotonic, inverse[max code] is the saturation level, about 1);
- ``{"model": "linear"}``, ``{"model": "gamma", "gamma": g}``, ``{"model": "srgb"}``.

Radiance follows as ``inverse[code] * radiance_per_unit / (exposure_s * gain)`` where
``radiance_per_unit`` (default 1) is the camera's absolute calibration.
"""
from __future__ import annotations

import numpy as np

from processing.errors import InputError


def inverse_table(spec: dict | None, bits: int = 8) -> np.ndarray:
    """(3, 2**bits) float64 inverse response from a manifest entry (None means sRGB)."""
    n = 1 << bits
    x = np.arange(n, dtype=np.float64) / (n - 1)
    spec = spec or {"model": "srgb"}
    model = spec.get("model")
    if model == "linear":
        t = x
    elif model == "gamma":
        g = spec.get("gamma")
        if not isinstance(g, (int, float)) or not g > 0:
            raise InputError("response model 'gamma' needs a positive 'gamma'")
        t = x ** float(g)
    elif model == "srgb":
        t = np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)
    elif model == "table":
        inv = np.asarray(spec.get("inverse"), dtype=np.float64)
        if inv.ndim == 1:
            inv = np.repeat(inv[None], 3, axis=0)
        if inv.shape != (3, n):
            raise InputError(f"response table must be 3 x {n} values for {bits}-bit frames, got {inv.shape}")
        if not np.isfinite(inv).all() or (np.diff(inv, axis=1) < 0).any() or inv[:, -1].min() <= 0:
            raise InputError("response table must be finite, non-decreasing and positive at the top code")
        return inv
    else:
        raise InputError(f"unknown response model {model!r} (known: table, linear, gamma, srgb)")
    return np.repeat(t[None], 3, axis=0)
