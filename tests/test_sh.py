import numpy as np
from numpy.polynomial import legendre

from processing.sphere import equirect, sh
from tests.conftest import disc_env


def test_basis_orthonormal_on_grid():
    h = 128
    y = sh.basis(equirect.directions(h)).reshape(-1, 9)
    gram = (y * equirect.solid_angle(h).reshape(-1, 1)).T @ y
    assert np.allclose(gram, np.eye(9), atol=2e-3)


def test_constant_environment_gives_constant_irradiance_over_pi():
    env = np.full((64, 128, 3), 2.5, np.float32)
    c = sh.irradiance_over_pi(sh.project(env))
    vals = sh.evaluate(c, equirect.directions(16).reshape(-1, 3))
    assert np.allclose(vals, 2.5, rtol=1e-3)


def test_small_light_matches_truncated_cosine_law():
    # A tiny disc: SH9 irradiance must equal the order-2 truncation of max(0, cos), which is
    # sum_l A_l (2l+1)/(4 pi) P_l(cos t) times the disc's flux (Ramamoorthi & Hanrahan 2001).
    h = 256
    c = np.array([0.3, 0.8, -0.5])
    c /= np.linalg.norm(c)
    env, inside = disc_env(h, c, 1.0, (1000.0, 1000.0, 1000.0), sky=(0, 0, 0), ground=(0, 0, 0))
    flux = 1000.0 * (equirect.solid_angle(h) * inside).sum()
    n = np.random.default_rng(3).normal(size=(200, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    e_sh = sh.evaluate(sh.irradiance_over_pi(sh.project(env)), n)[:, 0] * np.pi
    t = n @ c
    coef = [sh.A_BAND[l] * (2 * l + 1) / (4 * np.pi) for l in range(3)]
    expected = flux * legendre.legval(t, coef)
    assert np.allclose(e_sh, expected, rtol=0, atol=2e-3 * flux)
    # and the known SH9 error against the exact cosine law stays within ~10% of the peak
    exact = flux * np.maximum(t, 0)
    assert np.abs(e_sh - exact).max() <= 0.1 * flux
    assert np.abs(e_sh - exact).max() >= 0.03 * flux  # SH9 is not exact for a point light


def test_window_scales_whole_bands():
    w = sh.window("hanning")
    assert w[0] == 1.0 and 0 < w[2] < w[1] < 1
    c = np.ones((9, 3))
    out = sh.irradiance_over_pi(c, w)
    assert np.allclose(out[4:9], out[4]) and np.allclose(out[1:4], out[1])


def test_webxr_layout_is_rgb_interleaved():
    c = np.arange(27, dtype=float).reshape(9, 3)
    assert sh.webxr(c) == list(map(float, range(27)))


def test_projection_equals_the_per_pixel_basis_sum():
    # The separable projection against the definition: sum over pixels of Y_k(d) L(d) dOmega.
    rng = np.random.default_rng(11)
    for h in (8, 33, 128):
        img = rng.lognormal(0.0, 2.0, (h, 2 * h, 3)).astype(np.float32)
        img[h // 3, h // 2] = 1e5  # a sun
        d = equirect.directions(h)
        ref = np.einsum("hwk,hwc->kc", sh.basis(d) * equirect.solid_angle(h)[..., None], img.astype(np.float64))
        np.testing.assert_allclose(sh.project(img), ref, rtol=0, atol=2e-6 * np.abs(ref).max())
