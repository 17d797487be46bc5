import numpy as np
import pytest

from processing import merge, response
from processing.errors import InputError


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
    frames, inv = _bracket(np.zeros((3, 3, 3)), [1e-3, 1e-2])
    m = merge.merge(frames, [1e-3, 1e-2], inverse=inv)
    assert np.isfinite(m.radiance).all() and (m.radiance > 0).all() and m.black.all()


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
