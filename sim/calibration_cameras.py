"""The cameras of the simulated calibration rig, and the rotations that pose boards before them.

Cameras (OpenCV frame: x right, y down, z forward; pixel (row i, column j) centred at (u, v) = (j, i)):

- ``PinholeCamera``: Brown-Conrady distortion (k1, k2, p1, p2, k3) in OpenCV's order. Its forward
  projection is written here from the model's equations and inverted by Newton's method for the
  rays, so the truth does not depend on the OpenCV code under test.
- ``FisheyeCamera``: equidistant, r = f theta (any field of view).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class PinholeCamera:
    """Pinhole with Brown-Conrady distortion; intrinsics in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    model: str = field(default="pinhole", init=False)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def _distort(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k1, k2, p1, p2, k3 = self.distortion
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return xd, yd

    def project(self, p: np.ndarray) -> np.ndarray:
        """(..., 3) camera-frame points in front (z > 0) to (..., 2) pixels."""
        p = np.asarray(p, dtype=np.float64)
        z = np.where(p[..., 2] > 1e-12, p[..., 2], 1e-12)
        xd, yd = self._distort(p[..., 0] / z, p[..., 1] / z)
        return np.stack([self.fx * xd + self.cx, self.fy * yd + self.cy], axis=-1)

    def rays(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Unit rays (..., 3) through pixels (u, v): the distortion inverted by Newton's method
        (analytic 2 x 2 Jacobian; converged far below 1e-6 px for lens-like distortions)."""
        k1, k2, p1, p2, k3 = self.distortion
        xd = (np.asarray(u, dtype=np.float64) - self.cx) / self.fx
        yd = (np.asarray(v, dtype=np.float64) - self.cy) / self.fy
        x, y = xd.copy(), yd.copy()
        for _ in range(8):
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dr = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
            ex = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xd
            ey = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - yd
            j11 = radial + 2.0 * x * x * dr + 2.0 * p1 * y + 6.0 * p2 * x
            j12 = 2.0 * x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y
            j22 = radial + 2.0 * y * y * dr + 6.0 * p1 * y + 2.0 * p2 * x
            det = j11 * j22 - j12 * j12
            det = np.where(np.abs(det) > 1e-12, det, 1e-12)
            x -= (j22 * ex - j12 * ey) / det
            y -= (j11 * ey - j12 * ex) / det
        d = np.stack([x, y, np.ones_like(x)], axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def to_dict(self) -> dict:
        """The take manifest's intrinsics record."""
        return {"model": "pinhole", "fx": float(self.fx), "fy": float(self.fy), "cx": float(self.cx),
                "cy": float(self.cy), "width": int(self.width), "height": int(self.height),
                "distortion": [float(v) for v in self.distortion]}


@dataclass(frozen=True)
class FisheyeCamera:
    """Equidistant fisheye r = f theta around (cx, cy); black outside ``fov_deg``."""

    focal_px: float
    cx: float
    cy: float
    width: int
    height: int
    fov_deg: float = 190.0
    model: str = field(default="fisheye", init=False)

    def project(self, p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, dtype=np.float64)
        rho = np.hypot(p[..., 0], p[..., 1])
        theta = np.arctan2(rho, p[..., 2])
        s = self.focal_px * theta / np.where(rho > 1e-15, rho, 1.0)
        return np.stack([self.cx + s * p[..., 0], self.cy + s * p[..., 1]], axis=-1)

    def rays(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        dx = np.asarray(u, dtype=np.float64) - self.cx
        dy = np.asarray(v, dtype=np.float64) - self.cy
        rho = np.hypot(dx, dy)
        theta = rho / self.focal_px
        s = np.sin(theta) / np.where(rho > 0, rho, 1.0)
        return np.stack([s * dx, s * dy, np.cos(theta)], axis=-1)

    def in_fov(self, d: np.ndarray) -> np.ndarray:
        return np.arccos(np.clip(d[..., 2], -1.0, 1.0)) <= math.radians(self.fov_deg) / 2.0

    def to_dict(self) -> dict:
        return {"model": "fisheye", "fx": float(self.focal_px), "fy": float(self.focal_px), "cx": float(self.cx),
                "cy": float(self.cy), "width": int(self.width), "height": int(self.height),
                "distortion": [0.0, 0.0, 0.0, 0.0]}

    def probe_record(self) -> dict:
        return {"type": "fisheye", "model": "equidistant", "center_px": [float(self.cx), float(self.cy)],
                "focal_px": float(self.focal_px), "fov_deg": float(self.fov_deg)}


# ----------------------------------------------------------------------------------- geometry
def rotation(axis, angle_deg: float) -> np.ndarray:
    """Rodrigues rotation matrix about ``axis`` by ``angle_deg``."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    t = math.radians(angle_deg)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(t) * k + (1 - math.cos(t)) * (k @ k)


def facing(direction, up_hint=(0.0, 1.0, 0.0)) -> np.ndarray:
    """Rotation whose z column is ``direction`` and whose y column is as close to ``up_hint`` as possible."""
    z = np.asarray(direction, dtype=np.float64)
    z = z / np.linalg.norm(z)
    y = np.asarray(up_hint, dtype=np.float64)
    y = y - (y @ z) * z
    if np.linalg.norm(y) < 1e-9:
        y = np.array([1.0, 0.0, 0.0]) - z[0] * z
    y /= np.linalg.norm(y)
    return np.stack([np.cross(y, z), y, z], axis=1)
