"""Reference balls lit by the products, as an operator compares them with the real ones on set.

A grey ball (Lambertian, albedo 0.18) shows the irradiance map; a chrome ball (an ideal mirror)
shows the radiance map. Both are seen orthographically from +Z, looking down -Z (the products'
forward direction), so the chrome ball's centre reflects what is behind the camera (+Z) and its rim
what is in front of it (-Z), as a real mirror ball photographed from the camera's position does.
"""
from __future__ import annotations

import functools

import numpy as np

from processing.sphere import equirect

GREY_ALBEDO = 0.18  # an on-set grey ball's reflectance
BACKGROUND = -1.0  # value of the pixels outside the ball (the page draws them as background)


@functools.lru_cache(maxsize=8)
def _lookup(size: int, h: int, w: int, kind: str) -> tuple[np.ndarray, ...]:
    """The bilinear taps (flat indices into an (h, w) map, weights) of a ball's directions, made
    once per ball and map size: a new map then costs one gather."""
    n, inside = ball_normals(size)
    if kind == "chrome":
        v = np.array([0.0, 0.0, -1.0])
        d = v - 2.0 * (n @ v)[..., None] * n
    else:
        d = n
    u, vv = equirect.dir_to_uv(d)
    x = u * w - 0.5
    y = np.clip(vv * h - 0.5, 0.0, h - 1.0)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    y1 = np.minimum(y0 + 1, h - 1)
    idx = [(yy * w + xx % w) for yy in (y0, y1) for xx in (x0, x0 + 1)]
    wts = [(1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx]
    return tuple(idx), tuple(np.asarray(a, np.float32) for a in wts), inside


def _sample(img: np.ndarray, size: int, kind: str) -> tuple[np.ndarray, np.ndarray]:
    h, w = img.shape[:2]
    idx, wts, inside = _lookup(size, h, w, kind)
    flat = np.asarray(img, np.float32).reshape(h * w, -1)
    out = sum(flat[i] * wt for i, wt in zip(idx, wts))
    return out, inside


def _ball(img: np.ndarray, size: int, kind: str, factor: float) -> np.ndarray:
    """``factor`` times the map seen through the ball's lookup; ``BACKGROUND`` outside it."""
    got, inside = _sample(img, size, kind)
    return np.where(inside[..., None], float(factor) * got, BACKGROUND).astype(np.float32)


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
    return _ball(irradiance, size, "grey", albedo)


def chrome_ball(radiance: np.ndarray, size: int = 160, reflectivity: float = 1.0) -> np.ndarray:
    """An ideal mirror ball reflecting ``radiance`` (an equirect map), seen from +Z.

    The view ray is v = (0, 0, -1); it leaves the ball along r = v - 2 (v . n) n.

    Returns
    -------
    (size, size, 3) float32
        Scene-linear radiance; ``BACKGROUND`` outside the ball.
    """
    return _ball(radiance, size, "chrome", reflectivity)
