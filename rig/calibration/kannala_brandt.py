"""The fisheye lens model of ``cv2.fisheye`` evaluated from the angle off the axis, and board poses
solved through it.

Kannala & Brandt ("A generic camera model and calibration method for conventional, wide-angle, and
fish-eye lenses", IEEE TPAMI 2006): theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 +
k4 theta^8), u = fx theta_d cos(phi) + cx, v = fy theta_d sin(phi) + cy.

``cv2.fisheye`` finds theta as atan(r) of the pinhole coordinates (x/z, y/z): a point 90 degrees or
more off the axis lands on the wrong side of the image, and a pixel there undistorts to the wrong
side. A probe fisheye sees 180 degrees and more, and a board held beside it crosses 90 degrees.
Here theta = atan2(hypot(x, y), z), so every direction has its pixel, and pixels go back to unit
rays, not to a plane.

A board's pose (``board_pose``) starts from IPPE (Collins & Bartoli, "Infinitesimal plane-based
pose estimation", IJCV 2014) in a virtual pinhole camera turned to look at the board's corners,
where the board subtends well under 180 degrees whatever the lens, and is then refined by
Levenberg-Marquardt on the corners' pixel residuals (so each corner counts by its pixel error,
not by its error on a tangent plane, which grows without bound towards 90 degrees).
"""
from __future__ import annotations

import math

import numpy as np

from processing.probe.geometry import kannala_brandt_theta_d


def _terms(D) -> list[float]:
    """k1..k4 (missing ones 0)."""
    return [float(v) for v in (list(np.ravel(D)) + [0.0] * 4)[:4]]


def _normalised(pixels: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distorted normalised coordinates (x, y) of pixels: K undone, skew included."""
    px = np.asarray(pixels, np.float64).reshape(-1, 2)
    y = (px[:, 1] - K[1, 2]) / K[1, 1]
    return (px[:, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0], y


def theta_d(theta: np.ndarray, D) -> np.ndarray:
    """The distorted angle (radians) of angles ``theta`` off the axis (D: k1..k4, shorter padded)."""
    return kannala_brandt_theta_d(theta, _terms(D))


def project(points: np.ndarray, K: np.ndarray, D) -> np.ndarray:
    """Pixels (N, 2) of camera-frame points or directions (N, 3), at any angle off the axis."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    rxy = np.hypot(p[:, 0], p[:, 1])
    th = np.arctan2(rxy, p[:, 2])
    # on the axis the direction about it does not matter; theta_d / r tends to 1 / z there
    scale = np.where(rxy > 1e-15, theta_d(th, D) / np.maximum(rxy, 1e-300), 1.0 / np.maximum(np.abs(p[:, 2]), 1e-300))
    x, y = p[:, 0] * scale, p[:, 1] * scale
    return np.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]], axis=1)


def angles(pixels: np.ndarray, K: np.ndarray, D, iters: int = 30) -> np.ndarray:
    """The angle off the axis (radians) of each pixel: theta_d inverted by Newton's method, where
    the model still rises; a pixel beyond the image of that last rising angle gets that angle."""
    x, y = _normalised(pixels, K)
    k = _terms(D)
    top = _last_rising(k)
    td = np.minimum(np.hypot(x, y), theta_d(np.array(top), k))
    th = np.minimum(td, top)
    for _ in range(iters):
        t2 = th * th
        f = theta_d(th, k) - td
        df = 1.0 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))
        step = np.where(df > 1e-6, f / np.where(df > 1e-6, df, 1.0), 0.0)
        th = np.clip(th - step, 0.0, top)
        if np.max(np.abs(step)) < 1e-14:
            break
    return th


def _last_rising(k, limit: float = math.pi * 1.5, n: int = 4097) -> float:
    """The largest angle (radians, up to ``limit``) up to which theta_d still rises: past it the
    model folds back, and a pixel beyond its image has no angle."""
    t = np.linspace(0.0, limit, n)
    rising = np.diff(theta_d(t, k)) > 0
    return float(t[-1]) if rising.all() else float(t[int(np.argmin(rising))])


def rays(pixels: np.ndarray, K: np.ndarray, D) -> np.ndarray:
    """Unit camera-frame rays (N, 3) of pixels, at any angle off the axis."""
    x, y = _normalised(pixels, K)
    r = np.hypot(x, y)
    th = angles(pixels, K, D)
    s = np.where(r > 1e-15, np.sin(th) / np.maximum(r, 1e-300), 1.0)
    return np.stack([x * s, y * s, np.cos(th)], axis=1)


def reproject(obj: np.ndarray, rv, tv, K: np.ndarray, D) -> np.ndarray:
    """Pixels (N, 2) of board points ``obj`` (N, 3) with the board-to-camera pose (rv, tv)."""
    import cv2

    R = cv2.Rodrigues(np.ravel(np.asarray(rv, np.float64)).reshape(3, 1))[0]
    return project(np.asarray(obj, np.float64).reshape(-1, 3) @ R.T + np.ravel(tv), K, D)


def _facing(r: np.ndarray) -> np.ndarray:
    """A rotation whose third row is the unit vector ``r``: camera vectors to a frame looking along r."""
    z = r / np.linalg.norm(r)
    a = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def board_poses(obj: np.ndarray, pixels: np.ndarray, K: np.ndarray, D) -> list[tuple[np.ndarray, np.ndarray]]:
    """The board-to-camera poses (rotation vector, translation) that fit a planar board's corners:
    both IPPE solutions (a small or distant board is nearly ambiguous), each refined in pixels.
    Poses with the board behind the camera are left out; the list may be empty."""
    import cv2
    from scipy.optimize import least_squares

    obj = np.asarray(obj, np.float64).reshape(-1, 3)
    px = np.asarray(pixels, np.float64).reshape(-1, 2)
    m = rays(px, K, D)
    V = _facing(m.sum(axis=0))
    q = m @ V.T
    if not (q[:, 2] > 0.05).all():  # the board spans nearly a half-space: no pinhole sees it whole
        return []
    try:
        n, rvs, tvs, _ = cv2.solvePnPGeneric(obj, q[:, :2] / q[:, 2:], np.eye(3), None, flags=cv2.SOLVEPNP_IPPE)
    except cv2.error:
        return []
    out = []
    for rv0, tv0 in zip(list(rvs)[:n], list(tvs)[:n]):
        if not (np.isfinite(rv0).all() and np.isfinite(tv0).all()):  # a degenerate board: no start
            continue
        Rv, _ = cv2.Rodrigues(rv0)
        R = V.T @ Rv
        t = V.T @ np.ravel(tv0)
        x0 = np.concatenate([cv2.Rodrigues(R)[0].ravel(), t])

        def residuals(x):
            return (reproject(obj, x[:3], x[3:], K, D) - px).ravel()

        sol = least_squares(residuals, x0, method="lm", xtol=1e-12, ftol=1e-12, max_nfev=200)
        rv, tv = sol.x[:3], sol.x[3:]
        pts = obj @ cv2.Rodrigues(rv.reshape(3, 1))[0].T + tv
        if np.all(np.isfinite(sol.x)) and np.einsum("ij,ij->i", pts, m).min() > 0:  # every corner in front along its ray
            out.append((rv, tv))
    return out
