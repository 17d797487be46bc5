"""Cube maps in the OpenGL face convention, and conversions to and from equirect maps.

Faces are stored as an array (6, N, N, 3) in the order +X, -X, +Y, -Y, +Z, -Z (GL_TEXTURE_CUBE_MAP_
POSITIVE_X + i). Texel (row i, column j) of a face has face coordinates s = (2 j + 1) / N - 1 and
t = (2 i + 1) / N - 1, and looks along the world direction (normalised):

    +X: ( 1, -t, -s)    -X: (-1, -t,  s)    +Y: ( s,  1,  t)
    -Y: ( s, -1, -t)    +Z: ( s, -t,  1)    -Z: (-s, -t, -1)

which is the major-axis table of the OpenGL specification with row 0 uploaded first, so the array
can be handed to glTexImage2D face by face. World axes are those of docs/conventions.md.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from processing.errors import InputError
from processing.sphere import equirect

FACES = ("+X", "-X", "+Y", "-Y", "+Z", "-Z")


def _face_dir(face: int, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    one = np.ones_like(s)
    x, y, z = {
        0: (one, -t, -s),
        1: (-one, -t, s),
        2: (s, one, t),
        3: (s, -one, -t),
        4: (s, -t, one),
        5: (-s, -t, -one),
    }[face]
    d = np.stack([x, y, z], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


@lru_cache(maxsize=8)
def directions(n: int, supersample: int = 1) -> np.ndarray:
    """Unit directions (6, N*ss, N*ss, 3) of texel (sub-)centres."""
    m = n * supersample
    c = (2.0 * np.arange(m) + 1.0) / m - 1.0
    s, t = np.meshgrid(c, c)
    d = np.stack([_face_dir(f, s, t) for f in range(6)])
    d.setflags(write=False)
    return d


@lru_cache(maxsize=8)
def texel_solid_angle(n: int) -> np.ndarray:
    """Exact solid angle (N, N) of each texel of one face (the same for every face); 6 faces sum to 4 pi."""
    e = np.linspace(-1.0, 1.0, n + 1)

    def corner(x, y):  # solid angle of the rectangle [0, x] x [0, y] on the plane at distance 1
        return np.arctan2(x * y, np.sqrt(x * x + y * y + 1.0))

    x0, y0 = np.meshgrid(e[:-1], e[:-1])
    x1, y1 = np.meshgrid(e[1:], e[1:])
    sa = corner(x1, y1) - corner(x0, y1) - corner(x1, y0) + corner(x0, y0)
    sa.setflags(write=False)
    return sa


def face_and_coords(d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For directions (..., 3): face index and face coordinates (s, t) in [-1, 1]."""
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    ax, ay, az = np.abs(x), np.abs(y), np.abs(z)
    face = np.where((ax >= ay) & (ax >= az), np.where(x >= 0, 0, 1),
                    np.where(ay >= az, np.where(y >= 0, 2, 3), np.where(z >= 0, 4, 5)))
    ma = np.maximum(np.maximum(ax, ay), az)
    ma = np.where(ma > 0, ma, 1.0)
    # Invert the table in the module docstring.
    s = np.select([face == 0, face == 1, face == 2, face == 3, face == 4], [-z, z, x, x, x], -x) / ma
    t = np.select([face == 0, face == 1, face == 2, face == 3, face == 4], [-y, -y, z, -z, -y], -y) / ma
    return face, s, t


def from_equirect(img: np.ndarray, n: int, supersample: int = 2) -> np.ndarray:
    """Cube faces (6, N, N, C) from an equirect map: each texel the mean of ss x ss sub-samples."""
    h = img.shape[0]
    equirect.check_shape(h, img.shape[1])
    if n < 1:
        raise InputError(f"cube face size must be positive, got {n}")
    d = directions(n, supersample)
    v = equirect.sample(img.astype(np.float64), d.reshape(-1, 3)).reshape(6, n * supersample, n * supersample, -1)
    if supersample > 1:
        # Texel means weighted by sub-sample solid angle (sub-texels are not equal in area).
        w = texel_solid_angle(n * supersample)[None, ..., None]
        num = (v * w).reshape(6, n, supersample, n, supersample, -1).sum(axis=(2, 4))
        den = w.reshape(1, n, supersample, n, supersample, 1).sum(axis=(2, 4))
        v = num / den
    return v.astype(np.float32)


def sample(cube: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Bilinear lookup of cube faces at directions (..., 3), clamped at face edges."""
    n = cube.shape[1]
    face, s, t = face_and_coords(np.asarray(d, dtype=np.float64))
    x = np.clip((s + 1.0) * 0.5 * n - 0.5, 0.0, n - 1.0)
    y = np.clip((t + 1.0) * 0.5 * n - 0.5, 0.0, n - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), n - 1)
    y0 = np.minimum(np.floor(y).astype(np.int64), n - 1)
    x1, y1 = np.minimum(x0 + 1, n - 1), np.minimum(y0 + 1, n - 1)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    c = cube.astype(np.float64)
    a = c[face, y0, x0] * (1 - fx) + c[face, y0, x1] * fx
    b = c[face, y1, x0] * (1 - fx) + c[face, y1, x1] * fx
    return a * (1 - fy) + b * fy


def to_equirect(cube: np.ndarray, h: int) -> np.ndarray:
    """Equirect map (h, 2h, C) from cube faces by bilinear lookup (for maps not coarser than the cube)."""
    if cube.ndim != 4 or cube.shape[0] != 6 or cube.shape[1] != cube.shape[2]:
        raise InputError(f"cube faces must be 6 x N x N x C, got {cube.shape}")
    return sample(cube, equirect.directions(h)).astype(np.float32)
