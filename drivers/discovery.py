"""What cameras are attached: V4L2 video nodes, DepthAI devices, gphoto2 (tethered stills) cameras and
USB devices, each best effort.

Every lister returns what it could find plus one-line notes for what it could not (no libusb
backend, no permission, no depthai); none of them raises for a missing facility, and none claims
a USB interface (that would break XLink and uvcvideo).

USB port paths are written as the kernel does, ``BUS-PORT.PORT...`` (e.g. ``1-2.3``): they name
the physical socket, so they give a role-to-port mapping that survives re-plugging and reboots,
unlike ``/dev/videoN`` numbers.
"""
from __future__ import annotations

import logging
import os
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

from processing.errors import DeviceError

log = logging.getLogger(__name__)

LUXONIS_VID = 0x03E7
LUXONIS_BOOTED_PID = 0xF63B
UVC_CLASS = 0x0E
_SPEEDS = {1: "low (1.5 Mb/s)", 2: "full (12 Mb/s)", 3: "high (480 Mb/s, USB 2)", 4: "super (5 Gb/s, USB 3)",
           5: "super+ (10 Gb/s, USB 3.1)"}
_PORT_RE = re.compile(r"^\d+-\d+(\.\d+)*$")


@dataclass
class VideoNode:
    path: str                     # /dev/videoN
    name: str                     # the driver's card name (sysfs)
    index: int | None = None      # N of /dev/videoN
    port_path: str | None = None  # USB port path (e.g. "1-2.3") when the node belongs to a USB device
    interface_class: int | None = None
    vendor_id: int | None = None
    product_id: int | None = None
    capture_index: int | None = None  # sysfs "index": 0 for a device's main capture node


@dataclass
class DepthAIDevice:
    device_id: str
    name: str
    state: str
    protocol: str
    platform: str


@dataclass
class GPhoto2Device:
    model: str  # as libgphoto2 names it ("Canon EOS 5D Mark III")
    port: str   # libgphoto2's port ("usb:001,004": bus, device number), what ``device`` may name


@dataclass
class UsbDevice:
    bus: int
    address: int
    port_path: str | None
    vendor_id: int
    product_id: int
    speed: str
    is_luxonis: bool
    is_uvc: bool
    interface_classes: list[int] = field(default_factory=list)


@dataclass
class Discovery:
    v4l2: list[VideoNode] = field(default_factory=list)
    depthai: list[DepthAIDevice] = field(default_factory=list)
    usb: list[UsbDevice] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    gphoto2: list[GPhoto2Device] = field(default_factory=list)

    def to_json(self) -> dict:
        return {"v4l2": [asdict(v) for v in self.v4l2], "depthai": [asdict(d) for d in self.depthai],
                "gphoto2": [asdict(g) for g in self.gphoto2], "usb": [asdict(u) for u in self.usb],
                "notes": list(self.notes)}


def _read(p: Path) -> str | None:
    try:
        return p.read_text(encoding="utf-8", errors="replace").strip()
    except OSError:
        return None


def _hex(s: str | None) -> int | None:
    try:
        return int(s, 16) if s else None
    except ValueError:
        return None


def _usb_of(sys_dev: Path) -> tuple[str | None, int | None, int | None, int | None]:
    """(port path, interface class, vid, pid) for a sysfs device directory inside a USB tree."""
    try:
        real = sys_dev.resolve()
    except OSError:
        return None, None, None, None
    iface_class = _hex(_read(real / "bInterfaceClass"))
    for d in (real, *real.parents):
        if _PORT_RE.match(d.name):
            return d.name, iface_class, _hex(_read(d / "idVendor")), _hex(_read(d / "idProduct"))
    return None, iface_class, None, None


def list_v4l2(dev_root: str | os.PathLike = "/dev", sys_root: str | os.PathLike = "/sys/class/video4linux"
              ) -> tuple[list[VideoNode], list[str]]:
    """V4L2 video nodes from ``/dev/video*`` with names and USB ports from sysfs."""
    dev_root, sys_root = Path(dev_root), Path(sys_root)
    nodes, notes = [], []
    try:
        paths = sorted(dev_root.glob("video*"), key=lambda p: int(re.sub(r"\D", "", p.name) or 0))
    except OSError as exc:
        return [], [f"cannot list {dev_root}: {exc}"]
    for p in paths:
        m = re.fullmatch(r"video(\d+)", p.name)
        if not m:
            continue
        s = sys_root / p.name
        port, cls, vid, pid = _usb_of(s / "device") if (s / "device").exists() else (None, None, None, None)
        idx = _read(s / "index")
        nodes.append(VideoNode(str(p), _read(s / "name") or "(unknown)", int(m.group(1)), port, cls, vid, pid,
                               int(idx) if idx and idx.isdigit() else None))
    if not nodes:
        notes.append(f"no V4L2 video nodes ({dev_root}/video* not found)")
    return nodes, notes


def resolve_v4l2_device(spec, dev_root: str | os.PathLike = "/dev",
                        sys_root: str | os.PathLike = "/sys/class/video4linux") -> str | int:
    """Turn a device spec into what ``cv2.VideoCapture`` opens: an index, a /dev path, or the main
    capture node of the USB device at a port path ("1-2.3" or "usb:1-2.3")."""
    if isinstance(spec, int) and not isinstance(spec, bool):
        return spec
    s = str(spec or "").strip()
    if s == "":
        return 0
    if s.isdigit():
        return int(s)
    port = s[4:] if s.startswith("usb:") else s
    if _PORT_RE.match(port):
        nodes, _ = list_v4l2(dev_root, sys_root)
        hits = [n for n in nodes if n.port_path == port]
        hits.sort(key=lambda n: (n.capture_index if n.capture_index is not None else 99, n.index or 0))
        if not hits:
            known = ", ".join(sorted({n.port_path for n in nodes if n.port_path})) or "none"
            raise DeviceError(f"no V4L2 video node on USB port {port} (ports with video nodes: {known})")
        return hits[0].path
    return s


def list_depthai() -> tuple[list[DepthAIDevice], list[str]]:
    """DepthAI devices from ``dai.Device.getAllAvailableDevices()`` (imported only here)."""
    # depthai logs its own warnings (e.g. no USB access in a container) to stderr at import; the
    # listing reports that itself, in one line, so keep the library quiet unless asked otherwise.
    os.environ.setdefault("DEPTHAI_LEVEL", "error")
    try:
        import depthai as dai
    except ImportError:
        return [], ["depthai is not installed: pip install depthai"]
    try:
        infos = dai.Device.getAllAvailableDevices()
    except Exception as exc:  # XLink errors are plain RuntimeErrors
        return [], [f"DepthAI device search failed: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"]
    out = []
    for i in infos:
        def s(v):
            return str(getattr(v, "name", v)).split(".")[-1] if v is not None else ""
        out.append(DepthAIDevice(str(i.getDeviceId() if hasattr(i, "getDeviceId") else i.deviceId), str(i.name),
                                 s(getattr(i, "state", None)), s(getattr(i, "protocol", None)),
                                 s(getattr(i, "platform", None))))
    return out, ([] if out else ["no DepthAI devices found"])


def list_gphoto2() -> tuple[list[GPhoto2Device], list[str]]:
    """Tethered stills cameras from ``gp.Camera.autodetect()`` (model and port; imported only here).

    Autodetection reads USB descriptors and claims nothing; a body's serial number needs it opened
    (``lightrig`` opens it when ``device`` names a serial).
    """
    try:
        import gphoto2 as gp
    except ImportError:
        return [], ["gphoto2 is not installed (pip install gphoto2): tethered stills cameras not listed"]
    try:
        found = gp.Camera.autodetect()
    except gp.GPhoto2Error as exc:
        return [], [f"gphoto2 camera search failed: {str(exc).splitlines()[0] if str(exc) else exc.code}"]
    out = [GPhoto2Device(str(found.get_name(i)), str(found.get_value(i))) for i in range(found.count())]
    return out, ([] if out else ["no gphoto2 cameras found (a body must be on, in PTP/tether mode, not mounted)"])


def list_usb(usb_core=None) -> tuple[list[UsbDevice], list[str]]:
    """USB devices through pyusb: vendor/product, speed, port path, Luxonis and UVC flags.

    Reads descriptors only (no interface is claimed). Without a libusb backend or without
    permission it returns a one-line note instead of raising.
    """
    if usb_core is None:
        try:
            import usb.core as usb_core
        except ImportError:
            return [], ["pyusb is not installed (pip install pyusb): USB devices not listed"]
    try:
        devs = list(usb_core.find(find_all=True))
    except usb_core.NoBackendError:
        return [], ["no USB backend (libusb) available here: USB devices not listed "
                    "(install libusb-1.0 and give access to /dev/bus/usb)"]
    except usb_core.USBError as exc:
        return [], [f"USB devices not listed: {exc} (permission to /dev/bus/usb is needed)"]
    out = []
    for d in devs:
        classes: set[int] = set()
        try:
            for cfg in d:
                for intf in cfg:
                    classes.add(int(intf.bInterfaceClass))
        except Exception as exc:  # a device that refuses its configuration descriptor
            log.debug("usb %04x:%04x: no configuration descriptor (%s)", d.idVendor, d.idProduct, exc)
        ports = getattr(d, "port_numbers", None)
        port_path = f"{d.bus}-{'.'.join(str(p) for p in ports)}" if ports else None
        out.append(UsbDevice(int(d.bus), int(d.address), port_path, int(d.idVendor), int(d.idProduct),
                             _SPEEDS.get(getattr(d, "speed", None), "unknown"), int(d.idVendor) == LUXONIS_VID,
                             UVC_CLASS in classes or int(getattr(d, "bDeviceClass", 0)) == UVC_CLASS, sorted(classes)))
    return out, ([] if out else ["no USB devices found"])


def discover(dev_root="/dev", sys_root="/sys/class/video4linux", usb_core=None) -> Discovery:
    """Everything the four listers find, with their notes."""
    d = Discovery()
    d.v4l2, n1 = list_v4l2(dev_root, sys_root)
    d.depthai, n2 = list_depthai()
    d.gphoto2, n4 = list_gphoto2()
    d.usb, n3 = list_usb(usb_core)
    d.notes = n1 + n2 + n4 + n3
    return d
