"""Write the simulator's ground truth next to a take: environment map, lights, cameras.

    truth/environment.exr  equirect (h, 2h) RGB float32 radiance (processing/sphere/equirect.py layout)
    truth/lights.json      World.lights_truth()
    truth/cameras.json     per role: intrinsics, pose, sensor parameters and the manifest entries

Every file is written under a temporary name in the same directory and renamed into place.
"""
from __future__ import annotations

import os
from pathlib import Path

from processing.formats.image_files import write_exr
from processing.formats.jsonio import write_json
from sim.rig import SimRig
from sim.world import World


def cameras_truth(world: World, rig: SimRig) -> dict:
    """Per role the exact camera model: intrinsics, pose, sensor and manifest entries (JSON-ready)."""
    from drivers.sim import SimCamera

    out = {}
    for role in ("probe", "scene"):
        d = SimCamera(role, world=world, rig=rig).describe()
        out[role] = {**d, "sensor": rig.sensors[role].to_dict()}
    return out


def save_ground_truth(directory: str | os.PathLike, world: World, rig: SimRig, env_height: int = 256,
                      supersample: int = 4) -> Path:
    """Write ``directory/truth/{environment.exr, lights.json, cameras.json}``; returns the truth folder."""
    truth = Path(directory) / "truth"
    truth.mkdir(parents=True, exist_ok=True)
    write_exr(truth / "environment.exr", world.render_equirect(env_height, supersample))
    write_json(truth / "lights.json", world.lights_truth())
    write_json(truth / "cameras.json", cameras_truth(world, rig))
    return truth
