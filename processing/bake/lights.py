"""Light extraction by threshold and connected components, with an energy-conserving residual.

The seed paper's method (threshold the probe, group bright pixels into lights), with the energy
bookkeeping that makes it safe: each light takes only the radiance above its local background, and
the residual keeps the rest, so ``residual + sum of light excesses == original`` pixel for pixel and
total irradiance is conserved. Lights are then handled exactly (as their pixel sets) by the diffuse
and specular stages, while the smooth residual can be filtered at a coarse resolution.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from processing.sphere import equirect
from processing.sphere.envmap import EnvMap


@dataclass
class Light:
    """An extracted light. Units: irradiance at normal incidence (RGB), solid angle in sr."""

    direction: np.ndarray  # unit vector towards the light, world frame (energy centroid)
    irradiance: np.ndarray  # RGB, sum of excess radiance x solid angle
    solid_angle: float
    angular_radius_deg: float  # of the disc with the same solid angle
    clipped: bool  # some pixel was saturated in every exposure: irradiance is a lower bound
    pixels: int
    background: np.ndarray  # RGB radiance level the light sits on

    @property
    def luminance(self) -> float:
        return float(equirect.luminance(self.irradiance.astype(np.float64)))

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
        wl = self.flux @ np.array([0.2126, 0.7152, 0.0722])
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


def no_lights(env: EnvMap, reason: str) -> Extraction:
    """An empty extraction: no lights, the whole map as the residual (for when none are wanted)."""
    z = np.zeros(0, dtype=np.int64)
    empty = LightPixels(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), z, z, z)
    return Extraction([], env.radiance.copy(), empty, float("inf"), [f"light extraction skipped: {reason}"])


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
    """
    import cv2

    # The whole map stays in its float32 (luminance to 1e-7); each light's window is worked on in float64.
    rad = np.asarray(env.radiance, dtype=np.float32)
    h, w = rad.shape[:2]
    sa = equirect.solid_angle(h, w)
    lum = equirect.luminance(rad)
    total = float((lum * sa).sum())
    mean = total / (4.0 * np.pi)
    z = np.zeros(0, dtype=np.int64)
    empty = LightPixels(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), z, z, z)
    if not total > 0:
        return Extraction([], env.radiance.copy(), empty, 0.0, ["map is black: no lights"])
    thr = threshold_factor * mean
    seed = lum > thr
    if not seed.any():
        return Extraction([], env.radiance.copy(), empty, thr)
    n, lab = _label_wrapped(seed)
    lit = lab > 0
    dirs = equirect.directions(h, w)
    clipped = env.clipped
    k3 = np.ones((3, 3), np.uint8)
    residual = rad.copy()
    found: list[tuple[Light, np.ndarray, np.ndarray]] = []
    for i in range(1, n):
        comp = lab == i
        ys, xs = np.nonzero(comp)
        y0, y1 = max(ys.min() - 4, 0), min(ys.max() + 5, h)
        wraps = xs.min() == 0 and xs.max() == w - 1
        # Work in a window around the component (the whole row span when it wraps the seam).
        x0, x1 = (0, w) if wraps else (max(xs.min() - 4, 0), min(xs.max() + 5, w))
        sub = comp[y0:y1, x0:x1].astype(np.uint8)
        grown = cv2.dilate(sub, k3, iterations=1).astype(bool)
        ring = cv2.dilate(sub, k3, iterations=3).astype(bool) & ~grown & ~lit[y0:y1, x0:x1]
        srad = rad[y0:y1, x0:x1].astype(np.float64)
        bg = np.median(srad[ring], axis=0) if ring.sum() >= 3 else np.zeros(3)
        bg_lum = float(equirect.luminance(bg))
        # Include the soft edge around the seed pixels, but only where clearly above background.
        member = grown & (lum[y0:y1, x0:x1].astype(np.float64) > 2.0 * bg_lum + 1e-30) | sub.astype(bool)
        excess = np.maximum(srad - bg, 0.0) * member[..., None]
        ssa = sa[y0:y1, x0:x1]
        flux = excess * ssa[..., None]
        e_rgb = flux.reshape(-1, 3).sum(axis=0)
        e_lum = float(equirect.luminance(e_rgb))
        if e_lum <= 0:
            continue
        wl = equirect.luminance(flux)
        cdir = (dirs[y0:y1, x0:x1] * wl[..., None]).reshape(-1, 3).sum(axis=0)
        norm = np.linalg.norm(cdir)
        if norm <= 0:
            continue
        # Optics and resampling blur a source but keep its flux and its interior radiance, so the
        # size is flux / (flux-weighted median excess luminance), never more than the pixels covered.
        ex_lum = equirect.luminance(excess)[member]
        wts = wl[member]
        order = np.argsort(ex_lum)
        cw = np.cumsum(wts[order])
        l_med = float(ex_lum[order][np.searchsorted(cw, 0.5 * cw[-1])])
        omega = float((ssa * member).sum())
        if l_med > 0:
            omega = min(omega, e_lum / l_med)
        ang = float(np.degrees(np.arccos(np.clip(1.0 - omega / (2.0 * np.pi), -1.0, 1.0))))
        light = Light(cdir / norm, e_rgb, omega, ang, bool(clipped[y0:y1, x0:x1][member].any()), int(member.sum()), bg)
        yy, xx = np.nonzero(member)
        found.append((light, yy + y0, xx + x0, excess[yy, xx], ssa[yy, xx]))
    found.sort(key=lambda t: -t[0].luminance)
    big = [t for t in found if t[0].solid_angle > max_solid_angle]
    keep = [t for t in found if t[0].luminance >= min_share * total and t[0].solid_angle <= max_solid_angle][:max_lights]
    notes = []
    if big:
        notes.append(f"{len(big)} bright regions wider than {max_solid_angle} sr left in the residual (sky, not lights)")
    if len(keep) < len(found):
        notes.append(f"{len(found) - len(keep)} faint or surplus light regions left in the residual")
    dl, fl, sl, ll, rl, cl = [], [], [], [], [], []
    for idx, (light, yy, xx, exc, ssa) in enumerate(keep):
        residual[yy, xx] -= exc
        dl.append(dirs[yy, xx])
        fl.append(exc * ssa[:, None])
        sl.append(ssa)
        ll.append(np.full(len(yy), idx))
        rl.append(yy)
        cl.append(xx)
    np.maximum(residual, 0.0, out=residual)  # exact subtraction; guards float rounding only
    pixels = (
        LightPixels(*(np.concatenate(a) for a in (dl, fl, sl, ll, rl, cl))) if keep else empty
    )
    return Extraction([t[0] for t in keep], residual, pixels, thr, notes)


def irradiance_from_pixels(pix: LightPixels, normals: np.ndarray, chunk: int = 1024) -> np.ndarray:
    """Exact irradiance sum_p flux_p max(0, n . d_p) at normals (N, 3) -> (N, 3)."""
    out = np.zeros((len(normals), 3))
    if len(pix.flux) == 0:
        return out
    for i in range(0, len(normals), chunk):
        c = np.maximum(normals[i : i + chunk] @ pix.directions.T, 0.0)
        out[i : i + chunk] = c @ pix.flux
    return out
