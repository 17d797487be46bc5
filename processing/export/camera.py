"""maps.json's ``scene_camera`` read for the exports: checked intrinsics and a rigid pose."""
from __future__ import annotations

import math

import numpy as np

from processing.errors import InputError

KEYS = ("fx", "fy", "cx", "cy", "width", "height")


def scene_camera(meta: dict) -> tuple[dict[str, float], np.ndarray] | None:
    """(intrinsics {fx, fy, cx, cy, width, height} as floats, camera_to_world 4 x 4) from maps.json's
    ``scene_camera`` (OpenCV camera axes), or None where the products record none.

    Raises ``InputError`` for a camera that is there but unusable: missing or non-numeric
    intrinsics, non-positive focal lengths or size, or a pose that is not a rigid transform.
    """
    cam = meta.get("scene_camera")
    if not cam:
        return None
    intr = cam.get("intrinsics") if isinstance(cam, dict) else None
    if not isinstance(intr, dict) or any(k not in intr for k in KEYS):
        raise InputError(f"maps.json: scene_camera intrinsics need {', '.join(KEYS)}")
    try:
        vals = {k: float(intr[k]) for k in KEYS}
        m = np.asarray(cam.get("camera_to_world"), dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("maps.json: scene_camera has a non-numeric value") from None
    if not all(math.isfinite(v) for v in vals.values()) or min(vals["fx"], vals["fy"], vals["width"], vals["height"]) <= 0:
        raise InputError("maps.json: scene_camera intrinsics must be finite, fx, fy, width and height positive")
    r = m[:3, :3] if m.shape == (4, 4) else None
    if r is None or not np.isfinite(m).all() or not np.allclose(r.T @ r, np.eye(3), atol=1e-4) or np.linalg.det(r) < 0:
        raise InputError("maps.json: scene_camera camera_to_world must be a 4 x 4 rigid transform (rotation and translation)")
    return vals, m
