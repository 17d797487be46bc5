"""A synthetic lighting world: an environment at infinity with exactly known radiance.

Units: radiance is scene-linear RGB in absolute units (W sr^-1 m^-2-like); solid angle in sr;
irradiance is radiance x sr. World frame as in ``processing/sphere/equirect.py``: right-handed, +Y up,
-Z forward. Azimuth is measured from -Z towards +X (so azimuth 90 deg is +X and equirect
u = 0.5 + azimuth / 360 deg); elevation is the angle above the horizon plane y = 0.

Compositing rule: a light *replaces* what lies behind it (the sun disc is the sun, not sun + sky).
Suns are drawn over area lights; among lights of one kind the later one in the file wins.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from processing.errors import InputError
from processing.schema import NUMBER, check_keys, check_value, number_list
from processing.sphere import equirect

# the keys of each table, in the order error messages list them
_TOP_KEYS = ("area_light", "ground", "sky", "sun")
_SKY_KEYS = ("horizon", "zenith")
_GROUND_KEYS = ("albedo", "radiance")
_SUN_KEYS = ("angular_radius_deg", "azimuth_deg", "direction", "elevation_deg", "name", "radiance")
_AREA_KEYS = ("azimuth_deg", "center", "elevation_deg", "half_u", "half_v", "height_deg", "name", "radiance",
              "width_deg")


def _unit_rows(d: np.ndarray) -> np.ndarray:
    """Normalise (..., 3); zero vectors become +Y (the equirect top pole) so nothing is NaN."""
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    out = d / np.where(n > 0, n, 1.0)
    zero = n[..., 0] <= 0
    if np.any(zero):
        out[zero] = (0.0, 1.0, 0.0)
    return out


def azel_to_dir(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit world direction for an azimuth (from -Z towards +X) and elevation (above y = 0), degrees."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([math.cos(el) * math.sin(az), math.sin(el), -math.cos(el) * math.cos(az)])


def _basis(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing ``axis`` to an orthonormal basis."""
    helper = np.array([0.0, 1.0, 0.0]) if abs(axis[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(helper, axis)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(axis, e1)


# --------------------------------------------------------------------------- validation helpers
def _err(ctx: str, msg: str) -> InputError:
    return InputError(f"world: {ctx}: {msg}")


def _num(d: dict, key: str, ctx: str) -> float:
    if key not in d:
        raise _err(ctx, f"missing '{key}'")
    return float(check_value(d[key], NUMBER, f"{ctx} {key}", "world"))


def _vec3(d: dict, key: str, ctx: str, nonneg: bool = False) -> np.ndarray:
    a = np.array(number_list(d.get(key), 3, f"{ctx} {key}", "world"), dtype=np.float64)
    if nonneg and np.any(a < 0):
        raise _err(ctx, f"'{key}' must not be negative, got {d[key]!r}")
    return a


# --------------------------------------------------------------------------- components
@dataclass(frozen=True)
class Sun:
    """A disc of uniform radiance around ``direction`` (unit, towards the sun)."""

    direction: np.ndarray
    angular_radius: float  # radians
    radiance: np.ndarray
    name: str = "sun"

    @property
    def solid_angle(self) -> float:
        """Exact solid angle of the disc, 2 pi (1 - cos r), sr (written with sin^2 to stay exact when small)."""
        return 4.0 * math.pi * math.sin(self.angular_radius / 2.0) ** 2

    def contains(self, dirs: np.ndarray) -> np.ndarray:
        return dirs @ self.direction >= math.cos(self.angular_radius)

    def footprint(self, n: int = 48) -> tuple[np.ndarray, np.ndarray]:
        """Directions (n*2n, 3) and exact solid angles covering the disc (rings uniform in cos)."""
        ca = 1.0 - (np.arange(n) + 0.5) / n * (1.0 - math.cos(self.angular_radius))
        sa = np.sqrt(np.maximum(0.0, 1.0 - ca * ca))
        b = (np.arange(2 * n) + 0.5) / (2 * n) * 2.0 * math.pi
        e1, e2 = _basis(self.direction)
        d = (ca[:, None, None] * self.direction
             + sa[:, None, None] * (np.cos(b)[None, :, None] * e1 + np.sin(b)[None, :, None] * e2))
        w = np.full(n * 2 * n, self.solid_angle / (n * 2 * n))
        return d.reshape(-1, 3), w


@dataclass(frozen=True)
class AreaLight:
    """A parallelogram seen from the origin: points center + s half_u + t half_v, |s|, |t| <= 1."""

    center: np.ndarray
    half_u: np.ndarray
    half_v: np.ndarray
    radiance: np.ndarray
    name: str = "area_light"

    @property
    def corners(self) -> np.ndarray:
        c, a, b = self.center, self.half_u, self.half_v
        return np.array([c - a - b, c + a - b, c + a + b, c - a + b])

    @property
    def solid_angle(self) -> float:
        """Exact solid angle (sr) of the quad: two spherical triangles (Van Oosterom and Strackee)."""
        v = self.corners
        return _triangle_solid_angle(v[0], v[1], v[2]) + _triangle_solid_angle(v[0], v[2], v[3])

    @property
    def vector_irradiance(self) -> np.ndarray:
        """Exact integral of the unit direction over the quad's solid angle (Arvo's edge formula)."""
        v = self.corners / np.linalg.norm(self.corners, axis=1, keepdims=True)
        total = np.zeros(3)
        for i in range(4):
            p, q = v[i], v[(i + 1) % 4]
            cr = np.cross(p, q)
            s = np.linalg.norm(cr)
            if s > 0:
                total += math.atan2(s, float(p @ q)) * cr / s
        total *= 0.5
        return total if total @ self.center >= 0 else -total

    def contains(self, dirs: np.ndarray) -> np.ndarray:
        n = np.cross(self.half_u, self.half_v)
        cn = float(self.center @ n)
        den = dirs @ n
        ok = den * cn > 0  # the ray from the origin meets the plane in front
        lam = cn / np.where(ok, den, 1.0)
        p = lam[..., None] * dirs - self.center
        a, b = self.half_u, self.half_v
        g = np.array([[a @ a, a @ b], [a @ b, b @ b]])
        gi = np.linalg.inv(g)
        pa, pb = p @ a, p @ b
        s = gi[0, 0] * pa + gi[0, 1] * pb
        t = gi[1, 0] * pa + gi[1, 1] * pb
        return ok & (np.abs(s) <= 1.0) & (np.abs(t) <= 1.0)

    def footprint(self, n: int = 64) -> tuple[np.ndarray, np.ndarray]:
        """Directions (n*n, 3) and solid angles over the quad (midpoint rule on the parallelogram)."""
        s = (np.arange(n) + 0.5) / n * 2.0 - 1.0
        x = (self.center + s[:, None, None] * self.half_u + s[None, :, None] * self.half_v).reshape(-1, 3)
        r = np.linalg.norm(x, axis=1)
        nrm = np.cross(self.half_u, self.half_v)
        w = np.abs(x @ nrm) / r ** 3 * (2.0 / n) ** 2
        return x / r[:, None], w

    @property
    def bounding_half_angle(self) -> float:
        axis = self.vector_irradiance / max(np.linalg.norm(self.vector_irradiance), 1e-300)
        v = self.corners / np.linalg.norm(self.corners, axis=1, keepdims=True)
        return float(np.arccos(np.clip(v @ axis, -1.0, 1.0)).max())

    @property
    def smallest_half_angle(self) -> float:
        """Rough angular half-size of the quad's shorter side (sets the sampling density)."""
        d = float(np.linalg.norm(self.center))
        return math.atan2(min(np.linalg.norm(self.half_u), np.linalg.norm(self.half_v)), d)


def _triangle_solid_angle(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
    la, lb, lc = np.linalg.norm(a), np.linalg.norm(b), np.linalg.norm(c)
    num = abs(float(a @ np.cross(b, c)))
    den = la * lb * lc + float(a @ b) * lc + float(a @ c) * lb + float(b @ c) * la
    return 2.0 * math.atan2(num, den) % (2.0 * math.pi)


# --------------------------------------------------------------------------- the world
@dataclass
class World:
    """An environment at infinity: sky gradient, ground, sun discs and area lights.

    ``sky_zenith``/``sky_horizon``: radiance at elevation 90 deg and 0 deg, linearly interpolated
    in elevation angle. Below the horizon the ground has ``ground_radiance``; when the file gives
    ``albedo`` instead, ground radiance = albedo x E_up / pi with E_up the irradiance of everything
    above the horizon on an upward normal (a Lambertian ground lit by the sky and lights, no shadows).
    """

    sky_zenith: np.ndarray
    sky_horizon: np.ndarray
    ground_radiance: np.ndarray
    suns: list[Sun]
    areas: list[AreaLight]

    # ---------------------------------------------------------------- construction
    @classmethod
    def from_toml(cls, path: str | Path) -> World:
        """Read a world file; raises InputError (one line) for a missing, unreadable or invalid file."""
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise InputError(f"world file {p} does not exist") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"world file {p} is unreadable ({exc})") from None
        except tomllib.TOMLDecodeError as exc:
            raise InputError(f"world file {p} is not valid TOML ({exc})") from None
        return cls.from_dict(data)

    @classmethod
    def from_dict(cls, d: dict) -> World:
        """Validate a world description (the TOML's table structure) and build it."""
        check_keys(d, _TOP_KEYS, "the top level", "world")
        sky = check_keys(d.get("sky", {}), _SKY_KEYS, "[sky]", "world")
        for k in _SKY_KEYS:
            if k not in sky:
                raise _err("[sky]", f"missing '{k}'")
        zen = _vec3(sky, "zenith", "[sky]", nonneg=True)
        hor = _vec3(sky, "horizon", "[sky]", nonneg=True)
        ground = check_keys(d.get("ground", {}), _GROUND_KEYS, "[ground]", "world")
        if ("radiance" in ground) == ("albedo" in ground):
            raise _err("[ground]", "give exactly one of 'radiance' or 'albedo'")
        suns = [_parse_sun(s, i) for i, s in enumerate(_list_of_tables(d, "sun"))]
        areas = [_parse_area(a, i) for i, a in enumerate(_list_of_tables(d, "area_light"))]
        world = cls(zen, hor, np.zeros(3), suns, areas)
        if "radiance" in ground:
            world.ground_radiance = _vec3(ground, "radiance", "[ground]", nonneg=True)
        else:
            albedo = _vec3(ground, "albedo", "[ground]", nonneg=True)
            if np.any(albedo > 1):
                raise _err("[ground]", f"'albedo' must be in [0, 1], got {albedo.tolist()}")
            e_up = world.irradiance(np.array([0.0, 1.0, 0.0]))  # ground is still 0 and unseen from +Y
            world.ground_radiance = albedo * e_up / math.pi
        return world

    # ---------------------------------------------------------------- evaluation
    def background(self, dirs: np.ndarray) -> np.ndarray:
        """Sky and ground radiance (..., 3) float64 for unit directions (..., 3), lights ignored."""
        y = np.clip(dirs[..., 1], -1.0, 1.0)
        t = np.arcsin(np.clip(y, 0.0, 1.0))[..., None] / (math.pi / 2.0)
        sky = self.sky_horizon + t * (self.sky_zenith - self.sky_horizon)
        return np.where((y >= 0)[..., None], sky, self.ground_radiance)

    def radiance(self, dirs: np.ndarray, suns: int | None = None) -> np.ndarray:
        """Exact radiance (..., 3) float64 seen along directions (..., 3) (normalised here; 0 -> +Y).

        suns: draw only the first ``suns`` suns (None: all) -- the layers below a given sun.
        """
        d = _unit_rows(np.asarray(dirs, dtype=np.float64))
        out = self.background(d)
        for light in [*self.areas, *self.suns[:suns]]:
            m = light.contains(d)
            out[m] = light.radiance
        return out

    def _sun_deposits(self, pixel: float):
        """Per sun: footprint directions (N, 3), exact solid angles (N,) and the radiance it adds
        over the layers below it (N, 3). Samples are ~pixel/8 apart, at least 48 x 96 per disc."""
        for i, s in enumerate(self.suns):
            n = int(min(400, max(48, math.ceil(s.angular_radius / (pixel / 8.0)))))
            d, w = s.footprint(n)
            yield d, w, s.radiance - self.radiance(d, suns=i)

    # ---------------------------------------------------------------- quadrature on equirect pixels
    def _refine_levels(self, h: int, base: int) -> np.ndarray:
        """Per equirect pixel, the sub-sample grid size (h, 2h) so small lights are sampled finely."""
        level = np.full((h, 2 * h), base, dtype=np.int64)
        pix = math.pi / h
        dirs = equirect.directions(h)
        for light in self.areas:  # suns are integrated over their own footprint instead
            vi = light.vector_irradiance
            axis = vi / max(np.linalg.norm(vi), 1e-300)
            reach, size = light.bounding_half_angle, light.smallest_half_angle
            if reach > math.radians(80.0):  # a cap that wide is no longer convex: refine everywhere
                reach = math.pi
            # pixel centre to any point of the pixel is < pi/h (see docs/simulator.md)
            near = dirs @ axis >= math.cos(min(math.pi, reach + 1.5 * pix))
            n = int(min(96, max(base, math.ceil(pix / max(size / 40.0, 1e-9)))))
            level[near] = np.maximum(level[near], n)
        return level

    def _pixel_samples(self, h: int, rows: np.ndarray, cols: np.ndarray, n: int):
        """Sub-sample directions (P, n*n, 3) and exact sub-pixel solid angles (P, n*n)."""
        w = 2 * h
        k = np.arange(n, dtype=np.float64)
        va = (rows[:, None] + k / n) / h * math.pi
        vb = (rows[:, None] + (k + 1) / n) / h * math.pi
        band = (np.cos(va) - np.cos(vb)) * (2.0 * math.pi / w) / n  # (P, n) exact sub-row solid angle
        theta = 0.5 * (va + vb)
        phi = ((cols[:, None] + (k + 0.5) / n) / w - 0.5) * 2.0 * math.pi
        st, ct = np.sin(theta)[:, :, None], np.cos(theta)[:, :, None]
        d = np.empty((len(rows), n, n, 3))
        d[..., 0] = st * np.sin(phi)[:, None, :]
        d[..., 1] = ct
        d[..., 2] = -st * np.cos(phi)[:, None, :]
        wts = np.broadcast_to(band[:, :, None], (len(rows), n, n))
        return d.reshape(len(rows), n * n, 3), wts.reshape(len(rows), n * n)

    def _groups(self, h: int, base: int, chunk: int = 1 << 20):
        """Yield (rows, cols, dirs, weights) over all pixels, grouped by sub-sample level, in chunks."""
        level = self._refine_levels(h, base)
        for n in np.unique(level):
            rr, cc = np.nonzero(level == n)
            step = max(1, chunk // int(n * n))
            for i in range(0, len(rr), step):
                r, c = rr[i:i + step], cc[i:i + step]
                d, wt = self._pixel_samples(h, r, c, int(n))
                yield r, c, d, wt

    def render_equirect(self, h: int, supersample: int = 4) -> np.ndarray:
        """Ground-truth equirect (h, 2h, 3) float32: each pixel the solid-angle-weighted mean radiance.

        Every pixel takes ``supersample`` x ``supersample`` sub-samples of the world without suns
        (pixels near an area light up to 96 x 96); each sun's disc is then integrated over its own
        exact-area footprint and deposited into the pixels its samples fall in, so a sun smaller
        than a pixel keeps its flux exactly (only its split between neighbouring pixels is sampled).
        """
        equirect.check_shape(int(h), 2 * int(h))
        if supersample < 1:
            raise InputError(f"supersample must be >= 1, got {supersample}")
        out = np.zeros((h, 2 * h, 3), dtype=np.float32)
        acc = np.zeros((h, 2 * h, 3))
        for r, c, d, wt in self._groups(int(h), int(supersample)):
            L = self.radiance(d, suns=0)
            acc[r, c] = np.einsum("pk,pkc->pc", wt, L) / wt.sum(axis=1)[:, None]
        om = equirect.row_solid_angle(h)
        for d, w, delta in self._sun_deposits(math.pi / h):
            u, v = equirect.dir_to_uv(d)
            row = np.minimum((v * h).astype(np.int64), h - 1)
            col = (u * 2 * h).astype(np.int64) % (2 * h)
            flat = row * 2 * h + col
            for ch in range(3):
                add = np.bincount(flat, weights=delta[:, ch] * w, minlength=2 * h * h).reshape(h, 2 * h)
                acc[..., ch] += add / om[:, None]
        out[:] = acc
        return out

    def irradiance(self, normals: np.ndarray, grid_h: int = 256) -> np.ndarray:
        """Irradiance (..., 3) float64 on surfaces with unit normals (..., 3): integral of L max(0, n.w) dw.

        Brute-force quadrature on an equirect grid of height ``grid_h`` with exact pixel solid angles,
        refined around area lights, plus every sun integrated over its own exact-area footprint
        (so small suns are exact to ~1e-4); the horizon falls on a
        pixel boundary for even ``grid_h``. For tests and the ground's albedo shading.
        """
        nrm = _unit_rows(np.asarray(normals, dtype=np.float64))
        flat = nrm.reshape(-1, 3)
        out = np.zeros((len(flat), 3))
        parts = ((d.reshape(-1, 3), self.radiance(d, suns=0).reshape(-1, 3) * wt.reshape(-1)[:, None])
                 for _, _, d, wt in self._groups(int(grid_h), 1, chunk=1 << 18))
        suns = ((d, delta * w[:, None]) for d, w, delta in self._sun_deposits(math.pi / grid_h))
        for dd, lw in [*parts, *suns]:
            for i in range(0, len(flat), 64):
                cos = np.maximum(flat[i:i + 64] @ dd.T, 0.0)
                out[i:i + 64] += cos @ lw
        return out.reshape(nrm.shape)

    # ---------------------------------------------------------------- truth records
    def lights_truth(self) -> list[dict]:
        """One record per sun and area light (JSON-ready): what a light extractor should find.

        direction: unit vector towards the light's energy centroid. solid_angle: exact, sr.
        angular_radius_deg: the disc's radius (quads: the disc of equal solid angle). irradiance: RGB
        on a surface facing ``direction``, exact (disc: L pi sin^2 r; quad: L |vector irradiance|).
        background_irradiance: what the sky/ground hidden behind the light would give on that surface
        (a background-subtracting extractor finds irradiance - background_irradiance).
        """
        out = []
        for s in self.suns:
            d, w = s.footprint()
            bg = (self.background(d) * (w * (d @ s.direction))[:, None]).sum(axis=0)
            out.append({
                "kind": "sun", "name": s.name, "direction": s.direction.tolist(),
                "solid_angle": s.solid_angle, "angular_radius_deg": math.degrees(s.angular_radius),
                "radiance": s.radiance.tolist(),
                "irradiance": (s.radiance * math.pi * math.sin(s.angular_radius) ** 2).tolist(),
                "background_irradiance": bg.tolist(),
            })
        for a in self.areas:
            vi = a.vector_irradiance
            mag = float(np.linalg.norm(vi))
            axis = vi / max(mag, 1e-300)
            om = a.solid_angle
            d, w = a.footprint()
            bg = (self.background(d) * (w * (d @ axis))[:, None]).sum(axis=0)
            out.append({
                "kind": "area", "name": a.name, "direction": axis.tolist(), "solid_angle": om,
                "angular_radius_deg": math.degrees(math.acos(max(-1.0, 1.0 - om / (2.0 * math.pi)))),
                "radiance": a.radiance.tolist(), "irradiance": (a.radiance * mag).tolist(),
                "background_irradiance": bg.tolist(),
            })
        return out


def _list_of_tables(d: dict, key: str) -> list:
    v = d.get(key, [])
    if isinstance(v, dict):
        v = [v]
    if not isinstance(v, list):
        raise _err(f"[[{key}]]", "must be an array of tables")
    return v


def _parse_sun(s: Any, i: int) -> Sun:
    ctx = f"[[sun]] #{i + 1}"
    check_keys(s, _SUN_KEYS, ctx, "world")
    has_dir = "direction" in s
    has_ang = "azimuth_deg" in s or "elevation_deg" in s
    if has_dir == has_ang:
        raise _err(ctx, "give either 'direction' or 'azimuth_deg' and 'elevation_deg'")
    if has_dir:
        v = _vec3(s, "direction", ctx)
        if np.linalg.norm(v) < 1e-9:
            raise _err(ctx, "'direction' must not be the zero vector")
        direction = v / np.linalg.norm(v)
    else:
        direction = azel_to_dir(_num(s, "azimuth_deg", ctx), _num(s, "elevation_deg", ctx))
    if "angular_radius_deg" not in s:
        raise _err(ctx, "missing 'angular_radius_deg'")
    r = _num(s, "angular_radius_deg", ctx)
    if not 0.0 < r < 90.0:
        raise _err(ctx, f"'angular_radius_deg' must be in (0, 90), got {r}")
    if "radiance" not in s:
        raise _err(ctx, "missing 'radiance'")
    return Sun(direction, math.radians(r), _vec3(s, "radiance", ctx, nonneg=True), _name(s, ctx, "sun"))


def _parse_area(a: Any, i: int) -> AreaLight:
    ctx = f"[[area_light]] #{i + 1}"
    check_keys(a, _AREA_KEYS, ctx, "world")
    quad = {"center", "half_u", "half_v"}
    ang = {"azimuth_deg", "elevation_deg", "width_deg", "height_deg"}
    given_q, given_a = quad & a.keys(), ang & a.keys()
    if bool(given_q) == bool(given_a) or (given_q and given_q != quad) or (given_a and given_a != ang):
        raise _err(ctx, "give either 'center', 'half_u', 'half_v' or all of "
                        "'azimuth_deg', 'elevation_deg', 'width_deg', 'height_deg'")
    if given_q:
        c, hu, hv = (_vec3(a, k, ctx) for k in ("center", "half_u", "half_v"))
    else:
        wd, ht = _num(a, "width_deg", ctx), _num(a, "height_deg", ctx)
        if not (0 < wd < 180 and 0 < ht < 180):
            raise _err(ctx, f"'width_deg' and 'height_deg' must be in (0, 180), got {wd}, {ht}")
        c = azel_to_dir(_num(a, "azimuth_deg", ctx), _num(a, "elevation_deg", ctx))
        right = np.cross(c, [0.0, 1.0, 0.0])
        if np.linalg.norm(right) < 1e-9:
            right = np.array([1.0, 0.0, 0.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, c)
        hu, hv = math.tan(math.radians(wd) / 2) * right, math.tan(math.radians(ht) / 2) * up
    nrm = np.cross(hu, hv)
    if np.linalg.norm(nrm) < 1e-12 * max(1.0, np.linalg.norm(hu) * np.linalg.norm(hv)):
        raise _err(ctx, "'half_u' and 'half_v' must be non-zero and not parallel")
    if abs(c @ nrm) <= 1e-9 * np.linalg.norm(c) * np.linalg.norm(nrm):
        raise _err(ctx, "the quad's plane passes through the origin (it would be seen edge-on)")
    if "radiance" not in a:
        raise _err(ctx, "missing 'radiance'")
    return AreaLight(c, hu, hv, _vec3(a, "radiance", ctx, nonneg=True), _name(a, ctx, "area_light"))


def _name(d: dict, ctx: str, default: str) -> str:
    v = d.get("name", default)
    if not isinstance(v, str):
        raise _err(ctx, f"'name' must be a string, got {v!r}")
    return v
