"""Tethered stills cameras (DSLR, mirrorless) through libgphoto2's Python binding (``gphoto2``).

The body is found with ``gp.Camera.autodetect()`` (model name and port such as ``usb:001,004``)
and opened with ``set_port_info`` / ``set_abilities`` / ``init``. Settings are config widgets
(``camera.get_config()``, ``get_child_by_name``): ``shutterspeed``, ``iso``, ``aperture`` (Canon) or
``f-number`` (Nikon), ``capturetarget``. A widget's choices are the body's quantisation: a
requested exposure goes to the choice nearest in stops (``"1/250"``, ``"0.5"``, ``"30"``; ``bulb``
and ``auto`` are never chosen), and ``set_config`` writes it. Each frame is one
``camera.capture(GP_CAPTURE_IMAGE)``, downloaded with ``file_get(..., GP_FILE_TYPE_NORMAL)`` and
deleted from the body. The exposure a frame reports is its own EXIF ``ExposureTime`` (with
``ISOSpeedRatings`` and ``FNumber``), never the setting: a body whose mode dial is not on M
accepts a shutter setting and then ignores it, and only the file shows that.

Frames are JPEG by default (the body's image format must be JPEG). With ``image_format="raw"``
the body's ``imageformat`` (Canon) or ``imagequality`` (Nikon, Sony) widget is set to its RAW-only
choice, each downloaded file must be a RAW file (DNG, CR2, CR3, NEF, ARW), its exposure is verified
from the RAW's own metadata (``processing.formats.exif``: the TIFF IFDs' exact ExposureTime, else
LibRaw's), and the frame's pixels are the file developed to linear 16-bit RGB
(``processing.formats.raw_frames``); the file itself rides with the frame
(``processing.formats.take.EncodedFile``) and is what the take stores. Gain is
ISO / ``iso_base``. The bracket steps the shutter (the body's AEB is not used: its frames and
their order are the body's own choice).
"""
from __future__ import annotations

import importlib
import io
import logging
import math
import time
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from drivers.base import Camera, Capabilities, check_exposure
from drivers.v4l2 import camera_entry
from processing.errors import DeviceError
from processing.formats.take import ENCODED_KEY, EncodedFile, Frame, FrameMetadata

log = logging.getLogger(__name__)

INSTALL = "pip install gphoto2"
_ROLES = ("probe", "scene")
_SHUTTER_WIDGETS = ("shutterspeed", "shutterspeed2")
_APERTURE_WIDGETS = ("aperture", "f-number")
_FORMAT_WIDGETS = ("imageformat", "imagequality")
IMAGE_FORMATS = ("jpeg", "raw")
# EXIF tags (CIPA DC-008): the Exif IFD pointer and the exposure fields inside it
_EXIF_IFD, _EXPOSURE_TIME, _F_NUMBER, _ISO = 0x8769, 0x829A, 0x829D, 0x8827
# libgphoto2 error codes that mean the body is gone (gphoto2-port-result.h)
_GONE = {-7: "I/O error", -52: "USB device not found", -53: "USB device cannot be claimed", -10: "timeout"}


def _import_gp():
    try:
        return importlib.import_module("gphoto2")
    except ImportError:
        raise DeviceError(f"gphoto2 backend needs libgphoto2's Python binding: {INSTALL}") from None


def _pil_image():
    try:
        from PIL import Image
    except ImportError:
        raise DeviceError("gphoto2 backend reads each frame's EXIF with Pillow: pip install Pillow") from None
    return Image


def _why(exc: BaseException) -> str:
    s = str(exc).strip()
    return s.splitlines()[0] if s else type(exc).__name__


def parse_shutter(choice: str) -> Fraction | None:
    """A shutter widget choice in seconds ("1/250", "0.5", "30", '2"', "1/4000s"); None for
    choices that are not a time (bulb, time, auto, "x 1/200" flash sync)."""
    s = str(choice).strip().lower().rstrip('s"').strip()
    try:
        t = Fraction(s)
    except (ValueError, ZeroDivisionError):
        return None
    return t if t > 0 else None


def parse_number(choice: str) -> float | None:
    """An ISO or f-number choice as a number ("200", "f/5.6", "5.6"); None for "Auto" and the like."""
    s = str(choice).strip().lower()
    s = s[2:] if s.startswith("f/") else s
    try:
        v = float(s)
    except ValueError:
        return None
    return v if math.isfinite(v) and v > 0 else None


def _us(t: Fraction | float) -> int:
    return int(round(float(t) * 1e6))


def _nearest(choices: dict[str, float], value: float) -> str:
    """The choice nearest ``value`` in stops (log2), ties to the shorter one."""
    return min(choices, key=lambda c: (abs(math.log2(choices[c] / value)), choices[c]))


@dataclass(frozen=True)
class ShutterCapabilities(Capabilities):
    """Capabilities of a body whose shutter is a list of choices (microseconds, shortest first):
    a frame counts as a request when its EXIF exposure is the choice the request maps to."""

    shutter_choices_us: tuple[int, ...] = ()
    # choices are labels rounded for display (Canon's "0.3" is 1/3 s in the EXIF): half a third of
    # a stop accepts the rounding and still tells neighbouring third-stop speeds apart
    choice_tolerance_ev: float = 1 / 6

    def choice_for(self, requested_us: int) -> int:
        return min(self.shutter_choices_us, key=lambda c: (abs(math.log2(c / max(1, int(requested_us)))), c))

    def is_choice(self, choice_us: int, reported_us: int) -> bool:
        """True when a frame's EXIF exposure is the shutter choice ``choice_us`` (to display rounding)."""
        return reported_us > 0 and abs(math.log2(int(reported_us) / choice_us)) <= self.choice_tolerance_ev + 1e-9

    def exposure_matches(self, requested_us: int, reported_us: int) -> bool:
        return self.is_choice(self.choice_for(requested_us), reported_us)


def read_exif(data: bytes) -> dict:
    """ExposureTime (exact ``Fraction`` seconds), ISO and FNumber of a JPEG/TIFF file's EXIF, with Pillow.

    Raises DeviceError when the file cannot be read or has no ExposureTime.
    """
    Image = _pil_image()
    try:
        with Image.open(io.BytesIO(data)) as im:
            exif = im.getexif()
    except Exception as exc:  # Pillow raises several types for unreadable data
        raise DeviceError(f"gphoto2: the downloaded frame is not an image Pillow reads ({_why(exc)}): "
                          "set the body's image format to JPEG") from None
    ifd = exif.get_ifd(_EXIF_IFD)
    t = ifd.get(_EXPOSURE_TIME)
    if t is None:
        raise DeviceError("gphoto2: the downloaded frame has no EXIF ExposureTime, so its exposure cannot be verified")
    out = {"exposure_s": _fraction(t)}
    iso = ifd.get(_ISO)
    if isinstance(iso, (tuple, list)):
        iso = iso[0] if iso else None
    if iso is not None:
        out["iso"] = int(iso)
    if ifd.get(_F_NUMBER) is not None:
        out["f_number"] = float(ifd[_F_NUMBER])
    return out


def _fraction(v) -> Fraction:
    num, den = getattr(v, "numerator", None), getattr(v, "denominator", None)
    if isinstance(num, int) and isinstance(den, int) and den:
        return Fraction(num, den)
    return Fraction(float(v)).limit_denominator(1_000_000)


@dataclass
class Body:
    """A tethered camera as autodetect reports it (serial only once opened)."""

    model: str
    port: str
    serial: str | None = None


def autodetect(gp) -> list[Body]:
    """The bodies libgphoto2 sees (model, port); reads USB descriptors only, claims nothing."""
    try:
        found = gp.Camera.autodetect()
    except gp.GPhoto2Error as exc:
        raise DeviceError(f"gphoto2: camera search failed: {_why(exc)}") from None
    return [Body(str(found.get_name(i)), str(found.get_value(i))) for i in range(found.count())]


def _detail(exc) -> str:
    code = getattr(exc, "code", None)
    return f"{_why(exc)}" + (f", {_GONE[code]}" if code in _GONE and _GONE[code].lower() not in _why(exc).lower() else "")


class GPhoto2Camera(Camera):
    """A tethered stills camera behind the lightrig camera protocol.

    Parameters
    ----------
    role : "probe" or "scene".
    device : which body: its port ("usb:001,004"), model ("Canon EOS 5D Mark III") or serial
        number; "" = the only one attached.
    aperture : f-number to set (e.g. 8), None = leave the body's. Every frame's EXIF FNumber must
        then agree.
    iso_base : the ISO that counts as gain 1.
    capture_target : a ``capturetarget`` choice to set ("Memory card", "Internal RAM"), None = leave.
    keep_on_camera : leave each frame on the card after download (default: delete it).
    image_format : "jpeg" (default) or "raw" (the body set to its RAW-only image format).
    mismatch_retries : captures repeated (with the setting written again) when a frame's EXIF
        shows another exposure than the setting, before the body is refused.
    width, height : frame size in pixels when known; otherwise one frame is taken at open to learn it.
    response, intrinsics, radiance_per_unit, probe, probe_to_world, camera_to_world : manifest
        entries this camera supplies.
    """

    def __init__(self, role: str = "probe", device: str = "", aperture: float | None = None, iso_base: int = 100,
                 capture_target: str | None = None, keep_on_camera: bool = False, mismatch_retries: int = 1,
                 width: int | None = None, height: int | None = None, response=None, intrinsics=None,
                 radiance_per_unit: float | None = None, probe: dict | None = None, probe_to_world=None,
                 camera_to_world=None, image_format: str = "jpeg"):
        if role not in _ROLES:
            raise DeviceError(f"unknown camera role {role!r} (known: {', '.join(_ROLES)})")
        if not (isinstance(iso_base, int) and iso_base > 0):
            raise DeviceError("gphoto2: iso_base must be a positive integer")
        if aperture is not None and not (isinstance(aperture, (int, float)) and aperture > 0):
            raise DeviceError(f"gphoto2: aperture must be a positive f-number, got {aperture!r}")
        if image_format not in IMAGE_FORMATS:
            raise DeviceError(f"gphoto2: image_format must be one of {', '.join(IMAGE_FORMATS)}, got {image_format!r}")
        self.raw = image_format == "raw"
        self.role, self.device, self.aperture, self.iso_base = role, str(device or ""), aperture, iso_base
        self.capture_target, self.keep_on_camera = capture_target, bool(keep_on_camera)
        self.mismatch_retries = int(mismatch_retries)
        self.width, self.height = width, height
        self.response, self.intrinsics, self.radiance_per_unit = response, intrinsics, radiance_per_unit
        self.probe, self.probe_to_world, self.camera_to_world = probe, probe_to_world, camera_to_world
        self._gp = self._cam = None
        self._caps: ShutterCapabilities | None = None
        self._body: Body | None = None
        self._shutter: dict[str, Fraction] = {}
        self._iso: dict[str, float] = {}
        self._widget_names: dict[str, str] = {}
        self._setting: tuple[str, str | None] | None = None  # (shutter choice, iso choice) last written
        self._f_number: float | None = None
        self._limits: list[str] = []
        self._seq = 0

    # ------------------------------------------------------------------ opening
    def _name(self) -> str:
        b = self._body
        return f"gphoto2 {b.model} ({b.port})" if b else "gphoto2"

    def _call(self, what: str, fn, *args):
        """A libgphoto2 call; its error becomes one line naming the body and what was being done."""
        try:
            return fn(*args)
        except self._gp.GPhoto2Error as exc:
            gone = getattr(exc, "code", None) in _GONE
            hint = ": check the cable and that the camera is on and not asleep" if gone else ""
            raise DeviceError(f"{self._name()}: {what} failed ({_detail(exc)}){hint}") from None

    def _init_body(self, gp, body: Body):
        cam = gp.Camera()
        ports = gp.PortInfoList()
        ports.load()
        abilities = gp.CameraAbilitiesList()
        abilities.load()
        try:
            cam.set_port_info(ports[ports.lookup_path(body.port)])
            cam.set_abilities(abilities[abilities.lookup_model(body.model)])
            cam.init()
        except gp.GPhoto2Error as exc:
            busy = " (another program, e.g. a desktop photo importer, holds it)" if exc.code == -53 else ""
            raise DeviceError(f"gphoto2: cannot open {body.model} on {body.port}: {_detail(exc)}{busy}") from None
        return cam

    def _serial(self, cam) -> str | None:
        try:
            return str(cam.get_config().get_child_by_name("serialnumber").get_value()) or None
        except self._gp.GPhoto2Error:
            return None

    def _pick(self, gp) -> tuple[Body, object]:
        bodies = autodetect(gp)
        if not bodies:
            raise DeviceError("gphoto2: no tethered camera found (check the USB cable, that the body is on and in "
                              "PTP/tether mode, and `lightrig devices`)")
        want = self.device
        hits = [b for b in bodies if want in ("", b.port, b.model)]
        if want == "" and len(bodies) > 1:
            raise DeviceError("gphoto2: several cameras attached (" + ", ".join(f"{b.model} on {b.port}" for b in bodies)
                              + "): name one with device = PORT, MODEL or SERIAL")
        if len(hits) > 1:
            raise DeviceError(f"gphoto2: several {want} attached ({', '.join(b.port for b in hits)}): name one by port")
        if hits:
            cam = self._init_body(gp, hits[0])
            hits[0].serial = self._serial(cam)
            return hits[0], cam
        for b in bodies:  # by serial: each body has to be opened to read it
            cam = self._init_body(gp, b)
            b.serial = self._serial(cam)
            if b.serial == want:
                return b, cam
            cam.exit()
        known = ", ".join(f"{b.model} on {b.port}" + (f" serial {b.serial}" if b.serial else "") for b in bodies)
        raise DeviceError(f"gphoto2: no camera {want!r} (found: {known})")

    def open(self) -> None:
        if self._cam is not None:
            return
        gp = self._gp = _import_gp()
        self._limits, self._setting, self._f_number, self._iso = [], None, None, {}
        self._body, self._cam = self._pick(gp)
        try:
            self._configure()
        except BaseException:
            self._release()
            raise
        log.info("%s: opened, %d shutter speeds %s..%s", self._name(), len(self._shutter),
                 min(self._shutter.values()), max(self._shutter.values()))

    def _widget(self, config, names):
        for n in names:
            try:
                return n, config.get_child_by_name(n)
            except self._gp.GPhoto2Error:
                continue
        return None, None

    def _configure(self) -> None:
        config = self._call("reading the configuration", self._cam.get_config)
        name, w = self._widget(config, _SHUTTER_WIDGETS)
        if w is None:
            raise DeviceError(f"{self._name()}: the body has no shutter speed control (no 'shutterspeed' widget), "
                              "so it cannot bracket")
        choices = [str(c) for c in w.get_choices()]
        self._shutter = {c: t for c in choices if (t := parse_shutter(c)) is not None}
        if not self._shutter:
            raise DeviceError(f"{self._name()}: the shutter speed offers only {', '.join(choices) or 'nothing'}: "
                              "set the mode dial to M (manual)")
        if w.get_readonly():
            raise DeviceError(f"{self._name()}: the shutter speed is read-only: set the mode dial to M (manual)")
        self._widget_names["shutter"] = name
        if any(parse_shutter(c) is None and "bulb" in c.lower() for c in choices):
            self._limits.append("bulb exposures are not used: the longest is the longest timed shutter speed")
        iso_name, iw = self._widget(config, ("iso",))
        if iw is not None and not iw.get_readonly():
            self._iso = {c: v for c in map(str, iw.get_choices()) if (v := parse_number(c)) is not None}
        if self._iso:
            self._widget_names["iso"] = iso_name
        else:
            self._limits.append("no ISO control: gain stays at the body's ISO")
        _, aeb = self._widget(config, ("aeb", "autoexposurebracketing"))
        if aeb is not None:
            self._limits.append("the body's AEB is not used: brackets step the shutter")
        changed = self._set_aperture(config) | self._set_target(config) | self._set_format(config)
        if changed:
            self._call("writing the configuration", self._cam.set_config, config)
        us = sorted(_us(t) for t in self._shutter.values())
        gains = [v / self.iso_base for v in self._iso.values()] or [1.0]
        w_, h_ = self._frame_size(config)
        self._caps = ShutterCapabilities(us[0], us[-1], 1, min(gains), max(gains), w_, h_, 16 if self.raw else 8, True,
                                         gain_tolerance_rel=0.02, shutter_choices_us=tuple(us))

    def _set_aperture(self, config) -> bool:
        name, w = self._widget(config, _APERTURE_WIDGETS)
        if self.aperture is None:
            if w is None:
                self._limits.append("no aperture control")
            return False
        if w is None:
            raise DeviceError(f"{self._name()}: aperture f/{self.aperture:g} asked, but the body has no aperture control "
                              "(a manual lens?): leave aperture unset")
        opts = {c: v for c in map(str, w.get_choices()) if (v := parse_number(c)) is not None}
        hit = [c for c, v in opts.items() if abs(v - float(self.aperture)) <= 0.01 * float(self.aperture)]
        if not hit:
            raise DeviceError(f"{self._name()}: aperture f/{self.aperture:g} is not offered (choices: "
                              f"{', '.join(opts) or 'none'})")
        w.set_value(hit[0])
        self._f_number = opts[hit[0]]
        return True

    def _set_target(self, config) -> bool:
        if self.capture_target is None:
            return False
        _, w = self._widget(config, ("capturetarget",))
        if w is None:
            raise DeviceError(f"{self._name()}: the body has no capturetarget setting: leave capture_target unset")
        opts = [str(c) for c in w.get_choices()]
        hit = [c for c in opts if c.lower() == str(self.capture_target).lower()]
        if not hit:
            raise DeviceError(f"{self._name()}: capture_target {self.capture_target!r} is not one of {', '.join(opts)}")
        w.set_value(hit[0])
        return True

    def _set_format(self, config) -> bool:
        """RAW frames asked: the body's RAW-only image format (RAW + JPEG would download two files)."""
        if not self.raw:
            return False
        _, w = self._widget(config, _FORMAT_WIDGETS)
        if w is None:
            raise DeviceError(f"{self._name()}: RAW frames asked, but the body has no image format setting "
                              "(imageformat / imagequality): set it to RAW on the body and leave image_format unset")
        opts = [str(c) for c in w.get_choices()]
        raw = [c for c in opts if ("raw" in c.lower() or "nef" in c.lower()) and "+" not in c and "jpeg" not in c.lower()]
        if not raw:
            raise DeviceError(f"{self._name()}: the body offers no RAW-only image format (choices: {', '.join(opts)})")
        raw.sort(key=lambda c: c.strip().lower() != "raw")  # plain RAW before Canon's lossy cRAW
        if str(w.get_value()) == raw[0]:
            return False
        w.set_value(raw[0])
        return True

    def _frame_size(self, config) -> tuple[int, int]:
        if self.width and self.height:
            return int(self.width), int(self.height)
        _, w = self._widget(config, ("imagesize",))
        if w is not None and not self.raw:  # a RAW file's size is its sensor's, not the JPEG size setting
            try:
                a, b = str(w.get_value()).lower().split("x")
                return int(a), int(b)
            except ValueError:
                pass
        img = self._shoot()[0]  # one frame to learn the size: the body does not say
        return int(img.shape[1]), int(img.shape[0])

    def _release(self) -> None:
        cam, self._cam = self._cam, None
        if cam is not None:
            try:
                cam.exit()
            except Exception as exc:  # the body may already be gone; nothing left to release
                log.debug("%s: exit failed (%s)", self._name(), _why(exc))

    def close(self) -> None:
        self._release()

    @property
    def is_open(self) -> bool:
        return self._cam is not None

    def capabilities(self) -> ShutterCapabilities:
        if self._caps is None:
            raise DeviceError("gphoto2: capabilities are known once the camera is open")
        return self._caps

    # ------------------------------------------------------------------ settings
    def shutter_choice(self, exposure_us: int) -> tuple[str, Fraction]:
        """The body's shutter choice nearest ``exposure_us`` (in stops), and its time in seconds."""
        c = _nearest({k: float(v) for k, v in self._shutter.items()}, exposure_us * 1e-6)
        return c, self._shutter[c]

    def prepare_bracket(self, exposures_us) -> None:
        """Refuse a bracket two of whose exposures land on the same shutter speed."""
        self._require_open()
        picks = [self.shutter_choice(int(e))[0] for e in exposures_us]
        for a, b, ca, cb in zip(exposures_us, exposures_us[1:], picks, picks[1:]):
            if ca == cb:
                raise DeviceError(f"{self._name()}: exposures {a} and {b} us both become shutter speed {ca}: "
                                  "widen the bracket's EV step")

    def set_exposure(self, exposure_us: int, gain: float = 1.0) -> None:
        """Write the nearest shutter speed (and ISO = gain x iso_base) and read them back."""
        self._require_open()
        e, g = check_exposure(self._caps, exposure_us, gain)
        shutter, t = self.shutter_choice(e)
        iso = None
        if self._iso:
            iso = _nearest(self._iso, g * self.iso_base)
        elif abs(g - 1.0) > 1e-6:
            raise DeviceError(f"{self._name()}: gain {g:g} asked, but the body has no ISO control")
        self._write(shutter, iso)
        if _us(t) != e:
            log.info("%s: %d us requested, shutter speed %s (%d us) set", self._name(), e, shutter, _us(t))

    def _write(self, shutter: str, iso: str | None) -> None:
        config = self._call("reading the configuration", self._cam.get_config)
        config.get_child_by_name(self._widget_names["shutter"]).set_value(shutter)
        if iso is not None:
            config.get_child_by_name(self._widget_names["iso"]).set_value(iso)
        self._call(f"setting shutter speed {shutter}", self._cam.set_config, config)
        back = self._call("reading the configuration", self._cam.get_config)
        got = str(back.get_child_by_name(self._widget_names["shutter"]).get_value())
        if got != shutter:
            raise DeviceError(f"{self._name()}: shutter speed {shutter} refused (the body reads {got}): "
                              "set the mode dial to M (manual)")
        self._setting = (shutter, iso)

    # ------------------------------------------------------------------ frames
    def _shoot(self) -> tuple[np.ndarray, dict, str, int]:
        """One exposure: capture, download, delete; (RGB uint8 image, EXIF, file name, host start ns)."""
        gp = self._gp
        t0 = time.monotonic_ns()
        path = self._call("capture", self._cam.capture, gp.GP_CAPTURE_IMAGE)
        f = self._call(f"downloading {path.name}", self._cam.file_get, path.folder, path.name, gp.GP_FILE_TYPE_NORMAL)
        data = bytes(self._call(f"downloading {path.name}", f.get_data_and_size))
        if not self.keep_on_camera:
            try:
                self._cam.file_delete(path.folder, path.name)
            except gp.GPhoto2Error as exc:  # RAM targets have nothing to delete; the frame is already here
                log.debug("%s: %s not deleted (%s)", self._name(), path.name, _why(exc))
        if self.raw:
            return (*_raw_frame(data, str(path.name), self._name()), str(path.name), t0)
        exif = read_exif(data)
        return _decode(data), exif, str(path.name), t0

    def capture(self, timeout_s: float = 2.0) -> Frame:
        """One verified frame; ``timeout_s`` is not applied (a body exposes as long as it was set to).

        A frame whose EXIF exposure is not the shutter speed set is taken again (the setting
        written again) up to ``mismatch_retries`` times; then DeviceError: the body ignores it.
        """
        self._require_open()
        tries = 0
        while True:
            img, exif, name, t0 = self._shoot()
            encoded = exif.pop("encoded", None)
            if self._setting is None or self._exif_agrees(exif):
                break
            tries += 1
            shutter = self._setting[0]
            if tries > self.mismatch_retries:
                raise DeviceError(f"{self._name()}: shutter speed {shutter} set but the frame's EXIF says "
                                  f"{exif['exposure_s']} s ({tries} tries): the body ignores the setting "
                                  "(set the mode dial to M)")
            log.warning("%s: %s shows %s s, not %s: writing the setting again", self._name(), name,
                        exif["exposure_s"], shutter)
            self._write(*self._setting)
        caps = self._caps
        if caps is not None and img.shape[:2] != (caps.height, caps.width):
            raise DeviceError(f"{self._name()}: frame {name} is {img.shape[1]}x{img.shape[0]}, expected "
                              f"{caps.width}x{caps.height}: the image size changed on the body")
        if self._f_number is not None and "f_number" in exif and abs(exif["f_number"] - self._f_number) > 0.02 * self._f_number:
            raise DeviceError(f"{self._name()}: frame {name} was taken at f/{exif['f_number']:g}, not the f/"
                              f"{self._f_number:g} set: the body changes aperture (set the mode dial to M)")
        t = exif["exposure_s"]
        iso = exif.get("iso")
        extra = {"exposure_source": "exif", "exposure_s": f"{t.numerator}/{t.denominator}", "camera_file": name,
                 "timestamp_source": "host_before_capture"}
        if self._setting is not None:
            extra["shutter_setting"] = self._setting[0]
        if iso is not None:
            extra["iso"] = iso
        if "f_number" in exif:
            extra["f_number"] = exif["f_number"]
        if tries:
            extra["exif_retries"] = tries
        if encoded is not None:  # the RAW file, stored in the take as the body wrote it
            extra[ENCODED_KEY] = encoded
        gain = iso / self.iso_base if (iso is not None and self._iso) else 1.0
        seq, self._seq = self._seq, self._seq + 1
        return Frame(img, FrameMetadata(_us(t), float(gain), seq, int(t0), extra))

    def _exif_agrees(self, exif: dict) -> bool:
        return self._caps.is_choice(_us(self._shutter[self._setting[0]]), _us(exif["exposure_s"]))

    def describe(self) -> dict:
        b = self._body
        model = b.model if b else "gphoto2"
        response = {"model": "linear"} if self.raw else self.response  # takes decode RAW to linear 16-bit
        cam = camera_entry("gphoto2", model, 16 if self.raw else 8, response, self.intrinsics, self.radiance_per_unit,
                           self.camera_to_world, self.role)
        if b is not None:
            cam["port"] = b.port
            if b.serial:
                cam["serial"] = b.serial
        if self._f_number is not None:
            cam["f_number"] = self._f_number
        out = {"backend": "gphoto2", "model": model, "id": (b.serial or b.port) if b else self.device, "role": self.role,
               "capabilities": self._caps.to_dict() if self._caps else None, "camera": cam,
               "shutter_speeds": list(self._shutter), "limitations": list(self._limits)}
        if self.role == "probe" and self.probe is not None:
            out["probe"] = dict(self.probe)
        if self.role == "probe" and self.probe_to_world is not None:
            out["probe_to_world"] = [list(map(float, r)) for r in self.probe_to_world]
        return out


def _raw_frame(data: bytes, name: str, who: str) -> tuple[np.ndarray, dict]:
    """A downloaded RAW file: (linear 16-bit RGB, EXIF from its own metadata, with the file as ``encoded``)."""
    from processing.errors import InputError, TakeError
    from processing.formats.exif import read_raw_exposure
    from processing.formats.raw_frames import develop_linear16, is_raw_name

    if not is_raw_name(name):
        raise DeviceError(f"{who}: the body wrote {name}, not a RAW file (DNG, CR2, CR3, NEF, ARW): set its image "
                          "format to RAW")
    try:
        e = read_raw_exposure(data, name)
        img = develop_linear16(data, f"{who}: {name}")
    except (InputError, TakeError) as exc:
        raise DeviceError(f"{who}: {exc}") from None
    if e.exposure_s is None:
        raise DeviceError(f"{who}: {name} has no ExposureTime in its metadata, so its exposure cannot be verified")
    exif: dict = {"exposure_s": e.exposure_s, "encoded": EncodedFile(Path(name).suffix, data)}
    if e.iso is not None:
        exif["iso"] = int(e.iso)
    if e.f_number is not None:
        exif["f_number"] = float(e.f_number)
    return img, exif


def _decode(data: bytes) -> np.ndarray:
    """RGB uint8 (H, W, 3) pixels of a downloaded JPEG/TIFF frame."""
    with _pil_image().open(io.BytesIO(data)) as im:
        if im.mode not in ("RGB", "L"):
            raise DeviceError(f"gphoto2: the frame is {im.mode} {im.format}, not an 8-bit RGB JPEG: set the body's image "
                              "format to JPEG")
        a = np.asarray(im.convert("RGB"))
    return np.ascontiguousarray(a)
