import numpy as np

from processing.bake.median_cut import median_cut
from processing.sphere import envmap, equirect
from tests.conftest import brute_irradiance, disc_env, fibonacci, rel_rms


def _irr_from_lights(lights, n):
    return sum(np.maximum(n @ L.direction, 0)[:, None] * L.irradiance[None, :] for L in lights)


def test_median_cut_conserves_flux_and_converges():
    env, _ = disc_env(64, [0.3, 0.6, -0.7], 4.0, (300.0,) * 3)
    em = envmap.from_array(env)
    n = fibonacci(200)
    ref = brute_irradiance(env, n)
    errs = []
    for it in (4, 6, 8):
        L = median_cut(em, it)
        assert 2 ** (it - 1) < len(L) <= 2 ** it  # single-pixel regions are not split further
        total = (env * equirect.solid_angle(64)[..., None]).sum((0, 1))
        assert np.allclose(sum(l.irradiance for l in L), total, rtol=1e-9)
        errs.append(rel_rms(_irr_from_lights(L, n), ref))
    assert errs[0] > errs[1] > errs[2] and errs[2] < 0.01


def test_median_cut_puts_a_light_on_the_sun():
    c = np.array([-0.4, 0.5, 0.77])
    env, _ = disc_env(64, c, 3.0, (1e4,) * 3)
    L = median_cut(envmap.from_array(env), 5)
    best = L[0]
    assert np.degrees(np.arccos(best.direction @ (c / np.linalg.norm(c)))) < 2.0
