"""The planner: only the stages a scene profile needs, skips recorded, accuracy held (vs brute force)."""
from __future__ import annotations

import numpy as np
import pytest

from processing.bake import plan
from processing.bake.plan import SceneProfile
from processing.pipeline import bake_env
from processing.sphere import envmap, equirect
from tests.conftest import brute_ggx, brute_irradiance, disc_env, fibonacci, rel_rms

H = 64
NORMALS = fibonacci(400)


def _env(sun_radiance: float, radius_deg: float = 3.0):
    img, _ = disc_env(H, (0.3, 0.6, -0.74), radius_deg, (sun_radiance,) * 3)
    return envmap.from_array(img), img


def _irr_error(products, img) -> float:
    ref = brute_irradiance(img.astype(np.float64), NORMALS) / np.pi
    return rel_rms(equirect.sample(products.irradiance.astype(np.float64), NORMALS), ref)


def test_diffuse_only_no_shadows_profile_skips_specular_and_shadows():
    p = plan.plan_stages(SceneProfile(roughness=(), shadows=False, casters=0))
    assert p.options.roughness == ()
    assert set(p.skipped) == {"specular", "shadows"} and not p.lights_required
    env, img = _env(0.0)
    prod = bake_env(env, SceneProfile(roughness=(), shadows=False, casters=0))
    assert prod.specular == [] and "specular" in prod.skipped
    assert "lights" in prod.skipped  # no pixel above the threshold
    assert _irr_error(prod, img) < 0.01


def test_faint_hot_spot_without_shadows_skips_lights_within_target():
    env, img = _env(4.0)  # a dim lamp: a small share of the flux
    share = plan.hot_flux_share(env.radiance, 8.0)
    assert 0 < share and plan.diffuse_error_bound(share) <= 0.005
    prof = SceneProfile(roughness=(0.5,), shadows=False, casters=0)
    prod = bake_env(env, prof)
    assert "lights" in prod.skipped and prod.extraction.lights == []
    assert "diffuse error bound" in prod.skipped["lights"]
    assert _irr_error(prod, img) < prof.diffuse_target
    d = fibonacci(60)
    ref = brute_ggx(img.astype(np.float64), d, 0.5)
    lvl = dict(prod.specular)[0.5]
    assert rel_rms(equirect.sample(lvl.astype(np.float64), d), ref) < 0.03


def test_strong_sun_without_shadows_still_extracts_for_diffuse_accuracy():
    env, img = _env(3000.0)
    share = plan.hot_flux_share(env.radiance, 8.0)
    assert plan.diffuse_error_bound(share) > 0.005
    prod = bake_env(env, SceneProfile(roughness=(), shadows=False, casters=0))
    assert "lights" not in prod.skipped and len(prod.extraction.lights) == 1
    assert "diffuse accuracy" in prod.meta["plan"]["lights_extracted_for"]
    assert _irr_error(prod, img) < 0.01


def test_shadows_always_extract_lights():
    env, img = _env(4.0)
    prod = bake_env(env, SceneProfile(roughness=(), shadows=True, casters=2))
    assert "lights" not in prod.skipped and len(prod.extraction.lights) == 1
    L = prod.extraction.lights[0]
    true = np.array([0.3, 0.6, -0.74]) / np.linalg.norm([0.3, 0.6, -0.74])
    assert np.degrees(np.arccos(np.clip(L.direction @ true, -1, 1))) < 1.0
    assert prod.meta["plan"]["shadow_casters"] == 2


@pytest.mark.parametrize("sun", [20.0, 200.0, 3000.0])
def test_error_bound_holds_when_extraction_is_forced_off(sun):
    """The analytic bound really bounds the extra error of leaving hot pixels in the coarse path."""
    env, img = _env(sun, radius_deg=1.5)
    share = plan.hot_flux_share(env.radiance, 8.0)
    p = plan.plan_stages(SceneProfile(roughness=(), shadows=False, casters=0))
    off = plan.bake_planned(env, p, plan.LightsDecision(False, "forced for the test", {}))
    on = plan.bake_planned(env, p, plan.LightsDecision(True, None, {}))
    extra = _irr_error(off, img) - _irr_error(on, img)
    assert extra <= plan.diffuse_error_bound(share)


def test_hot_flux_share_matches_a_direct_count():
    env, img = _env(50.0)
    sa = equirect.solid_angle(H)
    lum = equirect.luminance(img.astype(np.float64))
    flux = lum * sa
    mean = flux.sum() / (4 * np.pi)
    # float32 luminance (the map's own precision) against this float64 count: rounding only
    assert plan.hot_flux_share(env.radiance, 8.0) == pytest.approx(flux[lum > 8 * mean].sum() / flux.sum(), rel=1e-6)
    assert plan.hot_flux_share(np.zeros((H, 2 * H, 3), np.float32), 8.0) == 0.0


def test_skipped_names_lights_only_when_none_were_extracted():
    """``bake`` with extract_lights=False records the skip, unless the caller handed in an
    extraction that holds lights (then lights were extracted, whatever the options say)."""
    from processing.bake import lights
    from processing.bake.baker import BakeOptions, bake

    sun, _ = _env(2000.0)
    o = BakeOptions(extract_lights=False, roughness=(), irradiance_height=16)
    assert bake(sun, o).skipped["lights"] == "not requested"
    ex = lights.extract(sun)
    assert ex.lights
    p = bake(sun, o, extraction=ex)
    assert "lights" not in p.skipped and len(p.lights) == len(ex.lights)
