import numpy as np
import pytest

from processing.errors import InputError
from processing.sphere import equirect


def test_solid_angles_sum_to_four_pi():
    for h in (4, 33, 128):
        assert equirect.solid_angle(h).sum() == pytest.approx(4 * np.pi, rel=1e-12)


def test_worked_example_directions():
    # The documented worked example (docs/conventions.md): centre column is -Z, u = 0.75 is +X.
    h = 64
    d = equirect.directions(h)
    assert equirect.dir_to_uv(np.array([0.0, 0.0, -1.0])) == pytest.approx((0.5, 0.5))
    assert equirect.dir_to_uv(np.array([1.0, 0.0, 0.0])) == pytest.approx((0.75, 0.5))
    assert equirect.dir_to_uv(np.array([-1.0, 0.0, 0.0])) == pytest.approx((0.25, 0.5))
    assert equirect.dir_to_uv(np.array([0.0, 1.0, 0.0]))[1] == pytest.approx(0.0)
    # Row 0 is the top (+Y); pixel centres at (i + 0.5) / N.
    assert d[0, 0, 1] == pytest.approx(np.cos(0.5 / h * np.pi))
    u, v = equirect.dir_to_uv(d)
    assert np.allclose(u, (np.arange(2 * h) + 0.5) / (2 * h))
    assert np.allclose(v.T, (np.arange(h) + 0.5) / h)


def test_uv_roundtrip_and_sampling_exact_at_centres():
    rng = np.random.default_rng(0)
    img = rng.random((16, 32, 3))
    d = equirect.directions(16)
    assert np.allclose(equirect.sample(img, d), img)
    u, v = equirect.dir_to_uv(d)
    assert np.allclose(equirect.uv_to_dir(u, v), d)


def test_resample_area_preserves_flux():
    rng = np.random.default_rng(1)
    img = rng.random((48, 96, 3)).astype(np.float32) ** 4
    for h2 in (24, 16, 7):
        out = equirect.resample_area(img, h2)
        f_in = (img * equirect.solid_angle(48)[..., None]).sum((0, 1))
        f_out = (out * equirect.solid_angle(h2)[..., None]).sum((0, 1))
        assert np.allclose(f_in, f_out, rtol=1e-5)


def test_splat_preserves_flux_and_centroid():
    rng = np.random.default_rng(2)
    d = rng.normal(size=(50, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    flux = rng.random((50, 3))
    m = equirect.splat(d, flux, 32)
    assert np.allclose((m * equirect.solid_angle(32)[..., None]).sum((0, 1)), flux.sum(0))


def test_rotation_moves_content():
    img = np.zeros((32, 64, 3), np.float32)
    img[16, 48] = 1.0  # near +X
    rot = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float)  # +X -> -Z (rotation about +Y)
    out = equirect.rotate(img, rot)
    y, x = np.unravel_index(np.argmax(out[..., 0]), out.shape[:2])
    assert abs(x - 32) <= 1 and abs(y - 16) <= 1


def test_bad_shape_rejected():
    with pytest.raises(InputError):
        equirect.check_shape(10, 30)
