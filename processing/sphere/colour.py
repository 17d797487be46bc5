"""Colour conventions, written once: the luminance weights and the sRGB transfer curve.

Every radiance and irradiance value in lightrig is linear RGB with the ITU-R BT.709 primaries
(the sRGB primaries), so one luminance weight vector serves the whole pipeline. 8-bit images
(backgrounds, previews) use the sRGB transfer curve of IEC 61966-2-1.
"""
from __future__ import annotations

import numpy as np

LUMA = np.array([0.2126, 0.7152, 0.0722])
"""Relative luminance Y of linear RGB with BT.709 primaries (ITU-R BT.709-6, item 3.3); sums to 1."""
LUMA.setflags(write=False)


def luminance(img: np.ndarray) -> np.ndarray:
    """Relative luminance of linear RGB values.

    Parameters
    ----------
    img : numpy.ndarray
        Linear RGB, shape (..., 3), BT.709 primaries.

    Returns
    -------
    numpy.ndarray
        Shape (...): ``img @ LUMA``. A float input keeps its dtype (float32 stays float32, so a
        whole map costs no float64 copy); integer inputs give float64.
    """
    return img @ LUMA.astype(img.dtype if img.dtype.kind == "f" else np.float64)


def srgb_to_linear(c) -> np.ndarray:
    """Decode sRGB-encoded values (IEC 61966-2-1:1999, the inverse transfer function).

    Parameters
    ----------
    c : array_like
        Encoded values in [0, 1] (an 8-bit code divided by 255).

    Returns
    -------
    numpy.ndarray
        Linear values in [0, 1], float64: ``c / 12.92`` up to 0.04045, else
        ``((c + 0.055) / 1.055) ** 2.4``.
    """
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x) -> np.ndarray:
    """Encode linear values with the sRGB transfer function (IEC 61966-2-1:1999).

    Parameters
    ----------
    x : array_like
        Linear values; clipped to [0, 1] first (the curve is defined there, and the power of a
        negative number would be NaN).

    Returns
    -------
    numpy.ndarray
        Encoded values in [0, 1], float64: ``12.92 x`` up to 0.0031308, else
        ``1.055 x ** (1 / 2.4) - 0.055``. Multiply by 255 and round for 8-bit codes.
    """
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)
