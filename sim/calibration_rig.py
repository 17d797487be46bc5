"""The simulated calibration rig and where its boards go: cameras, ball, probe-to-scene pose, view poses.

``default_scene`` draws a plausible rig (seeded variations of focal length, distortion, principal
point, probe-to-scene rotation and ball position); ``intrinsics_poses``, ``shared_poses`` and
``ball_marker_pose`` place boards and the ball marker where the cameras see them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from processing.errors import InputError
from sim.calibration_cameras import FisheyeCamera, PinholeCamera, facing, rotation


@dataclass
class Ball:
    """The mirror ball: centre (metres, probe camera frame), radius (metres) and reflectivity."""

    center: np.ndarray
    radius: float
    reflectivity: float = 0.8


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
        norm = np.linalg.norm(pts_cam, axis=-1, keepdims=True)
        ok = cam.in_fov(pts_cam / norm) & (pts_cam[..., 2] > 0.05 * norm[..., 0])
    else:
        ok = pts_cam[..., 2] > 0.05
    uv = cam.project(pts_cam)
    ok &= ((uv[:, 0] >= margin) & (uv[:, 0] <= cam.width - 1 - margin)
           & (uv[:, 1] >= margin) & (uv[:, 1] <= cam.height - 1 - margin))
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


def intrinsics_poses(cam, spec, rng, n: int, min_visible: float = 0.5, max_tilt_deg: float = 48.0,
                     max_incidence_deg: float = 65.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Board poses covering the camera's field of view (a grid of targets, random tilts up to
    ``max_tilt_deg`` off the line of sight, the board seen at most ``max_incidence_deg`` off its normal)."""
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
        R, t = _board_pose_for(cam, spec, rng, target, dist, max_tilt_deg)
        pts = spec.corner_points() @ R.T + t
        if _visible_fraction(cam, pts) >= min_visible and _incidence_ok(R, t, spec, max_incidence_deg):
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
