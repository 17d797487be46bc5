"""Headless OpenGL context creation, in one place (EGL standalone; Mesa llvmpipe works)."""
from __future__ import annotations

import logging
import threading

from processing.errors import LightrigError

log = logging.getLogger(__name__)

_lock = threading.Lock()
_ctx = None
GL_REQUIRED = 410


class RenderContextError(LightrigError):
    """No usable OpenGL context could be created."""


def get_context():
    """Return the process-wide headless moderngl context, creating it on first use."""
    global _ctx
    with _lock:
        if _ctx is not None:
            return _ctx
        try:
            import moderngl
        except ImportError as exc:
            raise RenderContextError(f"cannot create a GL context: moderngl is not importable ({exc})") from None
        errors = []
        for backend in ("egl", None):
            try:
                kw = {"standalone": True, "require": GL_REQUIRED}
                if backend:
                    kw["backend"] = backend
                ctx = moderngl.create_context(**kw)
                break
            except Exception as exc:  # moderngl/glcontext raise plain Exception types
                msg = str(exc).strip().splitlines()
                errors.append(f"{backend or 'default'}: {msg[0] if msg else type(exc).__name__}")
        else:
            raise RenderContextError("cannot create a headless GL context (" + "; ".join(errors) + ")")
        log.info("GL context: %s, %s", ctx.info.get("GL_RENDERER"), ctx.info.get("GL_VERSION"))
        _ctx = ctx
        return ctx
