"""Write the simulator's ground truth next to a take: environment map, lights, cameras.

    truth/environment.exr  equirect (h, 2h) RGB float32 radiance (processing/equirect.py layout)
    truth/lights.json      World.lights_truth()
    truth/cameras.json     per role: intrinsics, pose, sensor parameters and the manifest entries

Every file is written under a temporary name in the same directory and renamed into place.
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

from sim.rig import SimRig
from sim.world import World


def _atomic(path: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_exr(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Write an (H, W, 3) float32 image as a ZIP-compressed scanline EXR, atomically."""
    import OpenEXR

    img = np.ascontiguousarray(rgb, dtype=np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    _atomic(Path(path), lambda tmp: OpenEXR.File(header, {"RGB": img}).write(tmp))


def _write_json(path: Path, obj) -> None:
    def w(tmp):
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(obj, fh, indent=1)
            fh.flush()
            os.fsync(fh.fileno())
    _atomic(path, w)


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
    _write_json(truth / "lights.json", world.lights_truth())
    _write_json(truth / "cameras.json", cameras_truth(world, rig))
    return truth
