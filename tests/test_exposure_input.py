"""Exposure input as people have it (issue #18): seconds and fractions, a shutter-times file, EXIF
(ExposureTime, FNumber, ISO) and the JPEG policy. The CLI runs as its own process."""
from __future__ import annotations

import json
import struct
import subprocess
import sys
import zlib
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from processing.errors import InputError
from processing.hdr import exposures

ROOT = Path(__file__).resolve().parents[1]
MEMORIAL = ROOT.parent / "shared" / "data" / "memorial"
needs_memorial = pytest.mark.skipif(not MEMORIAL.is_dir(), reason="../shared/data/memorial is absent")
FRAMES = [MEMORIAL / f"memorial00{i}.png" for i in range(61, 77)]  # 32 s .. 1/1024 s


def cli(*args):
    return subprocess.run([sys.executable, "-m", "rig.cli", *map(str, args)], capture_output=True, text=True, timeout=300)


class _Run:
    """``main(ARGS)`` in this process, shaped like a finished subprocess (no interpreter start-up)."""

    def __init__(self, capsys, args):
        from rig.cli.main import main

        try:
            self.returncode = main([str(a) for a in args])
        except SystemExit as exc:  # argparse's usage errors
            self.returncode = exc.code
        cap = capsys.readouterr()
        self.stdout, self.stderr = cap.out, cap.err


def one_error_line(r) -> str:
    assert r.returncode != 0 and "Traceback" not in r.stderr, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    return lines[0]


def read_exr(p: Path) -> np.ndarray:
    from processing.formats.image_files import read_exr

    return read_exr(p)


def exif_bytes(seconds: Fraction, f_number: Fraction | None = None, iso: int | None = None) -> bytes:
    """EXIF written by Pillow (the writer, independent of the reader under test)."""
    from PIL import Image, TiffImagePlugin

    ex = Image.Exif()
    sub = ex.get_ifd(0x8769)
    sub[0x829A] = TiffImagePlugin.IFDRational(seconds.numerator, seconds.denominator)
    if f_number is not None:
        sub[0x829D] = TiffImagePlugin.IFDRational(f_number.numerator, f_number.denominator)
    if iso is not None:
        sub[0x8827] = iso
    return ex.tobytes()


def with_exif(src: Path, dst: Path, seconds, f_number=None, iso=None, crop=None) -> Path:
    from PIL import Image

    im = Image.open(src)
    if crop:
        im = im.crop(crop)
    im.save(dst, exif=exif_bytes(Fraction(seconds), f_number, iso))
    return dst


# ----------------------------------------------------------------------------- parsing
def test_seconds_are_parsed_exactly():
    assert exposures.parse_seconds("1/1024") == Fraction(1, 1024)
    assert exposures.parse_seconds("0.1") == Fraction(1, 10)  # the decimal as written, not the float 0.1
    assert exposures.parse_seconds(" 1/2.5 ") == Fraction(2, 5)
    assert exposures.parse_seconds("1e-3") == Fraction(1, 1000)
    assert [t for _, t in exposures.parse_seconds_list("1/1024,1/256,0.5")] == [Fraction(1, 1024), Fraction(1, 256),
                                                                                 Fraction(1, 2)]
    for bad in ("", "abc", "1/0", "-1", "0", "nan", "inf", "1/2/3", "1e-9", "100000"):
        with pytest.raises(InputError):
            exposures.parse_seconds(bad)


@needs_memorial
def test_memorials_shutter_times_file_is_read_as_given(tmp_path):
    got = exposures.read_exposures_file(MEMORIAL / "shutter_times.txt")
    assert [t for _, t in got] == [Fraction(32, 2**k) for k in range(16)]
    assert got[-1][0] == "1/1024"
    # comments, blank lines, CRLF and a byte-order mark are what editors leave behind
    f = tmp_path / "t.txt"
    f.write_bytes(b"\xef\xbb\xbf# bracket\r\n1/4\r\n\r\n0.5  # middle\r\n2\r\n")
    assert [t for _, t in exposures.read_exposures_file(f)] == [Fraction(1, 4), Fraction(1, 2), Fraction(2)]
    f.write_text("1/4\nfast\n")
    with pytest.raises(InputError, match="line 2"):
        exposures.read_exposures_file(f)


# ----------------------------------------------------------------------------- EXIF
def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def test_exif_is_read_from_png_jpeg_and_tiff_without_decoding_pixels(tmp_path):
    from PIL import Image

    from processing.formats.exif import read_exposure_exif

    img = Image.fromarray(np.full((16, 24, 3), 100, np.uint8))
    blob = exif_bytes(Fraction(1, 1024), Fraction(28, 10), 400)
    for ext in ("png", "jpg", "tif"):
        img.save(tmp_path / f"a.{ext}", exif=blob)
        r = read_exposure_exif(tmp_path / f"a.{ext}")
        assert (r.exposure_s, r.f_number, r.iso) == (Fraction(1, 1024), Fraction(14, 5), 400.0), ext
    # eXIf after the image data, and image data that is garbage: only chunk lengths are followed
    ihdr = struct.pack(">IIBBBBB", 24, 16, 8, 2, 0, 0, 0)
    png = (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", b"not deflate at all")
           + _png_chunk(b"eXIf", blob[6:]) + _png_chunk(b"IEND", b""))
    (tmp_path / "late.png").write_bytes(png)
    assert read_exposure_exif(tmp_path / "late.png").exposure_s == Fraction(1, 1024)
    # a header declaring 30000 x 30000 pixels is refused from the header
    big = png.replace(ihdr, struct.pack(">IIBBBBB", 30000, 30000, 8, 2, 0, 0, 0))
    (tmp_path / "big.png").write_bytes(big)
    with pytest.raises(InputError, match="30000 x 30000"):
        read_exposure_exif(tmp_path / "big.png")
    (tmp_path / "none.png").write_bytes(png.replace(_png_chunk(b"eXIf", blob[6:]), b""))
    assert read_exposure_exif(tmp_path / "none.png").exposure_s is None


# ----------------------------------------------------------------------------- the Memorial bracket
CROP = (0, 0, 512, 160)  # the top fifth of the 512 x 768 frames: the oculus, bright enough for the shortest frames


@pytest.fixture(scope="module")
def memorial(tmp_path_factory):
    """The Memorial PNGs cropped to ``CROP`` (to keep the test fast), as plain PNGs and as copies
    with their shutter times (and f/8, ISO 100) in EXIF."""
    from PIL import Image

    d = tmp_path_factory.mktemp("memorial")
    (d / "plain").mkdir()
    (d / "exif").mkdir()
    times = [t for _, t in exposures.read_exposures_file(MEMORIAL / "shutter_times.txt")]
    plain = []
    for src in FRAMES:
        plain.append(d / "plain" / src.name)
        Image.open(src).crop(CROP).save(plain[-1])
    return plain, [with_exif(src, d / "exif" / src.name, t, Fraction(8), 100) for src, t in zip(plain, times)]


@needs_memorial
def test_memorial_through_the_shutter_times_file_and_exif_is_the_microsecond_merge(tmp_path, memorial):
    """The 12 frames whose times are whole microseconds (32 s .. 1/64 s) give the same HDR through
    --exposure-us, --exposure-s and EXIF; the whole 16-frame bracket
    (to 1/1024 s, past whole microseconds) is the same through the file as given and through EXIF."""
    from processing.hdr import debevec1997, merge, response

    plain, memorial_exif = memorial
    us = [32_000_000 >> k for k in range(12)]
    lines = (MEMORIAL / "shutter_times.txt").read_text().split()
    runs = {"us": ["--exposure-us", ",".join(map(str, us))], "s": ["--exposure-s", ",".join(lines[:12])], "exif": []}
    out = {}
    for name, opts in runs.items():
        frames = memorial_exif[:12] if name == "exif" else plain[:12]
        r = cli("hdr", "merge", *frames, *opts, "--out", tmp_path / f"{name}.exr")
        assert r.returncode == 0, r.stderr
        out[name] = read_exr(tmp_path / f"{name}.exr")
    for name in ("s", "exif"):
        assert np.array_equal(out[name], out["us"]), name
    meta = json.loads((tmp_path / "exif.json").read_text())
    assert meta["exposures"]["source"] == "exif" and meta["exposures_us"] == us
    # today's path, in the library: microseconds times 1e-6 (float rounding apart, the same)
    from processing.formats.image_files import read_ldr_image

    images = [read_ldr_image(p) for p in plain[:12]]
    t = np.asarray(us, dtype=np.float64) * 1e-6
    spec = debevec1997.calibrate(images, t)
    ref = merge.merge(images, t, None, response.inverse_table(spec, 8)).radiance
    np.testing.assert_allclose(out["us"], ref, rtol=1e-5)

    r = cli("hdr", "merge", *plain, "--exposures-file", MEMORIAL / "shutter_times.txt", "--out", tmp_path / "f16.exr")
    assert r.returncode == 0, r.stderr
    r = cli("hdr", "merge", *memorial_exif, "--out", tmp_path / "e16.exr")
    assert r.returncode == 0, r.stderr
    assert np.array_equal(read_exr(tmp_path / "f16.exr"), read_exr(tmp_path / "e16.exr"))
    rec = json.loads((tmp_path / "f16.json").read_text())["exposures"]
    assert rec["given"] == lines and rec["seconds"] == [32.0 / 2**k for k in range(16)]


@needs_memorial
def test_one_1024th_of_a_second_is_merged_exactly(tmp_path, memorial):
    from processing.formats import jsonio
    from processing.formats.image_files import read_ldr_image
    from processing.hdr import debevec1997, merge, response

    frames = memorial[0][12:]  # 1/128 .. 1/1024 s
    images = [read_ldr_image(p) for p in frames]
    exact = [1 / 128, 1 / 256, 1 / 512, 1 / 1024]
    spec = debevec1997.calibrate(images, np.asarray(exact))
    jsonio.write_json(tmp_path / "r.json", spec)
    r = cli("hdr", "merge", *frames, "--exposure-s", "1/128,1/256,1/512,1/1024", "--response", tmp_path / "r.json",
            "--out", tmp_path / "m.exr")
    assert r.returncode == 0, r.stderr
    meta = json.loads((tmp_path / "m.json").read_text())
    assert meta["exposures_us"][-1] == 976.5625 and meta["exposures"]["seconds"][-1] == 0.0009765625
    assert meta["exposures"]["given"][-1] == "1/1024"
    inv = response.inverse_table(spec, 8)
    got = read_exr(tmp_path / "m.exr")
    assert np.array_equal(got, merge.merge(images, np.asarray(exact), None, inv).radiance)
    # 976 us (what whole microseconds would have made of it) is a different merge
    assert not np.array_equal(got, merge.merge(images, np.asarray(exact[:3] + [976e-6]), None, inv).radiance)


# ----------------------------------------------------------------------------- aperture and ISO
@pytest.fixture(scope="module")
def four(tmp_path_factory, memorial):
    """Four Memorial frames (2 s .. 1/4 s), cropped."""
    return tmp_path_factory.mktemp("four"), memorial[0][4:8], [Fraction(2), Fraction(1), Fraction(1, 2), Fraction(1, 4)]


@needs_memorial
def test_a_changing_iso_is_refused_unless_allowed_and_then_is_a_gain(four, capsys):
    d, src, true = four
    # frame 1 shot at ISO 200 for half the time: the same light on the sensor
    times = [true[0], true[1] / 2, true[2], true[3]]
    isos = [100, 200, 100, 100]
    files = [with_exif(s, d / f"iso{i}.png", t, Fraction(8), iso) for i, (s, t, iso) in enumerate(zip(src, times, isos))]
    line = one_error_line(_Run(capsys, ("hdr", "merge", *files, "--out", d / "x.exr")))
    assert "ISO changes" in line and "--allow-varying-iso" in line
    assert not (d / "x.exr").exists()
    r = _Run(capsys, ("hdr", "merge", *files, "--allow-varying-iso", "--out", d / "iso.exr"))
    assert r.returncode == 0, r.stderr
    meta = json.loads((d / "iso.json").read_text())
    assert meta["gains"] == [1.0, 2.0, 1.0, 1.0] and meta["exposures"]["isos"] == [100, 200, 100, 100]
    r = _Run(capsys, ("hdr", "merge", *files, "--exposure-s", ",".join(str(t) for t in times), "--gains", "1,2,1,1",
                      "--out", d / "typed.exr"))
    assert r.returncode == 0, r.stderr
    assert np.array_equal(read_exr(d / "iso.exr"), read_exr(d / "typed.exr"))
    line = one_error_line(_Run(capsys, ("hdr", "merge", *files, "--allow-varying", "--gains", "1,1,1,1",
                                        "--out", d / "y.exr")))
    assert "--gains" in line


@needs_memorial
def test_a_changing_aperture_is_refused_unless_allowed_and_then_scales_the_exposure(four, capsys):
    d, src, true = four
    # frame 0 at f/4 for a quarter of the time of the others at f/8: (4/8)^2 = 1/4 the light each
    times = [true[0], true[1] * 4, true[2] * 4, true[3] * 4]
    stops = [Fraction(4), Fraction(8), Fraction(8), Fraction(8)]
    files = [with_exif(s, d / f"ap{i}.png", t, n, 100) for i, (s, t, n) in enumerate(zip(src, times, stops))]
    line = one_error_line(_Run(capsys, ("hdr", "merge", *files, "--out", d / "x.exr")))
    assert "aperture changes" in line and "--allow-varying-aperture" in line
    r = _Run(capsys, ("hdr", "merge", *files, "--allow-varying", "--out", d / "ap.exr"))
    assert r.returncode == 0, r.stderr
    rec = json.loads((d / "ap.json").read_text())["exposures"]
    assert rec["effective_seconds_exact"] == ["2", "1", "1/2", "1/4"] and rec["f_numbers"] == [4.0, 8.0, 8.0, 8.0]
    r = _Run(capsys, ("hdr", "merge", *files, "--exposure-s", "2,1,1/2,1/4", "--out", d / "ap_typed.exr"))
    assert r.returncode == 0, r.stderr
    assert np.array_equal(read_exr(d / "ap.exr"), read_exr(d / "ap_typed.exr"))


@needs_memorial
def test_exposure_sources_are_one_and_counted(four, tmp_path, capsys):
    d, src, _ = four
    r = _Run(capsys, ("hdr", "merge", *src, "--exposure-s", "2,1,1/2,1/4", "--exposure-us", "1,2,3,4",
                      "--out", tmp_path / "m.exr"))
    assert r.returncode == 2 and "not allowed with" in one_error_line(r)
    line = one_error_line(_Run(capsys, ("hdr", "merge", *src, "--exposures-file", MEMORIAL / "shutter_times.txt",
                                        "--out", tmp_path / "m.exr")))
    assert "4 images but 16 exposures" in line
    line = one_error_line(_Run(capsys, ("hdr", "merge", *src, "--out", tmp_path / "m.exr")))
    assert "no exposure times" in line and "--exposure-s" in line
    line = one_error_line(_Run(capsys, ("hdr", "calibrate", *src, "--exposure-s", "2,1,1/0,1/4",
                                        "--out", tmp_path / "r.json")))
    assert "'1/0'" in line
    assert list(tmp_path.iterdir()) == []
    r = _Run(capsys, ("hdr", "calibrate", *src, "--exposure-s", "2,1,1/2,1/4", "--out", tmp_path / "r.json"))
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "r.json").read_text())["exposures"]["seconds_exact"] == ["2", "1", "1/2", "1/4"]


# ----------------------------------------------------------------------------- JPEG
@pytest.fixture(scope="module")
def sim_jpeg(tmp_path_factory):
    """A simulated bracket and the same frames re-encoded as JPEG at quality 95 (by Pillow)."""
    from PIL import Image

    from rig.capture.record import record_sim_take

    d = tmp_path_factory.mktemp("jpeg")
    take = record_sim_take(d / "t", seed=3, probe_size=128, scene_size=(48, 32))
    probe = [f for f in json.loads((take / "manifest.json").read_text())["frames"] if f["role"] == "probe"]
    pngs = [take / f["file"] for f in probe]
    jpegs = []
    for p in pngs:
        jpegs.append(d / (p.stem + ".jpg"))
        Image.open(p).save(jpegs[-1], quality=95)
    return d, pngs, jpegs, ",".join(str(f["exposure_us"]) for f in probe)


def test_jpeg_frames_are_refused_unless_allowed_and_then_merge_near_the_png_path(sim_jpeg):
    d, pngs, jpegs, us = sim_jpeg
    line = one_error_line(cli("hdr", "merge", *jpegs, "--exposure-us", us, "--out", d / "j.exr"))
    assert "JPEG" in line and "--allow-jpeg" in line and not (d / "j.exr").exists()
    assert cli("hdr", "merge", *pngs, "--exposure-us", us, "--out", d / "p.exr").returncode == 0
    r = cli("hdr", "merge", *jpegs, "--exposure-us", us, "--allow-jpeg", "--out", d / "j.exr")
    assert r.returncode == 0, r.stderr
    assert r.stderr.count("JPEG") == 1
    assert json.loads((d / "j.json").read_text())["frames_used"] == list(range(len(jpegs)))  # no frame lost
    p, j = read_exr(d / "p.exr"), read_exr(d / "j.exr")
    err = np.log(j) - np.log(p)
    scale = np.median(err.reshape(-1, 3), axis=0)
    # docs/hdr.md's figures: colour balance within 2x, per-pixel log error (balance removed) 0.06 at the 90th percentile
    assert np.all(np.abs(scale) < np.log(2.0))
    resid = np.abs(err - scale)
    assert np.median(resid) < 0.05 and np.percentile(resid, 90) < 0.1


@needs_memorial
def test_memorial_as_jpeg_is_refused_in_one_line_not_merged_short_of_frames(tmp_path, memorial):
    """docs/hdr.md: the Memorial frames' film pedestal turns JPEG's code errors into exposure errors
    in the short frames; the bracket is refused whole, naming the exposures, with no output."""
    from PIL import Image

    jpegs = []
    for p in memorial[0]:
        jpegs.append(tmp_path / (p.stem + ".jpg"))
        Image.open(p).save(jpegs[-1], quality=95)
    line = one_error_line(cli("hdr", "merge", *jpegs, "--out", tmp_path / "m.exr", "--exposures-file",
                              MEMORIAL / "shutter_times.txt"))
    assert "JPEG" in line and "--allow-jpeg" in line
    r = cli("hdr", "merge", *jpegs, "--allow-jpeg", "--exposures-file", MEMORIAL / "shutter_times.txt",
            "--out", tmp_path / "m.exr")
    assert r.returncode != 0 and "Traceback" not in r.stderr
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1 and "contradicts their exposure times" in errors[0], r.stderr
    assert not (tmp_path / "m.exr").exists()
