"""`lightrig devices` and discovery: USB through a pyusb-shaped fake, DepthAI through the fake, sysfs in tmp."""
import types

import fake_depthai
import numpy as np

from drivers import discovery
from rig.cli.main import main


class _Intf:
    def __init__(self, cls):
        self.bInterfaceClass = cls


class _Dev:
    def __init__(self, vid, pid, bus, addr, ports, speed, classes):
        self.idVendor, self.idProduct, self.bus, self.address = vid, pid, bus, addr
        self.port_numbers, self.speed, self.bDeviceClass = ports, speed, 0xEF
        self._cfg = [[_Intf(c) for c in classes]]

    def __iter__(self):
        return iter(self._cfg)


def _usb_core(devs=None, error=None):
    core = types.SimpleNamespace()

    class NoBackendError(Exception):
        pass

    class USBError(Exception):
        pass

    core.NoBackendError, core.USBError = NoBackendError, USBError

    def find(find_all=False):
        if error == "nobackend":
            raise NoBackendError("No backend available")
        if error == "perm":
            raise USBError("[Errno 13] Access denied (insufficient permissions)")
        return iter(devs or [])

    core.find = find
    return core


def test_usb_listing_flags_luxonis_and_uvc():
    devs = [_Dev(0x03E7, 0xF63B, 2, 5, (1, 3), 4, [0xFF]), _Dev(0x046D, 0x085B, 1, 7, (2,), 3, [0x0E, 0x0E, 0x01])]
    usb, notes = discovery.list_usb(_usb_core(devs))
    assert notes == []
    oak, cam = usb
    assert oak.is_luxonis and not oak.is_uvc and oak.port_path == "2-1.3" and "USB 3" in oak.speed
    assert cam.is_uvc and not cam.is_luxonis and cam.port_path == "1-2" and "USB 2" in cam.speed


def test_missing_backend_or_permission_is_one_note():
    for err, word in (("nobackend", "no USB backend"), ("perm", "permission")):
        usb, notes = discovery.list_usb(_usb_core(error=err))
        assert usb == [] and len(notes) == 1 and word in notes[0] and "\n" not in notes[0]


def test_depthai_listing(monkeypatch):
    fake_depthai.install(monkeypatch, fake_depthai.FakeOAK(np.ones((2, 2, 3))))
    found, notes = discovery.list_depthai()
    assert [(d.device_id, d.name) for d in found] == [("18443010C1F2E41200", "1.3")] and notes == []
    fake_depthai.install(monkeypatch, None)
    assert discovery.list_depthai() == ([], ["no DepthAI devices found"])


def test_devices_command_exits_0_and_lists_what_it_can(monkeypatch, capsys, tmp_path):
    """Here (no /dev/video*, no libusb) and with a fake machine: exit 0 either way."""
    fake_depthai.install(monkeypatch, None)
    assert main(["devices"]) == 0
    out = capsys.readouterr().out
    assert "V4L2 video nodes:" in out and "DepthAI devices: 0" in out and "USB devices:" in out
    dev, v4l = tmp_path / "dev", tmp_path / "v4l"
    dev.mkdir()
    (dev / "video0").write_text("")
    (v4l / "video0").mkdir(parents=True)
    (v4l / "video0" / "name").write_text("HD USB Camera\n")
    real = discovery.discover
    monkeypatch.setattr(discovery, "discover", lambda: real(dev, v4l, _usb_core(error="nobackend")))
    assert main(["devices", "--json"]) == 0
    import json

    d = json.loads(capsys.readouterr().out)
    assert d["v4l2"][0]["path"].endswith("video0") and d["v4l2"][0]["name"] == "HD USB Camera"
    assert any("no USB backend" in n for n in d["notes"])
