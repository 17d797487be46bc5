"""Numerical stress: property-based tests over the processing pipeline (hypothesis).

Whatever the input within the documented domain, outputs are finite, irradiance is never
negative, and energy is conserved within stated bounds; outside the domain, a clear error.
"""
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from processing.bake import irradiance, lights, specular
from processing.bake.baker import BakeOptions, bake
from processing.errors import InputError
from processing.probe import unwrap
from processing.probe.geometry import probe_from_json
from processing.sphere import envmap, equirect, sh

SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])

def _ball_table(geo: dict, intr, rot, out_h: int, supersample: int = 2):
    """The unwrap's table of a mirror-ball record, through its typed geometry."""
    return probe_from_json(geo).remap_table(rot, out_h, supersample, intr)



@st.composite
def maps(draw, h=None):
    hh = draw(h if h is not None else st.sampled_from([8, 16, 32]))
    lo = draw(st.floats(-6, 3))
    span = draw(st.floats(0, 4))
    seed = draw(st.integers(0, 2**16))
    rng = np.random.default_rng(seed)
    img = 10.0 ** (lo + span * rng.random((hh, 2 * hh, 3)))
    # sometimes one blazing pixel (a sun far below the pixel size), up to 1e7
    if draw(st.booleans()):
        y, x = rng.integers(0, hh), rng.integers(0, 2 * hh)
        img[y, x] = 10.0 ** draw(st.floats(3, 7))
    return img.astype(np.float32)


def _flux(img):
    return (img.astype(np.float64) * equirect.solid_angle(img.shape[0])[..., None]).sum((0, 1))


@SETTINGS
@given(maps())
def test_bake_outputs_finite_non_negative_and_energy_conserving(img):
    p = bake(envmap.from_array(img), BakeOptions(roughness=(0.0, 0.25, 1.0)))
    assert np.isfinite(p.irradiance).all() and (p.irradiance >= 0).all()
    for _, lvl in p.specular:
        assert np.isfinite(lvl).all() and (lvl >= 0).all()
    assert np.isfinite(p.sh_radiance).all() and np.isfinite(p.sh_irradiance_over_pi).all()
    # energy: the mean of E/pi over the sphere equals the map's flux / (4 pi) (cosine lobe integrates to pi)
    e = (p.irradiance.astype(np.float64) * equirect.solid_angle(p.irradiance.shape[0])[..., None]).sum((0, 1))
    assert np.allclose(e, _flux(img), rtol=0.02)
    # the roughest level is a normalised average: it conserves the map's mean radiance too
    lvl1 = dict(p.specular)[1.0].astype(np.float64)
    m1 = (lvl1 * equirect.solid_angle(lvl1.shape[0])[..., None]).sum((0, 1))
    assert np.allclose(m1, _flux(img), rtol=0.03)
    for L in p.extraction.lights:
        assert np.isfinite(L.direction).all() and abs(np.linalg.norm(L.direction) - 1) < 1e-9
        assert (L.irradiance >= 0).all() and L.solid_angle >= 0


@SETTINGS
@given(maps())
def test_residual_plus_lights_is_the_original(img):
    ex = lights.extract(envmap.from_array(img))
    back = ex.residual.astype(np.float64).copy()
    sa = equirect.row_solid_angle(img.shape[0])
    np.add.at(back, (ex.pixels.rows, ex.pixels.cols), ex.pixels.flux / sa[ex.pixels.rows][:, None])
    assert np.allclose(back, img, rtol=1e-5, atol=1e-30)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_and_inf_are_refused(bad):
    img = np.ones((8, 16, 3), np.float32)
    img[2, 3, 1] = bad
    with pytest.raises(InputError, match="NaN or Inf"):
        envmap.from_array(img)


def test_negative_values_are_repaired_and_recorded():
    img = np.ones((8, 16, 3), np.float32)
    img[1, 1] = -5
    env = envmap.from_array(img)
    assert env.radiance.min() == 0 and "negative" in env.repairs[0]


@pytest.mark.parametrize("shape", [(0, 0, 3), (4, 4, 3), (5, 10, 1), (1, 2, 3), (4, 8)])
def test_degenerate_shapes(shape):
    if shape == (4, 8):
        env = envmap.from_array(np.ones(shape, np.float32))  # grey is accepted as RGB
        assert env.radiance.shape == (4, 8, 3)
        return
    with pytest.raises(InputError):
        envmap.from_array(np.ones(shape, np.float32))


@SETTINGS
@given(st.sampled_from([0.0, 1e-4, 0.01, 0.25, 0.999, 1.0]), maps(h=st.just(16)))
def test_roughness_extremes(r, img):
    ex = lights.extract(envmap.from_array(img))
    lvl = specular.prefilter_level(ex, r)
    assert np.isfinite(lvl).all() and (lvl >= 0).all()


@SETTINGS
@given(st.floats(1.001, 1e6), st.floats(2.0, 40.0))
def test_ball_geometry_from_near_to_infinity(dist, radius_px):
    n = int(2 * radius_px + 6)
    geo = {"type": "mirror_ball", "center_px": [n / 2 - 0.5, n / 2 - 0.5], "radius_px": radius_px, "distance": dist}
    t = _ball_table(geo, None, np.diag([1.0, -1.0, -1.0]), 16, 1)
    img = np.full((n, n, 3), 2.0, np.float32)
    env, valid = unwrap.apply(t, img, 16)
    filled, sr = unwrap.fill_unobserved(env, valid)
    assert np.isfinite(t.map_x).all() and np.isfinite(t.map_y).all()
    assert np.isfinite(filled).all() and np.allclose(filled[valid], 2.0, rtol=1e-4)
    # the blind cone shrinks with distance: never more than its half-angle asin(1/D) (plus a pixel)
    cone = 2 * np.pi * (1 - np.cos(np.arcsin(1 / dist) + np.pi / 16 * 1.5))
    assert sr <= cone + 1e-9


def test_sh_of_extreme_dynamic_range_is_finite():
    img = np.full((32, 64, 3), 1e-6, np.float32)
    img[5, 7] = 1e7
    c = sh.project(img)
    win, strength = sh.auto_window(c)
    assert np.isfinite(c).all() and np.isfinite(sh.irradiance_over_pi(c, win)).all() and 0 <= strength <= 1.5


def test_irradiance_of_a_single_pixel_light_is_exact():
    h = 32
    img = np.zeros((h, 2 * h, 3), np.float32)
    img[10, 20] = 1e6
    ex = lights.extract(envmap.from_array(img))
    E = irradiance.irradiance_map(ex, out_h=16) * np.pi
    d = equirect.directions(16).reshape(-1, 3)
    src = equirect.directions(h)[10, 20]
    expected = 1e6 * equirect.row_solid_angle(h)[10] * np.maximum(d @ src, 0)
    assert np.allclose(E.reshape(-1, 3)[:, 0], expected, rtol=1e-3, atol=1e-6 * expected.max())


def test_half_float_outputs_clamp_past_65504(tmp_path):
    from processing.formats.image_files import read_exr
    from processing.formats.products import write_products

    img = np.full((16, 32, 3), 2.0, np.float32)
    img[3, 4] = 1e6  # a sun far beyond float16's range
    p = bake(envmap.from_array(img), BakeOptions(roughness=(0.0, 0.5), half_float=True))
    out = write_products(p, tmp_path / "p")
    rad = read_exr(out / "radiance.exr")
    assert np.isfinite(rad).all() and rad.max() == pytest.approx(65504.0)
    import json

    maps = json.loads((out / "maps.json").read_text())
    assert any("65504" in r for r in maps["repairs"]) and maps["half_float"] is True


@SETTINGS
@given(st.floats(-5, 5), st.floats(0.5, 3.0), st.integers(2, 6), st.integers(0, 2**16))
def test_merge_of_any_bracket_is_finite_and_bounded(log_scale, ev_step, count, seed):
    """Noise-free brackets through sRGB at any scene brightness: the merge is finite and positive,
    clipped-everywhere pixels sit at or above the physical bound, never below it."""
    from processing.hdr import merge, response

    rng = np.random.default_rng(seed)
    inv = response.inverse_table({"model": "srgb"})
    rad = 10.0 ** (log_scale + 3 * rng.random((6, 7, 3)))
    times = [1e-3 * 2.0 ** (ev_step * i) for i in range(count)]
    frames = []
    for t in times:
        x = np.clip(rad * t, 0, 1)
        codes = np.stack([np.clip(np.searchsorted(inv[c], x[..., c]), 0, 255) for c in range(3)], -1)
        frames.append(codes.astype(np.uint8))
    try:
        m = merge.merge(frames, times, inverse=inv)
    except InputError as exc:  # all black or all saturated: refused in one line, never a wrong number
        assert "\n" not in str(exc)
        return
    assert np.isfinite(m.radiance).all() and (m.radiance > 0).all()
    bound = np.broadcast_to(inv[:, 252][None, None, :] / min(times), m.radiance.shape)
    clipped = np.all([f > 252 for f in frames], axis=0)  # per channel, saturated in every frame
    assert (m.radiance[clipped] >= 0.95 * bound[clipped]).all()
    assert (m.clipped == clipped.any(axis=2)).all()


@pytest.mark.parametrize("value", [0, 255])
def test_all_black_or_all_white_brackets_are_refused(value):
    from processing.hdr import merge

    frames = [np.full((4, 4, 3), value, np.uint8) for _ in range(3)]
    with pytest.raises(InputError):
        merge.merge(frames, [1e-3, 1e-2, 1e-1])


def test_a_lobe_narrower_than_the_texels_on_a_small_map_takes_the_maps_radiance():
    # Found by the roughness property above: on a 16-row map a roughness of 1e-4 left the deposited
    # pixels apart on the level's grid, and the ratio of two sums ringing around 0 overflowed.
    img = np.ones((16, 32, 3), np.float32)
    img[8, 16] = 1e7  # a sun
    lvl = specular.prefilter_level(lights.extract(envmap.from_array(img)), 1e-4)
    assert np.isfinite(lvl).all() and (lvl >= 0).all() and lvl.max() <= 1e7 * (1 + 1e-5)
    assert np.median(lvl) == pytest.approx(1.0, rel=0.02)  # the sky, as the mirror sees it
