"""World: analytic radiance, exact light records against brute-force equirect sums."""
import math

import numpy as np
import pytest

from processing.errors import InputError
from processing.sphere import equirect
from sim.world import World, azel_to_dir

BLACK = {"sky": {"zenith": [0, 0, 0], "horizon": [0, 0, 0]}, "ground": {"radiance": [0, 0, 0]}}


def _world(**extra):
    return World.from_dict({**BLACK, **extra})


def test_sun_radiance_and_azimuth_convention():
    w = World.from_dict({"sky": {"zenith": [1, 2, 3], "horizon": [3, 3, 3]}, "ground": {"radiance": [0.2, 0.2, 0.1]},
                         "sun": [{"azimuth_deg": 90, "elevation_deg": 30, "angular_radius_deg": 1.0,
                                  "radiance": [100, 90, 80]}]})
    d = azel_to_dir(90, 30)
    assert np.allclose(d, [math.cos(math.radians(30)), 0.5, 0.0])  # azimuth 90 deg is +X
    assert np.allclose(w.radiance(d), [100, 90, 80])
    off = azel_to_dir(90, 32)  # 2 deg away: outside a 1 deg disc
    assert np.allclose(w.radiance(off), 3 + (np.array([1, 2, 3]) - 3) * 32 / 90)
    assert np.allclose(w.radiance([0, 1, 0]), [1, 2, 3])
    assert np.allclose(w.radiance([0, -1, 0]), [0.2, 0.2, 0.1])
    u, _ = equirect.dir_to_uv(azel_to_dir(90, 0))
    assert math.isclose(float(u), 0.75)  # u = 0.5 + azimuth / 360
    assert np.isfinite(w.radiance(np.zeros((2, 3)))).all()


def test_sun_truth_against_brute_force():
    w = _world(sun=[{"direction": [0.3, 0.5, -0.8], "angular_radius_deg": 5.0, "radiance": [10, 10, 10]}])
    t = w.lights_truth()[0]
    h = 720
    d = equirect.directions(h)
    om = equirect.solid_angle(h)
    inside = w.radiance(d)[..., 0] > 0
    assert abs(om[inside].sum() / t["solid_angle"] - 1) < 5e-3
    assert math.isclose(t["solid_angle"], 2 * math.pi * (1 - math.cos(math.radians(5))), rel_tol=1e-12)
    axis = np.array(t["direction"])
    brute = 10 * (om[inside] * (d[inside] @ axis)).sum()
    assert abs(brute / t["irradiance"][0] - 1) < 5e-3
    assert math.isclose(t["irradiance"][0], 10 * math.pi * math.sin(math.radians(5)) ** 2, rel_tol=1e-12)


def test_area_light_truth_against_brute_force():
    w = _world(area_light=[{"center": [-3.0, 1.0, 0.5], "half_u": [0, 0, 1.0], "half_v": [0, 0.6, 0.3],
                            "radiance": [4, 4, 4]}])
    t = w.lights_truth()[0]
    h = 720
    d = equirect.directions(h)
    om = equirect.solid_angle(h)
    inside = w.radiance(d)[..., 0] > 0
    assert abs(om[inside].sum() / t["solid_angle"] - 1) < 5e-3
    vec = (d[inside] * om[inside][:, None]).sum(axis=0)
    assert np.degrees(np.arccos(np.clip(vec @ t["direction"] / np.linalg.norm(vec), -1, 1))) < 0.1
    assert abs(4 * np.linalg.norm(vec) / t["irradiance"][0] - 1) < 5e-3
    r = math.radians(t["angular_radius_deg"])
    assert math.isclose(2 * math.pi * (1 - math.cos(r)), t["solid_angle"], rel_tol=1e-9)


def test_render_equirect_keeps_small_sun_energy():
    w = _world(sun=[{"azimuth_deg": 20, "elevation_deg": 47, "angular_radius_deg": 0.5, "radiance": [1e5, 1e5, 1e5]}])
    t = w.lights_truth()[0]
    for h in (16, 32):  # pixels 11 and 5.6 deg: the sun is far below a pixel
        m = w.render_equirect(h)
        assert m.shape == (h, 2 * h, 3) and m.dtype == np.float32
        flux = (m[..., 0] * equirect.solid_angle(h)).sum()
        assert abs(flux / (1e5 * t["solid_angle"]) - 1) < 3e-3


def test_irradiance_analytic_cases():
    c = 2.0
    w = World.from_dict({"sky": {"zenith": [c] * 3, "horizon": [c] * 3}, "ground": {"radiance": [c] * 3}})
    n = np.array([[0, 1, 0], [1, 0, 0], [0.3, -0.4, 0.866]])
    assert np.allclose(w.irradiance(n), math.pi * c, rtol=1e-4)
    r = math.radians(3)
    w = _world(sun=[{"direction": [0, 0, -1], "angular_radius_deg": 3, "radiance": [7, 7, 7]}])
    tilt = math.radians(60)
    n = np.array([[0, 0, -1], [math.sin(tilt), 0, -math.cos(tilt)]])
    e = w.irradiance(n)[:, 0]
    # the integral of the direction over a disc is axis x pi sin^2 r
    assert np.allclose(e, 7 * math.pi * math.sin(r) ** 2 * np.array([1, math.cos(tilt)]), rtol=2e-3)


def test_default_world_sun_dominates():
    from importlib import resources

    w = World.from_toml(resources.files("rig.defaults") / "world.toml")
    lights = w.lights_truth()
    assert [l["kind"] for l in lights] == ["sun", "area"]
    sun = lights[0]
    total = w.irradiance(np.array(sun["direction"]))
    assert sun["irradiance"][1] > 0.6 * total[1]
    assert 1 <= w.radiance([0, 1, 0]).max() <= 5
    assert np.all(w.ground_radiance > 0)


@pytest.mark.parametrize("patch, word", [
    ({"sky": {"zenith": [1, 1, 1], "horizon": [1, 1, 1], "colour": 1}}, "colour"),
    ({"skies": {}}, "skies"),
    ({"sun": [{"direction": [0, 1, 0], "angular_radius_deg": 1, "radiance": [1, 1, 1], "radus": 2}]}, "radus"),
    ({"sun": [{"direction": [0, 1, 0], "angular_radius_deg": 0, "radiance": [1, 1, 1]}]}, "angular_radius_deg"),
    ({"sun": [{"direction": [0, 1, 0], "angular_radius_deg": 1, "radiance": [1, -1, 1]}]}, "negative"),
    ({"sun": [{"direction": [0, 0, 0], "angular_radius_deg": 1, "radiance": [1, 1, 1]}]}, "zero"),
    ({"sun": [{"direction": [0, 1, 0], "azimuth_deg": 3, "angular_radius_deg": 1, "radiance": [1, 1, 1]}]}, "either"),
    ({"area_light": [{"center": [1, 0, 0], "half_u": [0, 1, 0], "half_v": [0, 2, 0], "radiance": [1, 1, 1]}]}, "parallel"),
    ({"area_light": [{"center": [0, 0, 0], "half_u": [0, 1, 0], "half_v": [0, 0, 1], "radiance": [1, 1, 1]}]}, "origin"),
    ({"ground": {"radiance": [1, 1, 1], "albedo": [0.1, 0.1, 0.1]}}, "exactly one"),
])
def test_validation_names_the_problem(patch, word):
    d = {"sky": {"zenith": [1, 1, 1], "horizon": [1, 1, 1]}, "ground": {"radiance": [0, 0, 0]}, **patch}
    with pytest.raises(InputError) as exc:
        World.from_dict(d)
    assert word in str(exc.value) and "\n" not in str(exc.value)


def test_from_toml_errors(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        World.from_toml(tmp_path / "nope.toml")
    p = tmp_path / "bad.toml"
    p.write_text("[sky\n")
    with pytest.raises(InputError, match="not valid TOML"):
        World.from_toml(p)


def test_angular_area_light_is_centred():
    w = _world(area_light=[{"azimuth_deg": -90, "elevation_deg": 10, "width_deg": 20, "height_deg": 10,
                            "radiance": [1, 1, 1]}])
    t = w.lights_truth()[0]
    assert np.degrees(np.arccos(np.dot(t["direction"], azel_to_dir(-90, 10)))) < 0.05
    assert np.allclose(w.radiance(azel_to_dir(-90, 10)), 1) and np.allclose(w.radiance(azel_to_dir(-90, 17)), 0)
