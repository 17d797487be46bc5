"""Rotations of equirect maps: turning an external HDRI so its forward is lightrig's -Z.

``rotate_map(img, R)`` gives out(d) = in(R^T d): what the input shows in direction d appears in
direction R d. A turn about +Y by a whole number of columns is an exact column shift; any other
rotation is sampled bilinearly on a 2 x 2 supersampled grid and area-averaged back, so the map's
integral (its irradiance) is kept to the interpolation's accuracy.
"""
from __future__ import annotations

import math

import numpy as np

from processing.sphere import equirect


def euler_deg(rx: float, ry: float, rz: float) -> np.ndarray:
    """R = Rz @ Ry @ Rx (about world X first, then Y, then Z; right-handed), angles in degrees."""
    x, y, z = (math.radians(a) for a in (rx, ry, rz))
    cx, sx, cy, sy, cz, sz = math.cos(x), math.sin(x), math.cos(y), math.sin(y), math.cos(z), math.sin(z)
    r_x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    r_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    r_z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return r_z @ r_y @ r_x


def _yaw_columns(rotation: np.ndarray, w: int) -> int | None:
    """The column shift that is ``rotation``, when it is a turn about +Y by whole columns."""
    r = np.asarray(rotation, dtype=np.float64)
    if abs(r[1, 1] - 1.0) > 1e-12 or np.abs(r[1, [0, 2]]).max() > 1e-12 or np.abs(r[[0, 2], 1]).max() > 1e-12:
        return None
    yaw = math.atan2(r[0, 2], r[0, 0])  # about +Y: x' = cos x + sin z
    cols = yaw / (2 * math.pi) * w
    k = round(cols)
    return k if abs(cols - k) < 1e-6 else None


def rotate_map(img: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """The equirect map ``img`` (H, 2H, C) rotated by the 3 x 3 ``rotation`` (float32)."""
    h, w = img.shape[:2]
    k = _yaw_columns(rotation, w)
    if k is not None:
        # u grows towards +X (u = 0.5 + atan2(x, -z) / 2pi); turning by +yaw about +Y moves a
        # feature from azimuth a to a - yaw, i.e. |k| columns towards lower u.
        return np.roll(np.asarray(img, dtype=np.float32), -k, axis=1)
    fine = equirect.directions(2 * h) @ np.asarray(rotation, dtype=np.float64)  # rows: R^T d
    return equirect.resample_area(equirect.sample(np.asarray(img, np.float32), fine).astype(np.float32), h)
