"""RAW against the 8-bit path on one simulated scene, both measured against the simulator's truth.

One Bayer sensor (sim.raw_sensor) sees the scene of tests/test_raw.py through one bracket. Its
mosaics go two ways: written as DNGs and merged by lightrig in the mosaic domain, or rendered by the
camera to 8-bit frames (demosaic, response, rounding, as a camera writing PNGs does) and merged
with the true response. The same photons reach both; the RAW merge must be the better one, and
better than the simulator's 8-bit sensor too (three samples a pixel, the same full well)."""
from fractions import Fraction

import numpy as np
import pytest

from processing.hdr.merge import merge
from processing.hdr.raw import SATURATION_MARGIN, NoiseModel, merge_raw
from sim.dng import dng_bytes
from sim.raw_sensor import RawSensor
from sim.sensor import SensorModel

TIMES = (Fraction(1, 4000), Fraction(1, 500), Fraction(1, 60), Fraction(1, 8))


def _scene(h=48, w=64):
    """Smooth Rec.709 radiance over 4 decades and a 'sun' no exposure holds (as tests/test_raw.py)."""
    yy, xx = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
    rad = (10.0 ** (-0.5 + 4.0 * xx + 0.3 * np.sin(3 * yy)))[..., None] * np.array([1.0, 0.8, 0.6])
    sun = (yy - 0.5) ** 2 + (xx - 0.9) ** 2 < 0.004
    rad[sun] = 3e6
    return rad, sun


def _log_lum(a):
    return np.log10(np.maximum(a @ np.array([0.2126, 0.7152, 0.0722]), 1e-30))


def _brackets(tmp_path, seed):
    pytest.importorskip("rawpy")
    rad, sun = _scene()
    sensor = SensorModel(k_electrons=12000.0, full_well_e=12000.0, read_noise_e=4.0, bit_depth=8)
    cam = RawSensor(sensor, black=512, white=15600)
    rng = np.random.default_rng(seed)
    paths, ldr = [], []
    for i, t in enumerate(TIMES):
        mosaic = cam.expose(rad, float(t), 1.0, rng)
        p = tmp_path / f"f{seed}_{i}.dng"
        p.write_bytes(dng_bytes(mosaic, cam.black, cam.white, t))
        paths.append(p)
        ldr.append(cam.render_ldr(mosaic))
    return rad, sun, sensor, cam, paths, ldr


def _rms(m, rad, ok) -> float:
    return float(np.sqrt(np.mean((_log_lum(m.radiance[ok]) - _log_lum(rad[ok])) ** 2)))


def _inner(mask):
    mask[:4] = mask[-4:] = False  # the demosaics' borders
    mask[:, :4] = mask[:, -4:] = False
    return mask


@pytest.mark.parametrize("seed", [0, 1])
def test_raw_beats_the_8bit_path_against_the_truth(tmp_path, seed):
    import cv2

    rad, sun, sensor, cam, paths, ldr = _brackets(tmp_path, seed)
    raw = merge_raw(paths, noise=NoiseModel(*cam.noise))  # exposures from the files
    ldr_m = merge(ldr, [float(t) for t in TIMES], None, sensor.inverse_table(), sensor.radiance_per_unit)
    # measurable by the truth: no photosite within 2 of the pixel saturates in the shortest exposure
    sat = (rad.max(-1) * float(TIMES[0]) * sensor.k_electrons / sensor.full_well_e >= 1).astype(np.uint8)
    measurable = _inner(~cv2.dilate(sat, np.ones((5, 5), np.uint8)).astype(bool))
    err_raw, err_ldr = _rms(raw, rad, measurable), _rms(ldr_m, rad, measurable)
    assert err_raw < 0.02, err_raw
    assert err_raw < err_ldr, (err_raw, err_ldr)  # the same photons: no rounding to 8 bits, noise-optimal weights
    # and the simulator's own 8-bit path (sim.sensor: three samples a pixel, the same full well)
    rng = np.random.default_rng(100 + seed)
    frames = [sensor.expose(rad, float(t) * 1e6, 1.0, rng) for t in TIMES]
    three = merge(frames, [float(t) for t in TIMES], None, sensor.inverse_table(), sensor.radiance_per_unit)
    assert err_raw < _rms(three, rad, measurable), (err_raw, _rms(three, rad, measurable))
    # beside a saturated photosite the camera's demosaic makes 8-bit codes that look unclipped and
    # are wrong; the RAW merge flags every such pixel
    beside = _inner(cv2.dilate(sat, np.ones((3, 3), np.uint8)).astype(bool) & ~ldr_m.clipped)
    assert beside.sum() > 10 and raw.clipped[beside].all()
    assert _rms(ldr_m, rad, beside) > 0.05
    # clipped in every frame: flagged, and the physical bound (the clipping level over the shortest
    # exposure, neutral), as the 8-bit path gives its clipped pixels
    assert raw.clipped[sun].all()
    assert np.allclose(raw.radiance[sun], (1 - SATURATION_MARGIN) / float(TIMES[0]), rtol=1e-6)
    assert np.isfinite(raw.radiance).all() and raw.radiance.dtype == np.float32


def test_mosaic_domain_keeps_what_the_developed_path_drops(tmp_path):
    """Per-photosite clipping: fewer pixels lost around the sun, and a smaller error, than developing each frame."""
    rad, sun, sensor, cam, paths, _ = _brackets(tmp_path, 2)
    noise = NoiseModel(*cam.noise)
    mos, dev = merge_raw(paths, noise=noise), merge_raw(paths, noise=noise, domain="developed")
    assert mos.clipped.sum() < dev.clipped.sum()
    ok = ~sun & ~dev.clipped
    ok[:4] = ok[-4:] = False
    ok[:, :4] = ok[:, -4:] = False
    truth = _log_lum(rad[ok])
    e_mos, e_dev = (float(np.sqrt(np.mean((_log_lum(m.radiance[ok]) - truth) ** 2))) for m in (mos, dev))
    assert e_mos < e_dev, (e_mos, e_dev)
