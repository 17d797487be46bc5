"""Camera backends behind one protocol (``drivers.base.Camera``), registered by name, imported lazily.

    with drivers.open_camera("sim", role="probe") as cam: ...

Registered: "sim" and "playback" (drivers.sim), "v4l2" (UVC through OpenCV, drivers.v4l2) and
"depthai" (Luxonis OAK, drivers.depthai_camera) and "gphoto2" (tethered stills cameras through
libgphoto2, drivers.gphoto2_camera). To add one:
``register_backend("name", "module:Class", pip="package")`` or a line in ``_BACKENDS`` below.
Importing this package imports no backend; ``drivers.discovery`` lists attached devices.
"""
from __future__ import annotations

import importlib

from processing.errors import DeviceError

# name -> ("module:Class", pip package that module needs)
_BACKENDS: dict[str, tuple[str, str | None]] = {
    "sim": ("drivers.sim:SimCamera", None),
    "playback": ("drivers.sim:PlaybackCamera", None),
    "v4l2": ("drivers.v4l2:V4L2Camera", "opencv-contrib-python-headless"),
    "depthai": ("drivers.depthai_camera:DepthAICamera", "depthai"),
    "gphoto2": ("drivers.gphoto2_camera:GPhoto2Camera", "gphoto2"),
}


def register_backend(name: str, target: str, pip: str | None = None) -> None:
    """Register (or replace) a backend: ``target`` is "module:Class"; ``pip`` the package it needs."""
    if ":" not in target:
        raise ValueError(f"backend target must be 'module:Class', got {target!r}")
    _BACKENDS[name] = (target, pip)


def available_backends() -> list[str]:
    """Registered backend names (registered, not necessarily importable here)."""
    return sorted(_BACKENDS)


def backend_class(name: str) -> type:
    """Import and return a backend's class; DeviceError (one line) if unknown or not installed."""
    if name not in _BACKENDS:
        raise DeviceError(f"unknown camera backend {name!r} (known: {', '.join(available_backends())})")
    target, pip = _BACKENDS[name]
    module, cls = target.split(":", 1)
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        missing = getattr(exc, "name", None) or "a dependency"
        hint = f"pip install {pip}" if pip else f"pip install {missing}"
        raise DeviceError(f"camera backend {name!r} cannot load ({missing} is not installed): {hint}") from None
    try:
        return getattr(mod, cls)
    except AttributeError:
        raise DeviceError(f"camera backend {name!r}: {module} has no class {cls}") from None


def backend_options(name: str) -> list[str]:
    """The keyword options backend ``name`` accepts (its constructor's parameters)."""
    import inspect

    params = inspect.signature(backend_class(name).__init__).parameters
    return [p for p in params if p != "self" and params[p].kind in (params[p].POSITIONAL_OR_KEYWORD, params[p].KEYWORD_ONLY)]


def open_camera(name: str, **options):
    """Construct backend ``name`` with ``options`` and open it; use the result as a context manager.

    An option the backend does not take is refused by name (DeviceError, one line).
    """
    known = backend_options(name)
    for k in options:
        if k not in known:
            raise DeviceError(f"camera backend {name!r} has no option {k!r} (known: {', '.join(known)})")
    cam = backend_class(name)(**options)
    cam.open()
    return cam


# The protocol's types, imported on first use (``drivers.Camera``, ``drivers.Capabilities``, ...).
_TYPES = {"Camera": "drivers.base", "Capabilities": "drivers.base", "quantise_exposure": "drivers.base",
          "check_exposure": "drivers.base", "discover": "drivers.discovery"}


def __getattr__(name: str):
    if name in _TYPES:
        value = getattr(importlib.import_module(_TYPES[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'drivers' has no attribute {name!r}")


__all__ = ["available_backends", "backend_class", "backend_options", "open_camera", "register_backend", *_TYPES]
