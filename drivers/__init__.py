"""Camera backends behind one protocol (``drivers.base.Camera``), registered by name, imported lazily.

    with drivers.open_camera("sim", role="probe") as cam: ...

To add a backend: ``register_backend("v4l2", "drivers.v4l2:V4L2Camera", pip="opencv-contrib-python-headless")``
or add a line to ``_BACKENDS`` below. Importing this package imports no backend.
"""
from __future__ import annotations

import importlib

from processing.errors import DeviceError

# name -> ("module:Class", pip package that module needs)
_BACKENDS: dict[str, tuple[str, str | None]] = {
    "sim": ("drivers.sim:SimCamera", None),
    "playback": ("drivers.sim:PlaybackCamera", None),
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


def open_camera(name: str, **options):
    """Construct backend ``name`` with ``options`` and open it; use the result as a context manager."""
    cam = backend_class(name)(**options)
    cam.open()
    return cam


__all__ = ["available_backends", "backend_class", "open_camera", "register_backend"]
