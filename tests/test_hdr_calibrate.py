"""Response calibration (processing.hdr.debevec1997) against the simulator's true camera response."""
import json

import numpy as np
import pytest

from processing.errors import InputError
from processing.hdr import debevec1997, merge, nnls, response
from sim.sensor import Response, SensorModel


def _scene(h=60, w=80, lo=2.0, hi=5000.0, seed=0):
    """Smooth blobs of log-uniform radiance with a colour tint: a still scene."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    f = np.zeros((h, w))
    for _ in range(10):
        cx, cy, s = rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0.05, 0.3)
        f += rng.normal() * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s))
    f = (f - f.min()) / (f.max() - f.min())
    base = np.exp(np.log(lo) + f * np.log(hi / lo))
    tint = np.stack([np.exp(0.3 * np.sin(7 * xx + k)) for k in range(3)], -1)
    return base[..., None] * tint


def _bracket(resp, us=(40, 160, 640, 2560, 10240), bits=8, seed=1, **scene):
    s = SensorModel(response=resp, bit_depth=bits)
    L = _scene(**scene)
    rng = np.random.default_rng(seed)
    return s, L, [s.expose(L, t, 1.0, rng) for t in us], np.array(us) * 1e-6


def _log_shape_error(table, truth, lo, hi):
    """RMS of the log difference over codes lo..hi after removing the best constant (the scale)."""
    d = np.log(table[:, lo:hi + 1]) - np.log(truth[:, lo:hi + 1])
    d -= d.mean(axis=1, keepdims=True)
    return float(np.sqrt(np.mean(d ** 2)))


@pytest.mark.parametrize("resp", [Response("filmic", 2.2, 1.5), Response("srgb"), Response("linear")],
                         ids=["s-curve-with-toe", "srgb", "linear"])
def test_recovers_the_simulated_response_shape(resp):
    s, L, frames, t = _bracket(resp)
    spec = debevec1997.calibrate(frames, t)
    inv = response.inverse_table(spec, 8)
    assert response.is_monotonic(inv, strict=True) and inv[:, 0].max() == 0.0
    assert _log_shape_error(inv, s.inverse_table(), 8, 250) < 0.01
    # merged with it, radiance is right up to one global scale
    m = merge.merge(frames, t, inverse=inv)
    ok = ~m.clipped & ~m.black
    d = np.log(m.radiance[ok]) - np.log(L[ok])
    assert np.sqrt(np.mean((d - d.mean()) ** 2)) < 0.03


def test_normalisation_is_neutral_at_the_reference_and_one_at_white():
    _, _, frames, t = _bracket(Response("gamma", 2.2))
    spec = debevec1997.calibrate(frames, t)
    inv = np.array(spec["inverse"])
    ref = spec["reference_code"]
    assert np.ptp(inv[:, ref]) < 1e-9
    assert inv[:, 255].max() == pytest.approx(1.0)
    json.dumps(spec)  # the entry is plain JSON


def test_reproducible_and_independent_of_frame_order():
    _, _, frames, t = _bracket(Response("filmic", 2.2, 1.3))
    a = debevec1997.calibrate(frames, t)
    b = debevec1997.calibrate(frames, t)
    assert a["inverse"] == b["inverse"]
    rev = debevec1997.calibrate(frames[::-1], t[::-1])
    np.testing.assert_allclose(np.array(rev["inverse"]), np.array(a["inverse"]), rtol=1e-6, atol=1e-12)
    assert not any("order" in w for w in rev["warnings"])  # longest-first is a normal bracket, not a warning


def test_monotonic_even_from_noisy_data_without_smoothing():
    _, _, frames, t = _bracket(Response("filmic", 2.2, 1.5), us=(100, 200), h=20, w=20)
    spec = debevec1997.calibrate(frames, t, smoothness=0.0, samples=20)
    assert response.is_monotonic(np.array(spec["inverse"]), strict=True)


def test_16_bit_bracket_calibrates_to_knots_that_resample():
    s, L, frames, t = _bracket(Response("filmic", 2.2, 1.5), bits=16, h=40, w=50)
    spec = debevec1997.calibrate(frames, t)
    assert spec["bits"] == 16 and len(spec["inverse"][0]) == 1024
    inv = response.inverse_table(spec, 16)
    assert inv.shape == (3, 65536) and response.is_monotonic(inv)
    assert _log_shape_error(inv, s.inverse_table(), 4000, 64000) < 0.01  # the deep toe has knots 64 codes apart


def test_a_frame_that_ignored_its_exposure_is_reported_and_left_out():
    s, L, frames, t = _bracket(Response("filmic", 2.2, 1.5))
    frames[3] = s.expose(L, 640, 1.0, np.random.default_rng(9))  # kept the previous exposure
    spec = debevec1997.calibrate(frames, t)
    assert spec["frames_used"] == [0, 1, 2, 4]
    assert any(w.startswith("frame 3 ") for w in spec["warnings"])
    assert _log_shape_error(response.inverse_table(spec), s.inverse_table(), 8, 250) < 0.01
    with pytest.raises(InputError, match="frame 3"):
        debevec1997.calibrate(frames, t, on_mismatch="error")


@pytest.mark.parametrize("case", ["one-exposure", "all-black", "all-white", "negative", "sizes"])
def test_bad_brackets_are_refused(case):
    a = np.full((10, 10, 3), 100, np.uint8)
    frames, t = [a, a + 20], [1e-3, 2e-3]
    if case == "one-exposure":
        t = [1e-3, 1e-3]
    elif case == "all-black":
        frames = [np.zeros_like(a)] * 2
    elif case == "all-white":
        frames = [np.full_like(a, 255)] * 2
    elif case == "negative":
        t = [1e-3, -2e-3]
    elif case == "sizes":
        frames = [a, np.zeros((10, 11, 3), np.uint8)]
    with pytest.raises(InputError):
        debevec1997.calibrate(frames, t)


def test_nnls_matches_brute_force_on_a_small_problem():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(12, 4))
    b = rng.normal(size=12)
    x = nnls.nnls_quadratic(a.T @ a, a.T @ b)
    best = None  # brute force over every active set
    for mask in range(16):
        idx = [i for i in range(4) if mask >> i & 1]
        z = np.zeros(4)
        if idx:
            sol, *_ = np.linalg.lstsq(a[:, idx], b, rcond=None)
            if (sol < 0).any():
                continue
            z[idx] = sol
        r = np.sum((a @ z - b) ** 2)
        if best is None or r < best[0]:
            best = (r, z)
    np.testing.assert_allclose(x, best[1], atol=1e-9)


def test_memorial_church_calibrates_monotonic_and_merges_finite(shared_data):
    import cv2

    d = shared_data / "memorial"
    if not d.is_dir():
        pytest.skip("memorial bracket not in shared data")
    files = sorted(d.glob("memorial*.png"))
    times = []
    for line in (d / "shutter_times.txt").read_text().split():
        num, _, den = line.partition("/")
        times.append(float(num) / float(den or 1))
    frames = [np.ascontiguousarray(cv2.imread(str(f), cv2.IMREAD_COLOR)[..., ::-1]) for f in files]
    assert len(frames) == len(times) == 16
    spec = debevec1997.calibrate(frames, times)
    inv = response.inverse_table(spec)
    assert response.is_monotonic(inv, strict=True)
    m = merge.merge(frames, times, inverse=inv)
    assert np.isfinite(m.radiance).all() and (m.radiance > 0).all()
    # the stained-glass windows are far brighter than the church floor
    lum = m.radiance.mean(axis=2)
    assert np.percentile(lum, 99.9) / np.percentile(lum, 10) > 100


@pytest.mark.parametrize("us", [(40, 160, 640, 2560, 10240), (160, 1280, 10240)], ids=["5x2EV", "3x3EV"])
def test_pixels_clipped_in_every_frame_keep_the_physical_bound_with_a_calibrated_response(us):
    # the calibrated curve's top (codes above the usable range) is what bounds a clipped sun: it must
    # reach the sensor's saturation level also when the frames are 3 EV apart
    s, L, _, t = _bracket(Response("filmic", 2.2, 1.5), us=us, h=120, w=160, seed=4)
    L = L.copy()
    L[10:14, 10:14] = 1e6  # a sun clipped even in the shortest frame
    rng = np.random.default_rng(9)
    frames = [s.expose(L, ti, 1.0, rng) for ti in us]
    inv = response.inverse_table(debevec1997.calibrate(frames, t), 8)
    m = merge.merge(frames, t, inverse=inv)
    ok = ~m.clipped & ~m.black
    scale = float(np.exp(np.median(np.log(L[ok] / np.maximum(m.radiance[ok], 1e-30)))))  # best global scale
    physical = s.radiance_per_unit / t.min()
    sun = m.radiance[10:14, 10:14] * scale / physical
    assert m.clipped[10:14, 10:14].all()
    assert 0.95 <= np.median(sun) <= 1.05
