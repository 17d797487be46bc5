"""A faithful fake of the device side of libgphoto2's Python binding, for tests without a body.

Only the camera is faked. ``GPhoto2Error``, the ``GP_*`` constants, ``CameraList`` (what
``Camera.autodetect`` returns), ``PortInfoList`` and ``CameraAbilitiesList`` (host-side driver
tables) are the real binding's, so the driver meets real errors and real lookups. Behaviour as
documented by libgphoto2 and python-gphoto2:

- ``Camera.init()`` on a body another program holds raises ``GP_ERROR_IO_USB_CLAIM`` (-53); with
  no body, ``GP_ERROR_MODEL_NOT_FOUND`` (-105);
- ``get_config()`` returns a fresh widget tree each call; ``get_child_by_name`` of a missing name
  raises ``GP_ERROR_BAD_PARAMETERS``; ``set_value`` on a radio widget stores any string and
  ``set_config`` refuses (``GP_ERROR_BAD_PARAMETERS``) a value that is not one of its choices;
- ``capture(GP_CAPTURE_IMAGE)`` returns a ``CameraFilePath`` (folder, name); ``file_get`` returns a
  ``CameraFile`` whose ``get_data_and_size()`` holds the JPEG, with EXIF (ExposureTime as a
  rational, ISOSpeedRatings, FNumber, Model) written by the body, i.e. by Pillow here;
- choices are display labels: ``true_times`` maps one to the time really exposed and written to
  the EXIF (Canon labels 1/3 s "0.3");
- ``image_formats``: the ``imageformat`` widget's choices; with "RAW" set, a capture writes a DNG
  (the radiance sampled RGGB, black level, clipping, its ExposureTime/ISO/FNumber tags);
- faults: ``ignore_shutter`` (a body not on M: the widget takes the setting, frames keep the old
  one), ``drop_after`` (the body leaves the bus during capture number ``drop_after`` + 1:
  ``GP_ERROR_IO``, then ``GP_ERROR_IO_USB_FIND`` for every later call), ``claimed``.

Install with ``install(monkeypatch, [FakeBody(radiance), ...])``.
"""
from __future__ import annotations

import copy
import io
import sys
import types
from fractions import Fraction

import gphoto2 as _gp
import numpy as np
from fake_cv2 import srgb_encode
from PIL import Image, TiffImagePlugin

CANON_SHUTTER = ["bulb", "30", "15", "8", "4", "2", "1", "0.5", "1/4", "1/8", "1/15", "1/30", "1/60", "1/125",
                 "1/250", "1/500", "1/1000", "1/2000", "1/4000"]
CANON_ISO = ["Auto", "100", "200", "400", "800", "1600", "3200"]
CANON_APERTURE = ["4", "5.6", "8", "11", "16"]
CANON_FORMATS = ["Large Fine JPEG", "Large Normal JPEG", "RAW + Large Fine JPEG", "RAW"]
RAW_BLACK, RAW_WHITE = 2048, 15000  # raw units of the fake body's 14-bit sensor


def _err(code: int):
    return _gp.GPhoto2Error(code)


class Widget:
    """A config widget as python-gphoto2 exposes ``CameraWidget`` (the methods the driver may call)."""

    def __init__(self, name, label, kind, value=None, choices=(), readonly=False, children=()):
        self._name, self._label, self._type, self._value = name, label, kind, value
        self._choices, self._readonly = list(choices), bool(readonly)
        self._children, self._changed = list(children), False

    def get_name(self):
        return self._name

    def get_label(self):
        return self._label

    def get_type(self):
        return self._type

    def get_readonly(self):
        return int(self._readonly)

    def get_value(self):
        return self._value

    def set_value(self, value):
        if self._type in (_gp.GP_WIDGET_WINDOW, _gp.GP_WIDGET_SECTION):
            raise _err(_gp.GP_ERROR_BAD_PARAMETERS)
        self._value, self._changed = value, True

    def changed(self):
        return int(self._changed)

    def count_choices(self):
        return len(self._choices)

    def get_choice(self, i):
        if not 0 <= i < len(self._choices):
            raise _err(_gp.GP_ERROR_BAD_PARAMETERS)
        return self._choices[i]

    def get_choices(self):
        yield from self._choices

    def count_children(self):
        return len(self._children)

    def get_children(self):
        yield from self._children

    def get_child_by_name(self, name):
        for c in self._children:
            if c._name == name:
                return c
            try:
                return c.get_child_by_name(name)
            except _gp.GPhoto2Error:
                continue
        raise _err(_gp.GP_ERROR_BAD_PARAMETERS)


class FakeBody:
    """One tethered camera: its scene, its widgets and what happened to it."""

    def __init__(self, radiance, model="Canon EOS 5D Mark III", port="usb:001,004", serial="0123456789",
                 shutter=CANON_SHUTTER, iso=CANON_ISO, aperture=CANON_APERTURE, shutter_value="1/60",
                 iso_value="100", aperture_value="8", ignore_shutter=False, drop_after=None, claimed=False,
                 imagesize=True, shutter_readonly=False, aeb=True, true_times=None, seed=0,
                 image_formats=CANON_FORMATS):
        self.radiance = np.asarray(radiance, np.float64)
        self.model, self.port, self.serial = model, port, serial
        self.ignore_shutter, self.drop_after, self.claimed = ignore_shutter, drop_after, claimed
        self.true_times = dict(true_times or {})  # a label -> the time the body really exposes and writes to EXIF
        self.rng = np.random.default_rng(seed)
        h, w = self.radiance.shape[:2]
        radio = _gp.GP_WIDGET_RADIO
        capture = [Widget("capturetarget", "Capture Target", radio, "Internal RAM", ["Internal RAM", "Memory card"])]
        if shutter is not None:
            capture.append(Widget("shutterspeed", "Shutter Speed", radio, shutter_value, shutter, shutter_readonly))
        if aperture is not None:
            capture.append(Widget("aperture", "Aperture", radio, aperture_value, aperture))
        if aeb:
            capture.append(Widget("aeb", "Auto Exposure Bracketing", radio, "off", ["off", "+/- 1/3", "+/- 1"]))
        image = [Widget("iso", "ISO Speed", radio, iso_value, iso)] if iso is not None else []
        if imagesize:
            image.append(Widget("imagesize", "Image Size", radio, f"{w}x{h}", [f"{w}x{h}"]))
        if image_formats is not None:
            image.append(Widget("imageformat", "Image Format", radio, image_formats[0], image_formats))
        status = [Widget("serialnumber", "Serial Number", _gp.GP_WIDGET_TEXT, serial, readonly=True),
                  Widget("cameramodel", "Camera Model", _gp.GP_WIDGET_TEXT, model, readonly=True)]
        sec = _gp.GP_WIDGET_SECTION
        self.config = Widget("main", "Camera and Driver Configuration", _gp.GP_WIDGET_WINDOW, children=[
            Widget("status", "Camera Status Information", sec, children=status),
            Widget("imgsettings", "Image Settings", sec, children=image),
            Widget("capturesettings", "Capture Settings", sec, children=capture)])
        self.exposed = self._setting("shutterspeed")  # what the sensor really does
        self.card: dict[tuple[str, str], bytes] = {}
        self.captures = 0
        self.gone = False
        self.opened = 0
        self.deleted: list[str] = []
        self.writes: list[dict] = []

    def _setting(self, name):
        try:
            return self.config.get_child_by_name(name).get_value()
        except _gp.GPhoto2Error:
            return None

    def apply(self, tree: Widget) -> None:
        """``set_config``: write every changed widget, refusing values outside its choices."""
        wrote = {}
        for w in _walk(tree):
            if not w.changed():
                continue
            mine = self.config.get_child_by_name(w.get_name())
            if mine.get_readonly() or (mine._choices and w.get_value() not in mine._choices):
                raise _err(_gp.GP_ERROR_BAD_PARAMETERS)
            wrote[w.get_name()] = w.get_value()
        for k, v in wrote.items():
            self.config.get_child_by_name(k)._value = v
        if "shutterspeed" in wrote and not self.ignore_shutter:
            self.exposed = wrote["shutterspeed"]
        self.writes.append(wrote)

    def shoot(self) -> tuple[str, str]:
        if self.drop_after is not None and self.captures >= self.drop_after:
            self.gone = True
            raise _err(_gp.GP_ERROR_IO)
        t = self.true_times.get(self.exposed) or Fraction(self.exposed)
        iso = int(self._setting("iso") or 100)
        n = float(self._setting("aperture") or 8)
        lin = self.radiance * float(t) * iso / 100.0 * (8.0 / n) ** 2
        lin = lin + self.rng.normal(0, 0.002, lin.shape) * np.sqrt(np.clip(lin, 0, 1) + 1e-4)
        if self._setting("imageformat") == "RAW":
            return self._store(self._dng(lin, t, iso, n), "DNG")
        img = Image.fromarray(np.round(np.clip(srgb_encode(np.clip(lin, 0, 1)), 0, 1) * 255).astype(np.uint8))
        exif = Image.Exif()
        exif[0x0110] = self.model
        ifd = exif.get_ifd(0x8769)
        ifd[0x829A] = TiffImagePlugin.IFDRational(t.numerator, t.denominator)
        ifd[0x8827] = iso
        ifd[0x829D] = TiffImagePlugin.IFDRational(int(round(n * 10)), 10)
        buf = io.BytesIO()
        img.save(buf, "JPEG", quality=98, exif=exif)
        return self._store(buf.getvalue(), "JPG")

    def _store(self, data: bytes, ext: str) -> tuple[str, str]:
        self.captures += 1
        key = ("/store_00020001/DCIM/100CANON", f"IMG_{self.captures:04d}.{ext}")
        self.card[key] = data
        return key

    def _dng(self, lin, t: Fraction, iso: int, n: float) -> bytes:
        """The RAW file: the linear values sampled RGGB, black level added, clipped at white, as a DNG
        whose tags (ExposureTime, ISO, FNumber) the body writes."""
        from sim.dng import dng_bytes

        h, w = lin.shape[:2]
        col = np.ones((h, w), int)
        col[0::2, 0::2], col[1::2, 1::2] = 0, 2
        site = np.take_along_axis(lin, col[..., None], -1)[..., 0]
        dn = np.clip(np.rint(RAW_BLACK + np.clip(site, 0, 1) * (RAW_WHITE - RAW_BLACK)), 0, RAW_WHITE)
        return dng_bytes(dn.astype(np.uint16), RAW_BLACK, RAW_WHITE, t, iso=iso, model=self.model,
                         f_number=Fraction(n).limit_denominator(100))


def _walk(w: Widget):
    yield w
    for c in w._children:
        yield from _walk(c)


class CameraFilePath:
    def __init__(self, folder, name):
        self.folder, self.name = folder, name


class CameraFile:
    def __init__(self, data: bytes):
        self._data = data

    def get_data_and_size(self):
        return memoryview(self._data)


def _make_module(bodies: list[FakeBody]) -> types.ModuleType:
    mod = types.ModuleType("gphoto2")
    for k in dir(_gp):
        if k.startswith("GP_"):
            setattr(mod, k, getattr(_gp, k))
    for k in ("GPhoto2Error", "CameraList", "PortInfoList", "CameraAbilitiesList", "__version__"):
        setattr(mod, k, getattr(_gp, k))

    class Camera:
        @staticmethod
        def autodetect(context=None):
            found = _gp.CameraList()
            for b in bodies:
                if not b.gone:
                    found.append(b.model, b.port)
            return found

        def __init__(self):
            self._port = self._model = None
            self._body = None

        def set_port_info(self, info):
            self._port = info.get_path()

        def set_abilities(self, abilities):
            self._model = abilities.model

        def init(self, context=None):
            live = [b for b in bodies if not b.gone]
            hits = [b for b in live if self._port in (None, b.port) and self._model in (None, b.model)]
            if not hits:
                raise _err(_gp.GP_ERROR_MODEL_NOT_FOUND)
            if hits[0].claimed:
                raise _err(_gp.GP_ERROR_IO_USB_CLAIM)
            self._body = hits[0]
            self._body.opened += 1

        def _live(self) -> FakeBody:
            if self._body is None:
                raise _err(_gp.GP_ERROR_MODEL_NOT_FOUND)
            if self._body.gone:
                raise _err(_gp.GP_ERROR_IO_USB_FIND)
            return self._body

        def get_config(self, context=None):
            return copy.deepcopy(self._live().config)

        def set_config(self, window, context=None):
            self._live().apply(window)

        def capture(self, kind, context=None):
            if kind != _gp.GP_CAPTURE_IMAGE:
                raise _err(_gp.GP_ERROR_NOT_SUPPORTED)
            return CameraFilePath(*self._live().shoot())

        def file_get(self, folder, name, kind, context=None):
            b = self._live()
            if (folder, name) not in b.card:
                raise _err(_gp.GP_ERROR_FILE_NOT_FOUND)
            return CameraFile(b.card[(folder, name)])

        def file_delete(self, folder, name, context=None):
            b = self._live()
            if b.card.pop((folder, name), None) is None:
                raise _err(_gp.GP_ERROR_FILE_NOT_FOUND)
            b.deleted.append(name)

        def exit(self, context=None):
            self._body = None

    mod.Camera = Camera
    return mod


def install(monkeypatch, bodies) -> types.ModuleType:
    """Put the fake gphoto2 (these bodies, maybe none) into sys.modules; returns it."""
    mod = _make_module(list(bodies))
    monkeypatch.setitem(sys.modules, "gphoto2", mod)
    return mod
