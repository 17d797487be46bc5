import numpy as np
import pytest

from processing.errors import InputError
from processing.hdr import _merge_kernel, exposure_screen, merge, response


@pytest.fixture(autouse=True, params=["kernel", "opencv"])
def merge_path(request, monkeypatch):
    """Every test here runs on both merge paths: the compiled kernel and the OpenCV fallback."""
    if request.param == "kernel" and not _merge_kernel.AVAILABLE:
        pytest.skip("numba is not installed: pip install numba")
    monkeypatch.setenv("LIGHTRIG_MERGE", request.param)
    return request.param


def _bracket(rad, times, inv_model="srgb", noise=0.0, seed=0):
    """Expose radiance through a known response: an 8-bit camera with full scale 1.0 at 1 s."""
    rng = np.random.default_rng(seed)
    inv = response.inverse_table({"model": inv_model})
    frames = []
    for t in times:
        x = rad * t
        if noise:
            x = x + rng.normal(size=x.shape) * noise * np.sqrt(np.maximum(x, 0) / 1000.0)
        x = np.clip(x, 0, 1)
        # forward response by inverting the monotonic table
        codes = np.stack([np.searchsorted(inv[c], x[..., c]) for c in range(3)], axis=-1)
        codes = np.clip(codes, 0, 255)
        lo = np.stack([inv[c][np.maximum(codes[..., c] - 1, 0)] for c in range(3)], -1)
        hi = np.stack([inv[c][codes[..., c]] for c in range(3)], -1)
        codes = np.where(np.abs(x - lo) < np.abs(hi - x), np.maximum(codes - 1, 0), codes)
        frames.append(codes.astype(np.uint8))
    return frames, inv


def test_noise_free_bracket_recovers_radiance():
    rng = np.random.default_rng(1)
    rad = np.exp(rng.uniform(np.log(0.5), np.log(5000), size=(40, 60, 3)))
    times = [1e-4, 1e-3, 1e-2, 1e-1, 1.0]
    frames, inv = _bracket(rad, times)
    m = merge.merge(frames, times, inverse=inv)
    err = np.abs(np.log(m.radiance / rad))
    assert np.median(err) < 0.01 and err.max() < 0.08
    assert not m.clipped.any()


def test_clipped_pixels_get_the_physical_bound_and_are_flagged():
    rad = np.full((4, 4, 3), 2.0)
    rad[1, 1] = 1e6  # a sun: saturated in every frame
    times = [1e-3, 1e-2, 1e-1]
    frames, inv = _bracket(rad, times)
    m = merge.merge(frames, times, inverse=inv)
    assert m.clipped[1, 1] and m.clipped.sum() == 1
    bound = inv[:, 252] / 1e-3
    assert (m.radiance[1, 1] >= 0.95 * bound).all()
    assert m.radiance[0, 0] == pytest.approx([2.0] * 3, rel=0.05)


def test_black_everywhere_is_not_zero_or_nan():
    rad = np.zeros((3, 3, 3))
    rad[0, 0] = 20.0  # one lit pixel: the bracket is not empty
    frames, inv = _bracket(rad, [1e-3, 1e-2])
    m = merge.merge(frames, [1e-3, 1e-2], inverse=inv)
    assert np.isfinite(m.radiance).all() and (m.radiance > 0).all()
    assert m.black.sum() == 8 and not m.black[0, 0]
    # half the detection threshold of the longest exposure: the middle of the interval it lies in
    assert m.radiance[1, 1] == pytest.approx(0.5 * inv[:, 1] / 1e-2, rel=1e-6)


@pytest.mark.parametrize("bad", [
    dict(times=[1e-3, -1e-2]),
    dict(times=[1e-3, 0.0]),
    dict(times=[1e-3]),
    dict(size_mismatch=True),
    dict(float_frames=True),
])
def test_bad_brackets_rejected(bad):
    frames = [np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4, 3), np.uint8)]
    times = bad.get("times", [1e-3, 1e-2])
    if bad.get("size_mismatch"):
        frames[1] = np.zeros((5, 4, 3), np.uint8)
    if bad.get("float_frames"):
        frames = [f.astype(np.float32) for f in frames]
    with pytest.raises(InputError):
        merge.merge(frames, times)


def test_response_tables_validated():
    with pytest.raises(InputError):
        response.inverse_table({"model": "table", "inverse": [list(range(256))[::-1]] * 3})
    with pytest.raises(InputError):
        response.inverse_table({"model": "magic"})
    t = response.inverse_table({"model": "gamma", "gamma": 2.2})
    assert t.shape == (3, 256) and t[0, -1] == pytest.approx(1.0)


# ---------------------------------------------------------------- fast path, bounds, bad brackets
from sim.sensor import Response, SensorModel  # noqa: E402


def _brute_force(frames, t, g, inv, lo, hi):
    """The ML merge written out per sample, independent of the lookup-table implementation."""
    h, w, _ = frames[0].shape
    out = np.zeros((h, w, 3))
    for y in range(h):
        for x in range(w):
            for c in range(3):
                num = den = 0.0
                for f, ti, gi in zip(frames, t, g):
                    z = int(f[y, x, c])
                    if lo <= z <= hi:
                        num += inv[c, z] / gi
                        den += ti
                out[y, x, c] = num / den if den > 0 else np.nan
    return out


@pytest.mark.parametrize("n_frames", [3, 11])  # 11: more frames than one 8-bit usable-mask holds
def test_lookup_merge_equals_the_per_sample_formula(n_frames):
    rng = np.random.default_rng(n_frames)
    frames = [rng.integers(0, 256, (6, 7, 3), dtype=np.uint8) for _ in range(n_frames)]
    t = np.geomspace(1e-4, 1e-1, n_frames)
    g = rng.uniform(1, 4, n_frames)
    inv = response.inverse_table({"model": "gamma", "gamma": 2.2})
    m = merge.merge(frames, t, g, inverse=inv, on_mismatch="warn")
    ref = _brute_force(frames, t, g, inv, 1, 252)
    have = np.isfinite(ref)
    np.testing.assert_allclose(m.radiance[have], ref[have], rtol=2e-5)
    assert np.isfinite(m.radiance).all()


def _scene(h=24, w=32, lo=5.0, hi=3000.0, seed=0):
    rng = np.random.default_rng(seed)
    f = np.linspace(0, 1, h * w).reshape(h, w)
    rng.shuffle(f.reshape(-1))
    return np.exp(np.log(lo) + f * np.log(hi / lo))[..., None] * np.array([1.0, 0.8, 0.6])


def test_16_bit_linear_bracket_recovers_sim_radiance():
    s = SensorModel(response=Response("linear"), bit_depth=16, shot_noise=False, read_noise_e=0.0)
    L = _scene()
    us = [50, 400, 3200]
    frames = [s.expose(L, t, 1.0, None) for t in us]
    m = merge.merge(frames, np.array(us) * 1e-6, inverse=s.inverse_table(), radiance_per_unit=s.radiance_per_unit)
    np.testing.assert_allclose(m.radiance, L, rtol=2e-3)
    assert not m.clipped.any() and not m.black.any()


def test_pixels_clipped_everywhere_get_the_physical_bound():
    s = SensorModel(response=Response("filmic", 2.2, 1.5))
    L = _scene()
    L[3, 4] = 1e7  # a sun
    us = [100, 400, 1600]
    frames = [s.expose(L, t, 1.0, np.random.default_rng(2)) for t in us]
    m = merge.merge(frames, np.array(us) * 1e-6, inverse=s.inverse_table(), radiance_per_unit=s.radiance_per_unit)
    assert m.clipped[3, 4]
    physical = s.radiance_per_unit / 100e-6  # saturation over the shortest exposure
    assert (m.radiance[3, 4] >= 0.95 * physical).all() and (m.radiance[3, 4] <= physical * 1.0001).all()


def test_black_in_some_frames_clipped_in_others_is_a_flagged_lower_bound():
    inv = response.inverse_table({"model": "linear"})
    a = np.full((2, 2, 3), 100, np.uint8)
    b = a.copy()
    a[0, 0] = 0  # short frame: black
    b[0, 0] = 255  # long frame: clipped (motion between frames)
    m = merge.merge([a, b], [1e-3, 4e-3], inverse=inv, on_mismatch="warn")
    assert m.clipped[0, 0] and not m.black[0, 0]
    assert m.radiance[0, 0] == pytest.approx([1.0 / 4e-3] * 3, rel=1e-6)


def test_all_black_and_all_clipped_brackets_are_refused():
    zeros = [np.zeros((4, 4, 3), np.uint8)] * 2
    with pytest.raises(InputError, match="black"):
        merge.merge(zeros, [1e-3, 1e-2])
    white = [np.full((4, 4, 3), 255, np.uint8)] * 2
    with pytest.raises(InputError, match="over-exposed"):
        merge.merge(white, [1e-3, 1e-2])


def test_unsorted_and_duplicate_exposures_merge_with_warnings():
    s = SensorModel(response=Response("srgb"))
    L = _scene()
    us = [1600, 100, 400, 400]
    rng = np.random.default_rng(5)
    frames = [s.expose(L, t, 1.0, rng) for t in us]
    inv = s.inverse_table()
    m = merge.merge(frames, np.array(us) * 1e-6, inverse=inv)
    assert not any("order" in w for w in m.warnings)  # any order is normal
    assert any("same exposure" in w for w in m.warnings)
    order = np.argsort(us, kind="stable")
    m2 = merge.merge([frames[i] for i in order], np.array(us)[order] * 1e-6, inverse=inv)
    np.testing.assert_allclose(m.radiance, m2.radiance, rtol=1e-6)


def test_a_frame_that_ignored_its_exposure_is_found_and_left_out():
    s = SensorModel(response=Response("filmic", 2.2, 1.3))
    L = _scene(48, 64)
    rng = np.random.default_rng(7)
    us = [100, 400, 1600, 6400]
    frames = [s.expose(L, t, 1.0, rng) for t in us]
    frames[2] = s.expose(L, 400, 1.0, rng)  # the camera kept the previous exposure
    t = np.array(us) * 1e-6
    inv = s.inverse_table()
    m = merge.merge(frames, t, inverse=inv, radiance_per_unit=s.radiance_per_unit)
    assert m.meta["frames_used"] == [0, 1, 3]
    assert any(w.startswith("frame 2 ") and "left out" in w for w in m.warnings)
    assert m.meta["exposure_factors"][2] == pytest.approx(0.25, rel=0.1)
    ok = ~m.clipped & ~m.black
    assert np.median(np.abs(np.log(m.radiance[ok] / L[ok]))) < 0.02
    with pytest.raises(InputError, match="frame 2"):
        merge.merge(frames, t, inverse=inv, on_mismatch="error")
    kept = merge.merge(frames, t, inverse=inv, on_mismatch="warn")
    assert kept.meta["frames_used"] == [0, 1, 2, 3] and any("kept" in w for w in kept.warnings)


def test_mismatched_bit_depths_and_grey_frames_rejected():
    a = np.zeros((4, 4, 3), np.uint8)
    with pytest.raises(InputError, match="bit depth"):
        merge.merge([a, a.astype(np.uint16)], [1e-3, 1e-2])
    with pytest.raises(InputError, match="H x W x 3"):
        merge.merge([a[..., 0], a[..., 0]], [1e-3, 1e-2])


def test_response_table_of_other_length_is_resampled_monotonically():
    knots = np.linspace(0, 1, 1024) ** 2.2
    inv = response.inverse_table({"model": "table", "inverse": [knots.tolist()] * 3}, 16)
    assert inv.shape == (3, 65536) and response.is_monotonic(inv)
    x = np.arange(65536) / 65535
    # geometric between knots: a power law is matched closely once knots are close in ratio
    hi = x[2048:] ** 2.2
    assert np.max(np.abs(inv[0, 2048:] - hi) / hi) < 1e-3
    assert inv[0, 0] == 0 and inv[0, -1] == pytest.approx(1.0)


def _per_sample_vectorised(frames, t, g, inv, lo, hi):
    """The same per-sample formula as _brute_force, vectorised over pixels (frames loop only)."""
    num = np.zeros(frames[0].shape)
    den = np.zeros(frames[0].shape)
    ch = np.arange(3)[None, None, :]
    for f, ti, gi in zip(frames, t, g):
        z = f.astype(np.int64)
        ok = (z >= lo) & (z <= hi)
        num += np.where(ok, inv[ch, z] / gi, 0.0)
        den += np.where(ok, ti, 0.0)
    return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


def test_many_tiles_with_and_without_black_samples_match_the_formula():
    # 150 rows of 700 pixels: several cache tiles on the thread pool; some tiles have black codes
    # (the range test) and some have none (the threshold alone)
    rng = np.random.default_rng(3)
    h, w, n = 150, 700, 5
    t = np.geomspace(1e-4, 1e-2, n)
    base = np.exp(rng.uniform(np.log(0.01), np.log(1e4), (h, w, 3)))
    inv = response.inverse_table({"model": "gamma", "gamma": 2.2})
    frames = []
    for ti in t:
        x = np.clip(base * ti * rng.uniform(0.9, 1.1, base.shape), 0, 1)
        frames.append(np.clip(np.rint(255 * x ** (1 / 2.2)), 0, 255).astype(np.uint8))
    frames[0][:100] = np.maximum(frames[0][:100], 1)  # the first tiles of the shortest frame: no black
    m = merge.merge(frames, t, inverse=inv, on_mismatch="warn")
    ref = _per_sample_vectorised(frames, t, np.ones(n), inv, 1, 252)
    have = np.isfinite(ref)
    assert have.mean() > 0.9 and (~have).any()
    np.testing.assert_allclose(m.radiance[have], ref[have], rtol=2e-5)
    # the samples with no usable code are exactly the ones flagged
    assert np.array_equal(m.clipped | m.black, (~have).any(axis=2))


def test_merge_with_the_true_response_reaches_the_noise_floor():
    # The Cramer-Rao bound of the unclipped samples for the simulator's noise (shot + read +
    # quantisation through the response): no unbiased merge does better on average, and the ML
    # merge should not do noticeably worse.
    s = SensorModel(response=Response("filmic", 2.2, 1.5))
    L = _scene(60, 80, lo=3.0, hi=3000.0, seed=4)
    us = [40 << k for k in range(0, 9, 2)]
    rng = np.random.default_rng(8)
    frames = [s.expose(L, t, 1.0, rng) for t in us]
    t = np.array(us) * 1e-6
    inv = s.inverse_table()
    m = merge.merge(frames, t, inverse=inv, radiance_per_unit=s.radiance_per_unit)
    lin = L / s.radiance_per_unit
    qv = np.gradient(inv, axis=1) ** 2 / 12.0
    ch = np.arange(3)[None, None, :]
    info = np.zeros(L.shape)
    for f, ti in zip(frames, t):
        use = (f >= 1) & (f <= 252)
        var = np.minimum(lin * ti, 1) / s.full_well_e + (s.read_noise_e / s.full_well_e) ** 2 + qv[ch, f]
        info += np.where(use, ti * ti / var, 0.0)
    ok = info > 0
    floor = np.sqrt(np.mean(1.0 / (info[ok] * lin[ok] ** 2)))
    err = np.sqrt(np.mean(np.log(m.radiance[ok] / L[ok]) ** 2))
    assert floor * 0.9 < err < floor * 1.1


def test_both_merge_paths_agree_on_a_clipped_and_black_bracket(monkeypatch):
    # a scene wider than the bracket: black in every frame in the deepest shadows and clipped in
    # every frame at the brightest points, over several row bands
    rng = np.random.default_rng(5)
    rad = np.exp(rng.uniform(np.log(1e-3), np.log(1e6), (90, 130, 3)))
    frames, inv = _bracket(rad, [1e-4, 1e-3, 1e-2], noise=1.0, seed=3)
    out = {}
    for path in ("kernel", "opencv"):
        if path == "kernel" and not _merge_kernel.AVAILABLE:
            pytest.skip("numba is not installed: pip install numba")
        monkeypatch.setenv("LIGHTRIG_MERGE", path)
        out[path] = merge.merge(frames, [1e-4, 1e-3, 1e-2], inverse=inv, on_mismatch="warn")
    a, b = out["kernel"], out["opencv"]
    assert a.clipped.any() and a.black.any()
    np.testing.assert_array_equal(a.clipped, b.clipped)
    np.testing.assert_array_equal(a.black, b.black)
    np.testing.assert_allclose(a.radiance, b.radiance, rtol=2e-6)
    assert a.meta == b.meta


def test_spans_merge_only_the_footprint():
    rng = np.random.default_rng(8)
    rad = np.exp(rng.uniform(np.log(1e-2), np.log(1e4), (30, 40, 3)))
    rad[2, 30] = 1e7  # clipped everywhere, inside the spans
    rad[20, 2] = 1e7  # clipped everywhere, outside them
    frames, inv = _bracket(rad, [1e-4, 1e-3, 1e-2], seed=2)
    spans = np.stack([np.full(30, 5), np.full(30, 36)], axis=1)
    spans[10] = [12, 12]  # an empty row
    full = merge.merge(frames, [1e-4, 1e-3, 1e-2], inverse=inv, on_mismatch="warn")
    part = merge.merge(frames, [1e-4, 1e-3, 1e-2], inverse=inv, on_mismatch="warn", spans=spans)
    inside = np.zeros((30, 40), bool)
    for y, (a, b) in enumerate(spans):
        inside[y, a:b] = True
    np.testing.assert_array_equal(part.radiance[inside], full.radiance[inside])
    assert (part.radiance[~inside] == 0).all()
    assert part.clipped[2, 30] and not part.clipped[20, 2] and full.clipped[20, 2]
    np.testing.assert_array_equal(part.clipped, full.clipped & inside)
    assert part.meta["clipped_pixels"] == int((full.clipped & inside).sum())
    with pytest.raises(InputError, match="spans"):
        merge.merge(frames, [1e-4, 1e-3, 1e-2], inverse=inv, spans=spans[:5])


def test_an_all_black_footprint_is_called_black_not_over_exposed():
    black = [np.zeros((20, 50, 3), np.uint8)] * 3
    spans = np.tile([10, 40], (20, 1))
    with pytest.raises(InputError, match="every frame is black"):
        merge.merge(black, [1e-3, 1e-2, 1e-1], spans=spans)


@pytest.mark.parametrize("bits", [8, 16])
def test_exposure_factors_agree_on_both_paths(monkeypatch, bits):
    if not _merge_kernel.AVAILABLE:
        pytest.skip("numba is not installed: pip install numba")
    rng = np.random.default_rng(bits)
    rad = np.exp(rng.uniform(np.log(0.5), np.log(5e3), (90, 120, 3)))
    times = [1e-4, 4e-4, 1.6e-3, 6.4e-3]
    frames, inv = _bracket(rad, times, noise=1.0, seed=4)
    frames[2] = _bracket(rad, [times[2] * 3], noise=1.0, seed=5)[0][0]  # a frame exposed 3x too long
    if bits == 16:
        frames = [f.astype(np.uint16) * 257 for f in frames]
        inv = response.inverse_table({"model": "srgb"}, 16)
    hi = (1 << bits) - 1 - 3 * (1 if bits == 8 else 257)
    out = {}
    for path in ("kernel", "opencv"):
        monkeypatch.setenv("LIGHTRIG_MERGE", path)
        out[path] = exposure_screen.exposure_factors(frames, times, np.ones(4), inv, 1, hi)
    np.testing.assert_allclose(out["kernel"], out["opencv"], rtol=1e-9, equal_nan=True)
    assert out["kernel"][2] > 2.0  # the outlier is seen
