"""Synthetic calibration views with exact ground truth: ChArUco boards, the ball with its marker.

Every view is ray traced: each pixel's sub-sample rays (S x S per pixel, box-filtered, so edges are
anti-aliased exactly) are intersected with the board plane, the marker plate and the mirror ball;
mirror reflections are traced once more (to the marker plate, else the environment of
``sim.world``). Radiance then passes a slight optical blur and ``sim.sensor.SensorModel`` (shot and
read noise, response, 8-bit codes). The cameras are ``sim.calibration_cameras``'s; the rig and the
poses of its boards, ``sim.calibration_rig``'s.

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
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from processing.errors import InputError
from sim.calibration_cameras import FisheyeCamera, rotation
from sim.calibration_rig import Ball, CalibrationScene, ball_marker_pose, default_scene, intrinsics_poses, shared_poses
from sim.camera_model import subpixel_offsets
from sim.sensor import Response, SensorModel
from sim.world import World

if TYPE_CHECKING:
    from rig.calibration.board import BoardSpec

log = logging.getLogger(__name__)

# progress(stage, done, total): called with done = 0 when a stage starts and after each view
Progress = Callable[[str, int, int], None]


def _no_progress(stage: str, done: int, total: int) -> None:
    pass


# ----------------------------------------------------------------------------------- targets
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
                    env_rotation: np.ndarray | None = None, supersample: int = 3, blur_px: float = 0.4,
                    lens: bool = False) -> np.ndarray:
    """Radiance image (H, W, 3) float32 of planes and an optional mirror ball, box-filtered over
    S x S sub-samples, then a Gaussian optical blur of ``blur_px`` (sigma, pixels).

    lens: blur first, as a lens does before the pixel integrates: the sub-samples, on their own
    S-times finer grid, are blurred by ``blur_px`` (S times as many of their spacings, so the
    kernel is sampled finely enough to be the Gaussian it names), then averaged per pixel. The
    default blurs the pixel grid itself, as every set rendered so far was: below about 0.5 px the
    kernel is then a few taps, not a Gaussian (at 0.4 px: a variance of 0.08 px^2, half a
    Gaussian's, with 4% side taps a pixel out). With ``supersample`` 1 there is no finer grid, and
    ``lens`` blurs as the default does.
    """
    import cv2

    rays = _camera_rays(cam, supersample)
    rot = np.eye(3) if env_rotation is None else np.asarray(env_rotation, float)

    def env(d):
        return world.radiance(d @ rot.T) if world is not None else _background(d)

    S = supersample
    fine = np.empty((cam.height, S, cam.width, S, 3), np.float32) if lens and blur_px > 0 else None
    out = np.empty((cam.height, cam.width, 3), np.float32) if fine is None else None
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
        if fine is not None:   # sub-samples in row-major cells (u fastest): (rows, W, S_v, S_u) -> rows, S_v, W, S_u
            n = L.shape[0]
            fine[r0:r0 + n] = L.reshape(n, cam.width, S, S, 3).transpose(0, 2, 1, 3, 4)
        else:
            out[r0:r0 + rows_per] = L.mean(axis=2)
    if fine is not None:
        hi = cv2.GaussianBlur(fine.reshape(cam.height * S, cam.width * S, 3), (0, 0), blur_px * S)
        return np.ascontiguousarray(hi.reshape(cam.height, S, cam.width, S, 3).mean(axis=(1, 3)), np.float32)
    if blur_px > 0:
        out = cv2.GaussianBlur(out, (0, 0), blur_px)
    return out


# ----------------------------------------------------------------------------------- harder ball views
@dataclass(frozen=True)
class BallHazards:
    """What real chrome balls show near their rim, for views harder than the set's defaults.

    reflectivity: the ball's (None keeps the scene's). horizon_inside_px: the world is turned so
    that the reflected horizon (sky above, ground below) runs parallel to the rim this many pixels
    inside it, centred on the image direction ``horizon_side_deg`` from the ball's centre (0 = +u,
    90 = +v, i.e. the lower side). rim_light_inside_px: a small bright light (a sun of
    ``rim_light_radius_deg`` and ``rim_light_radiance``) whose reflection lies this far inside the
    rim at ``rim_light_side_deg``. None leaves that hazard out.
    """

    reflectivity: float | None = None
    horizon_inside_px: float | None = None
    horizon_side_deg: float = 90.0
    rim_light_inside_px: float | None = None
    rim_light_side_deg: float = 135.0
    rim_light_radius_deg: float = 1.0
    rim_light_radiance: float = 3000.0


def _reflected_at(cam, ball: Ball, uv: np.ndarray) -> np.ndarray:
    """The mirror reflection (camera frame, unit) of the camera ray through pixel ``uv`` off ``ball``."""
    d = cam.rays(np.array(uv[0]), np.array(uv[1])).reshape(3)
    b = d @ ball.center
    disc = b * b - (ball.center @ ball.center - ball.radius ** 2)
    if disc < 0:
        raise InputError("the hazard's pixel misses the ball")
    p = (b - math.sqrt(disc)) * d
    n = (p - ball.center) / ball.radius
    return d - 2.0 * (d @ n) * n


def _rim_pixel(cam, ball: Ball, inside_px: float, side_deg: float) -> np.ndarray:
    """The pixel ``inside_px`` inside the ball's outline along the image direction ``side_deg``."""
    c_px = cam.project(ball.center)
    dist = float(np.linalg.norm(ball.center))
    r_px = math.sqrt(cam.fx * cam.fy) * math.tan(math.asin(ball.radius / dist))
    ang = math.radians(side_deg)
    return c_px + (r_px - inside_px) * np.array([math.cos(ang), math.sin(ang)])


def hazard_world(cam, ball: Ball, world: World, hz: BallHazards, yaw_deg: float) -> tuple[np.ndarray, World]:
    """The environment rotation (camera -> world, for ``render_radiance``) and the world with the
    hazards of ``hz`` placed (see ``BallHazards``); ``yaw_deg`` turns the world about its up axis."""
    from sim.world import Sun

    if hz.horizon_inside_px is None:
        rot = rotation([0, 1, 0], yaw_deg) @ np.diag([1.0, -1.0, -1.0])
    else:
        r = _reflected_at(cam, ball, _rim_pixel(cam, ball, hz.horizon_inside_px, hz.horizon_side_deg))
        a = ball.center / np.linalg.norm(ball.center)
        # world up: perpendicular to that reflection, in its plane with the ball's axis (so the
        # horizon's reflection runs along the rim there, the sky between it and the rim)
        up = a - (a @ r) * r
        up /= np.linalg.norm(up)
        ex = np.cross(up, a)
        ex /= np.linalg.norm(ex)
        ez = np.cross(ex, up)
        rot = rotation([0, 1, 0], yaw_deg) @ np.stack([ex, up, ez])
    if hz.rim_light_inside_px is not None:
        r = _reflected_at(cam, ball, _rim_pixel(cam, ball, hz.rim_light_inside_px, hz.rim_light_side_deg))
        sun = Sun(rot @ (r / np.linalg.norm(r)), math.radians(hz.rim_light_radius_deg),
                  np.full(3, float(hz.rim_light_radiance)), "rim light")
        world = World(world.sky_zenith, world.sky_horizon, world.ground_radiance, [*world.suns, sun], world.areas)
    return rot, world


def _in_view(cam, d: np.ndarray, margin_rad: float) -> bool:
    """Whether direction ``d`` (camera frame) lies within ``margin_rad`` of the camera's image."""
    if d[2] <= 0:
        return False
    pad = margin_rad * math.sqrt(cam.fx * cam.fy)
    u, v = cam.project(d)
    return -pad <= u <= cam.width - 1 + pad and -pad <= v <= cam.height - 1 + pad


def render_hazard_ball_view(sc: CalibrationScene, spec: BoardSpec, hz: BallHazards, seed: int,
                            world: World | None = None, sensor: SensorModel | None = None,
                            lens: bool = False) -> tuple[np.ndarray, dict]:
    """One probe-camera view of the ball and its marker with the hazards ``hz``: 8-bit codes and
    the truth (the ball's ``center_px`` and ``radius_px``, as ``truth.json`` records them);
    ``lens``: the optical blur before the pixel's area (``render_radiance``)."""
    from dataclasses import replace

    rng = np.random.default_rng(seed)
    cam = sc.probe_cam
    ball = sc.ball if hz.reflectivity is None else replace(sc.ball, reflectivity=float(hz.reflectivity))
    if world is None:
        from importlib import resources

        world = World.from_toml(Path(str(resources.files("rig.defaults") / "world.toml")))
    Rm, tm = ball_marker_pose(sc, spec, rng)
    for _ in range(100):
        rot, hw = hazard_world(cam, ball, world, hz, rng.uniform(0, 360))
        # the world's own suns out of the direct view (they would set the exposure and hide the marker)
        if not any(_in_view(cam, rot.T @ sun.direction, 4.0 * sun.angular_radius) for sun in world.suns):
            break
    world = hw
    rad = render_radiance(cam, [marker_plane(spec, Rm, tm, 2.5)], ball, world, rot, supersample=sc.supersample,
                          lens=lens)
    codes, _ = _expose(sensor or default_sensor(), rad, rng)
    dist = float(np.linalg.norm(ball.center))
    truth = {"center_px": cam.project(ball.center).tolist(),
             "radius_px": math.sqrt(cam.fx * cam.fy) * math.tan(math.asin(ball.radius / dist)),
             "marker_to_camera_R": Rm.tolist(), "marker_to_camera_t": tm.tolist()}
    return codes, truth


def default_sensor() -> SensorModel:
    return SensorModel(k_electrons=5.0e4, full_well_e=20000.0, read_noise_e=3.0, qe=(0.9, 1.0, 0.8), bit_depth=8,
                       response=Response("filmic", 2.2, 1.3))


def auto_exposure_us(sensor: SensorModel, radiance: np.ndarray, target: float = 0.7, pct: float = 99.5) -> int:
    """Integer microseconds putting the image's ``pct`` percentile radiance at ``target`` of the well."""
    ref = float(np.percentile(radiance[..., 1], pct))
    ref = max(ref, 1e-6)
    return max(10, int(round(target * sensor.full_well_e / (ref * sensor.k_electrons * max(sensor.qe)) * 1e6)))


# ----------------------------------------------------------------------------------- the set
def _expose(sensor: SensorModel, rad: np.ndarray, rng, exposure_us: int | None = None):
    e = auto_exposure_us(sensor, rad) if exposure_us is None else exposure_us
    return sensor.expose(rad, e, 1.0, rng), e


def _default_board(probe: str):
    from rig.calibration.board import BallMarker, BoardSpec

    if probe == "fisheye":
        # a fisheye's pixels cover ~4x the angle: a coarser, larger board keeps its markers readable
        return BoardSpec(6, 5, 0.06, 0.045, "DICT_4X4_50", ball_marker=BallMarker(id=40))
    return BoardSpec.from_toml(None)


@dataclass
class _SetWriter:
    """Renders a calibration set's views into ``tmp``, listing them in ``views`` and their truth in ``truth``.

    The methods draw from ``rng`` in the set's fixed order (scene, probe, shared, ball, response):
    a seed always gives the same set.
    """

    tmp: Path
    sc: CalibrationScene
    spec: BoardSpec
    rng: np.random.Generator
    sensor: SensorModel
    progress: Progress = _no_progress
    views: dict = field(init=False)
    truth: dict = field(init=False)

    def __post_init__(self):
        sc = self.sc
        self.views = {"scene_intrinsics": [], "probe_intrinsics": [], "ball": [], "shared": [], "response": []}
        self.truth = {"scene": {"intrinsics": sc.scene_cam.to_dict()},
                      "probe": {"intrinsics": sc.probe_cam.to_dict(), "type": sc.probe_type},
                      "probe_to_scene": sc.probe_to_scene.tolist(),
                      "probe_position_in_scene_m": sc.probe_position_m.tolist(), "views": {}}
        if sc.probe_type == "fisheye":
            self.truth["probe"]["probe"] = sc.probe_cam.probe_record()

    def _write(self, name: str, codes: np.ndarray) -> None:
        from processing.formats import image_files

        image_files.write_png(self.tmp / name, codes)

    def board_views(self, role: str, cam, n: int) -> None:
        """Step 1 or 2: ``n`` board views of one camera."""
        (self.tmp / f"{role}_intrinsics").mkdir()
        rec = []
        stage = f"{role} camera board views"
        self.progress(stage, 0, n)
        for k, (R, t) in enumerate(intrinsics_poses(cam, self.spec, self.rng, n)):
            rad = render_radiance(cam, [board_plane(self.spec, R, t, self.rng.uniform(2.0, 4.0))],
                                  supersample=self.sc.supersample)
            codes, e = _expose(self.sensor, rad, self.rng)
            name = f"{role}_intrinsics/{k:03d}.png"
            self._write(name, codes)
            self.views[f"{role}_intrinsics"].append(name)
            rec.append({"file": name, "board_to_camera_R": R.tolist(), "board_to_camera_t": t.tolist(), "exposure_us": e})
            self.progress(stage, k + 1, n)
        self.truth["views"][f"{role}_intrinsics"] = rec

    def shared_views(self) -> None:
        """Step 4: boards seen by both cameras at once."""
        sc = self.sc
        (self.tmp / "shared").mkdir()
        rec = []
        self.progress("shared board views (both cameras)", 0, sc.n_shared)
        for k, (R, t) in enumerate(shared_poses(sc, self.spec, self.rng, sc.n_shared)):
            illum = self.rng.uniform(2.0, 4.0)
            Rp, tp = sc.probe_to_scene.T @ R, sc.probe_to_scene.T @ (t - sc.probe_position_m)
            pair = {}
            for role, cam, RR, tt in (("scene", sc.scene_cam, R, t), ("probe", sc.probe_cam, Rp, tp)):
                rad = render_radiance(cam, [board_plane(self.spec, RR, tt, illum)], supersample=sc.supersample)
                codes, _ = _expose(self.sensor, rad, self.rng)
                name = f"shared/{role}_{k:03d}.png"
                self._write(name, codes)
                pair[role] = name
            self.views["shared"].append(pair)
            rec.append({**pair, "board_to_scene_R": R.tolist(), "board_to_scene_t": t.tolist()})
            self.progress("shared board views (both cameras)", k + 1, sc.n_shared)
        self.truth["views"]["shared"] = rec

    def ball_views(self, world: World) -> np.ndarray:
        """Step 3: the ball with its marker in the probe camera; returns the first view's radiance."""
        sc, cam = self.sc, self.sc.probe_cam
        (self.tmp / "ball").mkdir()
        Rm, tm = ball_marker_pose(sc, self.spec, self.rng)
        mplane = marker_plane(self.spec, Rm, tm, 2.5)
        center_px = cam.project(sc.ball.center)
        dist = float(np.linalg.norm(sc.ball.center))
        rec, static = [], None
        self.progress("mirror ball views", 0, sc.n_ball)
        for k in range(sc.n_ball):
            env_rot = rotation([0, 1, 0], self.rng.uniform(0, 360)) @ np.diag([1.0, -1.0, -1.0])
            rad = render_radiance(cam, [mplane], sc.ball, world, env_rot, supersample=sc.supersample)
            codes, e = _expose(self.sensor, rad, self.rng)
            name = f"ball/{k:03d}.png"
            self._write(name, codes)
            self.views["ball"].append(name)
            rec.append({"file": name, "exposure_us": e})
            if static is None:
                static = rad
            self.progress("mirror ball views", k + 1, sc.n_ball)
        self.truth["views"]["ball"] = rec
        f = math.sqrt(cam.fx * cam.fy)
        self.truth["ball"] = {"center_m": sc.ball.center.tolist(), "radius_m": sc.ball.radius,
                              "center_px": center_px.tolist(), "distance": dist / sc.ball.radius,
                              "radius_px": f * math.tan(math.asin(sc.ball.radius / dist)),
                              "marker_to_camera_R": Rm.tolist(), "marker_to_camera_t": tm.tolist()}
        return static

    def response_views(self, static: np.ndarray) -> None:
        """Step 5: a bracket of the probe camera's static scene, one stop apart."""
        sc = self.sc
        (self.tmp / "response").mkdir()
        base = auto_exposure_us(self.sensor, static, 0.25)
        half = sc.n_response // 2
        self.progress("response bracket", 0, sc.n_response)
        for k in range(sc.n_response):
            e = max(10, int(round(base * 2.0 ** (k - half))))
            codes = self.sensor.expose(static, e, 1.0, self.rng)
            name = f"response/{k:03d}.png"
            self._write(name, codes)
            self.views["response"].append({"file": name, "exposure_us": e, "gain": 1.0})
            self.progress("response bracket", k + 1, sc.n_response)
        self.truth["response"] = {"model": "table", "inverse": self.sensor.inverse_table().tolist()}


def check_new_set(out: str | Path) -> Path:
    """Refuse an output that is not a new directory in an existing one, before any rendering:
    a calibration set is never written over anything (a user's data may be there)."""
    out = Path(out)
    if out.exists() or out.is_symlink():
        raise InputError(f"{out} already exists (calibration sets are never overwritten: choose another --out)")
    if not out.parent.is_dir():
        raise InputError(f"{out.parent}: no such directory (the parent of --out {out})")
    return out


def write_calibration_set(out: str | Path, spec=None, seed: int = 1, probe: str = "mirror_ball",
                          scale: float = 1.0, counts: dict | None = None, world: World | None = None,
                          progress: Progress | None = None) -> Path:
    """Render a complete calibration set with ground truth into a new directory ``out``.

    ``spec``: the board (default: the packaged one, or a coarser one for a fisheye); ``scale``
    shrinks the images; ``counts`` overrides ``CalibrationScene``'s view counts; ``world``: what the
    ball reflects (default: the packaged world); ``progress(stage, done, total)`` hears of each
    view rendered. An existing ``out`` is refused (``check_new_set``).
    """
    from processing.formats import jsonio
    from processing.formats.atomic import atomic_dir

    if probe not in ("mirror_ball", "fisheye"):
        raise InputError(f"unknown probe type {probe!r} (mirror_ball or fisheye)")
    out = check_new_set(out)
    spec = spec if spec is not None else _default_board(probe)
    rng = np.random.default_rng(seed)
    sc = default_scene(rng, probe, scale, counts)
    if world is None:
        from importlib import resources

        world = World.from_toml(Path(str(resources.files("rig.defaults") / "world.toml")))
    with atomic_dir(out) as tmp:
        w = _SetWriter(tmp, sc, spec, rng, default_sensor(), progress or _no_progress)
        w.board_views("scene", sc.scene_cam, sc.n_scene)
        w.board_views("probe", sc.probe_cam, sc.n_probe)
        w.shared_views()
        # the probe camera's static scene: the ball with its marker (mirror ball) or the world (fisheye)
        if sc.ball is not None:
            static = w.ball_views(world)
        else:
            w.progress("probe camera static scene", 0, 1)
            static = render_radiance(sc.probe_cam, [], None, world, np.diag([1.0, -1.0, -1.0]), supersample=sc.supersample)
            w.progress("probe camera static scene", 1, 1)
        w.response_views(static)
        manifest = {"format": "lightrig-calibration-set", "version": 1, "source": {"backend": "sim", "seed": seed},
                    "board": spec.to_dict(), "probe_type": sc.probe_type, "views": w.views, "truth": "truth.json"}
        jsonio.write_json(tmp / "truth.json", w.truth)
        jsonio.write_json(tmp / "calibration_set.json", manifest)
    log.info("wrote calibration set %s", out)
    return out
