"""A camera sensor: scene radiance to integer codes, with shot and read noise, clipping and a response.

Pipeline per pixel and channel (units in brackets):
    electrons  = radiance x exposure_s x k_electrons x qe[c]          [e-]
    + shot noise (exact Poisson quantiles below 20 e-; above, Gaussian with the Poisson variance) + read noise
    clipped to [0, full_well_e]      (the well saturates; the ADC's white point is the full well)
    linear     = electrons x gain / full_well_e, clipped to [0, 1]     [normalised]
    code       = round(f(linear) x (2^bit_depth - 1))                  f: the response curve

The linear value is first quantised to ``adc_bits`` (default 20) so the response and the rounding
become one table lookup; 20 bits is far below the 8-bit code spacing anywhere on the curve.

Noise-free inversion for unclipped pixels (what a take's manifest records):
    radiance = inverse_table[c, code] x radiance_per_unit / (exposure_s x gain)
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from statistics import NormalDist

import numpy as np

from processing.errors import InputError

RESPONSE_MODELS = ("filmic", "linear", "gamma", "srgb")


@dataclass(frozen=True)
class Response:
    """A monotonic camera response f: [0, 1] -> [0, 1] with f(0) = 0, f(1) = 1, and its exact inverse.

    model: 'filmic' (default: gamma-encode x^(1/gamma), then a symmetric S-curve
    t^p / (t^p + (1-t)^p) with a toe and a shoulder of strength p = ``contrast``), 'linear',
    'gamma' (x^(1/gamma)) or 'srgb' (the IEC 61966-2-1 transfer curve).
    """

    model: str = "filmic"
    gamma: float = 2.2
    contrast: float = 1.3

    def __post_init__(self) -> None:
        if self.model not in RESPONSE_MODELS:
            raise InputError(f"unknown response model {self.model!r} (known: {', '.join(RESPONSE_MODELS)})")
        if not (math.isfinite(self.gamma) and 0.1 <= self.gamma <= 10):
            raise InputError(f"response gamma must be in [0.1, 10], got {self.gamma}")
        if not (math.isfinite(self.contrast) and 0.2 <= self.contrast <= 5):
            raise InputError(f"response contrast must be in [0.2, 5], got {self.contrast}")

    def forward(self, x: np.ndarray) -> np.ndarray:
        """f(x) for linear values x (clipped to [0, 1]); float64."""
        x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
        if self.model == "linear":
            return x
        if self.model == "gamma":
            return x ** (1.0 / self.gamma)
        if self.model == "srgb":
            return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
        t = x ** (1.0 / self.gamma)
        a, b = t ** self.contrast, (1.0 - t) ** self.contrast
        return a / np.maximum(a + b, 1e-300)  # a + b >= 2^(1-p) > 0 on [0, 1]

    def inverse(self, y: np.ndarray) -> np.ndarray:
        """f^-1(y) for codes normalised to [0, 1] (clipped); float64, exact (closed form)."""
        y = np.clip(np.asarray(y, dtype=np.float64), 0.0, 1.0)
        if self.model == "linear":
            return y
        if self.model == "gamma":
            return y ** self.gamma
        if self.model == "srgb":
            return np.where(y <= 0.04045, y / 12.92, ((y + 0.055) / 1.055) ** 2.4)
        # t^p / (t^p + (1-t)^p) = y  <=>  t / (1 - t) = (y / (1 - y))^(1/p)
        ratio = (y / np.maximum(1.0 - y, 1e-300)) ** (1.0 / self.contrast)
        t = np.where(y >= 1.0, 1.0, ratio / (1.0 + ratio))
        return t ** self.gamma


@dataclass(frozen=True)
class SensorModel:
    """Sensor parameters. k_electrons: e- per (radiance unit x second) at qe 1; qe: per-channel
    quantum efficiency (0, 1]; full_well_e and read_noise_e in electrons; bit_depth 8 or 16."""

    k_electrons: float = 5.0e4
    full_well_e: float = 20000.0
    read_noise_e: float = 3.0
    qe: tuple[float, float, float] = (1.0, 1.0, 1.0)
    bit_depth: int = 8
    response: Response = field(default_factory=Response)
    shot_noise: bool = True
    adc_bits: int = 20

    def __post_init__(self) -> None:
        for name in ("k_electrons", "full_well_e"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"sensor '{name}' must be a positive number, got {v}")
        if not (math.isfinite(self.read_noise_e) and self.read_noise_e >= 0):
            raise InputError(f"sensor 'read_noise_e' must be >= 0, got {self.read_noise_e}")
        if len(self.qe) != 3 or not all(math.isfinite(q) and 0 < q <= 1 for q in self.qe):
            raise InputError(f"sensor 'qe' must be 3 numbers in (0, 1], got {list(self.qe)}")
        if self.bit_depth not in (8, 16):
            raise InputError(f"sensor 'bit_depth' must be 8 or 16, got {self.bit_depth}")
        if not 10 <= self.adc_bits <= 24:
            raise InputError(f"sensor 'adc_bits' must be in [10, 24], got {self.adc_bits}")

    @property
    def max_code(self) -> int:
        return (1 << self.bit_depth) - 1

    @property
    def dtype(self) -> type:
        return np.uint8 if self.bit_depth == 8 else np.uint16

    @property
    def radiance_per_unit(self) -> float:
        """Radiance x seconds x gain of linear value 1 in the most sensitive channel: full_well / (k max qe)."""
        return self.full_well_e / (self.k_electrons * max(self.qe))

    def inverse_table(self, bits: int | None = None) -> np.ndarray:
        """(3, 2^bits) float64: linear value of every code, f^-1(code / max_code) x max(qe) / qe[c].

        Strictly increasing; code 0 -> 0; the top code -> max(qe)/qe[c] (1 for the most sensitive
        channel), which for a clipped pixel is only a lower bound of the true value.
        """
        bits = self.bit_depth if bits is None else int(bits)
        codes = np.arange(1 << bits, dtype=np.float64) / ((1 << bits) - 1)
        base = self.response.inverse(codes)
        scale = max(self.qe) / np.asarray(self.qe, dtype=np.float64)
        return scale[:, None] * base[None, :]

    def manifest_entry(self) -> dict:
        """The take-manifest keys for this camera: response table, radiance_per_unit, bit_depth."""
        return {
            "response": {"model": "table", "inverse": self.inverse_table().tolist()},
            "radiance_per_unit": float(self.radiance_per_unit),
            "bit_depth": int(self.bit_depth),
        }

    def to_dict(self) -> dict:
        r = self.response
        return {"k_electrons": self.k_electrons, "full_well_e": self.full_well_e, "read_noise_e": self.read_noise_e,
                "qe": list(self.qe), "bit_depth": self.bit_depth, "adc_bits": self.adc_bits,
                "shot_noise": self.shot_noise,
                "response": {"model": r.model, "gamma": r.gamma, "contrast": r.contrast}}

    # ------------------------------------------------------------------ simulation
    def electron_rate(self, radiance: np.ndarray) -> np.ndarray:
        """Expected electrons per second (H, W, 3) float32 for a radiance image (precompute once)."""
        k = self.k_electrons * np.asarray(self.qe, dtype=np.float64)
        e = np.maximum(np.asarray(radiance, dtype=np.float64), 0.0) * k
        return np.minimum(e, 1e30).astype(np.float32)  # stays finite in float32

    def expose(self, radiance: np.ndarray | None, exposure_us: int, gain: float,
               rng: np.random.Generator | None, rate: np.ndarray | None = None) -> np.ndarray:
        """Simulate one frame: codes (H, W, 3) uint8 or uint16.

        radiance: scene-linear (H, W, 3); or pass ``rate`` from ``electron_rate`` to skip that step.
        exposure_us: integer microseconds. gain: multiplier applied after the well. rng: a seeded
        generator, or None for a noise-free frame.
        """
        if rate is None:
            rate = self.electron_rate(radiance)
        if not (math.isfinite(gain) and gain > 0):
            raise InputError(f"gain must be a positive number, got {gain}")
        e = rate * np.float32(exposure_us * 1e-6)
        np.minimum(e, np.float32(4.0 * self.full_well_e), out=e)  # beyond that it saturates anyway
        if rng is not None:
            e = self._add_noise(e, rng)
        adc = (1 << self.adc_bits) - 1
        scale = np.float32(gain / self.full_well_e * adc)
        np.minimum(e, np.float32(self.full_well_e), out=e)
        e *= scale
        np.clip(e, 0.0, np.float32(adc), out=e)
        e += np.float32(0.5)
        idx = e.astype(np.int32)
        return np.take(_code_table(self.response, self.bit_depth, self.adc_bits), idx)

    def _add_noise(self, e: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        z = _normals(rng, e.size).reshape(e.shape)
        var = e + np.float32(self.read_noise_e ** 2) if self.shot_noise else np.full_like(e, self.read_noise_e ** 2)
        out = e + np.sqrt(var) * z
        if self.shot_noise:
            # Gaussian shot noise is poor at low counts: draw exact Poisson counts there
            low = e < _POIS_MAX
            nlow = int(np.count_nonzero(low))
            if nlow > e.size // 8:  # mostly dark: one pass over everything beats masked gathers
                out = np.where(low, _poisson_small(rng, e) + np.float32(self.read_noise_e) * z, out)
            elif nlow:
                out[low] = _poisson_small(rng, e[low]) + np.float32(self.read_noise_e) * z[low]
        return out


_POIS_STEP = 0.25  # e-: spacing of the tabulated Poisson means
_POIS_MAX = 20.0   # e-: below this the shot noise is drawn from the exact Poisson quantiles


@lru_cache(maxsize=1)
def _poisson_table() -> np.ndarray:
    """(bins, 65536) uint8: the Poisson(lam) quantile of every 16-bit uniform, lam = i x _POIS_STEP."""
    lams = np.arange(int(_POIS_MAX / _POIS_STEP) + 2) * _POIS_STEP
    k = np.arange(64, dtype=np.float64)
    lgk = np.array([math.lgamma(x + 1.0) for x in k])
    logpmf = k[None, :] * np.log(np.maximum(lams, 1e-300))[:, None] - lams[:, None] - lgk[None, :]
    pmf = np.exp(logpmf)
    pmf[0] = 0.0
    pmf[0, 0] = 1.0  # Poisson(0) is always 0
    cdf = np.cumsum(pmf, axis=1)
    p = (np.arange(65536) + 0.5) / 65536.0
    t = np.stack([np.minimum(np.searchsorted(c, p, side="left"), 63) for c in cdf]).astype(np.uint8)
    t.setflags(write=False)
    return t


def _poisson_small(rng: np.random.Generator, lam: np.ndarray) -> np.ndarray:
    """Poisson counts (float32) for means lam < _POIS_MAX by table lookup.

    The mean is dithered between neighbouring table rows with the right probability, so every
    pixel's expected count is exactly lam (variance differs by at most _POIS_STEP^2 / 4).
    """
    f = np.minimum(lam, np.float32(_POIS_MAX)).ravel() * np.float32(1.0 / _POIS_STEP)
    i0 = f.astype(np.int32)  # floor: f >= 0
    u = np.frombuffer(rng.bytes(4 * lam.size), dtype=np.uint16).reshape(2, -1)
    row = i0 + (u[0] < (f - i0) * np.float32(65536.0))
    flat = row * 65536 + u[1]
    t = _poisson_table().ravel()
    return np.take(t, flat).astype(np.float32).reshape(lam.shape)


@lru_cache(maxsize=8)
def _code_table(response: Response, bit_depth: int, adc_bits: int) -> np.ndarray:
    """ADC level -> output code: round(f(level / max_level) x max_code)."""
    levels = np.arange(1 << adc_bits, dtype=np.float64) / ((1 << adc_bits) - 1)
    maxc = (1 << bit_depth) - 1
    codes = np.clip(np.rint(response.forward(levels) * maxc), 0, maxc)
    t = codes.astype(np.uint8 if bit_depth == 8 else np.uint16)
    t.setflags(write=False)
    return t


@lru_cache(maxsize=1)
def _normal_quantiles() -> np.ndarray:
    """65536 standard-normal quantiles: a 16-bit uniform indexes an exact N(0, 1) (tails cut at 4.3 sigma)."""
    nd = NormalDist()
    q = np.array([nd.inv_cdf((i + 0.5) / 65536.0) for i in range(65536)], dtype=np.float32)
    q.setflags(write=False)
    return q


def _normals(rng: np.random.Generator, n: int) -> np.ndarray:
    """n standard normals, float32, ~3x faster than Generator.standard_normal (inverse-CDF lookup)."""
    u = np.frombuffer(rng.bytes(2 * n), dtype=np.uint16)
    return np.take(_normal_quantiles(), u)
