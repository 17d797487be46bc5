"""A Bayer sensor: scene radiance to a RAW mosaic (black level, shot + read noise, clipping), and
the camera's own 8-bit rendering of that mosaic.

Per photosite of colour c (RGGB; units in brackets):
    electrons = radiance_c x exposure_s x k_electrons x qe[c]                   [e-]
    + shot noise and read noise (``SensorModel``'s), clipped to [0, full_well_e]
    raw       = round(black + electrons x gain / full_well_e x (white - black)), clipped to [0, white]

so ``(raw - black) / (white - black)`` is the linear value of ``SensorModel`` and the radiance of
linear value 1 at 1 s, gain 1, is ``SensorModel.radiance_per_unit``. ``render_ldr`` is what a
camera writing 8-bit frames does with the same mosaic: demosaic (OpenCV's bilinear, as a camera's
firmware would, independent of lightrig's), the response curve, rounding to 8 bits.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from processing.errors import InputError
from sim.sensor import SensorModel


@dataclass(frozen=True)
class RawSensor:
    """A Bayer (RGGB) sensor built on a ``SensorModel`` (electrons, noise, response for 8-bit output)."""

    sensor: SensorModel = field(default_factory=SensorModel)
    black: int = 512
    white: int = 15600

    def __post_init__(self) -> None:
        if not (isinstance(self.black, int) and isinstance(self.white, int) and 0 <= self.black < self.white <= 65535):
            raise InputError(f"RAW levels need integers 0 <= black < white <= 65535, got {self.black}, {self.white}")

    @property
    def noise(self) -> tuple[float, float]:
        """(shot, read) of ``processing.hdr.raw.NoiseModel`` for this sensor, in full-scale units at gain 1."""
        s = self.sensor
        return 1.0 / s.full_well_e, (s.read_noise_e / s.full_well_e) ** 2

    @property
    def as_shot_neutral(self) -> tuple[float, float, float]:
        """A neutral's camera values (R, G, B), the brightest 1: the white balance a DNG records."""
        qe = np.asarray(self.sensor.qe, np.float64)
        return tuple((qe / qe.max()).tolist())

    @staticmethod
    def colors(h: int, w: int) -> np.ndarray:
        """(H, W) colour index 0 R, 1 G, 2 B of each photosite, RGGB."""
        c = np.ones((h, w), np.int64)
        c[0::2, 0::2] = 0
        c[1::2, 1::2] = 2
        return c

    def expose(self, radiance: np.ndarray, exposure_s: float, gain: float,
               rng: np.random.Generator | None) -> np.ndarray:
        """One RAW mosaic (H, W) uint16 of a radiance image (H, W, 3); rng None: noise-free."""
        s = self.sensor
        if not (math.isfinite(gain) and gain > 0 and math.isfinite(exposure_s) and exposure_s > 0):
            raise InputError(f"exposure and gain must be positive, got {exposure_s} s, gain {gain}")
        rad = np.asarray(radiance, np.float64)
        h, w = rad.shape[:2]
        col = self.colors(h, w)
        rate = np.take_along_axis(s.electron_rate(rad), col[..., None], -1)[..., 0]
        e = np.minimum(rate * np.float32(exposure_s), np.float32(4 * s.full_well_e)).astype(np.float32)
        if rng is not None:
            e = s._add_noise(e, rng)
        e = np.clip(e, 0, s.full_well_e)
        dn = self.black + e.astype(np.float64) * gain / s.full_well_e * (self.white - self.black)
        return np.clip(np.rint(dn), 0, self.white).astype(np.uint16)

    def linear(self, mosaic: np.ndarray) -> np.ndarray:
        """A mosaic's linear values, (raw - black) / (white - black), clipped to [0, 1] (float32)."""
        v = (np.asarray(mosaic, np.float32) - self.black) / np.float32(self.white - self.black)
        return np.clip(v, 0, 1)

    def render_ldr(self, mosaic: np.ndarray) -> np.ndarray:
        """The camera's 8-bit RGB frame of a mosaic: bilinear demosaic, the response, 8-bit codes."""
        import cv2

        lin16 = np.rint(self.linear(mosaic) * 65535).astype(np.uint16)
        rgb = cv2.cvtColor(lin16, cv2.COLOR_BayerBG2RGB).astype(np.float64) / 65535  # OpenCV's name of RGGB
        codes = self.sensor.response.forward(rgb) * 255  # SensorModel's codes of these linear values
        return np.clip(np.rint(codes), 0, 255).astype(np.uint8)
