"""Simulated and played-back cameras behind the ``drivers.base.Camera`` protocol.

SimCamera renders the synthetic world once (noise-free radiance, cached: the world is static) and
simulates only the sensor per capture. Like a real camera, a new exposure takes effect
``latency_frames`` frames late and the first frame after open() is a stale buffer from before; the
metadata of every frame states the exposure and gain that frame was really exposed with.

PlaybackCamera serves a recorded take: the frame whose exposure and gain match the current setting.
"""
from __future__ import annotations

import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from drivers.base import Camera, Capabilities, check_exposure, quantise_exposure
from processing.errors import DeviceError, InputError, TakeError
from processing.formats.take import Frame, FrameMetadata, read_take

_ROLES = ("probe", "scene")
_FRAME_INTERVAL_NS = 33_333_333  # the sim's nominal 30 fps, for stale-frame timestamps


class SimCamera(Camera):
    """A simulated probe or scene camera.

    role: "probe" or "scene". world: a sim.world.World, a path to a world TOML, or None (the
    rig's world). rig: a sim.rig.SimRig, a path to a rig TOML, or None (packaged default).
    seed: noise seed (None: the rig's). latency_frames: frames before a new exposure applies.
    exposure_step_us: exposure quantisation (None: the rig's, 10 us by default).
    stale_first_frame: the first frame after open() was exposed with the settings from before.
    width, height, supersample: override the rig (tests use small images).
    frame_metadata: False makes the camera behave like a UVC camera: frames carry the last
    *requested* (quantised) exposure and gain, not the ones the pixels got, and capabilities say
    ``has_frame_metadata=False`` (so a bracket must verify itself by brightness).
    ignore_exposure_requests: a fault: requests are accepted and validated but never applied (the
    camera keeps exposing with its earlier setting); frames still report what they really got
    unless ``frame_metadata`` is False.
    """

    def __init__(self, role: str = "probe", world=None, rig=None, seed: int | None = None,
                 latency_frames: int = 2, exposure_step_us: int | None = None, stale_first_frame: bool = True,
                 width: int | None = None, height: int | None = None, supersample: int | None = None,
                 frame_metadata: bool = True, ignore_exposure_requests: bool = False):
        from sim.rig import SimRig, load_sim_rig
        from sim.world import World

        if role not in _ROLES:
            raise DeviceError(f"unknown camera role {role!r} (known: {', '.join(_ROLES)})")
        if isinstance(latency_frames, bool) or not isinstance(latency_frames, int) or latency_frames < 0:
            raise DeviceError(f"latency_frames must be an integer >= 0, got {latency_frames!r}")
        try:
            rig = rig if isinstance(rig, SimRig) else load_sim_rig(rig)
            if width is not None or height is not None:
                cur = rig.probe if role == "probe" else rig.scene
                rig = rig.with_size(role, width or cur.width, height or cur.height)
            if supersample is not None:
                rig = (replace(rig, probe=replace(rig.probe, supersample=int(supersample))) if role == "probe"
                       else replace(rig, scene=replace(rig.scene, supersample=int(supersample))))
            self.world = world if isinstance(world, World) else (
                World.from_toml(world) if world is not None else rig.load_world())
        except InputError as exc:
            raise DeviceError(f"sim camera: {exc}") from None
        self.rig, self.role = rig, role
        self.sensor = rig.sensors[role]
        self.seed = rig.seed if seed is None else int(seed)
        step = rig.camera.exposure_step_us if exposure_step_us is None else exposure_step_us
        if isinstance(step, bool) or not isinstance(step, int) or step < 1:
            raise DeviceError(f"exposure_step_us must be a positive integer, got {step!r}")
        self.latency_frames, self.stale_first_frame = latency_frames, bool(stale_first_frame)
        lim = rig.camera
        w, h = (rig.probe.width, rig.probe.height) if role == "probe" else (rig.scene.width, rig.scene.height)
        self.frame_metadata, self.ignore_exposure_requests = bool(frame_metadata), bool(ignore_exposure_requests)
        self._caps = Capabilities(lim.exposure_min_us, lim.exposure_max_us, step, lim.gain_min, lim.gain_max,
                                  w, h, self.sensor.bit_depth, self.frame_metadata,
                                  drain_frames=0 if self.frame_metadata else latency_frames + 1)
        self._rng = np.random.default_rng([self.seed, _ROLES.index(role)])
        self._rate: np.ndarray | None = None
        self._radiance: np.ndarray | None = None
        self._open = False
        self._seq = 0
        self._last_ts = 0
        self._stale_pending = False
        self._stale_setting: tuple[int, float] = (self._quantise(lim.default_exposure_us), float(lim.gain_min))
        # (first sequence number it applies to, exposure_us, gain), in request order
        self._settings: list[tuple[int, int, float]] = [(0, *self._stale_setting)]
        self._requested: tuple[int, float] = self._stale_setting  # what a UVC-like readback would say

    # ------------------------------------------------------------------ protocol
    def open(self) -> None:
        if self._open:
            return
        self._render()
        self._open = True
        if self.stale_first_frame:
            self._stale_pending = True
            self._open_ns = time.monotonic_ns()

    def close(self) -> None:
        if self._open:
            self._stale_setting = self._setting_for(self._seq)  # what a buffer would hold next time
        self._open = False

    @property
    def is_open(self) -> bool:
        return self._open

    def capabilities(self) -> Capabilities:
        return self._caps

    def set_exposure(self, exposure_us: int, gain: float = 1.0) -> None:
        """Request exposure (integer us, rounded to the step) and gain; applies ``latency_frames``
        frames later while streaming, or from the first frame when set before open()."""
        e, g = check_exposure(self._caps, exposure_us, gain)
        self._requested = (self._quantise(e), g)
        if self.ignore_exposure_requests:
            return
        start = self._seq + (self.latency_frames if self._open else 0)
        self._settings = [s for s in self._settings if s[0] < start] + [(start, self._quantise(e), g)]

    def capture(self, timeout_s: float = 2.0) -> Frame:
        self._require_open()
        if not (isinstance(timeout_s, (int, float)) and math.isfinite(timeout_s) and timeout_s > 0):
            raise DeviceError(f"capture timeout must be a positive number of seconds, got {timeout_s!r}")
        if self._stale_pending:
            self._stale_pending = False
            (e, g), ts = self._stale_setting, self._open_ns - _FRAME_INTERVAL_NS
        else:
            (e, g), ts = self._setting_for(self._seq), max(time.monotonic_ns(), self._last_ts + 1)
        self._last_ts = max(self._last_ts, ts)
        img = self.sensor.expose(None, e, g, self._rng, rate=self._rate)
        seq = self._seq
        while len(self._settings) > 1 and self._settings[1][0] <= seq:  # forget superseded settings
            self._settings.pop(0)
        self._seq += 1
        if not self.frame_metadata:
            e, g = self._requested
        return Frame(img, FrameMetadata(exposure_us=e, gain=g, sequence=seq, timestamp_ns=ts))

    def describe(self) -> dict:
        """backend/model/id/role, capabilities, ``camera`` (= manifest cameras.<role>) and, for the
        probe, ``probe`` (= manifest probe) and ``probe_to_world``; for the scene ``camera_to_world``
        is inside ``camera``."""
        cam = {"backend": "sim", "model": f"lightrig-sim-{self.role}", **self.sensor.manifest_entry()}
        out = {"backend": "sim", "model": cam["model"], "id": f"sim-{self.role}-{self.seed}", "role": self.role,
               "capabilities": self._caps.to_dict(), "camera": cam}
        if self.role == "probe":
            p = self.rig.probe
            if p.type == "mirror_ball":
                from sim.probe_render import mirror_ball_geometry

                intr = p.intrinsics()
                cam["intrinsics"] = intr.to_dict()
                out["probe"] = mirror_ball_geometry(intr, p.center, p.ball_radius)
            else:
                from sim.probe_render import fisheye_geometry

                out["probe"] = fisheye_geometry(p.fisheye_focal_px, p.fisheye_center_px, p.fov_deg)
            out["probe_to_world"] = p.rotation.tolist()
        else:
            cam["intrinsics"] = self.rig.scene.intrinsics().to_dict()
            cam["camera_to_world"] = self.rig.scene.camera_to_world.tolist()
        return out

    # ------------------------------------------------------------------ simulation
    def radiance(self) -> np.ndarray:
        """The cached noise-free radiance image (H, W, 3) float32 this camera sees."""
        self._render()
        return self._radiance

    def _render(self) -> None:
        if self._radiance is not None:
            return
        if self.role == "probe":
            from sim.probe_render import render_fisheye, render_mirror_ball

            p = self.rig.probe
            if p.type == "mirror_ball":
                img = render_mirror_ball(self.world, p.intrinsics(), p.center, p.ball_radius, p.rotation,
                                         p.supersample, p.jitter, self.seed, p.reflectivity)
            else:
                img = render_fisheye(self.world, p.width, p.height, p.fisheye_focal_px, p.fisheye_center_px,
                                     p.fov_deg, p.rotation, p.supersample, p.jitter, self.seed)
        else:
            from sim.scene_render import render_scene

            s = self.rig.scene
            img = render_scene(self.world, s.intrinsics(), s.camera_to_world, s.texture, s.supersample)
        self._radiance = img
        self._rate = self.sensor.electron_rate(img)

    def _quantise(self, e: int) -> int:
        return quantise_exposure(self._caps, e)

    def _setting_for(self, seq: int) -> tuple[int, float]:
        cur = self._settings[0][1:]
        for start, e, g in self._settings:
            if start <= seq:
                cur = (e, g)
        return cur


class PlaybackCamera(Camera):
    """A recorded take played back: capture() returns the frame recorded at the current setting.

    take_dir: a take directory (processing.formats.take format). role: "probe" or "scene". Frames recorded
    at the same exposure and gain are served in turn (cycling). Metadata comes from the manifest.
    """

    def __init__(self, take_dir, role: str = "probe"):
        if role not in _ROLES:
            raise DeviceError(f"unknown camera role {role!r} (known: {', '.join(_ROLES)})")
        try:
            self._take = read_take(take_dir, load_images=False)
        except TakeError as exc:
            raise DeviceError(f"playback: {exc}") from None
        recs = sorted(self._take.role(role), key=lambda r: r.sequence)
        if not recs:
            raise DeviceError(f"playback: take {take_dir} has no {role} frames")
        self.role = role
        self._by_setting: dict[tuple[int, float], list] = {}
        for r in recs:
            self._by_setting.setdefault((r.exposure_us, r.gain), []).append(r)
        self._current = (recs[0].exposure_us, recs[0].gain)
        self._next: dict[tuple[int, float], int] = {}
        self._open = False
        self._caps: Capabilities | None = None

    def _available(self) -> str:
        return ", ".join(f"{e} us @ gain {g:g}" for e, g in sorted(self._by_setting))

    def open(self) -> None:
        if self._open:
            return
        first = next(iter(self._by_setting.values()))[0]
        try:
            img = self._take.image(first)
        except TakeError as exc:
            raise DeviceError(f"playback: {exc}") from None
        exps = [e for e, _ in self._by_setting]
        gains = [g for _, g in self._by_setting]
        bits = {np.dtype(np.uint8): 8, np.dtype(np.uint16): 16}.get(img.dtype, 32)
        self._caps = Capabilities(min(exps), max(exps), math.gcd(*exps), min(gains), max(gains),
                                  img.shape[1], img.shape[0], bits, True)
        self._open = True

    def close(self) -> None:
        self._open = False

    @property
    def is_open(self) -> bool:
        return self._open

    def capabilities(self) -> Capabilities:
        if self._caps is None:
            self.open()
        return self._caps

    def set_exposure(self, exposure_us: int, gain: float = 1.0) -> None:
        """Select the recorded setting; DeviceError listing what the take holds if it has no match."""
        import numbers

        if isinstance(exposure_us, bool) or not isinstance(exposure_us, numbers.Integral):
            raise DeviceError(f"exposure must be an integer number of microseconds, got {exposure_us!r}")
        for e, g in self._by_setting:
            if e == int(exposure_us) and math.isclose(g, float(gain), rel_tol=1e-6):
                self._current = (e, g)
                return
        raise DeviceError(f"playback: take {self._take.name} has no {self.role} frame at {int(exposure_us)} us "
                          f"@ gain {float(gain):g} (available: {self._available()})")

    def capture(self, timeout_s: float = 2.0) -> Frame:
        self._require_open()
        recs = self._by_setting[self._current]
        i = self._next.get(self._current, 0)
        self._next[self._current] = (i + 1) % len(recs)
        r = recs[i]
        try:
            img = self._take.image(r)
        except TakeError as exc:
            raise DeviceError(f"playback: {exc}") from None
        return Frame(img, FrameMetadata(r.exposure_us, r.gain, r.sequence, r.timestamp_ns, dict(r.extra)))

    def describe(self) -> dict:
        m = self._take.manifest
        cam = dict(m.get("cameras", {}).get(self.role, {}))
        out = {"backend": "playback", "model": str(cam.get("model", "playback")), "id": str(Path(self._take.root)),
               "role": self.role, "camera": cam}
        if self.role == "probe":
            out["probe"] = dict(m["probe"])
            if "probe_to_world" in m:
                out["probe_to_world"] = m["probe_to_world"]
        return out
