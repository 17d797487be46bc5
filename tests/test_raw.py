"""RAW brackets: simulated DNGs (a Bayer mosaic with black level, shot + read noise and clipping,
written with tifffile, read back by LibRaw) merged against the simulation's truth, and the merge's
weights against the Cramer-Rao bound of a Poisson + Gaussian sensor."""
from fractions import Fraction

import numpy as np
import pytest

from processing.errors import InputError
from processing.hdr.raw import NoiseModel, merge_linear

# LibRaw's sRGB (D65) to XYZ matrix; a DNG whose ColorMatrix1 (XYZ -> camera) is its inverse has a
# camera space of linear Rec.709, so LibRaw's colour conversion is the identity there
XYZ_RGB = np.array([[0.412453, 0.357580, 0.180423], [0.212671, 0.715160, 0.072169], [0.019334, 0.119193, 0.950227]])
FULL_WELL, READ_E = 12000.0, 4.0


def _rational(x, den=1_000_000):
    return Fraction(float(x)).limit_denominator(den)


def write_dng(path, mosaic: np.ndarray, black: int, white: int, exposure_s: Fraction) -> None:
    """A minimal CFA DNG (RGGB, 16-bit, uncompressed) with the tags LibRaw reads."""
    tifffile = pytest.importorskip("tifffile")
    cm = np.linalg.inv(XYZ_RGB).ravel()
    rats = [_rational(x) for x in cm]
    srat = [v for r in rats for v in (r.numerator, r.denominator)]
    tags = [(33421, "H", 2, (2, 2), True), (33422, "B", 4, bytes((0, 1, 1, 2)), True),
            (50706, "B", 4, bytes((1, 4, 0, 0)), True), (50708, "s", 0, "lightrig sim", True),
            (50714, "H", 1, int(black), True), (50717, "H", 1, int(white), True),
            (50721, "2i", 9, srat, True), (50778, "H", 1, 21, True),
            (50728, "2I", 3, (1, 1, 1, 1, 1, 1), True),
            (33434, "2I", 1, (exposure_s.numerator, exposure_s.denominator), True)]
    tifffile.imwrite(path, mosaic.astype(np.uint16), photometric=32803, extratags=tags, subfiletype=0)


def scene(h=48, w=64):
    """Smooth linear Rec.709 radiance over 4 decades (full-scale units per second) and a clipped 'sun'."""
    yy, xx = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
    lum = 10.0 ** (-0.5 + 4.0 * xx + 0.3 * np.sin(3 * yy))
    rad = lum[..., None] * np.array([1.0, 0.8, 0.6])
    sun = (yy - 0.5) ** 2 + (xx - 0.9) ** 2 < 0.004
    rad[sun] = 3e6
    return rad, sun


def expose(rad, t, black, white, rng):
    """The sensor: RGGB sampling, Poisson electrons, Gaussian read noise, quantisation, clipping."""
    h, w = rad.shape[:2]
    cfa = np.zeros((h, w), int)
    cfa[0::2, 1::2] = cfa[1::2, 0::2] = 1
    cfa[1::2, 1::2] = 2
    site = np.take_along_axis(rad, cfa[..., None], -1)[..., 0] * t
    e = rng.poisson(np.clip(site, 0, 4) * FULL_WELL) + rng.normal(0, READ_E, site.shape)
    dn = black + e / FULL_WELL * (white - black)
    return np.clip(np.round(dn), 0, white)


def _bracket(tmp_path, black=512, white=15600, seed=0):
    pytest.importorskip("rawpy")
    rad, sun = scene()
    rng = np.random.default_rng(seed)
    ts = [Fraction(1, 4000), Fraction(1, 500), Fraction(1, 60), Fraction(1, 8)]
    paths = []
    for i, t in enumerate(ts):
        p = tmp_path / f"f{i}_{black}.dng"
        write_dng(p, expose(rad, float(t), black, white, rng), black, white, t)
        paths.append(p)
    return paths, ts, rad, sun


def _lum(a):
    return a @ np.array([0.2126, 0.7152, 0.0722])


def _log_rms(m, rad, sun, also=None):
    ok = ~sun & ~m.clipped & (True if also is None else ~also)
    ok[:4] = ok[-4:] = False  # the demosaic's border
    ok[:, :4] = ok[:, -4:] = False
    return float(np.sqrt(np.mean((np.log10(_lum(m.radiance[ok])) - np.log10(_lum(rad[ok]))) ** 2)))


def test_a_simulated_dng_bracket_merges_to_the_truth(tmp_path):
    from processing.hdr.raw import merge_raw, read_raw

    paths, ts, rad, sun = _bracket(tmp_path)
    f = read_raw(paths[0])
    assert f.black == [512.0] * 4 and f.white == 15600 and f.exposure_s == 1 / 4000  # from the file
    m = merge_raw(paths)  # exposures from each file's EXIF
    assert m.meta["exposures_s"] == [float(t) for t in ts]
    err = _log_rms(m, rad, sun)
    assert err < 0.02, err
    # no pixel a clipped photosite reached through the demosaic is taken for a measurement
    ok = ~sun & ~m.clipped
    ok[:4] = ok[-4:] = False
    ok[:, :4] = ok[:, -4:] = False
    assert np.abs(np.log10(_lum(m.radiance[ok]) / _lum(rad[ok]))).max() < 0.08
    # clipped in every frame: flagged, and the bound is the clipping level over the shortest exposure
    assert m.clipped[sun].all()
    bound = m.radiance[sun & m.clipped]
    assert np.all(bound <= 3e6) and np.allclose(bound.max(), 4000.0, rtol=0.02)
    assert np.isfinite(m.radiance).all() and m.radiance.dtype == np.float32


def test_black_and_white_levels_come_from_the_file(tmp_path):
    from processing.hdr.raw import merge_raw

    a = merge_raw(_bracket(tmp_path, 512, 15600)[0])
    paths, _, rad, sun = _bracket(tmp_path, 2048, 16383, seed=1)
    b = merge_raw(paths)
    assert b.meta["black_levels"][0] == [2048.0] * 4 and b.meta["white_levels"][0] == 16383
    assert _log_rms(b, rad, sun) < 0.02
    ok = ~sun & ~a.clipped & ~b.clipped
    assert abs(np.median(b.radiance[ok] / np.maximum(a.radiance[ok], 1e-9)) - 1) < 0.01


def _noisy(L, ts, n, rng, shot, read):
    """n pixels of radiance L seen at exposures ts by a sensor var(v) = shot v + read (full-scale units)."""
    out = []
    for t in ts:
        v = rng.poisson(L * t / shot * np.ones((n, 1, 3))) * shot + rng.normal(0, np.sqrt(read), (n, 1, 3))
        out.append(v.astype(np.float32))
    return out


def test_weights_reach_the_cramer_rao_bound_and_beat_exposure_weights():
    """Read-noise-limited short frames: the inverse-variance merge sits on the bound, t weights do not."""
    rng = np.random.default_rng(2)
    shot, read, L = 1 / 12000, (20 / 12000) ** 2, 5.0
    ts = np.array([1 / 1000, 1 / 250, 1 / 60])
    frames = _noisy(L, ts, 20000, rng, shot, read)
    m = merge_linear(frames, ts, noise=NoiseModel(shot, read))
    var_opt = np.var(m.radiance[..., 1])
    crb = 1 / np.sum(ts**2 / (shot * L * ts + read))  # Fisher information of independent Gaussians
    assert abs(var_opt / crb - 1) < 0.05
    y = np.stack(frames)[..., 1] / ts[:, None, None]
    t_weighted = (ts[:, None, None] * y).sum(0) / ts.sum()
    assert np.var(t_weighted) > 1.15 * var_opt
    assert abs(np.mean(m.radiance[..., 1]) / L - 1) < 0.01


def test_clipped_everywhere_gets_the_bound_and_bad_input_is_one_line():
    a = np.full((2, 2, 3), 1.0, np.float32)
    m = merge_linear([a, a], [0.01, 0.1], clipped=[np.ones((2, 2), bool)] * 2)
    assert m.clipped.all() and np.allclose(m.radiance, 100.0)  # 1.0 over the shortest exposure
    for args, words in ((([a, a[:1]], [1, 2]), "one size"), (([a], [0]), "positive"), (([], []), "at least one"),
                        (([a * np.nan], [1]), "NaN")):
        with pytest.raises(InputError) as exc:
            merge_linear(*args)
        assert words in str(exc.value) and "\n" not in str(exc.value)


def test_unreadable_raw_is_one_line(tmp_path):
    pytest.importorskip("rawpy")
    from processing.hdr.raw import read_raw

    p = tmp_path / "x.dng"
    p.write_bytes(b"not a raw file")
    with pytest.raises(InputError) as exc:
        read_raw(p)
    assert "not a RAW file LibRaw reads" in str(exc.value) and "\n" not in str(exc.value)


def test_missing_rawpy_names_the_install_command(monkeypatch, tmp_path):
    import sys

    from processing.hdr.raw import read_raw

    monkeypatch.setitem(sys.modules, "rawpy", None)
    with pytest.raises(InputError, match="pip install rawpy"):
        read_raw(tmp_path / "x.dng")



def test_acescg_matrix_and_output(tmp_path):
    from processing.hdr.raw import merge_raw, rec709_to_acescg

    m = rec709_to_acescg()
    assert np.allclose(m @ np.ones(3), 1.0, atol=1e-6)  # white stays white (both whites normalised to Y = 1)
    # the published Rec.709 -> ACEScg (Bradford) matrix, to its 4 printed decimals
    pub = [[0.6131, 0.3395, 0.0474], [0.0702, 0.9164, 0.0135], [0.0206, 0.1096, 0.8698]]
    assert np.allclose(m, pub, atol=1.5e-4)
    paths = _bracket(tmp_path)[0]
    a, b = merge_raw(paths), merge_raw(paths, space="acescg")
    assert b.meta["space"] == "ACEScg" and np.allclose(b.radiance, np.maximum(a.radiance @ m.T, 0), rtol=1e-4, atol=1e-6)
    with pytest.raises(InputError, match="acescg"):
        merge_raw(paths, space="p3")


def test_a_dark_bracket_without_read_noise_stays_finite(tmp_path):
    """Shot noise only (read 0) and photosites at 0: the variance at an expected 0 is not 0."""
    from processing.hdr.raw import merge_raw

    paths = _bracket(tmp_path)[0]
    for domain in ("mosaic", "developed"):
        m = merge_raw(paths, noise=NoiseModel(1 / 12000, 0.0), domain=domain)
        assert np.isfinite(m.radiance).all(), domain
    z = np.zeros((2, 2, 3), np.float32)
    assert np.isfinite(merge_linear([z, z], [0.01, 0.1], noise=NoiseModel(1e-4, 0.0)).radiance).all()


def test_a_sensor_that_is_not_bayer_goes_the_developed_way(tmp_path):
    """An X-Trans DNG: merge_raw and a take's frame fall back to LibRaw's development, and stay right."""
    pytest.importorskip("rawpy")
    from processing.formats.raw_frames import develop_linear16
    from processing.hdr.raw import merge_raw
    from sim.dng import CFA_XTRANS, dng_bytes

    data = dng_bytes(np.full((48, 72), 3000, np.uint16), 512, 15600, Fraction(1, 100), cfa=CFA_XTRANS)
    p = tmp_path / "xt.dng"
    p.write_bytes(data)
    m = merge_raw([p])
    assert m.meta["domain"].startswith("developed")
    v = (3000 - 512) / (15600 - 512) * 100  # full-scale units per second of the flat field
    assert np.allclose(np.median(m.radiance[8:-8, 8:-8], axis=(0, 1)), v, rtol=0.01)
    img = develop_linear16(data)
    assert img.dtype == np.uint16 and img.shape == (48, 72, 3)
    assert np.allclose(np.median(img[8:-8, 8:-8], axis=(0, 1)) / 65535, v / 100, rtol=0.01)


def test_a_raw_file_states_its_exposure_even_under_ten_microseconds():
    """LibRaw gives the ExposureTime as float32; a 1 us exposure (the simulator's shortest) is not the
    0 its nearest fraction of denominator 100000 would be, and 1/3 s is 1/3, not 0.33333334."""
    pytest.importorskip("rawpy")
    pytest.importorskip("tifffile")
    from processing.hdr.raw_mosaic import read_mosaic
    from sim.dng import dng_bytes

    mosaic = np.full((64, 64), 2000, np.uint16)
    for t in (Fraction(1, 1_000_000), Fraction(1, 3), Fraction(7, 1_000_000), Fraction(30)):
        m = read_mosaic(dng_bytes(mosaic, 512, 15600, t))
        assert m.exposure_s == pytest.approx(float(t), rel=1e-6) and m.meta["file_exposure_s"] == m.exposure_s
    assert read_mosaic(dng_bytes(mosaic, 512, 15600, Fraction(1, 3))).exposure_s == 1 / 3
