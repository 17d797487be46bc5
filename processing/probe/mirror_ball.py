"""The mirror ball at a finite distance: which direction each pixel of the ball reflects.

For each output direction we solve for the point on the sphere whose reflection of the real camera
ray leaves in that direction (the reflection law in the plane of the camera, the ball centre and
the direction), then project it through the camera intrinsics. Directions inside the blind cone
behind the ball (half-angle asin(1/D)) are masked. The orthographic formula (pixel at radius r
reflects 2 asin(r) from the view axis) is used only when the distance is unknown
(``distance: null``). Camera frame: OpenCV (x right, y down, z forward).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from processing.errors import InputError
from processing.probe.intrinsics import Intrinsics, pixel_ray, project
from processing.probe.remap import RemapTable, cached
from processing.sphere import equirect

if TYPE_CHECKING:
    from processing.probe.geometry import MirrorBall


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _outside_blind_cone(cos_a: np.ndarray, dist: float) -> np.ndarray:
    """False for directions within asin(1/D) of straight behind the ball: never reflected to the camera.

    ``cos_a``: cosine of the angle between each direction and the ball-to-camera direction.
    """
    return np.arccos(np.clip(cos_a, -1.0, 1.0)) < np.pi - np.arcsin(1.0 / dist)


def _ball_points(d: np.ndarray, c: np.ndarray, iters: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Sphere points (unit radius, centre c, camera at the origin) reflecting the camera ray to d."""
    dist = float(np.linalg.norm(c))
    a = -c / dist  # from the ball centre towards the camera
    cos_a = d @ a
    e = d - cos_a[..., None] * a
    sin_a = np.linalg.norm(e, axis=-1)
    # Where d is along a the normal is a itself; any perpendicular serves as e.
    perp = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    perp /= np.linalg.norm(perp)
    e = np.where(sin_a[..., None] > 1e-12, e / np.maximum(sin_a, 1e-12)[..., None], perp)
    theta_rim = np.arccos(1.0 / dist)  # 24 halvings of this bracket: under 1e-7 rad
    lo = np.zeros(d.shape[:-1])
    hi = np.full(d.shape[:-1], theta_rim)
    for _ in range(iters):
        th = 0.5 * (lo + hi)
        n = np.cos(th)[..., None] * a + np.sin(th)[..., None] * e
        w = _unit(dist * a - n)
        # Reflection law: the normal makes equal angles with the ray back to the camera and with d.
        pos = (n * d).sum(-1) - (n * w).sum(-1) > 0
        hi = np.where(pos, th, hi)
        lo = np.where(pos, lo, th)
    th = 0.5 * (lo + hi)
    n = np.cos(th)[..., None] * a + np.sin(th)[..., None] * e
    return c + n, _outside_blind_cone(cos_a, dist)


def ball_table(ball: MirrorBall, intr: Intrinsics | None, probe_to_world: np.ndarray, out_h: int,
               supersample: int = 2) -> RemapTable:
    """Remap table from equirect directions (world) to pixels of a mirror-ball image (cached).

    ``intr``: the probe camera's intrinsics; without them an on-axis ball of the given apparent
    radius and distance implies the focal length.
    """
    (cu, cv), rpx, dist = ball.center_px, ball.radius_px, ball.distance
    if dist is not None and intr is None:
        f = rpx / np.tan(np.arcsin(1.0 / float(dist)))
        intr = Intrinsics(f, f, cu, cv, 0, 0)
    rot = np.asarray(probe_to_world, dtype=np.float64)
    key = ("ball", ball, intr, rot.tobytes(), out_h, supersample)

    def build() -> RemapTable:
        hs = out_h * supersample
        d = equirect.directions(hs) @ rot  # world -> camera: R^T d for row vectors
        if dist is None:
            n = _unit(d + np.array([0.0, 0.0, -1.0]))
            valid = (d[..., 2] < 1.0 - 1e-9)
            mx, my = cu + rpx * n[..., 0], cv + rpx * n[..., 1]
        else:
            if not float(dist) > 1.0:
                raise InputError(f"ball distance must exceed 1 ball radius, got {dist}")
            ray = pixel_ray(cu, cv, intr)
            c = float(dist) * ray / np.linalg.norm(ray)
            if supersample > 1:
                # Solve the reflection on the output grid and interpolate the (smooth) sphere points
                # to the sub-samples: ss^2 times less root finding, exact projection and masking after.
                p0, _ = _ball_points(equirect.directions(out_h) @ rot, c)
                p = equirect.upsample_wrapped(p0, hs) - c
                p = c + p / np.linalg.norm(p, axis=-1, keepdims=True)
                valid = _outside_blind_cone(d @ (-c / np.linalg.norm(c)), float(dist))
            else:
                p, valid = _ball_points(d, c)
            mx, my = project(p, intr)
        return RemapTable(mx.astype(np.float32), my.astype(np.float32), valid, supersample)

    return cached(key, build)


def ball_pixel_directions(ball: MirrorBall, intr: Intrinsics, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward map: reflected directions (camera frame) of image points (u, v) on the ball, and hit mask."""
    cu, cv = ball.center_px
    if ball.distance is None:
        raise InputError("the forward map needs the ball's distance")
    dist = float(ball.distance)
    ray_c = np.array([(cu - intr.cx) / intr.fx, (cv - intr.cy) / intr.fy, 1.0])
    c = dist * ray_c / np.linalg.norm(ray_c)
    r = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, dtype=np.float64)], axis=-1)
    r /= np.linalg.norm(r, axis=-1, keepdims=True)
    b = r @ c
    disc = b * b - (c @ c - 1.0)
    hit = disc >= 0
    t = b - np.sqrt(np.maximum(disc, 0.0))
    n = t[..., None] * r - c
    return r - 2.0 * (r * n).sum(-1, keepdims=True) * n, hit


def _triangle_solid_angle(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    # Van Oosterom & Strackee (1983): tan(omega / 2) = a.(b x c) / (1 + a.b + b.c + c.a)
    num = np.abs(np.einsum("...i,...i->...", a, np.cross(b, c)))
    den = 1.0 + (a * b).sum(-1) + (b * c).sum(-1) + (c * a).sum(-1)
    return 2.0 * np.arctan2(num, den)


def ball_pixel_solid_angles(ball: MirrorBall, intr: Intrinsics) -> np.ndarray:
    """Solid angle (sr) of the environment each pixel of a mirror-ball image sees, (H, W).

    Exact for the finite-distance geometry: the pixel's four corners are reflected off the sphere
    and the spherical quadrilateral they span is measured. Pixels not wholly on the ball get 0, so
    the sum is the solid angle the image actually covers (4 pi less the blind cone and the thin
    rim that only partial pixels see).
    """
    if ball.distance is None:
        raise InputError("per-pixel solid angles need the ball's distance")
    uu, vv = np.meshgrid(np.arange(intr.width + 1) - 0.5, np.arange(intr.height + 1) - 0.5)
    d, hit = ball_pixel_directions(ball, intr, uu, vv)
    a, b, c, e = d[:-1, :-1], d[:-1, 1:], d[1:, 1:], d[1:, :-1]
    sa = _triangle_solid_angle(a, b, c) + _triangle_solid_angle(a, c, e)
    full = hit[:-1, :-1] & hit[:-1, 1:] & hit[1:, 1:] & hit[1:, :-1]
    return np.where(full, sa, 0.0)
