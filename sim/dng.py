"""A minimal DNG writer for the simulator's RAW frames: one uncompressed 16-bit CFA image, RGGB (or X-Trans).

It writes the tags LibRaw needs to read the mosaic as a camera would have stored it (Adobe DNG
Specification 1.4): CFARepeatPatternDim / CFAPattern (RGGB), DNGVersion, UniqueCameraModel,
BlackLevel, WhiteLevel, ColorMatrix1 (XYZ -> camera), CalibrationIlluminant1 (D65), AsShotNeutral
and ExposureTime (seconds, as an exact RATIONAL), ISOSpeedRatings and, when given, FNumber. The camera's colour space is
linear Rec.709 (ColorMatrix1 is the inverse of the Rec.709 -> XYZ matrix), so the sensor's values
are Rec.709 radiance times the exposure and the developed image needs no colour conversion.
"""
from __future__ import annotations

import io
from fractions import Fraction

import numpy as np

from processing.errors import InputError

# linear Rec.709 (D65) -> XYZ, the matrix LibRaw itself uses for sRGB output
XYZ_FROM_REC709 = np.array([[0.412453, 0.357580, 0.180423], [0.212671, 0.715160, 0.072169],
                            [0.019334, 0.119193, 0.950227]])
CFA_RGGB = bytes((0, 1, 1, 2))
# Fujifilm's X-Trans 6 x 6 filter (0 R, 1 G, 2 B): a sensor that is not 2 x 2 Bayer
CFA_XTRANS = bytes((1, 1, 0, 1, 1, 2, 1, 1, 2, 1, 1, 0, 2, 0, 1, 0, 2, 1,
                    1, 1, 2, 1, 1, 0, 1, 1, 0, 1, 1, 2, 0, 2, 1, 2, 0, 1))


def _srational(x: float, den: int = 1_000_000) -> tuple[int, int]:
    r = Fraction(float(x)).limit_denominator(den)
    return r.numerator, r.denominator


def dng_bytes(mosaic: np.ndarray, black: int, white: int, exposure_s: Fraction, iso: int = 100,
              as_shot_neutral=(1.0, 1.0, 1.0), model: str = "lightrig sim", f_number: Fraction | None = None,
              cfa: bytes = CFA_RGGB) -> bytes:
    """The DNG file of one RGGB mosaic (H, W) of raw values in [0, white], as bytes.

    ``exposure_s`` is written as the exact fraction given; ``as_shot_neutral``: the camera's
    white balance as the neutral's camera values (R, G, B), 1 = none; ``f_number`` is written as
    FNumber when given; ``cfa``: the colour filter, ``CFA_RGGB`` (2 x 2) or ``CFA_XTRANS`` (6 x 6).
    """
    try:
        import tifffile
    except ImportError:
        raise InputError("simulated RAW frames are written with tifffile: pip install tifffile") from None
    mos = np.asarray(mosaic)
    side = {4: 2, 36: 6}.get(len(cfa))
    if side is None:
        raise InputError("a DNG colour filter is 2 x 2 or 6 x 6")
    if mos.ndim != 2 or mos.shape[0] % side or mos.shape[1] % side:
        raise InputError(f"a DNG mosaic is (H, W) with sides a multiple of {side}, got {mos.shape}")
    if not 0 <= black < white <= 65535:
        raise InputError(f"DNG levels need 0 <= black < white <= 65535, got {black}, {white}")
    t = Fraction(exposure_s)
    cm = np.linalg.inv(XYZ_FROM_REC709).ravel()
    srat = [v for x in cm for v in _srational(x)]
    neutral = [v for x in as_shot_neutral for v in _srational(x)]
    tags = [(33421, "H", 2, (side, side), True), (33422, "B", len(cfa), bytes(cfa), True),
            (50706, "B", 4, bytes((1, 4, 0, 0)), True), (50708, "s", 0, model, True),
            (50714, "H", 1, int(black), True), (50717, "H", 1, int(white), True),
            (50721, "2i", 9, srat, True), (50778, "H", 1, 21, True),
            (50728, "2I", 3, neutral, True),
            (33434, "2I", 1, (t.numerator, t.denominator), True), (34855, "H", 1, int(iso), True)]
    if f_number is not None:
        n = Fraction(f_number).limit_denominator(1000)
        tags.append((33437, "2I", 1, (n.numerator, n.denominator), True))
    buf = io.BytesIO()
    tifffile.imwrite(buf, np.clip(mos, 0, white).astype(np.uint16), photometric=32803, extratags=tags,
                     subfiletype=0)
    return buf.getvalue()
