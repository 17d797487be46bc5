"""The simulated rig: probe and scene camera geometry, sensors and limits, read from TOML.

``load_sim_rig(None)`` reads the packaged default ``config/sim_rig.toml`` (``rig.defaults``).
Lengths are in ball radii (world units), angles in degrees, exposures in integer microseconds.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path

import numpy as np

from processing.errors import InputError
from processing.schema import NUMBER, check_keys, check_value, read_toml
from sim.camera_model import Intrinsics, look_at
from sim.scene_render import GroundTexture
from sim.sensor import Response, SensorModel

_KEYS = {
    "": {"seed", "world", "probe", "scene", "camera", "sensor"},
    "probe": {"type", "width", "height", "supersample", "jitter", "probe_to_world", "mirror_ball", "fisheye"},
    "probe.mirror_ball": {"ball_radius", "distance", "ball_fill", "reflectivity", "ball_center"},
    "probe.fisheye": {"fov_deg", "circle_fill"},
    "scene": {"width", "height", "vfov_deg", "position", "look_at", "up", "supersample", "texture"},
    "scene.texture": {"checker_size", "albedo_min", "albedo_max", "softness", "tint"},
    "camera": {"exposure_min_us", "exposure_max_us", "exposure_step_us", "default_exposure_us", "gain_min", "gain_max"},
    "sensor": {"probe", "scene"},
    "sensor.*": {"k_electrons", "full_well_e", "read_noise_e", "qe", "bit_depth", "response", "gamma", "contrast",
                 "shot_noise", "adc_bits"},
}


def _table(d: dict, key: str, ctx: str) -> dict:
    known = _KEYS["sensor.*"] if ctx.startswith("sensor.") else _KEYS[ctx]
    return check_keys(d.get(key, {}), sorted(known), f"[{ctx}]", "sim rig")


@dataclass(frozen=True)
class ProbeRig:
    """Probe camera: a pinhole looking at a mirror ball, or an equidistant fisheye."""

    type: str = "mirror_ball"
    width: int = 512
    height: int = 512
    supersample: int = 3
    jitter: bool = False
    probe_to_world: tuple = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))
    ball_radius: float = 1.0
    distance: float = 12.0
    ball_fill: float = 0.9
    reflectivity: tuple = (1.0, 1.0, 1.0)
    ball_center: tuple | None = None  # camera frame; default on the optical axis at distance x radius
    fov_deg: float = 190.0
    circle_fill: float = 0.95

    @property
    def rotation(self) -> np.ndarray:
        return np.asarray(self.probe_to_world, dtype=np.float64)

    @property
    def center(self) -> np.ndarray:
        if self.ball_center is not None:
            return np.asarray(self.ball_center, dtype=np.float64)
        return np.array([0.0, 0.0, self.distance * self.ball_radius])

    def intrinsics(self) -> Intrinsics:
        """Focal length chosen so an on-axis ball's apparent radius is ball_fill x half the smaller side."""
        half = min(self.width, self.height) / 2.0
        d = float(np.linalg.norm(self.center)) / self.ball_radius
        f = self.ball_fill * half / math.tan(math.asin(1.0 / d))
        return Intrinsics(f, f, (self.width - 1) / 2.0, (self.height - 1) / 2.0, self.width, self.height)

    @property
    def fisheye_focal_px(self) -> float:
        return self.circle_fill * min(self.width, self.height) / 2.0 / (math.radians(self.fov_deg) / 2.0)

    @property
    def fisheye_center_px(self) -> list[float]:
        return [(self.width - 1) / 2.0, (self.height - 1) / 2.0]


@dataclass(frozen=True)
class SceneRig:
    """Scene camera: a pinhole at ``position`` looking at ``look_at``."""

    width: int = 640
    height: int = 360
    vfov_deg: float = 50.0
    position: tuple = (0.0, 1.0, 3.0)
    look_at: tuple = (0.0, 0.0, 0.0)
    up: tuple = (0.0, 1.0, 0.0)
    supersample: int = 2
    texture: GroundTexture = field(default_factory=GroundTexture)

    def intrinsics(self) -> Intrinsics:
        return Intrinsics.from_vfov(self.width, self.height, self.vfov_deg)

    @property
    def camera_to_world(self) -> np.ndarray:
        return look_at(self.position, self.look_at, self.up)


@dataclass(frozen=True)
class CameraLimits:
    """What a simulated camera accepts: exposure (integer us) range and step, gain (multiplier) range."""

    exposure_min_us: int = 10
    exposure_max_us: int = 1_000_000
    exposure_step_us: int = 10
    default_exposure_us: int = 10_000
    gain_min: float = 1.0
    gain_max: float = 16.0


@dataclass(frozen=True)
class SimRig:
    """Everything the simulator needs besides the world."""

    seed: int = 7
    world_path: Path | None = None
    probe: ProbeRig = field(default_factory=ProbeRig)
    scene: SceneRig = field(default_factory=SceneRig)
    camera: CameraLimits = field(default_factory=CameraLimits)
    sensors: dict = field(default_factory=lambda: {"probe": SensorModel(), "scene": SensorModel()})

    def load_world(self):
        """The world this rig points at (the packaged default world when none is named)."""
        from sim.world import World

        path = self.world_path if self.world_path is not None else resources.files("rig.defaults") / "world.toml"
        return World.from_toml(path)

    def with_size(self, role: str, width: int, height: int) -> SimRig:
        """A copy with one camera resized (the probe keeps its ball fill, the scene its fov)."""
        if role == "probe":
            return replace(self, probe=replace(self.probe, width=int(width), height=int(height)))
        if role == "scene":
            return replace(self, scene=replace(self.scene, width=int(width), height=int(height)))
        raise InputError(f"unknown camera role {role!r} (known: probe, scene)")


def _what(ctx: str, k: str) -> str:
    return f"[{ctx}] {k}" if ctx else k


def _int(d: dict, k: str, default: int, ctx: str, lo: int = 1) -> int:
    v = check_value(d.get(k, default), int, _what(ctx, k), "sim rig")
    if v < lo:
        raise InputError(f"sim rig: [{ctx}] '{k}' must be an integer >= {lo}, got {v!r}")
    return v


def _float(d: dict, k: str, default: float, ctx: str, positive: bool = True) -> float:
    v = check_value(d.get(k, default), NUMBER, _what(ctx, k), "sim rig")
    if positive and v <= 0:
        raise InputError(f"sim rig: [{ctx}] '{k}' must be a positive number, got {v!r}")
    return float(v)


def _vec(d: dict, k: str, default, ctx: str, n: int = 3) -> tuple:
    v = d.get(k, default)
    if v is None:
        return None
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        a = np.zeros(0)
    if a.shape != np.shape(default if default is not None else np.zeros(n)) or not np.isfinite(a).all():
        raise InputError(f"sim rig: [{ctx}] '{k}' has the wrong shape or non-finite values: {v!r}")
    return tuple(map(tuple, a)) if a.ndim == 2 else tuple(a.tolist())


def sim_rig_from_dict(d: dict, base_dir: Path | None = None) -> SimRig:
    """Validate a rig description (the TOML's tables); relative world paths resolve against base_dir."""
    check_keys(d, sorted(_KEYS[""]), "the top level", "sim rig")
    p = _table(d, "probe", "probe")
    mb = _table(p, "mirror_ball", "probe.mirror_ball")
    fe = _table(p, "fisheye", "probe.fisheye")
    dp = ProbeRig()
    ptype = p.get("type", dp.type)
    if ptype not in ("mirror_ball", "fisheye"):
        raise InputError(f"sim rig: [probe] 'type' must be 'mirror_ball' or 'fisheye', got {ptype!r}")
    rot = _vec(p, "probe_to_world", dp.probe_to_world, "probe")
    r = np.asarray(rot)
    if np.abs(r @ r.T - np.eye(3)).max() > 1e-6 or np.linalg.det(r) < 0:
        raise InputError("sim rig: [probe] 'probe_to_world' must be a rotation (orthonormal, det +1)")
    probe = ProbeRig(
        type=ptype, width=_int(p, "width", dp.width, "probe"), height=_int(p, "height", dp.height, "probe"),
        supersample=_int(p, "supersample", dp.supersample, "probe"), jitter=bool(p.get("jitter", False)),
        probe_to_world=rot, ball_radius=_float(mb, "ball_radius", dp.ball_radius, "probe.mirror_ball"),
        distance=_float(mb, "distance", dp.distance, "probe.mirror_ball"),
        ball_fill=_float(mb, "ball_fill", dp.ball_fill, "probe.mirror_ball"),
        reflectivity=_vec(mb, "reflectivity", dp.reflectivity, "probe.mirror_ball"),
        ball_center=_vec(mb, "ball_center", None, "probe.mirror_ball"),
        fov_deg=_float(fe, "fov_deg", dp.fov_deg, "probe.fisheye"),
        circle_fill=_float(fe, "circle_fill", dp.circle_fill, "probe.fisheye"))
    if probe.distance <= 1.0 and probe.ball_center is None:
        raise InputError(f"sim rig: [probe.mirror_ball] 'distance' must be > 1 ball radius, got {probe.distance}")
    if not 0 < probe.fov_deg <= 360:
        raise InputError(f"sim rig: [probe.fisheye] 'fov_deg' must be in (0, 360], got {probe.fov_deg}")
    s = _table(d, "scene", "scene")
    t = _table(s, "texture", "scene.texture")
    ds, dt = SceneRig(), GroundTexture()
    texture = GroundTexture(_float(t, "checker_size", dt.checker_size, "scene.texture"),
                            _float(t, "albedo_min", dt.albedo_min, "scene.texture", positive=False),
                            _float(t, "albedo_max", dt.albedo_max, "scene.texture", positive=False),
                            _float(t, "softness", dt.softness, "scene.texture"),
                            _vec(t, "tint", dt.tint, "scene.texture"))
    scene = SceneRig(_int(s, "width", ds.width, "scene"), _int(s, "height", ds.height, "scene"),
                     _float(s, "vfov_deg", ds.vfov_deg, "scene"), _vec(s, "position", ds.position, "scene"),
                     _vec(s, "look_at", ds.look_at, "scene"), _vec(s, "up", ds.up, "scene"),
                     _int(s, "supersample", ds.supersample, "scene"), texture)
    _ = scene.camera_to_world  # refuses a degenerate pose now, not at the first render
    c = _table(d, "camera", "camera")
    dc = CameraLimits()
    cam = CameraLimits(_int(c, "exposure_min_us", dc.exposure_min_us, "camera"),
                       _int(c, "exposure_max_us", dc.exposure_max_us, "camera"),
                       _int(c, "exposure_step_us", dc.exposure_step_us, "camera"),
                       _int(c, "default_exposure_us", dc.default_exposure_us, "camera"),
                       _float(c, "gain_min", dc.gain_min, "camera"), _float(c, "gain_max", dc.gain_max, "camera"))
    if not (cam.exposure_min_us <= cam.default_exposure_us <= cam.exposure_max_us and cam.gain_min <= cam.gain_max):
        raise InputError("sim rig: [camera] needs exposure_min_us <= default_exposure_us <= exposure_max_us "
                         "and gain_min <= gain_max")
    sens = _table(d, "sensor", "sensor")
    sensors = {role: _sensor(_table(sens, role, f"sensor.{role}"), f"sensor.{role}") for role in ("probe", "scene")}
    world = d.get("world")
    if world is not None and not isinstance(world, str):
        raise InputError(f"sim rig: 'world' must be a path string, got {world!r}")
    wpath = None
    if world is not None:
        wpath = Path(world)
        if not wpath.is_absolute() and base_dir is not None:
            wpath = Path(base_dir) / wpath
    return SimRig(_int(d, "seed", 7, "", lo=0), wpath, probe, scene, cam, sensors)


def _sensor(s: dict, ctx: str) -> SensorModel:
    dflt = SensorModel()
    resp = Response(str(s.get("response", "filmic")), _float(s, "gamma", 2.2, ctx), _float(s, "contrast", 1.3, ctx))
    qe = _vec(s, "qe", dflt.qe, ctx)
    return SensorModel(_float(s, "k_electrons", dflt.k_electrons, ctx), _float(s, "full_well_e", dflt.full_well_e, ctx),
                       _float(s, "read_noise_e", dflt.read_noise_e, ctx, positive=False), qe,
                       _int(s, "bit_depth", dflt.bit_depth, ctx), resp, bool(s.get("shot_noise", True)),
                       _int(s, "adc_bits", dflt.adc_bits, ctx))


def load_sim_rig(path: str | Path | None = None) -> SimRig:
    """Read a sim rig TOML (None: the packaged ``config/sim_rig.toml``). Raises InputError, one line."""
    if path is None:
        res = resources.files("rig.defaults") / "sim_rig.toml"
        rig = sim_rig_from_dict(tomllib.loads(res.read_text(encoding="utf-8")), None)
        if rig.world_path is not None and not rig.world_path.is_absolute():
            # the packaged world sits beside the packaged rig file
            rig = replace(rig, world_path=Path(str(resources.files("rig.defaults") / rig.world_path.name)))
        return rig
    p = Path(path)
    try:
        data = read_toml(p, "sim rig file")
    except OSError as exc:  # there but unreadable (permissions): still one line
        raise InputError(f"sim rig file {p} is unreadable ({exc})") from None
    return sim_rig_from_dict(data, p.parent)
