"""The gphoto2 backend (tethered stills cameras) against a faithful fake of the binding's device side
(tests/fake_gphoto2.py), the real binding where it can say something, and a real body (hardware)."""
import json
import os
import sys
from fractions import Fraction

import numpy as np
import pytest

pytest.importorskip("gphoto2")

import fake_gphoto2  # noqa: E402

import drivers  # noqa: E402
from drivers.gphoto2_camera import parse_number, parse_shutter, read_exif  # noqa: E402
from processing.errors import DeviceError  # noqa: E402
from processing.formats.take import read_take  # noqa: E402
from rig.capture.bracket import BracketPlan, capture_bracket  # noqa: E402
from rig.cli.main import main  # noqa: E402


def _scene(h=24, w=32):
    r = np.logspace(-1, 2, h * w).reshape(h, w)
    return np.stack([r, 0.9 * r, 0.8 * r], axis=-1)


def _cam(**kw):
    return drivers.open_camera("gphoto2", response={"model": "srgb"}, **kw)


def _one_line(exc) -> str:
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


def test_choices_parse_to_exact_seconds():
    assert parse_shutter("1/250") == Fraction(1, 250) and parse_shutter("0.5") == Fraction(1, 2)
    assert parse_shutter("30") == 30 and parse_shutter('2"') == 2 and parse_shutter("1/4000s") == Fraction(1, 4000)
    assert [parse_shutter(c) for c in ("bulb", "Time", "auto", "x 1/200", "0")] == [None] * 5
    assert parse_number("f/5.6") == 5.6 and parse_number("200") == 200 and parse_number("Auto") is None


def test_bracket_is_verified_by_each_frames_exif(monkeypatch):
    body = fake_gphoto2.FakeBody(_scene())
    fake_gphoto2.install(monkeypatch, [body])
    plan = BracketPlan((1_000, 4_000, 16_000, 64_000))
    with _cam() as cam:
        frames = capture_bracket(cam, plan)
        desc = cam.describe()
    # the nearest shutter speed in stops: 16 ms is 1/60 and 64 ms is 1/15 on this body
    want = [Fraction(1, 1000), Fraction(1, 250), Fraction(1, 60), Fraction(1, 15)]
    assert [f.meta.extra["exposure_s"] for f in frames] == [f"{t.numerator}/{t.denominator}" for t in want]
    assert [f.meta.exposure_us for f in frames] == [round(float(t) * 1e6) for t in want]
    assert [w["shutterspeed"] for w in body.writes] == ["1/1000", "1/250", "1/60", "1/15"]
    for f in frames:
        assert f.meta.extra["verified"] == "metadata" and f.meta.extra["exposure_source"] == "exif"
        assert f.meta.extra["brightness_check"]["pass"] and f.meta.gain == 1.0 and f.meta.extra["iso"] == 100
        assert f.image.dtype == np.uint8 and f.image.shape == (24, 32, 3)
    assert body.card == {} and len(body.deleted) == 4  # downloaded, then deleted from the body
    assert desc["id"] == "0123456789" and desc["camera"]["port"] == "usb:001,004"
    assert any("AEB" in s for s in desc["limitations"]) and any("bulb" in s for s in desc["limitations"])


def test_a_rounded_label_reports_the_time_the_exif_gives(monkeypatch):
    """Canon labels 1/3 s "0.3": the frame reports the EXIF's 1/3 s, and the neighbouring third-stop
    speed (0.4 s) does not pass for it."""
    labels = ["1/4", "0.3", "0.4", "0.5"]
    body = fake_gphoto2.FakeBody(_scene() * 1e-3, shutter=labels, shutter_value="1/4", true_times={"0.3": Fraction(1, 3)})
    fake_gphoto2.install(monkeypatch, [body])
    with _cam() as cam:
        frames = capture_bracket(cam, BracketPlan((250_000, 320_000, 400_000)))
        caps = cam.capabilities()
    assert [f.meta.exposure_us for f in frames] == [250_000, 333_333, 400_000]
    assert frames[1].meta.extra["exposure_s"] == "1/3" and frames[1].meta.extra["shutter_setting"] == "0.3"
    assert caps.exposure_matches(300_000, 333_333) and not caps.exposure_matches(300_000, 400_000)


def test_iso_is_gain_and_aperture_is_checked_in_the_exif(monkeypatch):
    body = fake_gphoto2.FakeBody(_scene())
    fake_gphoto2.install(monkeypatch, [body])
    with _cam(aperture=5.6) as cam:
        cam.set_exposure(4_000, 4.0)
        f = cam.capture()
    assert body.writes[0] == {"aperture": "5.6"} and body.writes[1]["iso"] == "400"
    assert f.meta.gain == 4.0 and f.meta.extra["iso"] == 400 and f.meta.extra["f_number"] == 5.6
    body = fake_gphoto2.FakeBody(_scene())
    fake_gphoto2.install(monkeypatch, [body])
    with pytest.raises(DeviceError) as exc:
        _cam(aperture=2.8)
    assert "f/2.8 is not offered" in _one_line(exc) and "5.6" in str(exc.value)


def test_a_body_that_ignores_the_shutter_is_caught_by_exif(monkeypatch):
    body = fake_gphoto2.FakeBody(_scene(), ignore_shutter=True, shutter_value="1/60")
    fake_gphoto2.install(monkeypatch, [body])
    with _cam() as cam:
        with pytest.raises(DeviceError) as exc:
            capture_bracket(cam, BracketPlan((1_000, 4_000)))
    msg = _one_line(exc)
    assert "1/1000 set" in msg and "1/60 s" in msg and "ignores" in msg
    assert body.captures == 2  # the frame, then one retry with the setting written again
    assert [w["shutterspeed"] for w in body.writes] == ["1/1000", "1/1000"]


def _rig(tmp_path) -> str:
    p = tmp_path / "rig.toml"
    ball = '{type = "mirror_ball", center_px = [15.5, 11.5], radius_px = 11.0, distance = 20.0}'
    p.write_text(f"""
[probe]
backend = "gphoto2"
options = {{response = {{model = "srgb"}}, probe = {ball}}}
[scene]
backend = "sim"
options = {{width = 32, height = 18, supersample = 1, seed = 3}}
[bracket]
mode = "fixed"
base_exposure_us = 1000
count = 3
ev_step = 2
[scene_exposure]
auto = false
exposure_us = 20000
""")
    return str(p)


def test_a_take_from_a_tethered_body(monkeypatch, tmp_path):
    from rig.capture.capture import capture_take

    fake_gphoto2.install(monkeypatch, [fake_gphoto2.FakeBody(_scene())])
    res = capture_take(tmp_path / "take", _rig(tmp_path))
    take = read_take(res.path)
    probe = take.role("probe")
    assert [f.exposure_us for f in probe] == [1000, 4000, 16667]
    assert [f.extra["shutter_setting"] for f in probe] == ["1/1000", "1/250", "1/60"]
    assert take.manifest["source"]["probe"] == {"backend": "gphoto2", "id": "0123456789", "model": "Canon EOS 5D Mark III"}


def test_a_body_that_leaves_the_bus_mid_bracket_writes_nothing(monkeypatch, tmp_path, capsys):
    body = fake_gphoto2.FakeBody(_scene(), drop_after=2)
    fake_gphoto2.install(monkeypatch, [body])
    cfg = _rig(tmp_path)
    rc = main(["capture", "--config", cfg, "--out", str(tmp_path / "take")])
    err = capsys.readouterr().err
    assert rc != 0 and err.startswith("error: ") and err.count("\n") == 1
    assert "capture failed" in err and "[-7]" in err and "check the cable" in err
    assert body.captures == 2 and not (tmp_path / "take").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rig.toml"]


def test_open_by_port_model_or_serial(monkeypatch):
    a = fake_gphoto2.FakeBody(_scene(), model="Nikon DSC D850", port="usb:001,005", serial="3000111",
                              shutter=["1/8000", "1/250", "1/30", "1"], aperture=None)
    b = fake_gphoto2.FakeBody(_scene(), serial="0222")
    fake_gphoto2.install(monkeypatch, [a, b])
    with pytest.raises(DeviceError) as exc:
        _cam()
    assert "several cameras" in _one_line(exc) and "usb:001,005" in str(exc.value)
    for spec, serial in (("usb:001,004", "0222"), ("Nikon DSC D850", "3000111"), ("0222", "0222")):
        with _cam(device=spec) as cam:
            assert cam.describe()["id"] == serial
    with pytest.raises(DeviceError) as exc:
        _cam(device="9999")
    msg = _one_line(exc)
    assert "no camera '9999'" in msg and "serial 3000111" in msg and "serial 0222" in msg
    assert a.opened == b.opened == 3  # each open, plus one for each serial search that reaches the body
    fake_gphoto2.install(monkeypatch, [fake_gphoto2.FakeBody(_scene(), claimed=True)])
    with pytest.raises(DeviceError) as exc:
        _cam()
    assert "[-53]" in _one_line(exc) and "another program" in str(exc.value)
    fake_gphoto2.install(monkeypatch, [])
    with pytest.raises(DeviceError, match="no tethered camera found"):
        _cam()


def test_what_a_body_cannot_do_is_said(monkeypatch):
    cases = [({"shutter": None}, "no shutter speed control"),
             ({"shutter": ["bulb"], "shutter_value": "bulb"}, "offers only bulb"),
             ({"shutter_readonly": True}, "read-only")]
    for kw, words in cases:
        fake_gphoto2.install(monkeypatch, [fake_gphoto2.FakeBody(_scene(), **kw)])
        with pytest.raises(DeviceError) as exc:
            _cam()
        assert words in _one_line(exc) and "Canon EOS 5D Mark III" in str(exc.value)
    fake_gphoto2.install(monkeypatch, [fake_gphoto2.FakeBody(_scene(), iso=None, aperture=None, aeb=False)])
    with _cam() as cam:
        lim = cam.describe()["limitations"]
        assert any("no ISO control" in s for s in lim) and "no aperture control" in lim
        assert cam.capabilities().gain_max == 1.0
        with pytest.raises(DeviceError, match="outside"):
            cam.set_exposure(1_000, 2.0)
        with pytest.raises(DeviceError, match="both become shutter speed 1/1000"):
            cam.prepare_bracket([1_000, 1_100])


def test_frame_size_is_learnt_from_a_frame_without_an_imagesize_widget(monkeypatch):
    body = fake_gphoto2.FakeBody(_scene(20, 30), imagesize=False)
    fake_gphoto2.install(monkeypatch, [body])
    with _cam() as cam:
        caps = cam.capabilities()
    assert (caps.width, caps.height) == (30, 20) and body.captures == 1


def test_exif_reader_against_pillow_written_files():
    from io import BytesIO

    from PIL import Image, TiffImagePlugin

    exif = Image.Exif()
    ifd = exif.get_ifd(0x8769)
    ifd[0x829A] = TiffImagePlugin.IFDRational(1, 3)
    ifd[0x8827] = 800
    buf = BytesIO()
    Image.new("RGB", (4, 4)).save(buf, "JPEG", exif=exif)
    assert read_exif(buf.getvalue()) == {"exposure_s": Fraction(1, 3), "iso": 800}
    buf = BytesIO()
    Image.new("RGB", (4, 4)).save(buf, "JPEG")
    with pytest.raises(DeviceError, match="no EXIF ExposureTime"):
        read_exif(buf.getvalue())
    with pytest.raises(DeviceError, match="set the body's image format to JPEG"):
        read_exif(b"\x00\x01 not an image file")


def test_devices_lists_gphoto2_cameras(monkeypatch, capsys):
    from drivers import discovery

    fake_gphoto2.install(monkeypatch, [fake_gphoto2.FakeBody(_scene()),
                                       fake_gphoto2.FakeBody(_scene(), model="Sony Alpha-A7 III", port="usb:002,003")])
    real = discovery.discover
    monkeypatch.setattr(discovery, "discover", lambda: real("/nonexistent", "/nonexistent"))
    assert main(["devices"]) == 0
    out = capsys.readouterr().out
    assert "gphoto2 cameras: 2" in out and "usb:001,004  Canon EOS 5D Mark III" in out and "usb:002,003  Sony" in out
    assert main(["devices", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["gphoto2"][1] == {"model": "Sony Alpha-A7 III", "port": "usb:002,003"}
    fake_gphoto2.install(monkeypatch, [])
    assert discovery.list_gphoto2() == ([], ["no gphoto2 cameras found (a body must be on, in PTP/tether mode, not mounted)"])
    monkeypatch.setitem(sys.modules, "gphoto2", None)
    assert "pip install gphoto2" in discovery.list_gphoto2()[1][0]


def test_missing_gphoto2_names_the_install_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "gphoto2", None)  # import gphoto2 -> ImportError
    with pytest.raises(DeviceError, match="pip install gphoto2"):
        _cam()


def test_the_real_binding_here():
    """The real libgphoto2: autodetect answers a CameraList, and the errors the fake raises are its own."""
    gp = pytest.importorskip("gphoto2")
    found = gp.Camera.autodetect()
    if found.count():
        pytest.skip("a camera is attached: the hardware test covers it")
    with pytest.raises(DeviceError, match="no tethered camera found"):
        _cam()
    e = gp.GPhoto2Error(gp.GP_ERROR_IO_USB_CLAIM)
    assert e.code == -53 and "claim" in str(e).lower()
    assert fake_gphoto2._make_module([]).GPhoto2Error is gp.GPhoto2Error


@pytest.mark.hardware
def test_real_body_bracket_verified_by_exif():
    """A body on M, JPEG, pointed at a static scene (LIGHTRIG_GPHOTO2_DEVICE picks one)."""
    with drivers.open_camera("gphoto2", device=os.environ.get("LIGHTRIG_GPHOTO2_DEVICE", "")) as cam:
        frames = capture_bracket(cam, BracketPlan((4_000, 16_000, 64_000)))
    assert [f.meta.extra["exposure_source"] for f in frames] == ["exif"] * 3
    assert all(f.meta.extra["verified"] == "metadata" for f in frames)


# ------------------------------------------------------------------------------------------ RAW
def _raw_ratio(a, b) -> float:
    """Median ratio of two linear 16-bit frames where both hold a measurement (not clipped, above the floor)."""
    a, b = a.astype(np.float64), b.astype(np.float64)
    ok = (a > 300) & (b > 300) & (a < 60000) & (b < 60000)
    return float(np.median(b[ok] / a[ok]))


def test_raw_frames_are_downloaded_and_verified_by_their_own_metadata(monkeypatch):
    pytest.importorskip("rawpy")
    from processing.formats.take import ENCODED_KEY

    body = fake_gphoto2.FakeBody(_scene())
    fake_gphoto2.install(monkeypatch, [body])
    with _cam(image_format="raw") as cam:
        frames = capture_bracket(cam, BracketPlan((1_000, 4_000, 16_000)))
        desc = cam.describe()
    assert body.writes[0]["imageformat"] == "RAW"  # the RAW-only choice, not RAW + JPEG
    assert [f.meta.extra["exposure_s"] for f in frames] == ["1/1000", "1/250", "1/60"]  # from each DNG's tags
    for f in frames:
        assert f.image.dtype == np.uint16 and f.image.shape == (24, 32, 3)
        assert f.meta.extra["camera_file"].endswith(".DNG") and f.meta.extra[ENCODED_KEY].suffix == ".DNG"
        assert f.meta.extra["f_number"] == 8.0 and f.meta.extra["iso"] == 100
    # linear frames: their values scale with the exposures the files report (the fake's radiance x t)
    assert abs(_raw_ratio(frames[0].image, frames[1].image) / 4 - 1) < 0.03
    assert abs(_raw_ratio(frames[1].image, frames[2].image) / (250 / 60) - 1) < 0.03
    assert desc["camera"]["response"] == {"model": "linear"} and desc["camera"]["bit_depth"] == 16


def test_a_raw_body_that_ignores_the_shutter_is_caught_by_the_raw_metadata(monkeypatch):
    pytest.importorskip("rawpy")
    body = fake_gphoto2.FakeBody(_scene(), ignore_shutter=True)
    fake_gphoto2.install(monkeypatch, [body])
    with _cam(image_format="raw") as cam, pytest.raises(DeviceError) as exc:
        capture_bracket(cam, BracketPlan((1_000, 4_000)))
    assert "ignores" in _one_line(exc) and "1/60 s" in _one_line(exc)


def test_raw_prefers_the_plain_raw_format(monkeypatch):
    body = fake_gphoto2.FakeBody(_scene(), image_formats=["Large Fine JPEG", "cRAW", "RAW + Large Fine JPEG", "RAW"])
    fake_gphoto2.install(monkeypatch, [body])
    with _cam(image_format="raw"):
        pass
    assert body.writes[0]["imageformat"] == "RAW"


def test_raw_asked_of_a_body_without_a_raw_format_is_refused(monkeypatch):
    fake_gphoto2.install(monkeypatch, [fake_gphoto2.FakeBody(_scene(), image_formats=["Large Fine JPEG",
                                                                                      "RAW + Large Fine JPEG"])])
    with pytest.raises(DeviceError) as exc:
        _cam(image_format="raw").open()
    assert "no RAW-only image format" in _one_line(exc)


def test_a_raw_take_from_a_tethered_body_stores_the_raw_files(monkeypatch, tmp_path):
    pytest.importorskip("rawpy")
    from rig.capture.capture import capture_take

    fake_gphoto2.install(monkeypatch, [fake_gphoto2.FakeBody(_scene())])
    cfg = tmp_path / "raw.toml"
    jpeg = open(_rig(tmp_path)).read()
    cfg.write_text(jpeg.replace('options = {response = {model = "srgb"}, ', 'options = {image_format = "raw", '))
    res = capture_take(tmp_path / "take", str(cfg))
    take = read_take(res.path)
    probe = take.role("probe")
    assert [f.file for f in probe] == ["probe_000.dng", "probe_001.dng", "probe_002.dng"]
    assert take.camera("probe")["response"] == {"model": "linear"}
    assert all("encoded_file" not in f.extra for f in probe)
    imgs = [take.image(f) for f in probe]  # decoded from the stored RAW files
    assert abs(_raw_ratio(imgs[0], imgs[1]) / 4 - 1) < 0.03
