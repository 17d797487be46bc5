"""Frames for the GL passes, in numpy: the camera's projection, the light and shadow-atlas frames.

World: right-handed, +Y up. Camera: OpenCV axes (x right, y down, z forward), pixel centres at
integer coordinates; matrices are row-major here and written column-major to GL by
``resources.set_uniform``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def projection(fx, fy, cx, cy, w, h, near, far) -> np.ndarray:
    """OpenCV intrinsics to GL clip space; image row 0 at NDC y = -1 (framebuffer row 0)."""
    return np.array([
        [2 * fx / w, 0, 2 * (cx + 0.5) / w - 1, 0],
        [0, 2 * fy / h, 2 * (cy + 0.5) / h - 1, 0],
        [0, 0, (far + near) / (far - near), -2 * far * near / (far - near)],
        [0, 0, 1, 0]])


def light_basis(L: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (e1, e2) completing the unit light direction ``L`` to a right-handed frame:
    the axes of the light's orthographic shadow tile."""
    a = np.array([0.0, 1.0, 0.0]) if abs(L[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(a, L)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(L, e1)


def pole_values(img: np.ndarray) -> np.ndarray:
    """(2, 3) values at the +Y and -Y poles: ring means of the two edge rows extrapolated to
    polar angle 0 (m = f0 + c theta^2 with theta = 1/2 and 3/2 rows gives f0 = (9 m0 - m1) / 8)."""
    rows = img.astype(np.float64).mean(axis=1)
    if len(rows) < 4:
        return np.maximum(np.stack([rows[0], rows[-1]]), 0.0)
    top = (9 * rows[0] - rows[1]) / 8
    bottom = (9 * rows[-1] - rows[-2]) / 8
    return np.maximum(np.stack([top, bottom]), 0.0)


def indexed(pos: np.ndarray, nrm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangle soup to unique (position, normal) vertices and uint32 indices, so each vertex is
    shaded once (the per-vertex sky occlusion is the costly part of the object vertex shader)."""
    key = np.concatenate([pos, nrm], axis=1).astype(np.float32)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    return (np.ascontiguousarray(uniq[:, :3]), np.ascontiguousarray(uniq[:, 3:]),
            inv.reshape(-1).astype(np.uint32))


@dataclass(frozen=True)
class Atlas:
    """A near-square atlas of ``count`` square shadow tiles of ``tile`` texels, row-major."""

    cols: int
    rows: int
    count: int
    tile: int

    @property
    def size(self) -> tuple[int, int]:
        """Texture size in texels (1 x 1 for an empty atlas: the sampler still needs a texture)."""
        return (self.cols * self.tile, self.rows * self.tile) if self.count else (1, 1)

    def viewport(self, i: int) -> tuple[int, int, int, int]:
        return ((i % self.cols) * self.tile, (i // self.cols) * self.tile, self.tile, self.tile)

    def rect(self, i: int) -> list[float]:
        """Tile ``i`` in texture coordinates: (u0, v0, du, dv)."""
        return [(i % self.cols) / self.cols, (i // self.cols) / self.rows, 1.0 / self.cols, 1.0 / self.rows]


def atlas(n: int, tile: int) -> Atlas:
    cols = max(1, math.ceil(math.sqrt(n)))
    return Atlas(cols, max(1, math.ceil(n / cols)), n, tile)


@dataclass(frozen=True)
class Frame:
    """The camera and the objects' bounds, as every pass needs them (render pixels: supersampled)."""

    width: int
    height: int
    intrinsics: tuple[float, float, float, float]  # fx, fy, cx, cy in render pixels
    camera_to_world: np.ndarray  # (4, 4)
    centre: np.ndarray  # of the objects' bounding sphere (world)
    radius: float  # of that sphere (1 without objects)
    viewproj: np.ndarray  # (4, 4) world to clip

    @property
    def cam_pos(self) -> np.ndarray:
        return self.camera_to_world[:3, 3]

    @property
    def tile_half(self) -> float:
        """Half extent of every shadow tile (world units): the bounds with a margin."""
        return self.radius * 1.05 + 1e-3


def frame(camera, width: int, height: int, supersample: int, world_positions: list[np.ndarray]) -> Frame:
    """The frame of a ``camera`` (scene.Camera) rendering (width x height) x ``supersample`` pixels
    of objects whose world-space vertices are ``world_positions``; near and far planes hug them."""
    s = supersample
    W, H = width * s, height * s
    fx, fy, cx, cy = camera.intrinsics(width, height)
    fx, fy, cx, cy = fx * s, fy * s, (cx + 0.5) * s - 0.5, (cy + 0.5) * s - 0.5
    c2w = np.asarray(camera.camera_to_world, dtype=np.float64)
    cam_pos = c2w[:3, 3]
    if world_positions:
        allp = np.concatenate(world_positions)
        lo, hi = allp.min(axis=0), allp.max(axis=0)
        centre = (lo + hi) / 2
        radius = float(np.linalg.norm(allp - centre, axis=1).max()) + 1e-6
        dist = float(np.linalg.norm(centre - cam_pos))
        near = max(1e-3, min(0.05, (dist - radius) * 0.5))
        far = dist + radius * 2 + 1.0
    else:
        centre, radius, near, far = np.zeros(3), 1.0, 0.05, 100.0
    viewproj = projection(fx, fy, cx, cy, W, H, near, far) @ np.linalg.inv(c2w)
    return Frame(W, H, (fx, fy, cx, cy), c2w, centre, radius, viewproj)
