"""What a probe camera sees: a chrome ball at a finite distance (real ray reflection), or a fisheye.

Deliberately independent of ``processing`` (it is the reference the unwrap is tested against): the
rays are traced here from first principles, nothing is shared with any unwrap code.

Frames: camera rays are in the OpenCV camera frame (x right, y down, z forward) and turned into the
world by ``probe_to_world`` (3x3 rotation, world_vector = probe_to_world @ camera_vector).
Output images are radiance (H, W, 3) float32, each pixel the mean over its sub-samples.
"""
from __future__ import annotations

import math

import numpy as np

from processing.errors import InputError
from sim.camera_model import Intrinsics, pixel_chunks, subpixel_offsets
from sim.world import World

_IDENTITY = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))  # a tuple: a default nobody can modify


def _check_rotation(r: np.ndarray) -> np.ndarray:
    r = np.asarray(r, dtype=np.float64)
    if r.shape != (3, 3) or not np.isfinite(r).all() or np.abs(r @ r.T - np.eye(3)).max() > 1e-6 \
            or np.linalg.det(r) < 0:
        raise InputError("probe_to_world must be a 3x3 rotation (orthonormal, det +1)")
    return r


def _reflectivity(rho) -> np.ndarray:
    a = np.broadcast_to(np.asarray(rho, dtype=np.float64), (3,)).copy()
    if not np.isfinite(a).all() or np.any(a < 0) or np.any(a > 1):
        raise InputError(f"ball reflectivity must be in [0, 1] per channel, got {a.tolist()}")
    return a


# --------------------------------------------------------------------------- mirror ball
def mirror_ball_rays(intr: Intrinsics, u: np.ndarray, v: np.ndarray, center: np.ndarray,
                     radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Directions seen (camera frame, unit, (..., 3)) through image points (u, v) and the hit mask.

    A ray that meets the ball (centre ``center`` in camera coordinates, ``radius`` in the same
    length unit) is reflected about the surface normal at the first intersection; a ray that misses
    sees the world along itself.
    """
    c = np.asarray(center, dtype=np.float64)
    if not float(c @ c) > radius * radius:
        raise InputError("the camera must be outside the ball (|center| > radius)")
    d = intr.rays(u, v)
    b = d @ c
    disc = b * b - (float(c @ c) - radius * radius)
    hit = (disc >= 0.0) & (b > 0.0)
    t = b - np.sqrt(np.maximum(disc, 0.0))  # nearest root: the camera is outside the sphere
    n = (t[..., None] * d - c) / radius
    r = d - 2.0 * np.sum(d * n, axis=-1, keepdims=True) * n
    r /= np.linalg.norm(r, axis=-1, keepdims=True)
    return np.where(hit[..., None], r, d), hit


def render_mirror_ball(world: World, intr: Intrinsics, center, radius: float = 1.0,
                       probe_to_world=_IDENTITY, supersample: int = 3, jitter: bool = False,
                       seed: int = 0, reflectivity=1.0) -> np.ndarray:
    """Radiance image (H, W, 3) float32 of a mirror ball seen by a pinhole camera.

    supersample: n x n sub-samples per pixel (regular, or stratified-jittered with ``seed``).
    reflectivity: scalar or RGB in [0, 1] scaling reflected radiance (1.0 = ideal mirror; real
    chrome is ~0.6-0.9 and slightly coloured).
    """
    rot = _check_rotation(probe_to_world)
    rho = _reflectivity(reflectivity)
    offs = subpixel_offsets(supersample, jitter, seed)
    out = np.empty((intr.height, intr.width, 3), dtype=np.float32)
    for rows, u, v in pixel_chunks(intr.width, intr.height, offs):
        dirs, hit = mirror_ball_rays(intr, u, v, center, radius)
        L = world.radiance(dirs @ rot.T)
        L = np.where(hit[..., None], L * rho, L)
        out[rows] = L.mean(axis=2)
    return out


def mirror_ball_geometry(intr: Intrinsics, center, radius: float = 1.0) -> dict:
    """The take manifest's probe record for a ball seen by ``intr``.

    center_px: projection of the ball's centre. radius_px: f tan(asin(radius / |center|)) with
    f = sqrt(fx fy): exact for an on-axis ball (its outline is then a circle); off-axis it is the
    radius the ball would have if the camera turned to face it. distance: |center| / radius (ball
    radii). ellipse: the exact outline (a conic) as centre, semi-axes (major, minor) and the major
    axis angle in degrees from +u towards +v; null if the outline is not an ellipse.
    """
    c = np.asarray(center, dtype=np.float64)
    dist = float(np.linalg.norm(c))
    if not dist > radius > 0:
        raise InputError("ball radius must be positive and the camera outside the ball")
    if c[2] <= 0:
        raise InputError("the ball centre must be in front of the camera (z > 0)")
    f = math.sqrt(intr.fx * intr.fy)
    ctr = [float(intr.fx * c[0] / c[2] + intr.cx), float(intr.fy * c[1] / c[2] + intr.cy)]
    rec = {"type": "mirror_ball", "center_px": ctr,
           "radius_px": float(f * math.tan(math.asin(radius / dist))), "distance": dist / radius,
           "ellipse": ball_outline(intr, c, radius)}
    return rec


def ball_outline(intr: Intrinsics, center: np.ndarray, radius: float) -> dict | None:
    """Exact image outline of the ball: the tangent cone X.X (|C|^2 - r^2) = (X.C)^2 cut by the image."""
    c = np.asarray(center, dtype=np.float64)
    q = np.outer(c, c) - (float(c @ c) - radius * radius) * np.eye(3)  # >= 0 inside the cone
    kinv = np.linalg.inv(intr.K)
    a = kinv.T @ q @ kinv
    m, lin = a[:2, :2], a[:2, 2]
    ev, evec = np.linalg.eigh(m)
    if not (ev[1] < 0 and ev[0] < 0):  # both negative: a bounded region (an ellipse)
        return None
    x0 = np.linalg.solve(m, -lin)
    f0 = float(x0 @ lin + a[2, 2])  # conic value at the centre (> 0: inside)
    if f0 <= 0:
        return None
    axes = np.sqrt(f0 / -ev)  # ev[0] most negative -> smallest axis
    major = evec[:, 1]
    return {"center_px": x0.tolist(), "semi_axes_px": [float(axes[1]), float(axes[0])],
            "angle_deg": float(math.degrees(math.atan2(major[1], major[0])) % 180.0)}


# --------------------------------------------------------------------------- fisheye
def fisheye_rays(u: np.ndarray, v: np.ndarray, focal_px: float, center_px, fov_deg: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Equidistant fisheye (r = f theta): camera-frame unit directions (..., 3) and the in-fov mask."""
    dx = np.asarray(u, dtype=np.float64) - center_px[0]
    dy = np.asarray(v, dtype=np.float64) - center_px[1]
    rho = np.hypot(dx, dy)
    theta = rho / focal_px
    s = np.sin(theta) / np.where(rho > 0, rho, 1.0)
    d = np.stack([s * dx, s * dy, np.cos(theta)], axis=-1)
    return d, theta <= math.radians(fov_deg) / 2.0


def render_fisheye(world: World, width: int, height: int, focal_px: float, center_px, fov_deg: float,
                   probe_to_world=_IDENTITY, supersample: int = 3, jitter: bool = False,
                   seed: int = 0) -> np.ndarray:
    """Radiance image (H, W, 3) float32 through an equidistant fisheye; outside the fov is black."""
    if not 0 < fov_deg <= 360:
        raise InputError(f"fisheye fov must be in (0, 360] degrees, got {fov_deg}")
    if not focal_px > 0:
        raise InputError(f"fisheye focal length must be positive (pixels per radian), got {focal_px}")
    rot = _check_rotation(probe_to_world)
    offs = subpixel_offsets(supersample, jitter, seed)
    out = np.empty((height, width, 3), dtype=np.float32)
    for rows, u, v in pixel_chunks(width, height, offs):
        d, ok = fisheye_rays(u, v, focal_px, center_px, fov_deg)
        L = np.where(ok[..., None], world.radiance(d @ rot.T), 0.0)
        out[rows] = L.mean(axis=2)
    return out


def fisheye_geometry(focal_px: float, center_px, fov_deg: float) -> dict:
    """The take manifest's probe record for an equidistant fisheye."""
    return {"type": "fisheye", "model": "equidistant", "center_px": [float(center_px[0]), float(center_px[1])],
            "focal_px": float(focal_px), "fov_deg": float(fov_deg)}
