"""Synthetic calibration views with exact ground truth: ChArUco boards, the ball with its marker.

Every view is ray traced: each pixel's sub-sample rays (S x S per pixel, box-filtered, so edges are
anti-aliased exactly) are intersected with the board plane, the marker plate and the mirror ball;
mirror reflections are traced once more (to the marker plate, else the environment of
``sim.world``). Radiance then passes a slight optical blur and ``sim.sensor.SensorModel`` (shot and
read noise, response, 8-bit codes).

Cameras (OpenCV frame: x right, y down, z forward; pixel (row i, column j) centred at (u, v) = (j, i)):

- ``PinholeCamera``: Brown-Conrady distortion (k1, k2, p1, p2, k3) in OpenCV's order. Its forward
  projection is written here from the model's equations and inverted by Newton's method for the
  rays, so the truth does not depend on the OpenCV code under test.
- ``FisheyeCamera``: equidistant, r = f theta (any field of view).

Textures come from OpenCV's own board and marker images (``CharucoBoard.generateImage`` with an
integer number of pixels per square, ``generateImageMarker``), looked up at the exact plane
coordinates of each sub-sample.

A calibration set on disk (``write_calibration_set``)::

    DIR/calibration_set.json     board, probe type, view lists (the wizard's input)
    DIR/truth.json               ground truth: intrinsics, per-view poses, ball, probe-to-scene, response
    DIR/scene_intrinsics/NNN.png DIR/probe_intrinsics/NNN.png DIR/ball/NNN.png
    DIR/shared/scene_NNN.png + DIR/shared/probe_NNN.png     DIR/response/NNN.png
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from processing.errors import InputError
from sim.camera_model import subpixel_offsets
from sim.sensor import Response, SensorModel
from sim.world import World

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------------- cameras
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


@dataclass
class Plane:
    """A textured rectangle: plane frame -> camera (R, t); texture pixel (col, row) =
    (X * s + c0, Y * sy + r0) for plane coordinates (X, Y) in metres; reflectance per texel."""

    R: np.ndarray
    t: np.ndarray
    albedo: np.ndarray  # (rows, cols) float32 reflectance
    scale: tuple[float, float]  # texels per metre along X and Y (sy may be negative)
    offset: tuple[float, float]
    illum: float  # radiance of a reflectance-1 texel

    def intersect(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ray parameter s (inf where missed) and radiance (..., 3) of rays o + s d."""
        n = self.R[:, 2]
        den = d @ n
        safe = np.where(np.abs(den) > 1e-12, den, 1e-12)
        s = ((self.t - o) @ n) / safe
        p = o + s[..., None] * d - self.t
        X, Y = p @ self.R[:, 0], p @ self.R[:, 1]
        col = X * self.scale[0] + self.offset[0]
        row = Y * self.scale[1] + self.offset[1]
        rows, cols = self.albedo.shape
        hit = (s > 1e-9) & (np.abs(den) > 1e-12) & (col >= 0) & (col < cols) & (row >= 0) & (row < rows)
        ci = np.clip(col, 0, cols - 1).astype(np.int64)
        ri = np.clip(row, 0, rows - 1).astype(np.int64)
        rad = self.albedo[ri, ci] * self.illum
        return np.where(hit, s, np.inf), np.repeat(rad[..., None], 3, axis=-1)


@dataclass
class Ball:
    center: np.ndarray
    radius: float
    reflectivity: float = 0.8


BLACK, WHITE = 0.04, 0.85  # printed reflectances


def board_plane(spec, R: np.ndarray, t: np.ndarray, illum: float, px_per_square: int = 48) -> Plane:
    """The ChArUco board (frame: origin at the outer top-left corner, x across, y down, z into the board)."""
    tex = spec.texture(px_per_square).astype(np.float32) / 255.0
    albedo = BLACK + (WHITE - BLACK) * tex
    s = px_per_square / spec.square_length_m
    return Plane(np.asarray(R, float), np.asarray(t, float), albedo, (s, s), (0.0, 0.0), illum)


def marker_plane(spec, R: np.ndarray, t: np.ndarray, illum: float, px_per_bit: int = 16) -> Plane:
    """The ball marker on a white plate (frame: centre of the marker, x right, y up, z out of the face)."""
    import cv2

    d = spec.aruco_dictionary()
    bits = int(d.markerSize) + 2
    side = bits * px_per_bit
    mk = cv2.aruco.generateImageMarker(d, spec.ball_marker.id, side, borderBits=1).astype(np.float32) / 255.0
    pad = int(round(0.35 * side))
    tex = np.ones((side + 2 * pad, side + 2 * pad), np.float32)
    tex[pad:pad + side, pad:pad + side] = mk
    L = spec.ball_marker.length_m
    s = side / L
    albedo = BLACK + (WHITE - BLACK) * tex
    # column = (X + L/2) s + pad, row = (L/2 - Y) s + pad: the marker's y axis points up the image
    return Plane(np.asarray(R, float), np.asarray(t, float), albedo, (s, -s), (L / 2 * s + pad, L / 2 * s + pad), illum)


# ----------------------------------------------------------------------------------- rendering
_RAYS: dict = {}


def _camera_rays(cam, supersample: int) -> np.ndarray:
    """(H, W, S*S, 3) float32 unit rays of every sub-sample, cached for the last two cameras."""
    key = (cam, supersample)
    if key not in _RAYS:
        offs = subpixel_offsets(supersample)
        j = np.arange(cam.width, dtype=np.float64)
        i = np.arange(cam.height, dtype=np.float64)
        u = j[None, :, None] + offs[None, None, :, 0]
        v = i[:, None, None] + offs[None, None, :, 1]
        u, v = np.broadcast_arrays(u, v)
        if len(_RAYS) >= 2:  # a scene and a probe camera; more would only hold memory
            _RAYS.pop(next(iter(_RAYS)))
        _RAYS[key] = cam.rays(u, v).astype(np.float32)
    return _RAYS[key]


def _background(d: np.ndarray) -> np.ndarray:
    # A dim, smooth room: enough texture that nothing is uniform, no structure a detector could lock on.
    b = 0.25 + 0.08 * np.sin(3.0 * d[..., 0]) * np.cos(2.0 * d[..., 1]) + 0.05 * d[..., 1]
    return np.repeat(b[..., None], 3, axis=-1)


def render_radiance(cam, planes: list[Plane], ball: Ball | None = None, world: World | None = None,
                    env_rotation: np.ndarray | None = None, supersample: int = 3, blur_px: float = 0.4) -> np.ndarray:
    """Radiance image (H, W, 3) float32 of planes and an optional mirror ball, box-filtered over
    S x S sub-samples, then a Gaussian optical blur of ``blur_px`` (sigma, pixels)."""
    import cv2

    rays = _camera_rays(cam, supersample)
    rot = np.eye(3) if env_rotation is None else np.asarray(env_rotation, float)

    def env(d):
        return world.radiance(d @ rot.T) if world is not None else _background(d)

    out = np.empty((cam.height, cam.width, 3), np.float32)
    rows_per = max(1, (1 << 19) // (cam.width * supersample * supersample))
    origin = np.zeros(3)
    for r0 in range(0, cam.height, rows_per):
        d = rays[r0:r0 + rows_per].astype(np.float64)
        best = np.full(d.shape[:-1], np.inf)
        L = np.zeros(d.shape, np.float64)
        for pl in planes:
            s, rad = pl.intersect(origin, d)
            nearer = s < best
            best = np.where(nearer, s, best)
            L = np.where(nearer[..., None], rad, L)
        if ball is not None:
            c, r = ball.center, ball.radius
            b = d @ c
            disc = b * b - (c @ c - r * r)
            tb = np.where((disc >= 0) & (b > 0), b - np.sqrt(np.maximum(disc, 0.0)), np.inf)
            hit = tb < best
            if hit.any():
                dh, th = d[hit], tb[hit]
                p = th[:, None] * dh
                n = (p - c) / r
                refl = dh - 2.0 * np.sum(dh * n, axis=-1, keepdims=True) * n
                Lr = np.zeros(refl.shape)
                sr = np.full(len(dh), np.inf)
                for pl in planes:
                    s, rad = pl.intersect(p, refl)
                    nearer = s < sr
                    sr = np.where(nearer, s, sr)
                    Lr = np.where(nearer[:, None], rad, Lr)
                miss = ~np.isfinite(sr)
                if miss.any():
                    Lr[miss] = env(refl[miss])
                L[hit] = ball.reflectivity * Lr
                best = np.where(hit, tb, best)
        miss = ~np.isfinite(best)
        if miss.any():
            L[miss] = env(d[miss])
        if isinstance(cam, FisheyeCamera):
            L = np.where(cam.in_fov(d)[..., None], L, 0.0)
        out[r0:r0 + rows_per] = L.mean(axis=2)
    if blur_px > 0:
        out = cv2.GaussianBlur(out, (0, 0), blur_px)
    return out


def default_sensor() -> SensorModel:
    return SensorModel(k_electrons=5.0e4, full_well_e=20000.0, read_noise_e=3.0, qe=(0.9, 1.0, 0.8), bit_depth=8,
                       response=Response("filmic", 2.2, 1.3))


def auto_exposure_us(sensor: SensorModel, radiance: np.ndarray, target: float = 0.7, pct: float = 99.5) -> int:
    """Integer microseconds putting the image's ``pct`` percentile radiance at ``target`` of the well."""
    ref = float(np.percentile(radiance[..., 1], pct))
    ref = max(ref, 1e-6)
    return max(10, int(round(target * sensor.full_well_e / (ref * sensor.k_electrons * max(sensor.qe)) * 1e6)))


# ----------------------------------------------------------------------------------- the set
@dataclass(frozen=True)
class CalibrationScene:
    """The simulated rig: cameras, probe-to-scene pose, ball, and the view counts."""

    scene_cam: PinholeCamera
    probe_cam: PinholeCamera | FisheyeCamera
    probe_to_scene: np.ndarray
    probe_position_m: np.ndarray  # probe camera centre in the scene camera frame
    ball: Ball | None
    n_scene: int = 16
    n_probe: int = 16
    n_shared: int = 8
    n_ball: int = 3
    n_response: int = 7
    supersample: int = 3

    @property
    def probe_type(self) -> str:
        return "fisheye" if isinstance(self.probe_cam, FisheyeCamera) else "mirror_ball"


def default_scene(rng: np.random.Generator, probe: str = "mirror_ball", scale: float = 1.0,
                  counts: dict | None = None) -> CalibrationScene:
    """A plausible rig with seeded variations. ``scale`` shrinks the images (for fast tests)."""
    def px(n):
        return max(32, int(round(n * scale)))

    w, h = px(800), px(600)
    f = 0.5 * w / math.tan(math.radians(62.0 / 2.0)) * rng.uniform(0.97, 1.03)
    scene = PinholeCamera(f, f * rng.uniform(0.998, 1.002), (w - 1) / 2 + rng.uniform(-0.02, 0.02) * w,
                          (h - 1) / 2 + rng.uniform(-0.02, 0.02) * h, w, h,
                          (rng.uniform(-0.18, -0.05), rng.uniform(0.0, 0.08), rng.uniform(-5e-4, 5e-4),
                           rng.uniform(-5e-4, 5e-4), 0.0))
    yaw, pitch, roll = rng.uniform(15, 30) * rng.choice([-1, 1]), rng.uniform(-10, 5), rng.uniform(-4, 4)
    if probe == "fisheye":
        pw = px(640)
        pf = 0.95 * (pw / 2) / math.radians(95.0)
        probe_cam = FisheyeCamera(pf * rng.uniform(0.98, 1.02), (pw - 1) / 2 + rng.uniform(-3, 3) * scale,
                                  (pw - 1) / 2 + rng.uniform(-3, 3) * scale, pw, pw, 190.0)
        ball = None
    else:
        pw, ph = px(640), px(480)
        pf = 0.5 * pw / math.tan(math.radians(46.0 / 2.0)) * rng.uniform(0.97, 1.03)
        probe_cam = PinholeCamera(pf, pf * rng.uniform(0.998, 1.002), (pw - 1) / 2 + rng.uniform(-0.015, 0.015) * pw,
                                  (ph - 1) / 2 + rng.uniform(-0.015, 0.015) * ph, pw, ph,
                                  (rng.uniform(-0.08, 0.0), rng.uniform(0.0, 0.03), 0.0, 0.0, 0.0))
        ball = Ball(np.array([rng.uniform(0.02, 0.06), rng.uniform(-0.03, 0.03), rng.uniform(0.55, 0.7)]), 0.05,
                    rng.uniform(0.7, 0.9))
    R = rotation([0, 1, 0], yaw) @ rotation([1, 0, 0], pitch) @ rotation([0, 0, 1], roll)
    pos = np.array([rng.uniform(0.08, 0.2) * np.sign(yaw), rng.uniform(-0.08, -0.02), rng.uniform(-0.05, 0.05)])
    return CalibrationScene(scene, probe_cam, R, pos, ball, **(counts or {}))


def _visible_fraction(cam, pts_cam: np.ndarray, margin: float = 4.0) -> float:
    if isinstance(cam, FisheyeCamera):
        ok = cam.in_fov(pts_cam / np.linalg.norm(pts_cam, axis=-1, keepdims=True)) & (pts_cam[..., 2] > 0.05 * np.linalg.norm(pts_cam, axis=-1))
    else:
        ok = pts_cam[..., 2] > 0.05
    uv = cam.project(pts_cam)
    ok &= (uv[:, 0] >= margin) & (uv[:, 0] <= cam.width - 1 - margin) & (uv[:, 1] >= margin) & (uv[:, 1] <= cam.height - 1 - margin)
    return float(ok.mean())


def _board_pose_for(cam, spec, rng, target_uv, dist, max_tilt=48.0):
    """A board pose whose centre projects near ``target_uv``, at ``dist`` metres, tilted and rolled."""
    d = cam.rays(np.array(target_uv[0]), np.array(target_uv[1]))
    centre = dist * d
    # board z (into the board) along the line of sight, tilted
    R = facing(d)
    tilt_axis = rng.normal(size=2)
    tilt_axis = np.array([tilt_axis[0], tilt_axis[1], 0.0])
    R = R @ rotation(tilt_axis, rng.uniform(15.0, max_tilt)) @ rotation([0, 0, 1], rng.uniform(-25, 25))
    bw, bh = spec.size_m
    t = centre - R @ np.array([bw / 2, bh / 2, 0.0])
    return R, t


def intrinsics_poses(cam, spec, rng, n: int, min_visible: float = 0.5) -> list[tuple[np.ndarray, np.ndarray]]:
    """Board poses covering the camera's field of view (a grid of targets, random tilts)."""
    poses = []
    bw, _ = spec.size_m
    if isinstance(cam, FisheyeCamera):
        f_eff = cam.focal_px
    else:
        f_eff = cam.fx
    tries = 0
    while len(poses) < n and tries < 200 * n:
        tries += 1
        k = len(poses)
        if isinstance(cam, FisheyeCamera):
            theta = math.radians(min(75.0, cam.fov_deg / 2 - 10) * math.sqrt((k * 0.618) % 1.0))
            phi = 2 * math.pi * ((k * 0.382) % 1.0) + rng.uniform(-0.2, 0.2)
            r = cam.focal_px * theta
            target = (cam.cx + r * math.cos(phi), cam.cy + r * math.sin(phi))
            dist = bw * f_eff / (rng.uniform(0.35, 0.55) * cam.width)
        else:
            g = [(0.5, 0.5), (0.2, 0.2), (0.8, 0.2), (0.2, 0.8), (0.8, 0.8), (0.5, 0.2), (0.5, 0.8), (0.2, 0.5),
                 (0.8, 0.5)]
            gx, gy = g[k % len(g)]
            target = ((gx + rng.uniform(-0.07, 0.07)) * cam.width, (gy + rng.uniform(-0.07, 0.07)) * cam.height)
            dist = bw * f_eff / (rng.uniform(0.4, 0.6) * cam.width)
        R, t = _board_pose_for(cam, spec, rng, target, dist)
        pts = spec.corner_points() @ R.T + t
        if _visible_fraction(cam, pts) >= min_visible and _incidence_ok(R, t, spec):
            poses.append((R, t))
    if len(poses) < n:
        raise InputError("could not place enough board views in the simulated camera")
    return poses


def _incidence_ok(R, t, spec, max_deg: float = 65.0) -> bool:
    centre = R @ np.array([*np.array(spec.size_m) / 2, 0.0]) + t
    cosang = (R[:, 2] @ centre) / np.linalg.norm(centre)
    return cosang > math.cos(math.radians(max_deg))


def shared_poses(sc: CalibrationScene, spec, rng, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Board poses (in the scene camera frame) that both cameras see (at least 60% of corners each)."""
    poses = []
    Rps, tps = sc.probe_to_scene, sc.probe_position_m
    bw, bh = spec.size_m
    tries = 0
    while len(poses) < n and tries < 800 * n:
        tries += 1
        # a rig whose views overlap little gets boards a little farther away and partly outside
        relax = 1.0 if tries < 400 * n else 1.3
        vis = 0.6 if tries < 400 * n else 0.5
        if isinstance(sc.probe_cam, FisheyeCamera):
            # the fisheye sees everything: put the board in the scene camera's view, near the rig
            axis = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.15, 0.15), 1.0])
            centre = rng.uniform(1.0, 1.4) * bw * axis / np.linalg.norm(axis)
        else:
            # aim along the probe camera's axis, in the scene frame
            axis = Rps @ np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.12, 0.12), 1.0])
            centre = tps + rng.uniform(1.9, 3.3) * relax * bw * axis / np.linalg.norm(axis)
        view_dir = centre / np.linalg.norm(centre) + (centre - tps) / np.linalg.norm(centre - tps)
        R = facing(view_dir, Rps[:, 1]) @ rotation([rng.normal(), rng.normal(), 0.0], rng.uniform(5, 30)) \
            @ rotation([0, 0, 1], rng.uniform(-20, 20))
        t = centre - R @ np.array([bw / 2, bh / 2, 0.0])
        pts_s = spec.corner_points() @ R.T + t
        pts_p = (pts_s - tps) @ Rps  # Rps^T (p - tps) for row vectors
        Rp, tp = Rps.T @ R, Rps.T @ (t - tps)
        if (_visible_fraction(sc.scene_cam, pts_s) >= vis and _visible_fraction(sc.probe_cam, pts_p) >= vis
                and _incidence_ok(R, t, spec) and _incidence_ok(Rp, tp, spec)):
            poses.append((R, t))
    if len(poses) < n:
        raise InputError("could not place enough shared board views in the simulated rig")
    return poses


def ball_marker_pose(sc: CalibrationScene, spec, rng) -> tuple[np.ndarray, np.ndarray]:
    """Marker pose (marker -> probe camera) so that the ball centre is at the marker's offset."""
    c = sc.ball.center
    # marker face towards the camera: marker z = -line of sight; marker y = image up (-y)
    R = facing(-c / np.linalg.norm(c), (0.0, -1.0, 0.0))
    R = R @ rotation([rng.normal(), rng.normal(), 0.0], rng.uniform(5, 20)) @ rotation([0, 0, 1], rng.uniform(-10, 10))
    t = c - R @ np.asarray(spec.ball_marker.ball_offset_m, float)
    return R, t


def _expose(sensor: SensorModel, rad: np.ndarray, rng, exposure_us: int | None = None):
    e = auto_exposure_us(sensor, rad) if exposure_us is None else exposure_us
    return sensor.expose(rad, e, 1.0, rng), e


def write_calibration_set(out: str | Path, spec=None, seed: int = 1, probe: str = "mirror_ball",
                          scale: float = 1.0, counts: dict | None = None, world: World | None = None) -> Path:
    """Render a complete calibration set with ground truth into a new directory ``out``."""
    from processing.formats import atomic, image_files, jsonio
    from rig.calibration.board import BoardSpec

    if probe not in ("mirror_ball", "fisheye"):
        raise InputError(f"unknown probe type {probe!r} (mirror_ball or fisheye)")
    out = Path(out)
    if out.exists():
        raise InputError(f"{out} already exists (calibration sets are never overwritten)")
    if not out.parent.is_dir():
        raise InputError(f"{out.parent}: no such directory")
    if spec is None:
        spec = BoardSpec.from_toml(None)
        if probe == "fisheye":
            # a fisheye's pixels cover ~4x the angle: a coarser, larger board keeps its markers readable
            from rig.calibration.board import BallMarker

            spec = BoardSpec(6, 5, 0.06, 0.045, "DICT_4X4_50", ball_marker=BallMarker(id=40))
    rng = np.random.default_rng(seed)
    sc = default_scene(rng, probe, scale, counts)
    if world is None:
        from importlib import resources

        world = World.from_toml(Path(str(resources.files("rig.defaults") / "world.toml")))
    sensor = default_sensor()
    tmp = atomic.temp_dir_beside(out)
    try:
        views: dict = {"scene_intrinsics": [], "probe_intrinsics": [], "ball": [], "shared": [], "response": []}
        truth: dict = {"scene": {"intrinsics": sc.scene_cam.to_dict()},
                       "probe": {"intrinsics": sc.probe_cam.to_dict(), "type": sc.probe_type},
                       "probe_to_scene": sc.probe_to_scene.tolist(),
                       "probe_position_in_scene_m": sc.probe_position_m.tolist(), "views": {}}
        if sc.probe_type == "fisheye":
            truth["probe"]["probe"] = sc.probe_cam.probe_record()
        ss = sc.supersample

        def board_views(role, cam, n):
            (tmp / f"{role}_intrinsics").mkdir()
            rec = []
            for k, (R, t) in enumerate(intrinsics_poses(cam, spec, rng, n)):
                rad = render_radiance(cam, [board_plane(spec, R, t, rng.uniform(2.0, 4.0))], supersample=ss)
                codes, e = _expose(sensor, rad, rng)
                name = f"{role}_intrinsics/{k:03d}.png"
                image_files.write_png(tmp / name, codes)
                views[f"{role}_intrinsics"].append(name)
                rec.append({"file": name, "board_to_camera_R": R.tolist(), "board_to_camera_t": t.tolist(),
                            "exposure_us": e})
            truth["views"][f"{role}_intrinsics"] = rec

        board_views("scene", sc.scene_cam, sc.n_scene)
        board_views("probe", sc.probe_cam, sc.n_probe)

        (tmp / "shared").mkdir()
        rec = []
        for k, (R, t) in enumerate(shared_poses(sc, spec, rng, sc.n_shared)):
            illum = rng.uniform(2.0, 4.0)
            Rp, tp = sc.probe_to_scene.T @ R, sc.probe_to_scene.T @ (t - sc.probe_position_m)
            pair = {}
            for role, cam, RR, tt in (("scene", sc.scene_cam, R, t), ("probe", sc.probe_cam, Rp, tp)):
                rad = render_radiance(cam, [board_plane(spec, RR, tt, illum)], supersample=ss)
                codes, _ = _expose(sensor, rad, rng)
                name = f"shared/{role}_{k:03d}.png"
                image_files.write_png(tmp / name, codes)
                pair[role] = name
            views["shared"].append(pair)
            rec.append({**pair, "board_to_scene_R": R.tolist(), "board_to_scene_t": t.tolist()})
        truth["views"]["shared"] = rec

        # The probe camera's static scene: the ball with its marker (mirror ball) or the world (fisheye).
        static = None
        if sc.ball is not None:
            (tmp / "ball").mkdir()
            Rm, tm = ball_marker_pose(sc, spec, rng)
            mplane = marker_plane(spec, Rm, tm, 2.5)
            cam = sc.probe_cam
            center_px = cam.project(sc.ball.center)
            dist = float(np.linalg.norm(sc.ball.center))
            rec = []
            for k in range(sc.n_ball):
                env_rot = rotation([0, 1, 0], rng.uniform(0, 360)) @ np.diag([1.0, -1.0, -1.0])
                rad = render_radiance(cam, [mplane], sc.ball, world, env_rot, supersample=ss)
                codes, e = _expose(sensor, rad, rng)
                name = f"ball/{k:03d}.png"
                image_files.write_png(tmp / name, codes)
                views["ball"].append(name)
                rec.append({"file": name, "exposure_us": e})
                if static is None:
                    static = (rad, env_rot)
            truth["views"]["ball"] = rec
            f = math.sqrt(cam.fx * cam.fy)
            truth["ball"] = {"center_m": sc.ball.center.tolist(), "radius_m": sc.ball.radius,
                             "center_px": center_px.tolist(), "distance": dist / sc.ball.radius,
                             "radius_px": f * math.tan(math.asin(sc.ball.radius / dist)),
                             "marker_to_camera_R": Rm.tolist(), "marker_to_camera_t": tm.tolist()}
        else:
            rad = render_radiance(sc.probe_cam, [], None, world, np.diag([1.0, -1.0, -1.0]), supersample=ss)
            static = (rad, None)

        (tmp / "response").mkdir()
        base = auto_exposure_us(sensor, static[0], 0.25)
        half = sc.n_response // 2
        for k in range(sc.n_response):
            e = max(10, int(round(base * 2.0 ** (k - half))))
            codes = sensor.expose(static[0], e, 1.0, rng)
            name = f"response/{k:03d}.png"
            image_files.write_png(tmp / name, codes)
            views["response"].append({"file": name, "exposure_us": e, "gain": 1.0})
        truth["response"] = {"model": "table", "inverse": sensor.inverse_table().tolist()}

        manifest = {"format": "lightrig-calibration-set", "version": 1, "source": {"backend": "sim", "seed": seed},
                    "board": spec.to_dict(), "probe_type": sc.probe_type, "views": views, "truth": "truth.json"}
        jsonio.write_json(tmp / "truth.json", truth)
        jsonio.write_json(tmp / "calibration_set.json", manifest)
        atomic.publish_dir(tmp, out)
    except BaseException:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("wrote calibration set %s", out)
    return out
