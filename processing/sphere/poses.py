"""Camera poses in the conventions of docs/conventions.md (OpenCV camera axes in a +Y-up world)."""
from __future__ import annotations

import numpy as np

from processing.errors import InputError


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """camera_to_world 4x4 for a camera at ``eye`` looking at ``target``: x right, y down, z forward."""
    p, t, u = (np.asarray(x, dtype=np.float64) for x in (eye, target, up))
    fwd = t - p
    if np.linalg.norm(fwd) < 1e-12:
        raise InputError("look_at: camera position and target coincide")
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, u)
    if np.linalg.norm(right) < 1e-9:
        raise InputError("look_at: 'up' is parallel to the viewing direction")
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)  # right x down = forward: a right-handed OpenCV frame
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, down, fwd, p
    return m
