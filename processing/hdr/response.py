"""Camera response curves: code value -> normalised linear exposure, as per-channel tables.

A response is stored in a take's manifest under ``cameras.<role>.response`` (and as the whole of a
``response.json`` written by ``lightrig hdr calibrate``):

- ``{"model": "table", "inverse": [[v0 .. vN-1] x 3]}``: per channel R, G, B, the normalised linear
  value of N codes spread evenly over the code range (monotonic; the value at the top code is the
  saturation level, about 1). N is normally 2**bits (256 for 8-bit frames); a table of any other
  length (for instance the 1024 knots ``processing.hdr.debevec1997.calibrate`` stores for 16-bit
  frames) is resampled to 2**bits codes, geometrically between positive knots (a straight line in
  log-linear value, which is how the calibration models the curve) and linearly from a zero knot.
  Extra keys (``method``, ``bits``, ``warnings`` ...) are kept and ignored;
- ``{"model": "linear"}``, ``{"model": "gamma", "gamma": g}``, ``{"model": "srgb"}``.

Radiance follows as ``inverse[code] * radiance_per_unit / (exposure_s * gain)`` where
``radiance_per_unit`` (default 1) is the camera's absolute calibration.
"""
from __future__ import annotations

import numpy as np

from processing.errors import InputError
from processing.sphere.colour import srgb_to_linear

MODELS = ("table", "linear", "gamma", "srgb")


def inverse_table(spec: dict | None, bits: int = 8) -> np.ndarray:
    """(3, 2**bits) float64 inverse response from a manifest entry (None means sRGB)."""
    if bits not in (8, 16):
        raise InputError(f"response tables exist for 8- or 16-bit frames, not {bits}-bit")
    n = 1 << bits
    x = np.arange(n, dtype=np.float64) / (n - 1)
    spec = spec or {"model": "srgb"}
    if not isinstance(spec, dict):
        raise InputError("a response must be a JSON object with a 'model' key")
    model = spec.get("model")
    if model == "linear":
        t = x
    elif model == "gamma":
        g = spec.get("gamma")
        if isinstance(g, bool) or not isinstance(g, (int, float)) or not g > 0 or not np.isfinite(g):
            raise InputError("response model 'gamma' needs a positive 'gamma'")
        if not 0.01 <= g <= 100:  # real curves lie near 1-3; beyond these everything is 0 or 1
            raise InputError(f"response model 'gamma': {g} is not a camera's gamma (0.01..100)", kind="implausible")
        t = x ** float(g)
    elif model == "srgb":
        t = srgb_to_linear(x)
    elif model == "table":
        inv = _table_array(spec.get("inverse"))
        if inv.shape[1] != n:
            inv = resample(inv, n)
        return inv
    else:
        raise InputError(f"unknown response model {model!r} (known: {', '.join(MODELS)})")
    return np.repeat(t[None], 3, axis=0)


def _table_array(values) -> np.ndarray:
    try:
        inv = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("response table 'inverse' must be numbers: 3 lists (R, G, B) of equal length") from None
    if inv.ndim == 1:
        inv = np.repeat(inv[None], 3, axis=0)
    if inv.ndim != 2 or inv.shape[0] != 3 or inv.shape[1] < 2:
        raise InputError(f"response table must be 3 x N values (N >= 2), got shape {inv.shape}")
    if not np.isfinite(inv).all() or (np.diff(inv, axis=1) < 0).any() or inv[:, -1].min() <= 0 or inv.min() < 0:
        raise InputError("response table must be finite, non-negative, non-decreasing and positive at the top code")
    top = float(inv[:, -1].max())
    if not 1e-30 <= top <= 1e30:  # the absolute scale belongs in radiance_per_unit
        raise InputError(f"response table's top value {top:.3g} is out of range (1e-30..1e30): normalise it and "
                         "give the scale as radiance_per_unit", kind="implausible")
    return inv


def resample(inv: np.ndarray, n: int) -> np.ndarray:
    """Resample a (3, K) table whose knots span the code range evenly to (3, n) codes.

    Between two positive knots the value is interpolated geometrically (linear in log value);
    a segment starting at a zero knot is interpolated linearly. Monotonicity is preserved.
    """
    inv = np.asarray(inv, dtype=np.float64)
    k = inv.shape[1]
    u = np.arange(n, dtype=np.float64) * ((k - 1) / (n - 1))
    i0 = np.minimum(np.floor(u).astype(np.int64), k - 2)
    a = u - i0
    lo, hi = inv[:, i0], inv[:, i0 + 1]
    lin = lo + a * (hi - lo)
    with np.errstate(divide="ignore", invalid="ignore"):
        geo = np.exp(np.log(np.where(lo > 0, lo, 1.0)) * (1 - a) + np.log(np.where(hi > 0, hi, 1.0)) * a)
    out = np.where((lo > 0) & (hi > 0), geo, lin)
    return np.maximum.accumulate(out, axis=1)  # rounding can not undo monotonicity


def is_monotonic(inv: np.ndarray, strict: bool = False) -> bool:
    """True when every channel of a (3, N) table is non-decreasing (increasing if ``strict``)."""
    d = np.diff(np.asarray(inv, dtype=np.float64), axis=1)
    return bool((d > 0).all() if strict else (d >= 0).all())


def load_response_file(path) -> dict:
    """Read a response JSON: a response entry itself, or a camera entry holding one under ``response``."""
    import json
    from pathlib import Path

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    try:
        spec = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{p}: not a readable JSON file ({exc})") from None
    if isinstance(spec, dict) and "model" not in spec and isinstance(spec.get("response"), dict):
        spec = spec["response"]
    if not isinstance(spec, dict) or "model" not in spec:
        raise InputError(f"{p}: not a response (expected a JSON object with a 'model' key)")
    return spec
