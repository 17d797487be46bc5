"""Reference balls lit by the products, as an operator compares them with the real ones on set.

A grey ball (Lambertian, albedo 0.18) shows the irradiance map; a chrome ball (an ideal mirror)
shows the radiance map. Both are seen orthographically from +Z, looking down -Z (the products'
forward direction), so the chrome ball's centre reflects what is behind the camera (+Z) and its rim
what is in front of it (-Z), as a real mirror ball photographed from the camera's position does.
"""
from __future__ import annotations

import numpy as np

from processing.sphere import equirect

GREY_ALBEDO = 0.18  # an on-set grey ball's reflectance
BACKGROUND = -1.0  # value of the pixels outside the ball (the page draws them as background)


def ball_normals(size: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (size, size, 3) of a ball filling a square image seen from +Z, and its mask.

    Pixel (i, j) has centre x = (j + 0.5) / size * 2 - 1, y = 1 - (i + 0.5) / size * 2; the ball is
    where x^2 + y^2 < 1, with normal (x, y, sqrt(1 - x^2 - y^2)). Outside the mask the normal is +Z.
    """
    if not 2 <= size <= 4096:
        raise ValueError(f"ball size must be in [2, 4096] pixels, got {size}")
    c = (np.arange(size) + 0.5) / size * 2.0 - 1.0
    x, y = np.meshgrid(c, -c)
    r2 = x * x + y * y
    inside = r2 < 1.0
    z = np.sqrt(np.clip(1.0 - r2, 0.0, 1.0))
    n = np.stack([np.where(inside, x, 0.0), np.where(inside, y, 0.0), np.where(inside, z, 1.0)], axis=-1)
    return n, inside


def grey_ball(irradiance: np.ndarray, size: int = 160, albedo: float = GREY_ALBEDO) -> np.ndarray:
    """A Lambertian ball lit by ``irradiance`` (an equirect map of E / pi, the products' convention).

    Its outgoing radiance is albedo * E(n) / pi: the map's value at each normal times the albedo.

    Returns
    -------
    (size, size, 3) float32
        Scene-linear radiance; ``BACKGROUND`` outside the ball.
    """
    n, inside = ball_normals(size)
    rad = float(albedo) * equirect.sample(np.asarray(irradiance, np.float32), n)
    return np.where(inside[..., None], rad, BACKGROUND).astype(np.float32)


def chrome_ball(radiance: np.ndarray, size: int = 160, reflectivity: float = 1.0) -> np.ndarray:
    """An ideal mirror ball reflecting ``radiance`` (an equirect map), seen from +Z.

    The view ray is v = (0, 0, -1); it leaves the ball along r = v - 2 (v . n) n.

    Returns
    -------
    (size, size, 3) float32
        Scene-linear radiance; ``BACKGROUND`` outside the ball.
    """
    n, inside = ball_normals(size)
    v = np.array([0.0, 0.0, -1.0])
    r = v - 2.0 * (n @ v)[..., None] * n
    rad = float(reflectivity) * equirect.sample(np.asarray(radiance, np.float32), r)
    return np.where(inside[..., None], rad, BACKGROUND).astype(np.float32)
