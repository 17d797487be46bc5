"""A printed dark square on white, rendered for the blur measurements' tests (issue #17).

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
