"""Probe geometry: where the pixels of a probe image look, one class per model.

A take's ``probe`` record (docs/take-format.md) is read once into one of these, and every stage
asks the object, never the record: the take reader, the unwrap, the pipeline, the daemon's frame
checks, capture's metering window and calibration.

- ``MirrorBall``: a chrome ball at ``distance`` ball radii (None: orthographic), its centre
  projecting to ``center_px``, of apparent radius ``radius_px``.
- ``EquidistantFisheye``: r = ``focal_px`` x theta about ``center_px``.
- ``OpenCVFisheye``: the Kannala-Brandt model of ``cv2.fisheye`` (K, D = k1..k4).
- ``Omnidir``: the unified (Mei) model of ``cv2.omnidir`` (K, D = k1 k2 p1 p2, xi).

Every fisheye sees the directions within ``fov_deg`` / 2 of its optical axis (camera +z).
Camera frame: OpenCV (x right, y down, z forward). All objects are immutable and hashable, so
the tables and masks derived from them are cached by value.
"""
from __future__ import annotations

import functools
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

import numpy as np

from processing.errors import InputError
from processing.probe.intrinsics import FOCAL_RANGE_PX, MAX_PIXELS_COORD, Intrinsics, implausible, is_number
from processing.probe.remap import RemapTable, cached
from processing.sphere import equirect

PROBE_TYPES = ("mirror_ball", "fisheye")
FISHEYE_MODELS = ("equidistant", "opencv_fisheye", "omnidir")


def _pow2_height(size_px: float, lo: int = 64, hi: int = 1024) -> int:
    """The largest power of two in [lo, hi] not above ``size_px`` (lo when it is smaller)."""
    h = lo
    while h * 2 <= size_px and h < hi:
        h *= 2
    return h


@functools.lru_cache(maxsize=8)
def _disc(h: int, w: int, cu: float, cv: float, r: float) -> np.ndarray:
    yy = (np.arange(h, dtype=np.float32) - cv)[:, None] ** 2
    xx = (np.arange(w, dtype=np.float32) - cu)[None, :] ** 2
    mask = xx + yy <= r * r
    mask.setflags(write=False)
    return mask


class ProbeGeometry(ABC):
    """What every probe model answers. The models are frozen dataclasses."""

    type: ClassVar[str]
    model: ClassVar[str]

    @abstractmethod
    def to_json(self) -> dict:
        """The manifest's ``probe`` record (``probe_from_json`` reads it back to an equal object)."""

    @property
    @abstractmethod
    def pixels_per_radian(self) -> float:
        """Image pixels per radian of view direction near the optical axis (the probe's resolution)."""

    @property
    def pixels_per_sr(self) -> float:
        """Sampling density of the image over the sphere of directions (pixels per steradian)."""
        return self.pixels_per_radian ** 2

    def default_env_height(self) -> int:
        """Equirect height the probe's resolution supports: a power of two in 64..1024 (for a
        fisheye, about the pixels across a quarter turn)."""
        return _pow2_height(self.pixels_per_radian * 1.57)

    def footprint(self, height: int, width: int) -> np.ndarray:
        """(height, width) bool, read-only: the pixels that see the environment (all of them when the
        probe's circle misses the frame entirely, so a check over it never divides by zero)."""
        mask = self._footprint(int(height), int(width))
        return mask if mask.any() else np.ones((height, width), dtype=bool)

    @abstractmethod
    def _footprint(self, height: int, width: int) -> np.ndarray:
        """The footprint as the model computes it (possibly empty)."""

    def check_frame(self, width: int, height: int) -> None:  # noqa: B027 (a fisheye fits any frame)
        """Raise InputError if the probe cannot be unwrapped from a ``width`` x ``height`` frame."""

    @abstractmethod
    def cropped(self, x0: float, y0: float) -> ProbeGeometry:
        """The same probe seen in a crop of the frame whose top-left pixel is (x0, y0)."""

    @abstractmethod
    def remap_table(self, probe_to_world: np.ndarray, out_h: int, supersample: int = 2,
                    intrinsics: Intrinsics | None = None) -> RemapTable:
        """The unwrap's table from world directions (an ``out_h``-row equirect map, ``supersample``^2
        samples per pixel) to probe-image pixels; cached. ``intrinsics``: the probe camera's, where
        the model needs them (the mirror ball)."""


def _pair(d: dict, key: str, what: str) -> tuple[float, float]:
    c = d.get(key)
    if not (isinstance(c, list) and len(c) == 2 and all(is_number(v) for v in c)):
        raise InputError(f"{what} '{key}' must be [u, v] in pixels")
    if max(abs(c[0]), abs(c[1])) > MAX_PIXELS_COORD:
        raise implausible(f"{what} '{key}' lies beyond {MAX_PIXELS_COORD:g} px")
    return float(c[0]), float(c[1])


def _positive(d: dict, key: str, message: str) -> float:
    v = d.get(key)
    if not (is_number(v) and v > 0):
        raise InputError(message)
    if not FOCAL_RANGE_PX[0] <= v <= MAX_PIXELS_COORD:
        raise implausible(f"probe '{key}' = {v:g} px is not a probe's ({FOCAL_RANGE_PX[0]:g}..{MAX_PIXELS_COORD:g})")
    return float(v)


@dataclass(frozen=True)
class MirrorBall(ProbeGeometry):
    """A mirror ball seen by a pinhole camera (``processing.probe.mirror_ball`` has the optics).

    center_px: where the ball's centre projects (through the lens distortion). radius_px: its
    apparent radius, sqrt(fx fy) tan(asin(1 / distance)). distance: camera to ball centre in ball
    radii, or None for the orthographic approximation. ellipse: the fitted outline, kept as
    calibration wrote it (informational: the unwrap uses the centre, radius and distance).
    """

    center_px: tuple[float, float]
    radius_px: float
    distance: float | None = None
    ellipse: dict | None = field(default=None, compare=False, repr=False)

    type: ClassVar[str] = "mirror_ball"
    model: ClassVar[str] = "mirror_ball"

    @classmethod
    def from_json(cls, d: dict) -> MirrorBall:
        c = _pair(d, "center_px", "probe")
        r = _positive(d, "radius_px", "probe 'radius_px' must be a positive number")
        dist = d.get("distance")
        if dist is not None and not (is_number(dist) and dist > 1.0):
            raise InputError("probe 'distance' (camera to ball centre, in ball radii) must be > 1, or null for orthographic")
        if dist is not None and dist > 1e9:
            raise implausible("probe 'distance' beyond 1e9 ball radii: give null (orthographic) for a ball that far")
        ellipse = d.get("ellipse")
        if ellipse is not None and not isinstance(ellipse, dict):
            raise InputError("probe 'ellipse' must be an object")
        return cls(c, r, None if dist is None else float(dist), ellipse)

    def to_json(self) -> dict:
        out = {"type": self.type, "center_px": list(self.center_px), "radius_px": self.radius_px,
               "distance": self.distance}
        if self.ellipse is not None:
            out["ellipse"] = self.ellipse
        return out

    @property
    def pixels_per_radian(self) -> float:
        # A pixel at radius rho reflects 2 asin(rho / r) from the view axis: r / 2 px per radian there.
        return self.radius_px / 2.0

    def default_env_height(self) -> int:
        return _pow2_height(self.radius_px)

    def _footprint(self, height: int, width: int) -> np.ndarray:
        return _disc(height, width, self.center_px[0], self.center_px[1], self.radius_px)

    def check_frame(self, width: int, height: int) -> None:
        (cu, cv), r = self.center_px, self.radius_px
        if cu - r < -0.5 or cv - r < -0.5 or cu + r > width - 0.5 or cv + r > height - 0.5:
            raise InputError(f"the ball (centre {cu:.1f},{cv:.1f}, radius {r:.1f} px) leaves the {width}x{height} frame")

    def cropped(self, x0: float, y0: float) -> MirrorBall:
        ellipse = self.ellipse
        if isinstance(ellipse, dict) and isinstance(ellipse.get("center_px"), list):
            ex, ey = ellipse["center_px"]
            ellipse = {**ellipse, "center_px": [ex - x0, ey - y0]}
        return replace(self, center_px=(self.center_px[0] - x0, self.center_px[1] - y0), ellipse=ellipse)

    def remap_table(self, probe_to_world, out_h, supersample=2, intrinsics=None) -> RemapTable:
        from processing.probe.mirror_ball import ball_table

        return ball_table(self, intrinsics, probe_to_world, out_h, supersample)


class Fisheye(ProbeGeometry):
    """The fisheye models' shared part: a field of view and a projection of camera-frame directions."""

    type: ClassVar[str] = "fisheye"
    fov_deg: float

    def project(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixel coordinates (u, v) of camera-frame directions ``d`` (..., 3), and which of them the
        lens sees (within ``fov_deg`` / 2 of the axis, and inside the model's domain)."""
        n = np.linalg.norm(d, axis=-1)
        d = d / np.where(n > 0, n, 1.0)[..., None]
        theta = np.arccos(np.clip(d[..., 2], -1.0, 1.0))
        rxy = np.hypot(d[..., 0], d[..., 1])
        cphi = np.where(rxy > 1e-12, d[..., 0] / np.maximum(rxy, 1e-12), 1.0)
        sphi = np.where(rxy > 1e-12, d[..., 1] / np.maximum(rxy, 1e-12), 0.0)
        u, v, ok = self._project(d, theta, cphi, sphi)
        return u, v, ok & (theta <= math.radians(self.fov_deg) / 2.0)

    @abstractmethod
    def _project(self, d, theta, cphi, sphi) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The model's pixel coordinates of unit directions ``d`` (theta from the axis, phi about it)
        and which of them it can image."""

    def _max_theta(self) -> float:
        """The widest angle from the axis the model can image (at most fov / 2)."""
        return math.radians(self.fov_deg) / 2.0

    def _footprint(self, height: int, width: int) -> np.ndarray:
        return _image_circle(self, height, width)

    def remap_table(self, probe_to_world, out_h, supersample=2, intrinsics=None) -> RemapTable:
        rot = np.asarray(probe_to_world, dtype=np.float64)

        def build() -> RemapTable:
            u, v, valid = self.project(equirect.directions(out_h * supersample) @ rot)
            return RemapTable(u.astype(np.float32), v.astype(np.float32), valid, supersample)

        return cached(("fisheye", self, rot.tobytes(), out_h, supersample), build)

    @staticmethod
    def _fov(d: dict) -> float:
        v = d.get("fov_deg")
        if not (is_number(v) and 0 < v <= 360):
            raise InputError("fisheye 'fov_deg' must be in (0, 360]")
        return float(v)


@functools.lru_cache(maxsize=8)
def _image_circle(lens: Fisheye, height: int, width: int, vertices: int = 1440) -> np.ndarray:
    """The pixels inside the image of the lens's widest circle of directions: a polygon of
    ``vertices`` points, filled (the fisheye models map circles about the axis to closed curves)."""
    import cv2

    th = lens._max_theta()
    phi = np.linspace(0.0, 2.0 * math.pi, vertices, endpoint=False)
    d = np.stack([math.sin(th) * np.cos(phi), math.sin(th) * np.sin(phi), np.full_like(phi, math.cos(th))], axis=-1)
    u, v, _ = lens.project(d)
    mask = np.zeros((height, width), np.uint8)
    pts = np.stack([u, v], axis=-1)
    pts = np.round(np.clip(pts, -8 * (width + height), 8 * (width + height)) * 16.0).astype(np.int32)  # 4 fraction bits
    cv2.fillPoly(mask, [pts.reshape(-1, 1, 2)], 1, lineType=cv2.LINE_8, shift=4)
    out = mask.astype(bool)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class EquidistantFisheye(Fisheye):
    """r = ``focal_px`` x theta about ``center_px`` (an ideal fisheye, any field of view to 360 deg)."""

    center_px: tuple[float, float]
    focal_px: float
    fov_deg: float

    model: ClassVar[str] = "equidistant"

    @classmethod
    def from_json(cls, d: dict) -> EquidistantFisheye:
        fov = cls._fov(d)
        c = _pair(d, "center_px", "fisheye")
        f = _positive(d, "focal_px", "fisheye 'focal_px' must be a positive number (pixels per radian)")
        return cls(c, f, fov)

    def to_json(self) -> dict:
        return {"type": self.type, "model": self.model, "center_px": list(self.center_px),
                "focal_px": self.focal_px, "fov_deg": self.fov_deg}

    @property
    def pixels_per_radian(self) -> float:
        return self.focal_px

    def _project(self, d, theta, cphi, sphi):
        r = self.focal_px * theta
        return self.center_px[0] + r * cphi, self.center_px[1] + r * sphi, np.ones(theta.shape, bool)

    def _footprint(self, height: int, width: int) -> np.ndarray:
        # The image circle is a circle: drawn exactly.
        return _disc(height, width, self.center_px[0], self.center_px[1], self.focal_px * math.radians(self.fov_deg) / 2)

    def cropped(self, x0: float, y0: float) -> EquidistantFisheye:
        return replace(self, center_px=(self.center_px[0] - x0, self.center_px[1] - y0))


def _k_matrix(d: dict, model: str, skew_key: str) -> tuple[float, float, float, float, float]:
    k = d.get("K")
    if not (isinstance(k, dict) and all(is_number(k.get(n)) for n in ("fx", "fy", "cx", "cy"))):
        raise InputError(f"fisheye model {model} needs 'K' with fx, fy, cx, cy")
    if not (k["fx"] > 0 and k["fy"] > 0):
        raise InputError(f"fisheye model {model}: K's focal lengths fx, fy must be positive")
    lo, hi = FOCAL_RANGE_PX
    if not (lo <= k["fx"] <= hi and lo <= k["fy"] <= hi) or max(abs(k["cx"]), abs(k["cy"])) > MAX_PIXELS_COORD:
        raise implausible(f"fisheye model {model}: K's fx, fy must lie in {lo:g}..{hi:g} px, cx, cy within "
                          f"{MAX_PIXELS_COORD:g} px")
    skew = k.get(skew_key, 0.0)
    if not is_number(skew):
        raise InputError(f"fisheye model {model}: K's '{skew_key}' must be a number")
    return float(k["fx"]), float(k["fy"]), float(k["cx"]), float(k["cy"]), float(skew)


def _coefficients(d: dict, model: str) -> tuple[float, float, float, float]:
    dist = d.get("D", [])
    if not (isinstance(dist, list) and len(dist) <= 4 and all(is_number(v) for v in dist)):
        raise InputError(f"fisheye model {model}: 'D' must be a list of up to 4 numbers")
    if any(abs(v) > 1e3 for v in dist):
        raise implausible(f"fisheye model {model}: 'D' coefficients beyond 1e3")
    return tuple(float(v) for v in (list(dist) + [0.0] * 4)[:4])  # type: ignore[return-value]


@dataclass(frozen=True)
class _KFisheye(Fisheye):
    """A fisheye with an OpenCV camera matrix K (fx, fy, cx, cy and a skew) and coefficients D;
    the models add their own fields after these."""

    fx: float
    fy: float
    cx: float
    cy: float
    skew: float
    D: tuple[float, float, float, float]
    _skew_key: ClassVar[str]

    def _k_json(self) -> dict:
        k = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}
        if self.skew:
            k[self._skew_key] = self.skew
        return k

    @property
    def focal(self) -> float:
        return math.sqrt(self.fx * self.fy)

    def cropped(self, x0: float, y0: float):
        return replace(self, cx=self.cx - x0, cy=self.cy - y0)


def kannala_brandt_theta_d(theta, D):
    """The Kannala-Brandt distorted angle theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8),
    radians, for ``D`` = (k1, k2, k3, k4) (Kannala & Brandt, IEEE TPAMI 2006; ``cv2.fisheye``'s model)."""
    k1, k2, k3, k4 = D
    t2 = theta * theta
    return theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))


@dataclass(frozen=True)
class OpenCVFisheye(_KFisheye):
    """The Kannala-Brandt model of ``cv2.fisheye``: theta_d = theta (1 + k1 theta^2 + ... + k4 theta^8),
    then x = theta_d cos phi, y = theta_d sin phi, u = fx (x + alpha y) + cx, v = fy y + cy.
    Evaluated from theta itself, so it also serves lenses past 180 deg, where cv2.fisheye cannot go."""

    fov_deg: float

    model: ClassVar[str] = "opencv_fisheye"
    _skew_key: ClassVar[str] = "alpha"

    @classmethod
    def from_json(cls, d: dict) -> OpenCVFisheye:
        fov = cls._fov(d)
        return cls(*_k_matrix(d, cls.model, cls._skew_key), _coefficients(d, cls.model), fov)

    def to_json(self) -> dict:
        return {"type": self.type, "model": self.model, "K": self._k_json(), "D": list(self.D), "fov_deg": self.fov_deg}

    @property
    def pixels_per_radian(self) -> float:
        return self.focal  # d theta_d / d theta = 1 on the axis

    def _theta_d(self, theta):
        return kannala_brandt_theta_d(theta, self.D)

    def _project(self, d, theta, cphi, sphi):
        td = self._theta_d(theta)
        x, y = td * cphi, td * sphi
        return self.fx * (x + self.skew * y) + self.cx, self.fy * y + self.cy, np.ones(theta.shape, bool)


@dataclass(frozen=True)
class Omnidir(_KFisheye):
    """The unified (Mei) model of ``cv2.omnidir``: the unit ray shifted by ``xi`` along the axis and
    projected, then radial-tangential distortion D = (k1, k2, p1, p2) and K with skew ``s``."""

    xi: float
    fov_deg: float

    model: ClassVar[str] = "omnidir"
    _skew_key: ClassVar[str] = "s"

    @classmethod
    def from_json(cls, d: dict) -> Omnidir:
        fov = cls._fov(d)
        k = _k_matrix(d, cls.model, cls._skew_key)
        coeffs = _coefficients(d, cls.model)
        xi = d.get("xi")
        if not (is_number(xi) and xi >= 0):
            raise InputError("fisheye model omnidir needs a non-negative 'xi'")
        if xi > 1e3:
            raise implausible("fisheye model omnidir: 'xi' beyond 1e3")
        return cls(*k, coeffs, float(xi), fov)

    def to_json(self) -> dict:
        return {"type": self.type, "model": self.model, "K": self._k_json(), "D": list(self.D), "xi": self.xi,
                "fov_deg": self.fov_deg}

    @property
    def pixels_per_radian(self) -> float:
        return self.focal / (1.0 + self.xi)  # r = sin(theta) / (cos(theta) + xi) ~ theta / (1 + xi) on the axis

    def _max_theta(self) -> float:
        # The ray is imaged while cos(theta) + xi > 0.
        limit = math.acos(-self.xi) - 1e-6 if self.xi < 1.0 else math.pi
        return min(super()._max_theta(), limit)

    def _project(self, d, theta, cphi, sphi):
        k1, k2, p1, p2 = self.D
        den = d[..., 2] + self.xi
        valid = den > 1e-9
        den = np.where(valid, den, 1.0)
        x, y = d[..., 0] / den, d[..., 1] / den
        r2 = x * x + y * y
        rad = 1 + k1 * r2 + k2 * r2 * r2
        xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return self.fx * xd + self.skew * yd + self.cx, self.fy * yd + self.cy, valid


_FISHEYES: dict[str, type[Fisheye]] = {"equidistant": EquidistantFisheye, "opencv_fisheye": OpenCVFisheye,
                                        "omnidir": Omnidir}


def probe_from_json(d: Any) -> ProbeGeometry:
    """Read and validate a manifest's ``probe`` record (raises InputError with one line).

    Keys a model does not use are ignored (a calibration's record carries extra facts, such as
    the ball's size in metres).
    """
    if not isinstance(d, dict):
        raise InputError("'probe' must be an object")
    kind = d.get("type")
    if kind == "mirror_ball":
        return MirrorBall.from_json(d)
    if kind == "fisheye":
        model = d.get("model", "equidistant")
        if model not in _FISHEYES:
            raise InputError(f"unknown fisheye model {model!r} (known: {', '.join(FISHEYE_MODELS)})")
        return _FISHEYES[model].from_json(d)
    raise InputError(f"unknown probe type {kind!r} (known: {', '.join(PROBE_TYPES)})")
