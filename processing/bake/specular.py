"""Specular products: GGX split-sum prefiltered equirect maps per roughness, and the DFG table.

Karis (2013), "Real Shading in Unreal Engine 4": with N = V = R the prefiltered radiance is

    P(R) = integral L(l) D(h) max(0, R.l) dl / integral D(h) max(0, R.l) dl,  alpha = roughness^2.

The residual map (lights removed) is integrated exactly on a grid fine enough for the lobe, by
FFT along azimuth (``processing.sphere.zonal``); the extracted lights are added as exact pixel sums. Hot
spots therefore never become sampling noise (the failure of importance sampling on such probes).
Roughness 0 is the mirror: the radiance map itself.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from processing.bake.lights import Extraction
from processing.sphere import equirect, zonal

DEFAULT_ROUGHNESS = (0.0, 0.25, 0.5, 0.75, 1.0)


def level_height(roughness: float, src_h: int, max_h: int = 256, method: str = "ggx") -> int:
    """Grid rows for a level: about 6 cells across the lobe's width, a power of 2.

    The GGX lobe's half-width at half maximum is about 1.3 alpha; the matched Phong lobe's is about
    0.83 alpha, so it gets proportionally more rows.
    """
    alpha = max(roughness, 1e-3) ** 2
    rows = int(np.ceil((10.0 if method == "ggx" else 16.0) / alpha))
    h = 32
    while h < rows and h < max_h:
        h *= 2
    return int(min(h, src_h, max_h))


MIN_CHAIN_HEIGHT = 4  # rows of a mip chain's smallest levels: a chain of many levels stops halving there


def chain_heights(n_levels: int, max_h: int = 256) -> list[int]:
    """Rows of ``n_levels`` levels as a mip chain: the largest power of two within ``max_h``, each
    next level half the one before, never below ``MIN_CHAIN_HEIGHT``."""
    top = MIN_CHAIN_HEIGHT
    while top * 2 <= int(max_h):
        top *= 2
    return [max(top >> k, MIN_CHAIN_HEIGHT) for k in range(n_levels)]


def chain_level(env, ex: Extraction, roughness: float, height: int, max_h: int = 256, method: str = "ggx") -> np.ndarray:
    """The level of ``roughness`` at its place in a mip chain, ``height`` rows: prefiltered on the
    grid its lobe needs (within ``max_h``), then area-averaged down (flux kept) or bilinearly up."""
    level = capped_level(env, ex, roughness, max_h, method)
    if level.shape[0] == height:
        return level
    if level.shape[0] > height:
        return equirect.resample_area(level, height).astype(np.float32, copy=False)
    return equirect.upsample(level, height)


def capped_level(env, ex: Extraction, roughness: float, max_h: int = 256, method: str = "ggx") -> np.ndarray:
    """The prefiltered level of ``roughness`` on the grid its lobe needs, at most ``max_h`` rows.

    A sharp level refines its highlights on a grid twice as fine as the one it is integrated on
    (``prefilter_level``); that grid, too, stays within ``max_h``. The mirror level is the radiance
    map itself (the same array) when the map fits, else its area-averaged reduction.
    """
    if roughness <= 0.0:
        rad = env.radiance
        return rad if rad.shape[0] <= max_h else equirect.resample_area(rad, max_h).astype(np.float32, copy=False)
    level = prefilter_level(ex, roughness, max_h, method=method)
    if level.shape[0] > max_h:  # the refined grid of a sharp level: refine within the cap instead
        level = prefilter_level(ex, roughness, max(max_h // 2, 1), method=method)
    return level


def _filtered(img: np.ndarray, roughness: float, h: int, method: str = "ggx") -> np.ndarray:
    """Exact lobe integral of an equirect map on an h-row grid (normalised on that grid)."""
    kern = zonal.KERNELS[method](roughness)
    spec, sums = zonal.kernel_spectrum((method, round(float(roughness), 6)), h, h, 2 * h, kern)
    return zonal.convolve(img, spec, h) / np.maximum(sums, 1e-300)[:, None, None]


def prefilter_level(ex: Extraction, roughness: float, max_h: int = 256, exact_budget: float = 1e8,
                    method: str = "ggx") -> np.ndarray:
    """One prefiltered level (float32 RGB equirect); its size follows the lobe width.

    ``method``: ``ggx`` (split sum, the default) or ``phong`` (the seed paper's Phong lobe with the
    exponent matched to the GGX peak, ``zonal.phong_exponent``).

    The residual is integrated on a grid sized for the lobe, then interpolated to an output grid
    twice as fine; the lights' excess flux is deposited straight onto the output grid from its exact
    directions and integrated there, so sharp highlights are not blurred by interpolation.
    """
    src = ex.residual
    src_h = src.shape[0]
    if roughness <= 0.0:
        # The mirror level is the radiance itself (lights added back).
        out = src.astype(np.float64).copy()
        p = ex.pixels
        if len(p):
            sa = equirect.row_solid_angle(src_h)[p.rows]
            np.add.at(out, (p.rows, p.cols), p.flux / sa[:, None])
        return out.astype(np.float32)
    h = level_height(roughness, src_h, max_h, method)
    lobe_h = level_height(roughness, 1 << 30, max_h, method)
    if 2 * h < lobe_h:
        # A map much coarser than the lobe: every pixel counts as a point at its centre, integrated
        # at the resolution the lobe needs and normalised on the map's own grid. (Down to half the
        # lobe's resolution the usual path, with exact light sums, is the more accurate.)
        return _small_map(ex, roughness, lobe_h, method)
    oh = max(h, min(2 * h, max_h))
    p = ex.pixels
    exact = len(p) and roughness < 0.4 and len(p) * 2 * oh * oh <= exact_budget
    res = equirect.resample_area(src, h)
    if len(p) and not exact and oh == h:
        # Same grid: deposit the lights into the residual and integrate both in one pass.
        res = res + equirect.splat(p.directions, p.flux, h)
        return np.maximum(_filtered(res, roughness, h, method), 0.0).astype(np.float32)
    # float32 from here on: the sums below are of a few terms each, far inside its precision
    out = equirect.upsample(_filtered(res, roughness, h, method), oh)
    if exact:
        # Sharp lobe and few light pixels: sum them exactly at every output direction (a deposit on
        # the grid would blur the highlight by a fraction of a cell, which matters only here).
        lights_part = _exact_light_sum(p, roughness, oh, method)
        if oh < 2 * max_h:
            # Then a grid twice as fine, exact again where the highlights are sharp (near each
            # light) and interpolated elsewhere, so a small bright sun keeps its peak.
            fine = 2 * oh
            out = equirect.upsample(out, fine)
            out += _refine_near_lights(p, roughness, lights_part, fine, method)
        else:
            out += lights_part
    elif len(p):
        # Many light pixels: deposit them on the output grid and integrate there (cost independent of N).
        out += _filtered(equirect.splat(p.directions, p.flux, oh), roughness, oh, method)
    return np.maximum(out, 0.0, out=out).astype(np.float32, copy=False)


@lru_cache(maxsize=64)
def lobe_normaliser(roughness: float, method: str = "ggx") -> float:
    """Integral of the lobe kernel over the sphere, 2 pi int_0^1 k(c) dc, by fine 1-D quadrature."""
    k = zonal.KERNELS[method](roughness)
    n = 400_000
    s = (np.arange(n) + 0.5) / n  # c = 1 - s^2 puts the nodes where the lobe lives
    return float(2.0 * np.pi * np.sum(k(1.0 - s * s) * 2.0 * s) / n)


def _refine_near_lights(p, roughness: float, coarse: np.ndarray, fine: int, method: str) -> np.ndarray:
    """The lights' part on a finer grid: interpolated from ``coarse``, exact within the lobe's
    sharp core (about 6 alpha radians, plus the light's own extent) around every light pixel."""
    out = equirect.upsample(coarse, fine)
    alpha = max(float(roughness), 1e-3) ** 2
    reach = min(6.0 * alpha, np.radians(40.0))
    d = _directions32(fine)
    near = np.zeros(len(d), dtype=bool)
    for lab in np.unique(p.label):
        sel = p.label == lab
        c = p.directions[sel].mean(axis=0)
        c /= max(np.linalg.norm(c), 1e-30)
        spread = float(np.arccos(np.clip((p.directions[sel] @ c).min(), -1.0, 1.0)))
        near |= d @ c.astype(np.float32) >= np.float32(np.cos(min(reach + spread, np.pi)))
    idx = np.flatnonzero(near)
    if len(idx):
        out.reshape(-1, 3)[idx] = _light_sum_at(p, roughness, d[idx], method)
    return out


@lru_cache(maxsize=4)
def _directions32(h: int) -> np.ndarray:
    d = np.ascontiguousarray(equirect.directions(h).reshape(-1, 3), dtype=np.float32)
    d.setflags(write=False)
    return d


def _exact_light_sum(p, roughness: float, oh: int, method: str) -> np.ndarray:
    """sum_p flux_p k(R . d_p) / W at every texel of an oh-row grid."""
    return _light_sum_at(p, roughness, _directions32(oh), method).reshape(oh, 2 * oh, 3)


def _light_sum_at(p, roughness: float, dirs: np.ndarray, method: str) -> np.ndarray:
    """sum_p flux_p k(R . d_p) / W at directions R (N, 3): float32 in place, in chunks."""
    norm = lobe_normaliser(round(float(roughness), 6), method)
    d = np.ascontiguousarray(dirs, dtype=np.float32)
    pd = p.directions.astype(np.float32).T
    flux = (p.flux / norm).astype(np.float32)
    acc = np.empty((len(d), 3), dtype=np.float32)
    if method == "ggx":
        a2 = max(float(roughness), 1e-3) ** 4
        # c A + B with A = (a2 - 1) / 2, B = A + 1, written as a2 + H (1 - c): exactly a2 at c = 1,
        # where the other form cancels to 0 in float32 once a2 is below its spacing (roughness < 0.013)
        A2, H = np.float32(a2), np.float32(0.5 * (1.0 - a2))
        from processing.bake import _light_kernel

        if _light_kernel.AVAILABLE:
            from processing.threads import run_bands

            soa = [np.ascontiguousarray(v) for v in (*pd, *flux.T)]
            run_bands(_light_kernel.ggx_light_sums, len(d), d, *soa, A2, H, np.float32(a2 / np.pi), out=acc)
            return acc
    for i in range(0, len(d), 16384):
        c = d[i : i + 16384] @ pd
        np.clip(c, 0.0, 1.0, out=c)
        if method == "ggx":
            # D(h) max(0, R.l) with (N.H)^2 = (1 + c) / 2: (a2 / pi) c / (a2 + H (1 - c))^2
            t = np.float32(1.0) - c
            t *= H
            t += A2
            t *= t
            np.divide(c, t, out=c)
            c *= np.float32(a2 / np.pi)
        else:
            c = zonal.KERNELS[method](roughness)(c).astype(np.float32)
        acc[i : i + 16384] = c @ flux
    return acc


def _small_map(ex: Extraction, roughness: float, oh: int, method: str) -> np.ndarray:
    """P(R) = sum_p k(R.d_p) L_p dOmega_p / sum_p k(R.d_p) dOmega_p over every pixel of a small map.

    Each pixel is a point at its centre (as a brute-force sum takes it): its flux and its solid
    angle are deposited on the finer output grid and both are integrated there (one FFT pass), so
    the cost does not grow with the number of pixels.
    """
    src = ex.residual.astype(np.float64).copy()
    h = src.shape[0]
    p = ex.pixels
    if len(p):
        np.add.at(src, (p.rows, p.cols), p.flux / equirect.row_solid_angle(h)[p.rows][:, None])  # the original map
    d_src = equirect.directions(h).reshape(-1, 3)
    sa = equirect.solid_angle(h).reshape(-1)
    w4 = np.concatenate([src.reshape(-1, 3) * sa[:, None], sa[:, None]], axis=1)
    deposit = equirect.splat(d_src, w4, oh)  # flux and solid angle per output-texel solid angle
    kern = zonal.KERNELS[method](roughness)
    spec, _ = zonal.kernel_spectrum((method, round(float(roughness), 6)), oh, oh, 2 * oh, kern)
    conv = zonal.convolve(deposit, spec, oh).astype(np.float64)
    num, wsum = conv[..., :3], conv[..., 3:]
    # A lobe narrower than the output texels (roughness near 0) leaves the deposited points apart:
    # between them both sums are ringing around 0 and their ratio means nothing. There the lobe's
    # limit is taken instead, the map's own radiance in that direction.
    meaningful = wsum > 1e-6 * max(float(wsum.max()), 1e-300)
    out = np.divide(num, wsum, out=np.zeros_like(num), where=meaningful)
    if not meaningful.all():
        near = equirect.sample(src, equirect.directions(oh).reshape(-1, 3)).reshape(oh, 2 * oh, 3)
        out = np.where(meaningful, out, near)
    return np.maximum(out, 0.0).astype(np.float32)


@lru_cache(maxsize=4)
def dfg_lut(size: int = 32, samples: int = 4096) -> np.ndarray:
    """Split-sum DFG table (size x size x 3, float32): R = scale, G = bias of F0, B = 0.

    x = N.V in (0, 1], y = roughness in [0, 1]; GGX D, height-correlated Smith G, Schlick Fresnel,
    integrated by a deterministic stratified rule over the half-vector distribution.
    """
    nv = (np.arange(size) + 0.5) / size
    rough = (np.arange(size) + 0.5) / size
    # Stratified samples of (u1, u2) over the GGX half-vector pdf.
    k = int(np.sqrt(samples))
    u1 = ((np.arange(k) + 0.5) / k)[:, None]
    u2 = ((np.arange(k) + 0.5) / k)[None, :]
    out = np.zeros((size, size, 3), dtype=np.float32)
    for j, r in enumerate(rough):
        a = max(r * r, 1e-4)
        cos_h = np.sqrt((1 - u1) / (1 + (a * a - 1) * u1))
        sin_h = np.sqrt(np.maximum(0.0, 1 - cos_h * cos_h))
        phi = 2 * np.pi * u2
        hx = sin_h * np.cos(phi)
        hz = np.broadcast_to(cos_h, hx.shape)
        for i, c in enumerate(nv):
            v = np.array([np.sqrt(1 - c * c), 0.0, c])
            vh = v[0] * hx + v[2] * hz
            lz = 2 * vh * hz - v[2]
            ok = (lz > 0) & (vh > 0)
            a2 = a * a
            gv = lz * np.sqrt(c * c * (1 - a2) + a2)
            gl = c * np.sqrt(lz * lz * (1 - a2) + a2)
            vis = 0.5 / np.maximum(gv + gl, 1e-12)
            # Weight of a half-vector sample: G_vis * 4 (v.h) L.N / (N.H) (the pdf's D cancels).
            g = np.where(ok, vis * 4 * lz * vh / np.maximum(hz, 1e-12), 0.0)
            fc = (1 - np.clip(vh, 0, 1)) ** 5
            out[j, i, 0] = np.mean(g * (1 - fc))
            out[j, i, 1] = np.mean(g * fc)
    return out
