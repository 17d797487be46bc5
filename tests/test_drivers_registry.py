"""The backend registry: lazy imports, unknown names, missing packages."""
import subprocess
import sys

import pytest

import drivers
from processing.errors import DeviceError


def test_import_is_lazy():
    code = "import sys, drivers; drivers.available_backends(); print('drivers.sim' in sys.modules, 'sim.world' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]


def test_known_and_unknown_backends():
    assert {"sim", "playback"} <= set(drivers.available_backends())
    with pytest.raises(DeviceError) as exc:
        drivers.open_camera("gopro")
    msg = str(exc.value)
    assert "gopro" in msg and "sim" in msg and "playback" in msg and "\n" not in msg


def test_missing_package_names_pip(monkeypatch):
    monkeypatch.setitem(drivers._BACKENDS, "fakecam", ("lightrig_no_such_module_xyz:Cam", "fakecam-sdk"))
    with pytest.raises(DeviceError, match="pip install fakecam-sdk"):
        drivers.open_camera("fakecam")


def test_register_backend(monkeypatch):
    monkeypatch.setattr(drivers, "_BACKENDS", dict(drivers._BACKENDS))
    drivers.register_backend("sim2", "drivers.sim:SimCamera")
    assert drivers.backend_class("sim2").__name__ == "SimCamera"
