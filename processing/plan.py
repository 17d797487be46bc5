"""The scene profile and the planner: run only the stages the scene needs, record what was skipped.

A scene profile (``config/scene.toml``) says which materials exist (GGX roughness values, or
diffuse only), whether shadows are wanted and from how many casters, and the output resolutions.
``plan_stages`` turns it into a static plan (which specular levels, whether lights are required);
``execute`` runs the plan on an unwrapped environment map and decides the one data-dependent
question, whether light extraction can be skipped, with an error bound (see ``diffuse_error_bound``).
Every skipped stage is recorded, with its reason, in ``Products.skipped`` (``maps.json`` ``skipped``).
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from processing import equirect, irradiance, lights, sh, specular
from processing.bake import BakeOptions, Products
from processing.envmap import EnvMap
from processing.errors import InputError

log = logging.getLogger(__name__)

# The packaged defaults; config/scene.toml spells out the same values (a test keeps them equal).
DEFAULTS: dict[str, dict[str, Any]] = {
    "materials": {"diffuse_only": False, "roughness": [0.0, 0.25, 0.5, 0.75, 1.0]},
    "shadows": {"enabled": True, "casters": 1},
    "output": {"env_height": 0, "irradiance_height": 64, "specular_max_height": 256},
    "accuracy": {"diffuse_rel_rms": 0.01},
    "change": {"enabled": True, "sh_rel": 0.01, "light_angle_deg": 1.0, "light_rel": 0.05},
}

_TYPES: dict[str, dict[str, type | tuple[type, ...]]] = {
    "materials": {"diffuse_only": bool, "roughness": list},
    "shadows": {"enabled": bool, "casters": int},
    "output": {"env_height": int, "irradiance_height": int, "specular_max_height": int},
    "accuracy": {"diffuse_rel_rms": (int, float)},
    "change": {"enabled": bool, "sh_rel": (int, float), "light_angle_deg": (int, float), "light_rel": (int, float)},
}

SCENE_SECTIONS = tuple(_TYPES)

# Error of the coarse irradiance path per unit of hot flux left in the map (see diffuse_error_bound).
_WORK_H = 32


@dataclass(frozen=True)
class ChangeTolerance:
    """When a new probe counts as unchanged (see ``processing.change``).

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
    product must meet (the planner skips light extraction only within it).
    """

    roughness: tuple[float, ...] = tuple(DEFAULTS["materials"]["roughness"])
    shadows: bool = True
    casters: int = 1
    env_height: int | None = None
    irradiance_height: int = 64
    specular_max_height: int = 256
    diffuse_target: float = 0.01
    change: ChangeTolerance = field(default_factory=ChangeTolerance)

    @classmethod
    def from_dict(cls, doc: dict, source: str = "scene profile") -> "SceneProfile":
        """Validate a profile (missing keys take the defaults; unknown keys are rejected by name)."""
        merged = {s: dict(v) for s, v in DEFAULTS.items()}
        for section, values in doc.items():
            if section not in _TYPES:
                raise InputError(f"{source}: unknown section [{section}] (known: {', '.join(_TYPES)})")
            if not isinstance(values, dict):
                raise InputError(f"{source}: [{section}] must be a table")
            for key, v in values.items():
                if key not in _TYPES[section]:
                    raise InputError(f"{source}: unknown key '{key}' in [{section}] (known: {', '.join(_TYPES[section])})")
                want = _TYPES[section][key]
                if (isinstance(v, bool) and want is not bool) or not isinstance(v, want):
                    raise InputError(f"{source}: [{section}] {key} = {v!r} has the wrong type")
                merged[section][key] = v
        m, s, o, a, c = (merged[k] for k in SCENE_SECTIONS)
        rough = m["roughness"]
        if not all(isinstance(r, (int, float)) and not isinstance(r, bool) and 0.0 <= r <= 1.0 for r in rough):
            raise InputError(f"{source}: [materials] roughness must be numbers in [0, 1], got {rough!r}")
        if len(set(rough)) != len(rough):
            raise InputError(f"{source}: [materials] roughness values must be distinct")
        if not 0 <= s["casters"] <= 16:
            raise InputError(f"{source}: [shadows] casters must be in 0..16, got {s['casters']}")
        if o["env_height"] != 0 and not 16 <= o["env_height"] <= 4096:
            raise InputError(f"{source}: [output] env_height must be 0 (from the probe) or 16..4096")
        if not 4 <= o["irradiance_height"] <= 1024:
            raise InputError(f"{source}: [output] irradiance_height must be in 4..1024")
        if not 16 <= o["specular_max_height"] <= 2048:
            raise InputError(f"{source}: [output] specular_max_height must be in 16..2048")
        if not 0.0 < a["diffuse_rel_rms"] < 1.0:
            raise InputError(f"{source}: [accuracy] diffuse_rel_rms must be in (0, 1)")
        for key in ("sh_rel", "light_angle_deg", "light_rel"):
            if not (math.isfinite(c[key]) and c[key] >= 0):
                raise InputError(f"{source}: [change] {key} must be a finite number >= 0")
        return cls(
            roughness=() if m["diffuse_only"] else tuple(sorted(float(r) for r in rough)),
            shadows=bool(s["enabled"]) and s["casters"] > 0,
            casters=int(s["casters"]) if s["enabled"] else 0,
            env_height=int(o["env_height"]) or None,
            irradiance_height=int(o["irradiance_height"]),
            specular_max_height=int(o["specular_max_height"]),
            diffuse_target=float(a["diffuse_rel_rms"]),
            change=ChangeTolerance(bool(c["enabled"]), float(c["sh_rel"]), float(c["light_angle_deg"]), float(c["light_rel"])),
        )


@dataclass(frozen=True)
class Plan:
    """Static part of a plan: bake options for the stages that run, and what is skipped and why."""

    options: BakeOptions
    lights_required: bool
    skipped: dict[str, str]
    casters: int
    env_height: int | None


def plan_stages(profile: SceneProfile) -> Plan:
    """Decide from the profile alone which stages run."""
    skipped: dict[str, str] = {}
    if not profile.roughness:
        skipped["specular"] = "scene profile: diffuse materials only"
    if not profile.shadows:
        skipped["shadows"] = "scene profile: no shadows wanted"
    opts = BakeOptions(roughness=profile.roughness, irradiance_height=profile.irradiance_height,
                       specular_max_height=profile.specular_max_height)
    return Plan(opts, profile.shadows, skipped, profile.casters, profile.env_height)


def hot_flux_share(radiance: np.ndarray, threshold_factor: float) -> float:
    """Fraction of the map's luminous flux in pixels brighter than ``threshold_factor`` x the mean.

    These are the pixels light extraction would take (the same threshold as
    ``processing.lights.extract``); 0 for a black map.
    """
    h, w = radiance.shape[:2]
    sa = equirect.solid_angle(h, w)
    flux = equirect.luminance(radiance.astype(np.float64)) * sa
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


def _no_lights(env: EnvMap, threshold: float, note: str) -> lights.Extraction:
    z = np.zeros(0, dtype=np.int64)
    empty = lights.LightPixels(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), z, z, z)
    return lights.Extraction([], env.radiance, empty, threshold, [note])


def _specular_needs_lights(options: BakeOptions, src_h: int) -> float | None:
    """The smallest requested roughness whose level grid is too coarse for unextracted hot spots."""
    for r in options.roughness:
        if r <= 0.0:
            continue  # the mirror level is the radiance itself: exact with or without extraction
        alpha = r * r
        if specular.level_height(r, src_h, options.specular_max_height) < 10.0 / alpha:
            return r
    return None


@dataclass
class Stage1:
    """Result of the stages every take runs: lights (or not) and SH9, enough for change detection."""

    env: EnvMap
    extraction: lights.Extraction
    sh_radiance: np.ndarray
    sh_irradiance_over_pi: np.ndarray
    timings_s: dict
    skipped: dict
    notes: dict


def run_lights_and_sh(env: EnvMap, plan: Plan, diffuse_target: float) -> Stage1:
    """Decide on and run light extraction, then project SH9."""
    o = plan.options
    t: dict[str, float] = {}
    skipped = dict(plan.skipped)
    notes: dict[str, Any] = {}
    t0 = time.perf_counter()
    share = hot_flux_share(env.radiance, o.light_threshold)
    bound = diffuse_error_bound(share)
    notes["hot_flux_share"] = round(share, 6)
    notes["diffuse_error_bound_without_lights"] = round(bound, 6)
    mean = float((equirect.luminance(env.radiance.astype(np.float64)) * env.solid_angle()).sum()) / (4 * np.pi)
    thr = o.light_threshold * mean
    reason = None
    if not plan.lights_required:
        rough = _specular_needs_lights(o, env.height)
        # Half the diffuse budget is kept for the smooth part the full pipeline also has.
        if share == 0.0:
            reason = "no shadows wanted and no pixel above the light threshold"
        elif bound <= 0.5 * diffuse_target and (rough is None or share < 1e-4):
            reason = (f"no shadows wanted; hot pixels carry {100 * share:.3g}% of the flux, so the diffuse error "
                      f"bound without extraction is {100 * bound:.3g}% (target {100 * diffuse_target:.3g}%)")
    if reason is not None:
        ex = _no_lights(env, thr, f"light extraction skipped: {reason}")
        skipped["lights"] = reason
    else:
        ex = lights.extract(env, threshold_factor=o.light_threshold, max_lights=o.max_lights)
        if not plan.lights_required:
            notes["lights_extracted_for"] = "diffuse accuracy (bound without extraction above half the target)"
    t["lights"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    coeffs = sh.project(env.radiance)
    irr_sh = sh.irradiance_over_pi(coeffs, sh.window(o.sh_window))
    t["sh"] = time.perf_counter() - t0
    return Stage1(env, ex, coeffs, irr_sh, t, skipped, notes)


def finish(stage: Stage1, plan: Plan) -> Products:
    """Run the remaining stages (irradiance map, the requested specular levels, DFG)."""
    o = plan.options
    t = dict(stage.timings_s)
    t0 = time.perf_counter()
    irr = irradiance.irradiance_map(stage.extraction, out_h=o.irradiance_height)
    t["irradiance"] = time.perf_counter() - t0
    spec = []
    if o.roughness:
        t0 = time.perf_counter()
        spec = [(r, specular.prefilter_level(stage.extraction, r, o.specular_max_height)) for r in o.roughness]
        t["specular"] = time.perf_counter() - t0
    dfg = specular.dfg_lut()
    p = Products(stage.env, irr, spec, stage.sh_radiance, stage.sh_irradiance_over_pi, stage.extraction, dfg, t,
                 dict(stage.skipped))
    p.meta["plan"] = {"shadow_casters": plan.casters, "roughness": list(o.roughness), **stage.notes}
    return p


def execute(env: EnvMap, profile: SceneProfile) -> Products:
    """Every planned stage on one map (no change detection): the planner's products."""
    plan = plan_stages(profile)
    return finish(run_lights_and_sh(env, plan, profile.diffuse_target), plan)
