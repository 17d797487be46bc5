"""Record a take from the simulated rig through the same camera protocol real hardware uses."""
from __future__ import annotations

import datetime as _dt
import logging
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

import drivers
from processing.errors import InputError
from processing.formats.take import Frame, frame_records, write_take
from processing.hdr import response
from rig.capture.bracket import BracketPlan, capture_bracket, capture_verified
from rig.capture.config import load_rig_config

log = logging.getLogger(__name__)


def meter_scene(camera, start_us: int, target: float, inverse: np.ndarray, iterations: int = 4) -> Frame:
    """Auto-expose: scale the exposure until the median pixel's linear value is near ``target``.

    ``inverse`` is the camera's (3, 2**bits) inverse response; each step is a verified capture, and
    the factor per step is bounded to 16x so a wrong first guess cannot overshoot wildly.
    """
    caps = camera.capabilities()
    e = int(start_us)
    frame = None
    for _ in range(iterations):
        frame, _ = capture_verified(camera, e, 1.0)
        img = frame.image
        top = inverse.shape[1] - 1
        lin = np.stack([inverse[c][np.minimum(img[..., c], top)] for c in range(3)], -1).mean(axis=-1)
        med = float(np.median(lin))
        if med <= 0:
            factor = 8.0
        else:
            factor = target / med
        if 0.8 < factor < 1.25:
            break
        e = int(np.clip(e * np.clip(factor, 1 / 16, 16), caps.exposure_min_us, caps.exposure_max_us))
    return frame


def prepare_sim_recording(out, world, rig, probe, config, probe_size, scene_size, even_probe: bool = False):
    """What a simulated recording starts from: (out as a Path, refused if it exists; the rig
    config; the simulated rig with the probe type and frame sizes asked for; the world).
    ``even_probe`` rounds the probe's size up to even sides (a RAW frame's 2 x 2 Bayer pattern)."""
    from sim.rig import load_sim_rig
    from sim.world import World

    out = Path(out)
    if out.exists():
        raise InputError(f"take {out} already exists; choose another --out (takes are never overwritten)")
    cfg = load_rig_config(config)
    simrig = load_sim_rig(rig)
    if probe is not None:
        simrig = replace(simrig, probe=replace(simrig.probe, type=probe))
    if probe_size:
        side = probe_size + probe_size % 2 if even_probe else probe_size
        simrig = simrig.with_size("probe", side, side)
    if scene_size:
        simrig = simrig.with_size("scene", *scene_size)
    w = World.from_toml(world) if world is not None else simrig.load_world()
    return out, cfg, simrig, w


def record_sim_take(out: str | Path, seed: int = 1, world: str | Path | None = None, rig: str | Path | None = None,
                    probe: str | None = None, config: str | Path | None = None,
                    progress: Callable[[str, int, int], None] | None = None, probe_size: int | None = None,
                    scene_size: tuple[int, int] | None = None, frame_format: str = "png") -> Path:
    """Capture a probe bracket and a scene frame from the simulated rig; write a take with ground truth.

    ``frame_format``: ``png`` or ``tiff`` (uncompressed, fast to read; see processing.formats.take.frame_records).
    """
    from sim.ground_truth import save_ground_truth

    out, cfg, simrig, w = prepare_sim_recording(out, world, rig, probe, config, probe_size, scene_size)
    b = cfg["bracket"]
    plan = BracketPlan.geometric(b["base_exposure_us"], b["count"], b["ev_step"], cfg["gain"]["value"])
    step = (lambda i, n: progress("probe bracket", i, n)) if progress else None
    with drivers.open_camera("sim", role="probe", world=w, rig=simrig, seed=seed) as cam:
        probe_frames = capture_bracket(cam, plan, step)
        pdesc = cam.describe()
    se = cfg["scene_exposure"]
    with drivers.open_camera("sim", role="scene", world=w, rig=simrig, seed=seed) as cam:
        sdesc = cam.describe()
        if se["auto"]:
            inv = response.inverse_table(sdesc["camera"].get("response"), cam.capabilities().bit_depth)
            scene_frame = meter_scene(cam, se["exposure_us"], float(se["target"]), inv)
        else:
            scene_frame, _ = capture_verified(cam, se["exposure_us"], 1.0)
    if progress:
        progress("scene frame", 1, 1)
    manifest = {
        "created": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "source": {"backend": "sim", "seed": int(seed), "world": str(world) if world else "packaged default"},
        "probe": pdesc["probe"],
        "probe_to_world": pdesc["probe_to_world"],
        "cameras": {"probe": pdesc["camera"], "scene": sdesc["camera"]},
        "bracket": {"exposures_us": list(plan.exposures_us), "gain": plan.gain},
    }
    frames = (frame_records("probe", probe_frames, frame_format=frame_format)
              + frame_records("scene", [scene_frame], frame_format=frame_format))
    path = write_take(out, manifest, frames, extras=lambda tmp: save_ground_truth(tmp, w, simrig))
    log.info("recorded %s: %d probe frames, 1 scene frame", path, len(probe_frames))
    return path
