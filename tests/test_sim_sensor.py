"""Sensor: noise-free inversion through the manifest entries, clipping, noise statistics, seeds."""
import math

import numpy as np
import pytest

from processing.errors import InputError
from sim.sensor import Response, SensorModel


@pytest.mark.parametrize("model", ["filmic", "linear", "gamma", "srgb"])
def test_response_monotonic_and_exact_inverse(model):
    r = Response(model, gamma=2.4)
    x = np.linspace(0, 1, 2001)
    y = r.forward(x)
    assert y[0] == 0 and math.isclose(y[-1], 1.0) and np.all(np.diff(y) > 0)
    assert np.allclose(r.inverse(y), x, atol=1e-9)


def test_filmic_has_toe_and_shoulder():
    r = Response("filmic")
    x = np.array([1e-4, 0.5, 1 - 1e-4])
    # flatter than the plain gamma at both ends (toe and shoulder)
    assert r.forward(x[:1]) < x[:1] ** (1 / 2.2)
    assert 1 - r.forward(x[2:]) < 1 - x[2:] ** (1 / 2.2)


def _noise_free(**kw):
    return SensorModel(read_noise_e=0.0, shot_noise=False, **kw)


@pytest.mark.parametrize("qe", [(1.0, 1.0, 1.0), (0.9, 1.0, 0.7)])
def test_noise_free_roundtrip_through_manifest(qe):
    s = _noise_free(qe=qe)
    m = s.manifest_entry()
    assert set(m) == {"response", "radiance_per_unit", "bit_depth"} and m["bit_depth"] == 8
    inv = np.array(m["response"]["inverse"])
    assert inv.shape == (3, 256) and np.all(np.diff(inv, axis=1) > 0) and inv[:, 0].max() == 0
    rpu = m["radiance_per_unit"]
    t_us, gain = 2000, 2.0
    L = np.geomspace(0.002, 0.9, 64)[:, None, None] * rpu / (t_us * 1e-6 * gain) * np.ones((1, 1, 3))
    codes = s.expose(L, t_us, gain, None)
    assert codes.dtype == np.uint8
    back = inv[np.arange(3)[None, None, :], codes] * rpu / (t_us * 1e-6 * gain)
    # independent bound: the code's interval on the response, mapped back to radiance
    lo = s.response.inverse((codes - 0.5) / 255) * (max(qe) / np.asarray(qe)) * rpu / (t_us * 1e-6 * gain)
    hi = s.response.inverse((codes + 0.5) / 255) * (max(qe) / np.asarray(qe)) * rpu / (t_us * 1e-6 * gain)
    assert np.all(L >= lo * (1 - 1e-5)) and np.all(L <= hi * (1 + 1e-5))
    assert np.all(back >= lo - 1e-12) and np.all(back <= hi + 1e-12)
    assert np.max(np.abs(back / L - 1)[32:]) < 0.02  # above the toe 8 bits resolve ~1%


def test_clipping_at_full_well_and_gain():
    s = _noise_free(response=Response("linear"), bit_depth=16)
    rpu = s.radiance_per_unit
    L = np.array([[[0.25, 0.5, 2.0]]]) * rpu / 1e-3  # linear value 0.25, 0.5, 2 at 1 ms, gain 1
    c1 = s.expose(L, 1000, 1.0, None)
    assert c1.dtype == np.uint16
    assert abs(int(c1[0, 0, 0]) - 0.25 * 65535) <= 1 and int(c1[0, 0, 2]) == 65535
    c2 = s.expose(L, 1000, 2.0, None)
    assert abs(int(c2[0, 0, 0]) - 0.5 * 65535) <= 1 and int(c2[0, 0, 1]) == 65535


def test_noise_statistics_match_poisson_plus_read():
    for electrons, read in ((6.0, 0.5), (400.0, 4.0)):  # the exact-Poisson and the Gaussian branch
        s = SensorModel(response=Response("linear"), bit_depth=16, read_noise_e=read)
        L = np.full((200, 200, 3), electrons / (s.k_electrons * 1e-3))
        codes = s.expose(L, 1000, 1.0, np.random.default_rng(3)).astype(np.float64)
        e = codes / 65535 * s.full_well_e
        assert abs(e.mean() - electrons) < 0.02 * electrons + 0.15
        assert abs(e.var() / (electrons + read ** 2) - 1) < 0.05


def test_seed_reproducible():
    s = SensorModel()
    L = np.random.default_rng(0).uniform(0, 5, (16, 16, 3))
    a = s.expose(L, 5000, 1.0, np.random.default_rng(11))
    b = s.expose(L, 5000, 1.0, np.random.default_rng(11))
    c = s.expose(L, 5000, 1.0, np.random.default_rng(12))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_sensor_validation():
    for kw in ({"k_electrons": 0}, {"full_well_e": -1}, {"bit_depth": 12}, {"qe": (1, 1, 0)}, {"read_noise_e": -1}):
        with pytest.raises(InputError):
            SensorModel(**kw)
    with pytest.raises(InputError, match="unknown response"):
        Response("log")
    s = SensorModel()
    assert np.isfinite(s.inverse_table()).all()
    assert s.expose(np.full((2, 2, 3), 1e300), 10, 1.0, np.random.default_rng(0)).max() == 255
