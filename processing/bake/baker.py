"""Bake an environment map into the products a renderer needs (see docs/products.md).

``bake(env)`` is a pure function from an EnvMap to a Products value;
``processing.formats.products.write_products`` is the edge that puts it on disk.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from processing.bake import irradiance, lights, specular
from processing.errors import InputError
from processing.sphere import sh
from processing.sphere.envmap import EnvMap

if TYPE_CHECKING:  # the renderer's camera response: only its type is named here
    from processing.render.imageio import Response


@dataclass
class BakeOptions:
    roughness: tuple[float, ...] = specular.DEFAULT_ROUGHNESS
    irradiance_height: int = 64
    specular_max_height: int = 256
    specular_mip_chain: bool = False  # levels halving from specular_max_height (one texture's mips)
    sh_window: str = "none"  # none | hanning | auto (weakest window with no negative irradiance)
    light_threshold: float = 8.0
    max_lights: int = 16
    lights_method: str = "threshold"  # threshold | median_cut (lights.json only; maps stay exact)
    median_cut_iterations: int = 4  # 2^n median-cut lights
    specular_method: str = "ggx"  # ggx (split sum) | phong (the seed paper's Phong lobes)
    half_float: bool = False  # write EXR maps as float16 (values past 65504 clamped and recorded)
    exr_compression: str = "zip"  # zip | none | rle | piz (none: fastest writes, for latency)
    extract_lights: bool = True  # False: no lights; every map integrates the whole map as its residual
    skip_reason: str = "not requested"  # recorded in maps.json when extract_lights is False

    def __post_init__(self) -> None:
        r = tuple(float(x) for x in self.roughness)
        if any(not (0.0 <= x <= 1.0) for x in r):
            raise InputError(f"roughness values must lie in [0, 1], got {list(r)}")
        if len(set(r)) != len(r):
            raise InputError("roughness values must be distinct")
        if len(r) > 16:
            raise InputError(f"at most 16 roughness levels, got {len(r)} (each is a prefiltered map)")
        self.roughness = tuple(sorted(r))
        if self.irradiance_height < 4:
            raise InputError("irradiance height must be at least 4")
        choices = {"sh_window": ("none", "hanning", "auto"), "lights_method": ("threshold", "median_cut"),
                   "specular_method": ("ggx", "phong")}
        for key, allowed in choices.items():
            if getattr(self, key) not in allowed:
                raise InputError(f"{key} must be one of {', '.join(allowed)}, got {getattr(self, key)!r}")
        if not 0 <= self.median_cut_iterations <= 12:
            raise InputError("median cut iterations must be between 0 and 12")


@dataclass
class Products:
    """The products of a bake: what ``bake`` makes in memory and what ``load_products`` reads back.

    ``processing.formats.products`` writes a baked value to a products directory
    (``write_products``) and reads one from it (``load_products``); the renderer works from either.
    Conventions (docs/products.md): equirect maps H x 2H float32, scene-linear, +Y up.

    Set both ways:
        ``irradiance`` (E/pi), ``specular`` ((roughness, map) sorted by roughness), ``dfg``,
        ``sh_irradiance_over_pi``, ``lights`` and ``meta``.
    Set when baked (left at their defaults when loaded):
        ``env``, ``sh_radiance``, ``extraction``, ``timings_s``, ``skipped``, ``preview_inputs``.
        ``meta`` holds the bake's own keys, which the writer adds to maps.json.
    Set when loaded (left at their defaults when baked):
        ``root``, ``radiance_path``, ``residual_path``, ``exposure_scale`` and ``response`` (from maps.json's
        ``scene_exposure``, where present). ``meta`` is the whole of maps.json. A products
        directory without specular levels loads with the irradiance map as its roughness-1 level.
    """

    irradiance: np.ndarray | None = None  # E/pi, equirect RGB float32
    specular: list[tuple[float, np.ndarray]] = field(default_factory=list)  # (roughness, equirect), by roughness
    dfg: np.ndarray | None = None  # (H, W, 2) scale, bias; x = NdotV, y = roughness; None: none baked / in maps.json
    sh_irradiance_over_pi: np.ndarray | None = None  # (9, 3)
    lights: list[lights.Light] = field(default_factory=list)  # what lights.json lists, brightest first
    meta: dict = field(default_factory=dict)
    # baked
    env: EnvMap | None = None
    sh_radiance: np.ndarray | None = None  # (9, 3)
    extraction: lights.Extraction | None = None
    timings_s: dict = field(default_factory=dict)
    skipped: dict = field(default_factory=dict)
    preview_inputs: dict = field(default_factory=dict)  # brackets, merged camera image
    # loaded
    root: Path | None = None
    radiance_path: Path | None = None  # the radiance map (maps.json "radiance"), where present
    residual_path: Path | None = None  # the map without the extracted lights (maps.json "radiance_residual")
    exposure_scale: float | None = None  # display-linear value per unit scene radiance
    response: Response | None = None  # camera response from scene_exposure


def bake(env: EnvMap, options: BakeOptions | None = None, extraction: lights.Extraction | None = None,
         timings: dict[str, float] | None = None) -> Products:
    """Lights, SH9, irradiance (E/pi) and the GGX specular levels of an environment map.

    ``extraction``: the map's light extraction when the caller has made it already (as
    ``options`` asks for it: ``lights.extract`` or ``lights.no_lights``); otherwise it is made here.
    ``timings``: filled with each stage's seconds as it completes (progress reports use it; the
    products' ``timings_s`` hold the same).
    """
    o = options or BakeOptions()
    t: dict[str, float] = {} if timings is None else timings
    t0 = time.perf_counter()
    skipped = {}
    if not o.extract_lights and (extraction is None or not extraction.lights):
        skipped["lights"] = o.skip_reason  # (an extraction handed in with lights was made: nothing skipped)
    if extraction is not None:
        ex = extraction
    elif o.extract_lights:
        ex = lights.extract(env, threshold_factor=o.light_threshold, max_lights=o.max_lights)
        t["lights"] = time.perf_counter() - t0
    else:
        ex = lights.no_lights(env, o.skip_reason)
    t0 = time.perf_counter()
    coeffs = sh.project(env.radiance)
    if o.sh_window == "auto":
        band_window, strength = sh.auto_window(coeffs)
    else:
        band_window, strength = sh.window(o.sh_window), (1.0 if o.sh_window == "hanning" else 0.0)
    irr_sh = sh.irradiance_over_pi(coeffs, band_window)
    t["sh"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    irr = irradiance.irradiance_map(ex, out_h=o.irradiance_height)
    t["irradiance"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    # Each level on the grid its lobe needs, never taller than specular_max_height; roughness 0 is
    # the mirror: the radiance map itself (written as a link to radiance.exr) when it fits.
    if o.specular_mip_chain:
        heights = specular.chain_heights(len(o.roughness), o.specular_max_height)
        spec = [(r, specular.chain_level(env, ex, r, h, o.specular_max_height, o.specular_method))
                for r, h in zip(o.roughness, heights)]
    else:
        spec = [(r, specular.capped_level(env, ex, r, o.specular_max_height, o.specular_method)) for r in o.roughness]
    if spec:
        t["specular"] = time.perf_counter() - t0
    else:
        skipped["specular"] = "no roughness levels requested"
    dfg = specular.dfg_lut() if spec else None
    if dfg is None:
        skipped["dfg"] = "no specular levels (the DFG table serves only them)"
    listed = ex.lights
    if o.lights_method == "median_cut":
        from processing.bake.median_cut import median_cut

        t0 = time.perf_counter()
        listed = median_cut(env, o.median_cut_iterations)
        t["median_cut"] = time.perf_counter() - t0
    meta = {"sh_window": {"kind": o.sh_window, "strength": strength, "band_factors": [float(v) for v in band_window]},
            "lights_method": o.lights_method, "specular_method": o.specular_method, "half_float": o.half_float,
            "exr_compression": o.exr_compression}
    return Products(irradiance=irr, specular=spec, dfg=dfg, sh_irradiance_over_pi=irr_sh, lights=listed, meta=meta,
                    env=env, sh_radiance=coeffs, extraction=ex, timings_s=dict(t), skipped=skipped)


