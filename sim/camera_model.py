"""Pinhole intrinsics, per-pixel sub-sample rays and look-at poses shared by the simulated cameras.

OpenCV conventions: camera frame x right, y down, z forward; pixel (row i, column j) has its
centre at image coordinates (u, v) = (j, i); intrinsics in pixels.
"""
from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from processing.errors import InputError
from processing.sphere.poses import look_at  # noqa: F401  (re-exported for the simulator)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (no distortion)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        if not (self.width >= 1 and self.height >= 1):
            raise InputError(f"image size must be positive, got {self.width} x {self.height}")
        if not all(math.isfinite(v) for v in (self.fx, self.fy, self.cx, self.cy)) or self.fx <= 0 or self.fy <= 0:
            raise InputError(f"focal lengths must be positive and finite, got fx={self.fx}, fy={self.fy}")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict:
        """The manifest's intrinsics record."""
        return {"fx": float(self.fx), "fy": float(self.fy), "cx": float(self.cx), "cy": float(self.cy),
                "width": int(self.width), "height": int(self.height), "distortion": []}

    @classmethod
    def from_vfov(cls, width: int, height: int, vfov_deg: float) -> Intrinsics:
        """Square pixels, principal point at the image centre, vertical field of view in degrees."""
        if not 0 < vfov_deg < 180:
            raise InputError(f"vertical fov must be in (0, 180) degrees, got {vfov_deg}")
        f = (height / 2.0) / math.tan(math.radians(vfov_deg) / 2.0)
        return cls(f, f, (width - 1) / 2.0, (height - 1) / 2.0, int(width), int(height))

    def rays(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Unit camera-frame ray directions (..., 3) through image points (u, v)."""
        x = (np.asarray(u, dtype=np.float64) - self.cx) / self.fx
        y = (np.asarray(v, dtype=np.float64) - self.cy) / self.fy
        d = np.stack([x, y, np.ones_like(x)], axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)


def subpixel_offsets(n: int, jitter: bool = False, seed: int = 0) -> np.ndarray:
    """(n*n, 2) offsets (du, dv) in pixels within [-0.5, 0.5): a regular grid, optionally jittered
    (stratified: one uniform sample in each of the n x n cells, the same pattern for every pixel)."""
    if n < 1:
        raise InputError(f"supersample must be >= 1, got {n}")
    k = np.arange(n, dtype=np.float64)
    gu, gv = np.meshgrid(k, k, indexing="xy")
    cells = np.stack([gu.ravel(), gv.ravel()], axis=1)
    if jitter:
        cells = cells + np.random.default_rng(seed).random(cells.shape)
    else:
        cells = cells + 0.5
    return cells / n - 0.5


def pixel_chunks(width: int, height: int, offsets: np.ndarray, max_samples: int = 1 << 20
                 ) -> Iterator[tuple[slice, np.ndarray, np.ndarray]]:
    """Yield (row slice, u, v) with u, v of shape (rows, width, S) for all sub-samples, by row bands."""
    s = len(offsets)
    rows_per = max(1, max_samples // max(1, width * s))
    cols = np.arange(width, dtype=np.float64)
    for r0 in range(0, height, rows_per):
        r1 = min(height, r0 + rows_per)
        rr = np.arange(r0, r1, dtype=np.float64)
        u = cols[None, :, None] + offsets[None, None, :, 0]
        v = rr[:, None, None] + offsets[None, None, :, 1]
        yield slice(r0, r1), np.broadcast_to(u, (r1 - r0, width, s)), np.broadcast_to(v, (r1 - r0, width, s))


