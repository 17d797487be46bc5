"""A printed dark square on white, rendered for the blur measurements' tests (issue #17), and a
printed quadrilateral for the marker corners' test.

Box-filtered over 4 x 4 sub-samples (a pixel's area: variance 1/12 across any edge), then blurred
by OpenCV's sampled Gaussian kernel, plus noise. The square's edges do not fall on pixel borders.
"""
from __future__ import annotations

import cv2
import numpy as np


def printed_square(blur: float, dark: float, light: float, noise: float, ss: int = 4, n: int = 120
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The image (n x n float32) and the square's corners (4, 2) in pixel-centre coordinates."""
    big = np.full((n * ss, n * ss), light, np.float32)
    big[30 * ss + 1:90 * ss - 2, 33 * ss + 3:87 * ss + 1] = dark
    img = cv2.resize(big, (n, n), interpolation=cv2.INTER_AREA)
    img = cv2.GaussianBlur(img, (0, 0), blur) + np.random.default_rng(1).normal(0, noise, img.shape).astype(np.float32)
    x0, x1 = 33 + 3 / ss - 0.5, 87 + 1 / ss - 0.5
    y0, y1 = 30 + 1 / ss - 0.5, 90 - 2 / ss - 0.5
    return img, np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


def kernel_spread(blur: float) -> float:
    """The standard deviation (px) of the whole spread: OpenCV's sampled kernel for ``blur`` and the pixel's box."""
    kernel = cv2.getGaussianKernel(int(round(blur * 8 + 1)) | 1, blur).ravel()
    x = np.arange(len(kernel)) - len(kernel) // 2
    return float(np.sqrt(np.sum(kernel * x * x) + 1 / 12))


def printed_quad(corners: np.ndarray, blur: float = 0.45, ss: int = 8, n: int = 120) -> np.ndarray:
    """A dark convex quadrilateral (corners (4, 2) clockwise on screen, pixel-centre coordinates) printed on
    white, in linear light: each pixel the mean over ss x ss sub-samples of whether they lie inside (all
    four half-planes), then blurred, with a little noise."""
    sub = (np.arange(n * ss) + 0.5) / ss - 0.5          # sub-sample centres, pixel-centre coordinates
    x, y = np.meshgrid(sub, sub)
    inside = np.ones(x.shape, bool)
    for i in range(4):
        (x0, y0), (x1, y1) = corners[i], corners[(i + 1) % 4]
        inside &= (x1 - x0) * (y - y0) - (y1 - y0) * (x - x0) >= 0
    big = np.where(inside, 0.04, 0.8).astype(np.float32)
    img = big.reshape(n, ss, n, ss).mean(axis=(1, 3))
    return cv2.GaussianBlur(img, (0, 0), blur) + np.random.default_rng(3).normal(0, 0.002, img.shape).astype(np.float32)
