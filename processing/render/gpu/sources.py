"""The light sources of a frame, as the shaders read them: caster lights, sky regions, lobe shares."""
from __future__ import annotations

import logging
import math

import numpy as np

from processing.bake.baker import Products
from processing.bake.lights import Light
from processing.errors import InputError
from processing.render import ambient, highlights
from processing.render.gpu.geometry import Atlas, light_basis
from processing.render.imageio import read_exr

log = logging.getLogger(__name__)


def sky_sources(products: Products, casters: list[Light], n: int) -> list[Light]:
    """The sky regions (ambient.py) of the products' radiance with the caster lights taken out;
    [] when n is 0 or the products have no radiance map."""
    if n <= 0:
        return []
    if products.radiance_path is None:
        log.info("no radiance map in the products: no sky occlusion")
        return []
    rad = read_exr(products.radiance_path)
    if rad.shape[0] < 2 or rad.shape[1] != 2 * rad.shape[0]:
        raise InputError(f"{products.radiance_path}: an equirect map must be H x 2H, got {rad.shape[0]} x {rad.shape[1]}")
    return ambient.median_cut(ambient.residual_sky(np.maximum(rad, 0.0), casters), n)


def source_table(groups: list[tuple[list[Light], Atlas]], tile_half: float) -> np.ndarray:
    """(max(1, lights), 5, 4) float32, one row per light of every group in turn (casters, then sky
    regions): direction and tan(angular radius, at most 45 degrees); e1 and the texel size of its
    shadow tile; e2; irradiance (RGB); the tile's rectangle in its atlas (u0, v0, du, dv)."""
    table = np.zeros((max(1, sum(len(g) for g, _ in groups)), 5, 4), np.float32)
    i = 0
    for group, at in groups:
        for j, lt in enumerate(group):
            e1, e2 = light_basis(lt.direction)
            table[i, 0] = [*lt.direction, math.tan(math.radians(min(lt.angular_radius_deg, 45.0)))]
            table[i, 1] = [*e1, 2 * tile_half / at.tile]
            table[i, 2, :3] = e2
            table[i, 3, :3] = lt.irradiance
            table[i, 4] = at.rect(j)
            i += 1
    return table


def lobe_table(lights: list[Light], specular: list[tuple[float, np.ndarray]], used_levels: list[int]) -> np.ndarray:
    """(max(1, lights x levels), highlights.BINS) float32: row ``light * levels + level`` is the
    share of that light's disc in the level's prefiltered lobe (highlights.py), for the levels
    some object samples (the other rows stay 0)."""
    nlev = len(specular)
    lobes = np.zeros((max(1, len(lights) * nlev), highlights.BINS), np.float32)
    for i, lt in enumerate(lights):
        for lv in used_levels:
            r, img = specular[lv]
            lobes[i * nlev + lv] = highlights.share_table(float(r), math.radians(lt.angular_radius_deg),
                                                          math.pi / img.shape[0])
    return lobes


def specular_bracket(levels: list[tuple[float, np.ndarray]], roughness: float) -> tuple[int, int, float]:
    """Indices (a, b) and weight t of the two levels whose roughness brackets ``roughness``
    (result = (1 - t) * level_a + t * level_b); clamped outside the baked range."""
    rs = [r for r, _ in levels]
    if roughness <= rs[0]:
        return 0, 0, 0.0
    if roughness >= rs[-1]:
        n = len(rs) - 1
        return n, n, 0.0
    b = int(np.searchsorted(rs, roughness, side="right"))
    a = b - 1
    return a, b, float((roughness - rs[a]) / (rs[b] - rs[a]))
