"""The scene profile and the planner: run only the stages the scene needs, record what was skipped.

A scene profile (``config/scene.toml``) says which materials exist (GGX roughness values, or
diffuse only), whether shadows are wanted and from how many casters, and the output resolutions.
``plan_stages`` turns it into a static plan (which specular levels, whether lights are required);
``decide_lights`` answers, per map, the one data-dependent question, whether light extraction can
be skipped, with an error bound (see ``diffuse_error_bound``); ``bake_planned`` bakes to the plan.
``processing.pipeline`` runs these for every entry point.
Every skipped stage is recorded, with its reason, in ``Products.skipped`` (``maps.json`` ``skipped``).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from processing import schema
from processing.bake import lights, specular
from processing.bake.baker import BakeOptions, Products, bake
from processing.errors import InputError
from processing.sphere import equirect, sh
from processing.sphere.envmap import EnvMap

log = logging.getLogger(__name__)

# The packaged defaults; config/scene.toml spells out the same values (a test keeps them equal).
DEFAULTS: dict[str, dict[str, Any]] = {
    "materials": {"diffuse_only": False, "roughness": [0.0, 0.25, 0.5, 0.75, 1.0]},
    "shadows": {"enabled": True, "casters": 1},
    "output": {"env_height": 0, "irradiance_height": 64, "specular_max_height": 256, "specular_mip_chain": False,
               "exr_compression": "none"},
    "accuracy": {"diffuse_rel_rms": 0.01},
    "change": {"enabled": True, "sh_rel": 0.01, "light_angle_deg": 1.0, "light_rel": 0.05},
    "export": {"formats": []},
}

_TYPES: dict[str, dict[str, type | tuple[type, ...]]] = {
    "materials": {"diffuse_only": bool, "roughness": list},
    "shadows": {"enabled": bool, "casters": int},
    "output": {"env_height": int, "irradiance_height": int, "specular_max_height": int, "specular_mip_chain": bool,
               "exr_compression": str},
    "accuracy": {"diffuse_rel_rms": schema.NUMBER},
    "change": {"enabled": bool, "sh_rel": schema.NUMBER, "light_angle_deg": schema.NUMBER, "light_rel": schema.NUMBER},
    "export": {"formats": list},
}

SCENE_SECTIONS = tuple(_TYPES)

MAX_LEVELS = 16  # specular levels a profile may ask for (each costs a prefiltered map)

# Rows of the grid on which processing.bake.irradiance integrates the residual (its work_h default).
_WORK_H = 32


@dataclass(frozen=True)
class ChangeTolerance:
    """When a new probe counts as unchanged (see ``processing.daemon.change``).

    sh_rel: relative L2 difference of the SH9 irradiance over the sphere. light_angle_deg: largest
    direction change of a main light. light_rel: largest relative change of a main light's
    irradiance (luminance).
    """

    enabled: bool = True
    sh_rel: float = 0.01
    light_angle_deg: float = 1.0
    light_rel: float = 0.05


@dataclass(frozen=True)
class SceneProfile:
    """What the scene being lit needs.

    roughness: GGX roughness of the scene's glossy materials (empty: diffuse only). shadows /
    casters: whether shadows are wanted and from how many of the strongest lights. env_height:
    equirect height of the radiance map (None: from the probe size). irradiance_height,
    specular_max_height: output rows. diffuse_target: relative RMS irradiance error the diffuse
    product must meet (the planner skips light extraction only within it). export_formats: what
    the daemon exports after publishing each take's products (docs/interop.md).
    """

    roughness: tuple[float, ...] = tuple(DEFAULTS["materials"]["roughness"])
    shadows: bool = True
    casters: int = 1
    env_height: int | None = None
    irradiance_height: int = 64
    specular_max_height: int = 256
    specular_mip_chain: bool = False  # the levels halve from specular_max_height (costs accuracy: docs/products.md)
    exr_compression: str = "none"  # the daemon is latency-bound: ZIP costs about 70 ms per full update
    diffuse_target: float = 0.01
    change: ChangeTolerance = field(default_factory=ChangeTolerance)
    export_formats: tuple[str, ...] = ()  # what the daemon exports with every update (processing.export)

    @classmethod
    def from_dict(cls, doc: dict, source: str = "scene profile") -> SceneProfile:
        """Validate a profile (missing keys take the defaults; unknown keys are rejected by name)."""
        merged = {s: dict(v) for s, v in DEFAULTS.items()}
        for section, values in schema.check_sections(doc, _TYPES, source).items():
            merged[section].update(values)
        m, s, o, a, c, e = (merged[k] for k in SCENE_SECTIONS)
        rough = m["roughness"]
        if not all(isinstance(r, (int, float)) and not isinstance(r, bool) and 0.0 <= r <= 1.0 for r in rough):
            raise InputError(f"{source}: [materials] roughness must be numbers in [0, 1], got {rough!r}")
        if len(rough) > MAX_LEVELS:
            raise InputError(f"{source}: [materials] at most {MAX_LEVELS} roughness levels, got {len(rough)}")
        if len(set(rough)) != len(rough):
            raise InputError(f"{source}: [materials] roughness values must be distinct")
        if not 0 <= s["casters"] <= 16:
            raise InputError(f"{source}: [shadows] casters must be in 0..16, got {s['casters']}")
        if o["env_height"] != 0 and not 16 <= o["env_height"] <= 2048:
            raise InputError(f"{source}: [output] env_height must be 0 (from the probe) or 16..2048")
        if not 4 <= o["irradiance_height"] <= 1024:
            raise InputError(f"{source}: [output] irradiance_height must be in 4..1024")
        if not 16 <= o["specular_max_height"] <= 2048:
            raise InputError(f"{source}: [output] specular_max_height must be in 16..2048")
        from processing.formats.image_files import EXR_COMPRESSION

        if o["exr_compression"] not in EXR_COMPRESSION:
            raise InputError(f"{source}: [output] exr_compression must be one of {', '.join(EXR_COMPRESSION)}")
        if not 0.0 < a["diffuse_rel_rms"] < 1.0:
            raise InputError(f"{source}: [accuracy] diffuse_rel_rms must be in (0, 1)")
        for key in ("sh_rel", "light_angle_deg", "light_rel"):
            if not (math.isfinite(c[key]) and c[key] >= 0):
                raise InputError(f"{source}: [change] {key} must be a finite number >= 0")
        from processing.export import FORMATS

        bad = [f for f in e["formats"] if f not in FORMATS]
        if bad or len(set(e["formats"])) != len(e["formats"]):
            raise InputError(f"{source}: [export] formats must be distinct names from {', '.join(FORMATS)}, "
                             f"got {e['formats']!r}")
        return cls(
            roughness=() if m["diffuse_only"] else tuple(sorted(float(r) for r in rough)),
            shadows=bool(s["enabled"]) and s["casters"] > 0,
            casters=int(s["casters"]) if s["enabled"] else 0,
            env_height=int(o["env_height"]) or None,
            irradiance_height=int(o["irradiance_height"]),
            specular_max_height=int(o["specular_max_height"]),
            specular_mip_chain=bool(o["specular_mip_chain"]),
            exr_compression=o["exr_compression"],
            diffuse_target=float(a["diffuse_rel_rms"]),
            change=ChangeTolerance(bool(c["enabled"]), float(c["sh_rel"]), float(c["light_angle_deg"]), float(c["light_rel"])),
            export_formats=tuple(e["formats"]),
        )


def file_profile() -> SceneProfile:
    """The defaults for products kept as files (``lightrig process``/``bake``, the demo): every
    stage, EXR maps ZIP-compressed (the daemon's defaults write them uncompressed, for latency)."""
    return SceneProfile(exr_compression="zip")


@dataclass(frozen=True)
class Plan:
    """Static part of a plan: bake options for the stages that run, and what is skipped and why."""

    options: BakeOptions
    lights_required: bool
    skipped: dict[str, str]
    casters: int
    env_height: int | None


def plan_stages(profile: SceneProfile, base: BakeOptions | None = None) -> Plan:
    """Decide from the profile alone which stages run.

    ``base``: the bake's own choices the profile does not make (SH window, lobe, how lights are
    listed, half floats, the light threshold); the profile's roughness levels, resolutions and
    EXR compression replace base's.
    """
    skipped: dict[str, str] = {}
    if not profile.roughness:
        skipped["specular"] = "scene profile: diffuse materials only"
    if not profile.shadows:
        skipped["shadows"] = "scene profile: no shadows wanted"
    opts = replace(base or BakeOptions(), roughness=profile.roughness, irradiance_height=profile.irradiance_height,
                   specular_max_height=profile.specular_max_height, specular_mip_chain=profile.specular_mip_chain,
                   exr_compression=profile.exr_compression)
    return Plan(opts, profile.shadows, skipped, profile.casters, profile.env_height)


def hot_flux_share(radiance: np.ndarray, threshold_factor: float) -> float:
    """Fraction of the map's luminous flux in pixels brighter than ``threshold_factor`` x the mean.

    These are the pixels light extraction would take (the same threshold as
    ``processing.bake.lights.extract``); 0 for a black map.
    """
    h, w = radiance.shape[:2]
    sa = equirect.solid_angle(h, w)
    # Luminance in the map's float32 (1e-7 relative), the flux and its sums in float64.
    flux = equirect.luminance(np.asarray(radiance, dtype=np.float32)) * sa
    total = float(flux.sum())
    if not total > 0:
        return 0.0
    hot = flux[flux > threshold_factor * (total / (4.0 * np.pi)) * sa]
    return float(hot.sum()) / total


def diffuse_error_bound(share: float, work_h: int = _WORK_H) -> float:
    """Upper bound on the extra relative irradiance error of leaving hot pixels in the coarse path.

    Without extraction a hot pixel's flux is area-averaged into a ``work_h``-row cell and the
    cosine integral is evaluated at cell centres, then interpolated. max(0, n.l) is 1-Lipschitz in
    the angle, so moving flux F by at most the cell's half diagonal d = (pi / work_h) / sqrt(2)
    changes irradiance by at most F d anywhere; the bilinear upsample of a function with a unit
    slope kink adds at most F h / 4 (h = pi / work_h). The mean irradiance over all normals is
    total flux / 4, so the bound relative to it is 4 share (d + h / 4).
    """
    h = math.pi / work_h
    return 4.0 * share * (h / math.sqrt(2.0) + h / 4.0)


def _specular_needs_lights(options: BakeOptions, src_h: int) -> float | None:
    """The smallest requested roughness whose level grid is too coarse for unextracted hot spots."""
    for r in options.roughness:
        if r <= 0.0:
            continue  # the mirror level is the radiance itself: exact with or without extraction
        if specular.level_height(r, src_h, options.specular_max_height) < 10.0 / (r * r):
            return r
    return None


@dataclass(frozen=True)
class LightsDecision:
    """Whether light extraction runs for this map, and why (``reason`` is set when it is skipped)."""

    extract: bool
    reason: str | None
    notes: dict


def decide_lights(env: EnvMap, p: Plan, diffuse_target: float) -> LightsDecision:
    """Skip extraction only when no shadows are wanted and the diffuse (and specular) targets hold without it.

    Half the diffuse budget is kept for the smooth part of the map, which the full pipeline
    integrates the same way; the other half must cover ``diffuse_error_bound`` of the hot pixels.
    Sharp specular levels whose grid is capped below the lobe's needs also keep extraction.
    """
    share = hot_flux_share(env.radiance, p.options.light_threshold)
    bound = diffuse_error_bound(share)
    notes = {"hot_flux_share": round(share, 6), "diffuse_error_bound_without_lights": round(bound, 6)}
    if p.lights_required:
        return LightsDecision(True, None, notes)
    rough = _specular_needs_lights(p.options, env.height)
    if share == 0.0:
        return LightsDecision(False, "no shadows wanted and no pixel above the light threshold", notes)
    if bound <= 0.5 * diffuse_target and (rough is None or share < 1e-4):
        return LightsDecision(False, f"no shadows wanted; hot pixels carry {100 * share:.3g}% of the flux, so the "
                                     f"diffuse error bound without extraction is {100 * bound:.3g}% "
                                     f"(target {100 * diffuse_target:.3g}%)", notes)
    why = (f"diffuse accuracy: the bound without extraction, {100 * bound:.3g}%, exceeds half the target" if rough is None
           else f"specular accuracy: the roughness {rough:g} level's grid is too coarse for unextracted hot spots")
    return LightsDecision(True, None, {**notes, "lights_extracted_for": why})


def extraction(env: EnvMap, p: Plan, decision: LightsDecision) -> lights.Extraction:
    """The light extraction the decision calls for (an empty one, residual = map, when skipped)."""
    if not decision.extract:
        return lights.no_lights(env, decision.reason)
    return lights.extract(env, threshold_factor=p.options.light_threshold, max_lights=p.options.max_lights)


def sh_irradiance(env: EnvMap) -> np.ndarray:
    """Unwindowed SH9 E/pi coefficients (9, 3) of a map (the signature change detection compares)."""
    return sh.irradiance_over_pi(sh.project(env.radiance))


def bake_planned(env: EnvMap, p: Plan, decision: LightsDecision, extraction: lights.Extraction | None = None,
                 timings: dict[str, float] | None = None) -> Products:
    """``processing.bake.baker.bake`` with the planned options; skipped stages recorded in ``skipped``.

    ``extraction``: ``extraction(env, p, decision)`` when the caller has it already. ``timings``:
    as ``bake``'s."""
    o = p.options if decision.extract else replace(p.options, extract_lights=False, skip_reason=decision.reason)
    products = bake(env, o, extraction, timings=timings)
    products.skipped.update(p.skipped)
    if not decision.extract:
        mean = float((equirect.luminance(env.radiance.astype(np.float64)) * env.solid_angle()).sum()) / (4 * np.pi)
        products.extraction.threshold = p.options.light_threshold * mean  # the threshold the lights would have used
    products.meta["plan"] = {"shadow_casters": p.casters, "roughness": list(p.options.roughness), **decision.notes}
    return products
