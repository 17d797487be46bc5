"""What the scene camera sees: an empty Lambertian ground plane y = 0 under the world, and the sky.

The plane's radiance is albedo(x, z) x E_up / pi with E_up the world's irradiance on an upward
normal (sky, sun and lights above the horizon; the plane is empty, so there are no shadows).
Rays that do not hit the plane see the environment. Output radiance (H, W, 3) float32.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from processing.errors import InputError
from sim.camera_model import Intrinsics, pixel_chunks, subpixel_offsets
from sim.world import World


@dataclass(frozen=True)
class GroundTexture:
    """A soft checker of albedo between ``albedo_min`` and ``albedo_max`` (x ``tint``), squares of
    ``checker_size`` world units; far away (where a pixel covers a square) it fades to the mean
    so the horizon does not alias."""

    checker_size: float = 0.5
    albedo_min: float = 0.2
    albedo_max: float = 0.5
    softness: float = 4.0
    tint: tuple[float, float, float] = (1.0, 0.92, 0.8)

    def __post_init__(self) -> None:
        if not (self.checker_size > 0 and 0 <= self.albedo_min <= self.albedo_max <= 1 and self.softness > 0):
            raise InputError("ground texture needs checker_size > 0, 0 <= albedo_min <= albedo_max <= 1, softness > 0")
        if len(self.tint) != 3 or not all(0 <= t <= 1 for t in self.tint):
            raise InputError(f"ground tint must be 3 numbers in [0, 1], got {list(self.tint)}")

    def albedo(self, x: np.ndarray, z: np.ndarray, footprint: np.ndarray | None = None) -> np.ndarray:
        """RGB albedo (..., 3) at ground points (x, z); footprint: pixel size there in world units."""
        k = math.pi / self.checker_size
        s = np.tanh(self.softness * np.sin(k * x) * np.sin(k * z)) / math.tanh(self.softness)
        if footprint is not None:
            s = s * np.clip(1.0 - footprint / self.checker_size, 0.0, 1.0)
        a = 0.5 * (self.albedo_min + self.albedo_max) + 0.5 * (self.albedo_max - self.albedo_min) * s
        return a[..., None] * np.asarray(self.tint)


def render_scene(world: World, intr: Intrinsics, camera_to_world: np.ndarray,
                 texture: GroundTexture = GroundTexture(), supersample: int = 2,
                 e_up: np.ndarray | None = None) -> np.ndarray:
    """Radiance image (H, W, 3) float32 of the ground plane and sky from a pinhole camera.

    camera_to_world: 4x4, OpenCV camera axes (columns 0-2) and position (column 3) in the world;
    the camera must be above the plane (y > 0). e_up: the upward irradiance if already known.
    """
    m = np.asarray(camera_to_world, dtype=np.float64)
    rot, pos = m[:3, :3], m[:3, 3]
    if not pos[1] > 0:
        raise InputError(f"the scene camera must be above the ground plane y = 0, got y = {pos[1]}")
    if e_up is None:
        e_up = world.irradiance(np.array([0.0, 1.0, 0.0]))
    shade = np.asarray(e_up, dtype=np.float64) / math.pi
    pix_angle = 1.0 / math.sqrt(intr.fx * intr.fy)  # radians per pixel near the axis
    out = np.empty((intr.height, intr.width, 3), dtype=np.float32)
    for rows, u, v in pixel_chunks(intr.width, intr.height, subpixel_offsets(supersample)):
        d = intr.rays(u, v) @ rot.T
        down = d[..., 1] < -1e-9
        t = np.where(down, -pos[1] / np.where(down, d[..., 1], -1.0), 0.0)
        x, z = pos[0] + t * d[..., 0], pos[2] + t * d[..., 2]
        footprint = t * pix_angle / np.maximum(-d[..., 1], 1e-6)  # pixel stretched along the view
        ground = texture.albedo(x, z, footprint) * shade
        L = np.where(down[..., None], ground, world.radiance(d))
        out[rows] = L.mean(axis=2)
    return out
