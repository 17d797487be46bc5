"""Light extraction by threshold and connected components, with an energy-conserving residual.

The seed paper's method (threshold the probe, group bright pixels into lights), with the energy
bookkeeping that makes it safe: each light takes only the radiance above its local background, and
the residual keeps the rest, so ``residual + sum of light excesses == original`` pixel for pixel and
total irradiance is conserved. Lights are then handled exactly (as their pixel sets) by the diffuse
and specular stages, while the smooth residual can be filtered at a coarse resolution.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from processing.errors import InputError
from processing.sphere import equirect
from processing.sphere.colour import luminance
from processing.sphere.envmap import EnvMap


def _vec3(v, what: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64) if isinstance(v, (list, tuple)) else None
    if a is None or a.shape != (3,) or not np.isfinite(a).all():
        raise InputError(f"{what}: expected 3 finite numbers")
    return a


@dataclass
class Light:
    """A light: a disc source seen from the probe. The one light type of the bake and the renderer.

    Made by the bake (``extract``, ``median_cut``: every field set), read back from lights.json
    (``from_json``: ``pixels`` 0, ``background`` black) or made by the renderer for its sky
    regions (``processing.render.ambient``). Units: irradiance at normal incidence (RGB), solid
    angle in sr.
    """

    direction: np.ndarray  # unit vector towards the light, world frame (energy centroid)
    irradiance: np.ndarray  # RGB, sum of excess radiance x solid angle
    solid_angle: float = 0.0
    angular_radius_deg: float = 0.0  # of the disc with the same solid angle
    clipped: bool = False  # some pixel was saturated in every exposure: irradiance is a lower bound
    pixels: int = 0  # map pixels it was made of (0: not made from a map's pixels)
    background: np.ndarray = field(default_factory=lambda: np.zeros(3))  # RGB radiance level the light sits on

    @property
    def luminance(self) -> float:
        return float(luminance(self.irradiance.astype(np.float64)))

    @classmethod
    def from_json(cls, item, where: str = "light") -> Light:
        """A light from one entry of lights.json's ``lights`` list (as ``to_json`` writes it).

        ``direction`` and ``irradiance`` are required (3 finite numbers each; the direction is
        normalised); ``solid_angle`` defaults to 0 and ``angular_radius_deg`` to the radius of the
        disc of that solid angle. Anything wrong is a one-line InputError starting with ``where``.
        """
        if not isinstance(item, dict):
            raise InputError(f"{where} must be an object")
        try:
            d = _vec3(item["direction"], f"{where} direction")
            e = _vec3(item["irradiance"], f"{where} irradiance")
            sa = float(item.get("solid_angle", 0.0))
            if "angular_radius_deg" in item:
                r = float(item["angular_radius_deg"])
            else:  # a disc of solid angle sa: 2 pi (1 - cos r)
                r = math.degrees(math.acos(max(-1.0, 1.0 - sa / (2 * math.pi))))
        except KeyError as exc:
            raise InputError(f"{where} is missing {exc.args[0]!r}") from None
        except (TypeError, ValueError):
            raise InputError(f"{where} has a non-numeric field") from None
        n = np.linalg.norm(d)
        if n == 0 or not math.isfinite(r) or r < 0 or (e < 0).any():
            raise InputError(f"{where} has a zero direction, negative irradiance or bad radius")
        return cls(d / n, e, solid_angle=sa, angular_radius_deg=r, clipped=bool(item.get("clipped", False)))

    def to_json(self) -> dict:
        lum = self.luminance
        colour = self.irradiance / lum if lum > 0 else np.ones(3)
        return {
            "direction": [float(v) for v in self.direction],
            "irradiance": [float(v) for v in self.irradiance],
            "solid_angle": float(self.solid_angle),
            "angular_radius_deg": float(self.angular_radius_deg),
            "colour": [float(v) for v in colour],
            "radiance": [float(v) for v in self.irradiance / max(self.solid_angle, 1e-30)],
            "clipped": bool(self.clipped),
            "pixels": int(self.pixels),
        }


@dataclass
class LightPixels:
    """The excess radiance of every extracted light, as a flat list of pixels (for exact sums)."""

    directions: np.ndarray  # (N, 3)
    flux: np.ndarray  # (N, 3) excess radiance x solid angle
    solid_angle: np.ndarray  # (N,)
    label: np.ndarray  # (N,) index into the light list
    rows: np.ndarray  # (N,) pixel row on the source map
    cols: np.ndarray  # (N,) pixel column on the source map

    def __len__(self) -> int:
        return len(self.flux)

    def compact(self, max_pixels: int) -> LightPixels:
        """Merge pixels of the same light into coarser cells until at most ``max_pixels`` remain.

        Flux is summed and the direction is the flux-weighted centroid, so the first moment of each
        cell is kept; the error is second order in the cell size.
        """
        if len(self) <= max_pixels:
            return self
        f = 2
        while True:
            key = self.label * (1 << 40) + (self.rows // f) * (1 << 20) + (self.cols // f)
            uniq, inv = np.unique(key, return_inverse=True)
            if len(uniq) <= max_pixels or f > 1 << 12:
                break
            f *= 2
        n = len(uniq)
        flux = np.zeros((n, 3))
        np.add.at(flux, inv, self.flux)
        wl = luminance(self.flux)
        wsum = np.zeros(n)
        np.add.at(wsum, inv, wl)
        d = np.zeros((n, 3))
        np.add.at(d, inv, self.directions * wl[:, None])
        # Cells whose flux is all zero fall back to the plain mean direction.
        dm = np.zeros((n, 3))
        np.add.at(dm, inv, self.directions)
        d = np.where((wsum > 0)[:, None], d, dm)
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
        sa = np.zeros(n)
        np.add.at(sa, inv, self.solid_angle)
        first = np.zeros(n, dtype=np.int64)
        first[inv[::-1]] = np.arange(len(inv))[::-1]
        return LightPixels(d, flux, sa, self.label[first], self.rows[first], self.cols[first])


@dataclass
class Extraction:
    lights: list[Light]
    residual: np.ndarray  # (H, W, 3) float32
    pixels: LightPixels
    threshold: float
    notes: list[str] = field(default_factory=list)


def _no_pixels() -> LightPixels:
    z = np.zeros(0, dtype=np.int64)
    return LightPixels(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), z, z, z)


def no_lights(env: EnvMap, reason: str) -> Extraction:
    """An empty extraction: no lights, the whole map as the residual (for when none are wanted)."""
    return Extraction([], env.radiance.copy(), _no_pixels(), float("inf"), [f"light extraction skipped: {reason}"])


def _label_wrapped(mask: np.ndarray) -> tuple[int, np.ndarray]:
    """8-connected components that also join across the u = 0 / u = 1 seam."""
    import cv2

    n, lab = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    if n <= 2:
        return n, lab
    parent = np.arange(n)

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    left, right = lab[:, 0], lab[:, -1]
    h = mask.shape[0]
    for r in range(h):
        if left[r] == 0:
            continue
        for rr in (r - 1, r, r + 1):
            if 0 <= rr < h and right[rr] != 0:
                a, b = find(left[r]), find(right[rr])
                if a != b:
                    parent[max(a, b)] = min(a, b)
    roots = np.array([find(i) for i in range(n)])
    uniq, remap = np.unique(roots, return_inverse=True)
    return len(uniq), remap[lab]


@dataclass
class _Candidate:
    """A light found in one connected component, with the pixels it takes from the map."""

    light: Light
    rows: np.ndarray  # (N,) map rows of its member pixels
    cols: np.ndarray  # (N,) map columns
    excess: np.ndarray  # (N, 3) radiance above the background, taken out of the residual
    solid_angle: np.ndarray  # (N,) of each pixel, sr


def _window(comp: np.ndarray) -> tuple[int, int, int, int]:
    """Rows [y0, y1) and columns [x0, x1) around a component, 4 pixels beyond it (the background
    ring needs 3); the whole row span when it wraps the u = 0 / u = 1 seam."""
    h, w = comp.shape
    ys, xs = np.nonzero(comp)
    y0, y1 = max(ys.min() - 4, 0), min(ys.max() + 5, h)
    wraps = xs.min() == 0 and xs.max() == w - 1
    x0, x1 = (0, w) if wraps else (max(xs.min() - 4, 0), min(xs.max() + 5, w))
    return y0, y1, x0, x1


def _members(seed: np.ndarray, others_lit: np.ndarray, srad: np.ndarray, slum: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(member mask, background RGB) of one light in its window.

    The background is the per-channel median of a ring 2 to 3 pixels out from the seed pixels
    (other lights' pixels excluded; black when fewer than 3 remain). Members are the seed pixels
    and the soft edge one pixel around them where clearly (2x) above the background.
    """
    import cv2

    k3 = np.ones((3, 3), np.uint8)
    sub = seed.astype(np.uint8)
    grown = cv2.dilate(sub, k3, iterations=1).astype(bool)
    ring = cv2.dilate(sub, k3, iterations=3).astype(bool) & ~grown & ~others_lit
    bg = np.median(srad[ring], axis=0) if ring.sum() >= 3 else np.zeros(3)
    bg_lum = float(luminance(bg))
    member = grown & (slum.astype(np.float64) > 2.0 * bg_lum + 1e-30) | sub.astype(bool)
    return member, bg


def _disc_solid_angle(excess: np.ndarray, member: np.ndarray, wl: np.ndarray, ssa: np.ndarray, e_lum: float) -> float:
    """Solid angle (sr) of the light's disc. Optics and resampling blur a source but keep its flux
    and its interior radiance, so the size is flux / (flux-weighted median excess luminance),
    never more than the pixels covered."""
    ex_lum = luminance(excess)[member]
    wts = wl[member]
    order = np.argsort(ex_lum)
    cw = np.cumsum(wts[order])
    l_med = float(ex_lum[order][np.searchsorted(cw, 0.5 * cw[-1])])
    omega = float((ssa * member).sum())
    if l_med > 0:
        omega = min(omega, e_lum / l_med)
    return omega


def _component_light(comp: np.ndarray, lit: np.ndarray, rad: np.ndarray, lum: np.ndarray, sa: np.ndarray,
                     dirs: np.ndarray, clipped: np.ndarray) -> _Candidate | None:
    """The light of one connected component of bright pixels (None if it carries no excess)."""
    # Work in a window around the component (float64 there; the whole map stays float32).
    y0, y1, x0, x1 = _window(comp)
    win = (slice(y0, y1), slice(x0, x1))
    srad = rad[win].astype(np.float64)
    member, bg = _members(comp[win], lit[win], srad, lum[win])
    excess = np.maximum(srad - bg, 0.0) * member[..., None]
    ssa = sa[win]
    flux = excess * ssa[..., None]
    e_rgb = flux.reshape(-1, 3).sum(axis=0)
    e_lum = float(luminance(e_rgb))
    if e_lum <= 0:
        return None
    wl = luminance(flux)
    cdir = (dirs[win] * wl[..., None]).reshape(-1, 3).sum(axis=0)
    norm = np.linalg.norm(cdir)
    if norm <= 0:
        return None
    omega = _disc_solid_angle(excess, member, wl, ssa, e_lum)
    ang = float(np.degrees(np.arccos(np.clip(1.0 - omega / (2.0 * np.pi), -1.0, 1.0))))
    light = Light(cdir / norm, e_rgb, omega, ang, bool(clipped[win][member].any()), int(member.sum()), bg)
    yy, xx = np.nonzero(member)
    return _Candidate(light, yy + y0, xx + x0, excess[yy, xx], ssa[yy, xx])


def _select(found: list[_Candidate], total: float, max_lights: int, min_share: float,
            max_solid_angle: float) -> tuple[list[_Candidate], list[str]]:
    """The brightest candidates that are lights (not too faint, not too wide), and notes on the rest."""
    found = sorted(found, key=lambda c: -c.light.luminance)
    big = [c for c in found if c.light.solid_angle > max_solid_angle]
    keep = [c for c in found if c.light.luminance >= min_share * total and c.light.solid_angle <= max_solid_angle][:max_lights]
    notes = []
    if big:
        notes.append(f"{len(big)} bright regions wider than {max_solid_angle} sr left in the residual (sky, not lights)")
    if len(keep) < len(found):
        notes.append(f"{len(found) - len(keep)} faint or surplus light regions left in the residual")
    return keep, notes


def _take_out(keep: list[_Candidate], rad: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, LightPixels]:
    """The residual (``rad`` less every kept light's excess) and the kept lights' pixels."""
    residual = rad.copy()
    for c in keep:
        residual[c.rows, c.cols] -= c.excess
    np.maximum(residual, 0.0, out=residual)  # exact subtraction; guards float rounding only
    if not keep:
        return residual, _no_pixels()
    pixels = LightPixels(np.concatenate([dirs[c.rows, c.cols] for c in keep]),
                         np.concatenate([c.excess * c.solid_angle[:, None] for c in keep]),
                         np.concatenate([c.solid_angle for c in keep]),
                         np.concatenate([np.full(len(c.rows), i) for i, c in enumerate(keep)]),
                         np.concatenate([c.rows for c in keep]), np.concatenate([c.cols for c in keep]))
    return residual, pixels


def extract(env: EnvMap, threshold_factor: float = 8.0, max_lights: int = 16, min_share: float = 1e-3,
            max_solid_angle: float = 0.1) -> Extraction:
    """Find lights: connected regions whose luminance exceeds ``threshold_factor`` x the mean.

    Parameters
    ----------
    env : EnvMap
        Radiance map (scene-linear).
    threshold_factor : float
        Pixels brighter than this multiple of the solid-angle-weighted mean luminance seed lights.
    max_lights : int
        Keep at most this many lights (the brightest); the others stay in the residual.
    min_share : float
        Drop lights carrying less than this fraction of the map's total luminous flux.
    max_solid_angle : float
        A bright region larger than this (sr; 0.1 sr is a disc of about 10 degrees radius) is a patch
        of sky, not a light: it stays in the residual, so nobody treats it as a point or disc source.

    Returns
    -------
    Extraction
        The kept lights (brightest first), the residual map (float32) and the lights' pixels.
    """
    # The whole map stays in its float32 (luminance to 1e-7); each light's window is worked on in float64.
    rad = np.asarray(env.radiance, dtype=np.float32)
    h, w = rad.shape[:2]
    sa = equirect.solid_angle(h, w)
    lum = luminance(rad)
    total = float((lum * sa).sum())
    mean = total / (4.0 * np.pi)
    if not total > 0:
        return Extraction([], env.radiance.copy(), _no_pixels(), 0.0, ["map is black: no lights"])
    thr = threshold_factor * mean
    seed = lum > thr
    if not seed.any():
        return Extraction([], env.radiance.copy(), _no_pixels(), thr)
    n, lab = _label_wrapped(seed)
    lit = lab > 0
    dirs = equirect.directions(h, w)
    clipped = env.clipped
    found = []
    for i in range(1, n):
        c = _component_light(lab == i, lit, rad, lum, sa, dirs, clipped)
        if c is not None:
            found.append(c)
    keep, notes = _select(found, total, max_lights, min_share, max_solid_angle)
    residual, pixels = _take_out(keep, rad, dirs)
    return Extraction([c.light for c in keep], residual, pixels, thr, notes)


def irradiance_from_pixels(pix: LightPixels, normals: np.ndarray, chunk: int = 1024) -> np.ndarray:
    """Exact irradiance sum_p flux_p max(0, n . d_p) at normals (N, 3) -> (N, 3)."""
    out = np.zeros((len(normals), 3))
    if len(pix.flux) == 0:
        return out
    for i in range(0, len(normals), chunk):
        c = np.maximum(normals[i : i + chunk] @ pix.directions.T, 0.0)
        out[i : i + chunk] = c @ pix.flux
    return out
