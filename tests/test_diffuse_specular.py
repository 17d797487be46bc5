"""Irradiance and specular products against brute-force integrals of the same map."""
import numpy as np
import pytest

from processing.bake import irradiance, lights, specular
from processing.sphere import envmap, equirect, zonal
from tests.conftest import brute_ggx, brute_irradiance, disc_env, fibonacci, rel_rms


def _random_map(h, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.random((h, 2 * h, 3)) ** 3).astype(np.float32)


@pytest.mark.parametrize("kernel", ["cos", "ggx"])
def test_zonal_convolution_equals_direct_sum(kernel):
    h = 12
    f = _random_map(h, 1)
    k = zonal.cosine_kernel if kernel == "cos" else zonal.ggx_split_sum_kernel(0.5)
    spec, sums = zonal.kernel_spectrum((kernel, "test"), h, h, 2 * h, k)
    out = zonal.convolve(f, spec, h)
    d = equirect.directions(h).reshape(-1, 3)
    sa = equirect.solid_angle(h).reshape(-1)
    direct = k(np.clip(d @ d.T, -1, 1)) * sa[None, :] @ f.reshape(-1, 3)
    assert np.allclose(out.reshape(-1, 3), direct, rtol=1e-4, atol=1e-6)
    assert np.allclose(sums, (k(np.clip(d @ d.T, -1, 1)) * sa[None, :]).sum(1).reshape(h, 2 * h)[:, 0])


def test_constant_environment():
    env = envmap.from_array(np.full((64, 128, 3), 1.7, np.float32))
    ex = lights.extract(env)
    assert ex.lights == []
    assert np.allclose(irradiance.irradiance_map(ex), 1.7, rtol=2e-3)
    for r in (0.25, 0.5, 1.0):
        assert np.allclose(specular.prefilter_level(ex, r), 1.7, rtol=2e-3)


@pytest.mark.parametrize("ratio", [1e2, 1e5])
def test_sun_irradiance_within_one_percent(ratio):
    h = 128
    env, _ = disc_env(h, [0.4, 0.7, -0.6], 1.5, (ratio * 0.6,) * 3)
    ex = lights.extract(envmap.from_array(env))
    irr = irradiance.irradiance_map(ex)
    n = fibonacci(300)
    ref = brute_irradiance(env, n) / np.pi
    assert rel_rms(equirect.sample(irr.astype(np.float64), n), ref) < 0.01


def test_lights_conserve_energy_and_find_the_sun():
    h = 256
    c = np.array([-0.5, 0.6, 0.3])
    c /= np.linalg.norm(c)
    env, inside = disc_env(h, c, 2.0, (3e4, 2.8e4, 2.5e4))
    em = envmap.from_array(env)
    ex = lights.extract(em)
    # residual + excess == original, pixel for pixel
    back = ex.residual.astype(np.float64).copy()
    sa = equirect.row_solid_angle(h)
    np.add.at(back, (ex.pixels.rows, ex.pixels.cols), ex.pixels.flux / sa[ex.pixels.rows][:, None])
    assert np.allclose(back, env, rtol=1e-5, atol=1e-5)
    L = ex.lights[0]
    ang = np.degrees(np.arccos(np.clip(L.direction @ c, -1, 1)))
    assert ang < 0.5
    true_e = 3e4 * 2 * np.pi * (1 - np.cos(np.radians(2.0)))
    assert L.irradiance[0] == pytest.approx(true_e, rel=0.05)
    assert L.angular_radius_deg == pytest.approx(2.0, abs=0.3)


def test_light_across_the_seam_is_one_light():
    h = 64
    env, _ = disc_env(h, [0.0, 0.2, 1.0], 4.0, (500.0,) * 3)  # +Z sits on the u = 0 / 1 seam
    ex = lights.extract(envmap.from_array(env))
    assert len(ex.lights) == 1
    assert ex.lights[0].direction[2] > 0.95


@pytest.mark.parametrize("r", [0.25, 0.5, 1.0])
def test_specular_matches_brute_force_with_a_hot_spot(r):
    h = 64
    env, _ = disc_env(h, [0.3, 0.5, -0.8], 3.0, (2000.0,) * 3)
    ex = lights.extract(envmap.from_array(env))
    lvl = specular.prefilter_level(ex, r)
    dirs = fibonacci(80)
    ref = brute_ggx(env.astype(np.float64), dirs, r)
    assert rel_rms(equirect.sample(lvl.astype(np.float64), dirs), ref) < 0.03


def test_mirror_level_is_the_radiance():
    env, _ = disc_env(32, [0, 1, 0], 10, (50.0,) * 3)
    ex = lights.extract(envmap.from_array(env))
    assert np.allclose(specular.prefilter_level(ex, 0.0), env, rtol=1e-5, atol=1e-5)


def test_dfg_against_direct_integration():
    lut = specular.dfg_lut()
    n = 600
    for i, j in [(31, 31), (16, 16), (28, 12)]:
        nv, r = (i + 0.5) / 32, (j + 0.5) / 32
        a2 = (r * r) ** 2
        th = (np.arange(n) + 0.5) / n * np.pi / 2
        ph = (np.arange(2 * n) + 0.5) / (2 * n) * 2 * np.pi
        T, P = np.meshgrid(th, ph, indexing="ij")
        dA = np.sin(T) * (np.pi / 2 / n) * (np.pi / n)
        l = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1)
        v = np.array([np.sqrt(1 - nv * nv), 0, nv])
        hv = l + v
        hv /= np.linalg.norm(hv, axis=-1, keepdims=True)
        nh, vh, nl = hv[..., 2], hv @ v, l[..., 2]
        D = a2 / (np.pi * (nh * nh * (a2 - 1) + 1) ** 2)
        vis = 0.5 / (nl * np.sqrt(nv * nv * (1 - a2) + a2) + nv * np.sqrt(nl * nl * (1 - a2) + a2))
        f = D * vis * nl * dA
        fc = (1 - vh) ** 5
        assert lut[j, i, 0] == pytest.approx((f * (1 - fc)).sum(), rel=0.02)
        assert lut[j, i, 1] == pytest.approx((f * fc).sum(), rel=0.05, abs=1e-4)


def test_phong_option_matches_a_brute_force_phong_lobe():
    h = 96
    env, _ = disc_env(h, [0.2, 0.6, -0.77], 4.0, (800.0,) * 3)
    ex = lights.extract(envmap.from_array(env))
    r = 0.5
    lvl = specular.prefilter_level(ex, r, method="phong")
    dirs = fibonacci(60)
    d = equirect.directions(h).reshape(-1, 3)
    sa = equirect.solid_angle(h).reshape(-1)
    n = zonal.phong_exponent(r)
    w = np.maximum(dirs @ d.T, 0) ** n * sa
    ref = (w @ env.reshape(-1, 3)) / w.sum(1, keepdims=True)
    assert rel_rms(equirect.sample(lvl.astype(np.float64), dirs), ref) < 0.03


def test_auto_sh_window_removes_negative_irradiance():
    from processing.sphere import sh

    env, _ = disc_env(64, [0.0, 0.9, 0.3], 1.0, (1e5,) * 3, sky=(0.1, 0.1, 0.1), ground=(0.05,) * 3)
    c = sh.project(env)
    d = fibonacci(500)
    raw = sh.evaluate(sh.irradiance_over_pi(c), d)
    assert raw.min() < 0  # SH9 rings below zero on the far side of a sun
    win, strength = sh.auto_window(c)
    fixed = sh.evaluate(sh.irradiance_over_pi(c, win), d)
    assert 0 < strength <= 1.5 and fixed @ np.array([0.2126, 0.7152, 0.0722]) is not None
    assert (fixed @ np.array([0.2126, 0.7152, 0.0722])).min() >= -1e-9
    # the window scales whole bands: band-0 (the mean) is untouched
    assert np.allclose(sh.irradiance_over_pi(c, win)[0], sh.irradiance_over_pi(c)[0])


@pytest.mark.parametrize("h", [8, 24, 40])
def test_maps_coarser_than_the_lobe_still_match_the_brute_force_sum(h):
    # A tiny map: each pixel is a point sample, as the brute-force reference takes it.
    env, _ = disc_env(h, [0.3, 0.6, -0.74], 9.0, (400.0,) * 3)
    ex = lights.extract(envmap.from_array(env))
    dirs = fibonacci(60)
    for r in (0.25, 0.5):
        lvl = specular.prefilter_level(ex, r)
        assert rel_rms(equirect.sample(lvl.astype(np.float64), dirs), brute_ggx(env.astype(np.float64), dirs, r)) < 0.03


def test_small_bright_sun_keeps_its_specular_peak():
    # A 0.5 degree sun at 8e4 x the sky on a 256-row map: the sharpest level must still match the
    # brute-force integral (its peak is narrower than the level's own grid would resolve).
    h = 256
    env, _ = disc_env(h, [0.5, 0.45, -0.74], 0.5, (8e4,) * 3)
    ex = lights.extract(envmap.from_array(env))
    lvl = specular.prefilter_level(ex, 0.25)
    dirs = fibonacci(200)[:60]
    assert rel_rms(equirect.sample(lvl.astype(np.float64), dirs), brute_ggx(env.astype(np.float64), dirs, 0.25)) < 0.03


def test_very_small_roughness_stays_finite_and_both_light_sum_paths_agree(monkeypatch):
    # alpha^2 below float32's spacing near 0.5 (roughness < 0.013) once made the GGX denominator 0
    from processing.bake import _light_kernel

    env, _ = disc_env(128, [0.3, 0.8, -0.5], 1.0, (5e4,) * 3)
    ex = lights.extract(envmap.from_array(env))
    assert len(ex.pixels)
    out = {}
    for fast in ([True, False] if _light_kernel.AVAILABLE else [False]):
        monkeypatch.setattr(_light_kernel, "AVAILABLE", fast)
        out[fast] = [specular.prefilter_level(ex, r) for r in (0.01, 0.012, 0.02, 0.05)]
        assert all(np.isfinite(lv).all() for lv in out[fast])
    if len(out) == 2:
        for a, b in zip(out[True], out[False]):
            np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-3 * float(b.max()))
