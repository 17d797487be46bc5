"""The EnvMap type: an equirect radiance map with its valid mask and clipped mask."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from processing.errors import InputError
from processing.sphere import equirect

# Radiance above this cannot be integrated over the sphere in float32 (4 pi sr x 1e30 is far below
# float32's 3.4e38 even with the GGX lobe's peak); the sun is about 1e9 W/sr/m^2.
MAX_RADIANCE = 1e30


@dataclass
class EnvMap:
    """Scene-linear radiance on the equirect grid of ``processing.sphere.equirect`` (float32, H x 2H x 3).

    valid: pixels that were observed (False where the probe was blind and the value was filled in).
    clipped: pixels that were saturated in every exposure, so their radiance is only a lower bound.
    repairs: human-readable notes of what was changed on input (recorded in maps.json).
    """

    radiance: np.ndarray
    valid: np.ndarray | None = None
    clipped: np.ndarray | None = None
    repairs: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        h, w = self.radiance.shape[:2]
        if self.valid is None:
            self.valid = np.ones((h, w), dtype=bool)
        if self.clipped is None:
            self.clipped = np.zeros((h, w), dtype=bool)

    @property
    def height(self) -> int:
        return self.radiance.shape[0]

    @property
    def width(self) -> int:
        return self.radiance.shape[1]

    def solid_angle(self) -> np.ndarray:
        return equirect.solid_angle(self.height, self.width)

    def observed_solid_angle(self) -> float:
        return float((self.solid_angle() * self.valid).sum())


def from_array(img: np.ndarray, source: str = "map") -> EnvMap:
    """Validate a radiance array and wrap it. NaN/Inf are refused; negatives are clamped and noted."""
    a = np.asarray(img)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise InputError(f"{source}: expected an RGB image, got shape {a.shape}")
    a = a[..., :3]
    h, w = a.shape[:2]
    if h == 0 or w == 0:
        raise InputError(f"{source}: empty image")
    if w != 2 * h:
        raise InputError(f"{source}: {w} x {h} is not an equirect map (width must be twice the height)")
    equirect.check_shape(h, w)
    a = a.astype(np.float32, copy=True)
    bad = ~np.isfinite(a)
    if bad.any():
        n = int(bad.any(axis=2).sum())
        raise InputError(f"{source}: {n} pixels are NaN or Inf; fix the map (lightrig will not guess radiance)")
    peak = float(a.max())
    if peak > MAX_RADIANCE:
        raise InputError(f"{source}: radiance up to {peak:.3g}, beyond the {MAX_RADIANCE:g} lightrig integrates in "
                         "float32 without overflow; rescale the map", kind="implausible")
    repairs = []
    neg = a < 0
    if neg.any():
        n = int(neg.any(axis=2).sum())
        repairs.append(f"clamped {n} pixels with negative values (min {float(a.min()):.4g}) to 0")
        np.maximum(a, 0, out=a)
    return EnvMap(a, repairs=repairs)
