"""A camera's intrinsics (OpenCV's pinhole or fisheye model) and projecting through them.

The JSON record is a take manifest's ``cameras.<role>.intrinsics`` (docs/take-format.md):
``fx, fy, cx, cy`` in pixels, optional ``width``, ``height``, ``distortion`` (OpenCV's order) and
``model`` (``pinhole``, the default, or ``fisheye`` for ``cv2.fisheye``'s k1..k4).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from processing.errors import InputError

DISTORTION_LENGTHS = (0, 4, 5, 8, 12, 14)  # the coefficient counts OpenCV's pinhole model accepts
CAMERA_MODELS = ("pinhole", "fisheye")


# Beyond these, values are finite but no camera has them; the maths would overflow or underflow.
MAX_PIXELS_COORD = 1e7  # a principal point, a centre, a radius, in pixels
FOCAL_RANGE_PX = (1e-3, 1e7)


def is_number(x: Any) -> bool:
    """A finite int or float (not a bool): what every numeric manifest field must be."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def implausible(message: str) -> InputError:
    """The error for a finite value no camera or probe has (kind ``implausible``)."""
    return InputError(message, kind="implausible")


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels; ``distortion`` in OpenCV's order for ``model``.

    width, height: the image size they were calibrated for (0: unknown).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] = ()
    model: str = "pinhole"

    @classmethod
    def from_json(cls, d: Any, width: int = 0, height: int = 0) -> Intrinsics:
        """Validate and read an intrinsics record; ``width``/``height`` where the record has none.

        Raises InputError with one line (the caller names where the record came from).
        """
        if not isinstance(d, dict) or not all(is_number(d.get(k)) for k in ("fx", "fy", "cx", "cy")):
            raise InputError("intrinsics needs numbers fx, fy, cx, cy")
        if not (d["fx"] > 0 and d["fy"] > 0):
            raise InputError("intrinsics: focal lengths fx, fy must be positive")
        lo, hi = FOCAL_RANGE_PX
        if not (lo <= d["fx"] <= hi and lo <= d["fy"] <= hi) or max(abs(d["cx"]), abs(d["cy"])) > MAX_PIXELS_COORD:
            raise implausible(f"intrinsics: fx, fy must lie in {lo:g}..{hi:g} px and cx, cy within {MAX_PIXELS_COORD:g} px")
        model = d.get("model", "pinhole")
        if model not in CAMERA_MODELS:
            raise InputError(f"intrinsics: unknown model {model!r} (known: {', '.join(CAMERA_MODELS)})")
        dist = d.get("distortion", []) or []
        if not (isinstance(dist, list) and all(is_number(v) for v in dist)):
            raise InputError("intrinsics.distortion must be a list of numbers")
        if any(abs(v) > 1e6 for v in dist):
            raise implausible("intrinsics.distortion: coefficients beyond 1e6")
        if model == "fisheye" and len(dist) not in (0, 4):
            raise InputError(f"intrinsics.distortion has {len(dist)} coefficients; the fisheye model takes k1 k2 k3 k4")
        if model == "pinhole" and len(dist) not in DISTORTION_LENGTHS:
            raise InputError(f"intrinsics.distortion has {len(dist)} coefficients; OpenCV's models take "
                             f"{', '.join(map(str, DISTORTION_LENGTHS[1:]))} (k1 k2 p1 p2 [k3 [k4 k5 k6 "
                             "[s1 s2 s3 s4 [tx ty]]]]), or none")
        size = []
        for key, default in (("width", width), ("height", height)):
            v = d.get(key, default)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 0):
                raise InputError(f"intrinsics.{key} must be a whole number of pixels")
            size.append(v)
        return cls(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), size[0], size[1],
                   tuple(float(v) for v in dist), model)

    def to_json(self) -> dict:
        out: dict = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}
        if self.width and self.height:
            out.update(width=self.width, height=self.height)
        if self.distortion:
            out["distortion"] = list(self.distortion)
        if self.model != "pinhole":
            out["model"] = self.model
        return out

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)


def project(p: np.ndarray, k: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (u, v) of camera-frame points ``p`` (..., 3) through ``k``."""
    if any(k.distortion):
        import cv2

        pts = p.reshape(-1, 1, 3).astype(np.float64)
        dist = np.asarray(k.distortion, dtype=np.float64)
        if k.model == "fisheye":
            uv, _ = cv2.fisheye.projectPoints(pts, np.zeros(3), np.zeros(3), k.matrix, dist)
        else:
            uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), k.matrix, dist)
        uv = uv.reshape(p.shape[:-1] + (2,))
        return uv[..., 0], uv[..., 1]
    z = np.where(p[..., 2] > 1e-12, p[..., 2], 1e-12)
    return k.fx * p[..., 0] / z + k.cx, k.fy * p[..., 1] / z + k.cy


def pixel_ray(u: float, v: float, k: Intrinsics) -> np.ndarray:
    """The camera ray through an image point, undoing lens distortion when the intrinsics have it."""
    if any(k.distortion):
        import cv2

        pt = np.array([[[u, v]]], dtype=np.float64)
        dist = np.asarray(k.distortion, dtype=np.float64)
        und = cv2.fisheye.undistortPoints(pt, k.matrix, dist) if k.model == "fisheye" else \
            cv2.undistortPoints(pt, k.matrix, dist)
        x, y = und.reshape(2)
        return np.array([x, y, 1.0])
    return np.array([(u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0])
