"""The geometry of a ball's outline: the cone of rays from the camera's centre that graze the
sphere, with its axis towards the ball's centre and its half-angle alpha (sin alpha = radius /
distance), and the projections between those rays and pixels for either camera model. Shared by
the outline's fit (``ball``) and the rim's locator (``ball_silhouette``)."""
from __future__ import annotations

import numpy as np

from rig.calibration import kannala_brandt
from rig.calibration.intrinsics import normalised_points, project_board


def project(dirs: np.ndarray, K: np.ndarray, dist: np.ndarray, model: str) -> np.ndarray:
    """Pixels (N, 2) of camera-frame directions or points (N, 3) (``intrinsics.project_board`` with
    the camera's own frame)."""
    return project_board(dirs, np.zeros(3), np.zeros(3), K, dist, model)


def rays(points_px: np.ndarray, K, dist, model) -> np.ndarray:
    """Unit camera-frame rays (N, 3) of pixels (lens distortion removed; a fisheye's through
    ``kannala_brandt``, as ``project`` projects them)."""
    if model == "fisheye":
        return kannala_brandt.rays(points_px, np.asarray(K, float), dist)
    xy = normalised_points(points_px, model, K, dist)
    d = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors that complete the unit axis ``a`` to a right-handed frame."""
    h = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(a, h)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(a, e1)


def outline_dirs(a: np.ndarray, alpha, phi: np.ndarray) -> np.ndarray:
    """The cone's rays (N, 3) at angles ``phi`` about its axis ``a``, at half-angle ``alpha`` (one
    for all, or one per angle)."""
    e1, e2 = basis(a)
    alpha = np.asarray(alpha, np.float64)[..., None]
    return np.cos(alpha) * a + np.sin(alpha) * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
