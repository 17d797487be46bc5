"""Median-threshold-bitmap alignment against known shifts of a simulated handheld bracket."""
import numpy as np
import pytest

from processing.errors import InputError
from processing.hdr import align, merge
from sim.sensor import Response, SensorModel


def _scene(h, w, seed=0):
    """Blocky radiance with edges at many scales (a room with windows), log-uniform levels."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w))
    for _ in range(40):
        y0, x0 = rng.integers(0, h), rng.integers(0, w)
        img[y0:y0 + rng.integers(4, h // 3), x0:x0 + rng.integers(4, w // 3)] += rng.normal()
    img = np.exp(2.0 * (img - img.min()) / max(np.ptp(img), 1e-9) * np.log(40.0)) * 5.0
    return img[..., None] * np.array([1.0, 0.9, 0.8])


def test_recovers_known_shifts_between_exposures():
    s = SensorModel(response=Response("filmic", 2.2, 1.3))
    big = _scene(200, 260)
    shifts = [(3, -2), (0, 0), (-5, 4), (7, 1)]  # (dx, dy) of each frame's content
    us = [200, 800, 3200, 12800]
    rng = np.random.default_rng(1)
    frames = []
    for (dx, dy), t in zip(shifts, us):
        crop = big[30 - dy:30 - dy + 128, 40 - dx:40 - dx + 160]
        frames.append(s.expose(crop, t, 1.0, rng))
    aligned, found = align.align_bracket(frames, us, max_shift=16)
    ref = found[1]
    # frame i's content sits at +shift: moving it by -shift (relative to the reference) aligns it
    for (dx, dy), (fx, fy) in zip(shifts, found):
        assert (fx - ref[0], fy - ref[1]) == (-(dx - shifts[1][0]), -(dy - shifts[1][1]))
    assert len(aligned) == 4 and all(a.shape == frames[0].shape for a in aligned)


def test_aligned_bracket_merges_sharper():
    s = SensorModel(response=Response("srgb"))
    big = _scene(160, 200, seed=3)
    us = [20, 80, 320]
    offs = [(0, 0), (4, 3), (-3, 5)]
    frames = [s.expose(big[20 - dy:20 - dy + 100, 20 - dx:20 - dx + 140], t, 1.0, None) for (dx, dy), t in zip(offs, us)]
    truth = big[17:117, 16:156]  # the reference is the middle exposure, whose content sits at (4, 3)
    inv = s.inverse_table()
    t = np.array(us) * 1e-6
    aligned, _ = align.align_bracket(frames, us)
    inner = (slice(8, -8), slice(8, -8))
    def err(fr):
        m = merge.merge(fr, t, inverse=inv, radiance_per_unit=s.radiance_per_unit, on_mismatch="warn")
        return np.percentile(np.abs(np.log(m.radiance[inner] / truth[inner])), 95)
    assert err(aligned) < 0.02 and err(frames) > 0.1


def test_apply_shift_moves_content_and_repeats_edges():
    img = np.arange(5 * 6 * 3, dtype=np.uint8).reshape(5, 6, 3)
    out = align.apply_shift(img, 2, -1)
    assert (out[0, 2] == img[1, 0]).all() and (out[4, 5] == img[4, 3]).all()
    assert (out[:, 0] == out[:, 1]).all()  # left edge repeated


def test_alignment_refuses_mismatched_sizes():
    with pytest.raises(InputError):
        align.estimate_shift(np.zeros((10, 10, 3), np.uint8), np.zeros((10, 12, 3), np.uint8))
