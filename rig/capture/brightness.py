"""Brightness verification: does a bracket frame's brightness follow its exposure?

Cameras without per-frame metadata (UVC through V4L2) cannot say which exposure a frame really
had, so each frame is checked against its neighbour: through the inverse response, on pixels
unclipped and above the noise floor in both, the median log ratio must match the ratio of
exposure x gain. ``rig.capture.bracket.capture_bracket`` recaptures a frame that fails, and every
frame's record keeps the check (``BrightnessCheck.to_json``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from processing.errors import DeviceError
from processing.formats.take import Frame

BRIGHTNESS_METHOD = "median log ratio of linearised pixels unclipped and above the noise floor in both frames"


def linearise(image: np.ndarray, inverse: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 normalised linear values of an integer image through the inverse response."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[..., None].repeat(3, axis=-1)
    top = inverse.shape[1] - 1
    if img.dtype not in (np.uint8, np.uint16) or int(img.max(initial=0)) > top:
        img = np.minimum(img.astype(np.int64), top)
    tables = np.asarray(inverse, np.float32)
    out = np.empty(img.shape, np.float32)
    for c in range(3):
        out[..., c] = tables[c][img[..., c]]  # one table lookup per channel
    return out


def brightness_ratio(img_a: np.ndarray, img_b: np.ndarray, inverse: np.ndarray, floor: float = 0.01,
                     clip_margin: int = 2, max_samples: int = 250_000) -> tuple[float | None, int]:
    """How much brighter ``img_b`` is than ``img_a``: exp(median(log lin_b - log lin_a)), and the
    number of samples used (pixel-channels unclipped in both, above ``floor`` of saturation in both).

    Returns (None, n) when fewer than 64 samples qualify (nothing can be said).
    """
    a, b = np.asarray(img_a), np.asarray(img_b)
    if a.shape != b.shape:
        raise DeviceError(f"bracket frames differ in size: {a.shape} and {b.shape}")
    top = inverse.shape[1] - 1
    stride = max(1, int(math.ceil(a.size / max_samples)))
    a = a.reshape(-1, a.shape[-1] if a.ndim == 3 else 1)[::stride]
    b = b.reshape(-1, b.shape[-1] if b.ndim == 3 else 1)[::stride]
    if a.shape[1] == 1:
        a, b = a.repeat(3, 1), b.repeat(3, 1)
    logs = []
    for c in range(3):
        ca, cb = a[:, c].astype(np.int64), b[:, c].astype(np.int64)
        la, lb = inverse[c][np.minimum(ca, top)], inverse[c][np.minimum(cb, top)]
        sat = max(float(inverse[c][top]), 1e-12)
        ok = (ca <= top - clip_margin) & (cb <= top - clip_margin) & (la > floor * sat) & (lb > floor * sat)
        logs.append(np.log(lb[ok]) - np.log(la[ok]))
    d = np.concatenate(logs)
    if d.size < 64:
        return None, int(d.size)
    return float(np.exp(np.median(d))), int(d.size)


@dataclass(frozen=True)
class BrightnessCheck:
    """Did the brightness move from frame ``against`` to this one as the exposure ratio predicts?"""

    against_exposure_us: int
    expected_ratio: float
    measured_ratio: float | None
    pixels: int
    tolerance: float
    passed: bool | None  # None: too few usable pixels to decide
    response: str

    def to_json(self) -> dict:
        return {"method": BRIGHTNESS_METHOD, "against_exposure_us": self.against_exposure_us,
                "expected_ratio": round(self.expected_ratio, 6),
                "measured_ratio": None if self.measured_ratio is None else round(self.measured_ratio, 6),
                "pixels": self.pixels, "tolerance": round(self.tolerance, 6), "pass": self.passed,
                "response": self.response}


def check_pair(prev: Frame, cur: Frame, inverse: np.ndarray, response_known: bool) -> BrightnessCheck:
    """Brightness check of ``cur`` against ``prev`` (adjacent bracket frames).

    Tolerance on the ratio: a factor 1.25 with a known response, 1.6 with an assumed one, and never
    more than half the step (in log terms), so a frame that did not move at all always fails.
    """
    pm, cm = prev.meta, cur.meta
    expected = (cm.exposure_us * cm.gain) / max(pm.exposure_us * pm.gain, 1e-12)
    measured, n = brightness_ratio(prev.image, cur.image, inverse)
    tol = math.exp(min(math.log(1.25 if response_known else 1.6), 0.5 * abs(math.log(max(expected, 1e-12)))))
    passed = None if measured is None else abs(math.log(measured / expected)) <= math.log(tol)
    return BrightnessCheck(int(pm.exposure_us), float(expected), measured, n, float(tol), passed,
                           "known" if response_known else "assumed sRGB")


def camera_inverse(camera, response: dict | None = None) -> tuple[np.ndarray, bool]:
    """The camera's inverse response table (3, 2**bits) and whether it is known (else sRGB assumed)."""
    from processing.hdr.response import inverse_table

    spec = response
    if spec is None:
        try:
            spec = camera.describe().get("camera", {}).get("response")
        except Exception:  # describe() of a half-open device must not hide the capture itself
            spec = None
    bits = int(camera.capabilities().bit_depth)
    bits = bits if bits in (8, 16) else 8
    return inverse_table(spec, bits), spec is not None
