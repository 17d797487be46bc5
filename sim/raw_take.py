"""A simulated RAW take: the probe bracket as Bayer mosaics in DNG files, with ground truth.

The probe camera's noise-free radiance (``drivers.sim.SimCamera``, the packaged or given world and
rig) is exposed by a Bayer sensor (``sim.raw_sensor.RawSensor``: the rig's probe sensor, its
black and white levels, shot and read noise, clipping at the full well) at the rig configuration's
bracket, and each mosaic is written as a DNG (``sim.dng``) whose ExposureTime is the exact exposure
and whose levels are the sensor's. The manifest names the probe camera's response
``{"model": "linear"}`` (takes decode RAW frames to linear 16-bit RGB,
``processing.formats.raw_frames``) and its ``raw`` levels; the scene frame is the rig's usual
8-bit frame. ``truth/`` is the simulator's ground truth, as for every simulated take.
"""
from __future__ import annotations

import datetime as _dt
from fractions import Fraction
from pathlib import Path

import numpy as np

from processing.errors import InputError
from processing.formats.take import FrameRecord, write_take

FRAME_NS = 33_000_000  # a nominal 30 frames per second between frames


def record_raw_take(out: str | Path, seed: int = 1, world: str | Path | None = None, rig: str | Path | None = None,
                    probe: str | None = None, config: str | Path | None = None, probe_size: int | None = None,
                    scene_size: tuple[int, int] | None = None, black: int = 512, white: int = 15600,
                    progress=None) -> Path:
    """Write a take whose probe frames are simulated RAW (DNG) files; returns its path.

    ``seed`` seeds the sensor noise; ``black``/``white``: the RAW levels (raw units);
    ``progress(stage, i, n)`` is told of each frame, as ``rig.capture.record.record_sim_take`` tells it.
    """
    from drivers.sim import SimCamera
    from rig.capture.record import prepare_sim_recording
    from sim.dng import dng_bytes
    from sim.ground_truth import save_ground_truth
    from sim.raw_sensor import RawSensor

    out, cfg, simrig, w = prepare_sim_recording(out, world, rig, probe, config, probe_size, scene_size, even_probe=True)
    if simrig.probe.width % 2 or simrig.probe.height % 2:
        raise InputError(f"a RAW probe frame has even sides (a 2 x 2 Bayer pattern), the rig's is "
                         f"{simrig.probe.width} x {simrig.probe.height}")
    b = cfg["bracket"]
    exposures = [int(round(b["base_exposure_us"] * 2.0 ** (b["ev_step"] * i))) for i in range(b["count"])]
    gain = float(cfg["gain"]["value"])
    pcam = SimCamera("probe", world=w, rig=simrig, seed=seed)
    pdesc = pcam.describe()
    sensor = RawSensor(simrig.sensors["probe"], black=black, white=white)
    rng = np.random.default_rng([int(seed), 7])
    rad = pcam.radiance()
    t0 = 1_000_000_000
    frames: list[tuple[FrameRecord, bytes | np.ndarray]] = []
    for i, us in enumerate(exposures):
        t = Fraction(us, 1_000_000)
        mosaic = sensor.expose(rad, float(t), gain, rng)
        rec = FrameRecord("probe", f"probe_{i:03d}.dng", us, gain, i, t0 + i * FRAME_NS, {"raw": True})
        frames.append((rec, dng_bytes(mosaic, black, white, t, iso=int(round(100 * gain)),
                                      as_shot_neutral=sensor.as_shot_neutral)))
        if progress:
            progress("probe bracket", i + 1, len(exposures))
    scam = SimCamera("scene", world=w, rig=simrig, seed=seed)
    se_us = int(cfg["scene_exposure"]["exposure_us"])
    scene_img = scam.sensor.expose(scam.radiance(), se_us, 1.0, np.random.default_rng([int(seed), 8]))
    frames.append((FrameRecord("scene", "scene_000.png", se_us, 1.0, 0, t0 + len(exposures) * FRAME_NS), scene_img))
    if progress:
        progress("scene frame", 1, 1)
    shot, read = sensor.noise
    probe_cam = {"backend": "sim", "model": "lightrig-sim-probe-raw", "response": {"model": "linear"},
                 "radiance_per_unit": float(simrig.sensors["probe"].radiance_per_unit), "bit_depth": 16,
                 "raw": {"format": "DNG", "pattern": "RGGB", "black": black, "white": white,
                         "noise": {"shot": shot, "read": read}}}
    if "intrinsics" in pdesc["camera"]:
        probe_cam["intrinsics"] = pdesc["camera"]["intrinsics"]
    manifest = {
        "created": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "source": {"backend": "sim", "seed": int(seed), "world": str(world) if world else "packaged default",
                   "raw": True},
        "probe": pdesc["probe"], "probe_to_world": pdesc["probe_to_world"],
        "cameras": {"probe": probe_cam, "scene": scam.describe()["camera"]},
        "bracket": {"exposures_us": exposures, "gain": gain},
    }
    return write_take(out, manifest, frames, extras=lambda tmp: save_ground_truth(tmp, w, simrig))
