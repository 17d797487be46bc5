import numpy as np
import pytest

from processing.formats import preview


def _exact(img, key):
    x = np.maximum(np.nan_to_num(np.asarray(img, np.float64), nan=0.0, posinf=0.0, neginf=0.0), 0.0)
    x = x * 0.18 / key
    x = x / (1 + x)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.clip(np.rint(srgb * 255), 0, 255)


def test_tonemap_is_within_one_code_of_the_exact_curve():
    rng = np.random.default_rng(0)
    img = np.exp(rng.uniform(np.log(1e-4), np.log(1e5), (64, 96, 3))).astype(np.float32)
    img[0, :4] = np.array([np.nan, np.inf, -np.inf, -5.0])[:, None]
    out = preview.tonemap(img, key=2.0)
    assert out.dtype == np.uint8
    assert np.abs(out.astype(int) - _exact(img, 2.0)).max() <= 1
    assert (out[0, :4] == 0).all()  # non-finite and negative show as black


def test_tonemap_default_key_is_the_log_mean_luminance():
    img = np.full((8, 8, 3), 3.0, np.float32)  # key 3: mid-grey 0.18 -> Reinhard 0.1525 -> sRGB 109
    assert (preview.tonemap(img) == _exact(img, 3.0)).all()


def test_the_compiled_tonemap_matches_the_numpy_one_everywhere(monkeypatch):
    from processing.formats import preview

    rng = np.random.default_rng(7)
    img = (rng.lognormal(0.0, 3.0, (61, 47, 3)) * rng.choice([1.0, -1.0], (61, 47, 3), p=[0.9, 0.1])).astype(np.float32)
    img[0, :5, 0] = [np.nan, np.inf, -np.inf, 3e38, 0.0]
    img[1, 0] = [np.nan, 1.0, np.inf]
    if preview._tonemap_kernel is None:
        pytest.skip("numba missing: only the numpy tonemap exists here")
    fast = [preview.tonemap(img), preview.tonemap(img, key=0.5), preview.tonemap(img[::2, ::3])]
    monkeypatch.setattr(preview, "_tonemap_kernel", None)
    slow = [preview.tonemap(img), preview.tonemap(img, key=0.5), preview.tonemap(img[::2, ::3])]
    for a, b in zip(fast, slow):
        assert a.dtype == np.uint8 and a.shape == b.shape
        np.testing.assert_array_equal(a, b)


def test_the_shared_srgb_curve_round_trips_and_luminance_keeps_the_dtype():
    from processing.sphere import colour

    x = np.linspace(0.0, 1.0, 2001)
    assert np.abs(colour.srgb_to_linear(colour.linear_to_srgb(x)) - x).max() < 1e-12
    assert np.array_equal(colour.linear_to_srgb(x), np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055))
    assert colour.linear_to_srgb(-1.0) == 0.0 and abs(colour.linear_to_srgb(2.0) - 1.0) < 1e-12  # clipped to [0, 1]
    assert abs(colour.LUMA.sum() - 1.0) < 1e-15
    img = np.ones((2, 3, 3), np.float32)
    assert colour.luminance(img).dtype == np.float32 and colour.luminance(img.astype(np.int64)).dtype == np.float64
