"""The daemon's configuration: the [daemon] and [http] sections of a scene-profile file.

One TOML file holds both what the scene needs (``processing.bake.plan.SceneProfile``: materials,
shadows, outputs, accuracy, change detection) and how the daemon runs (``DaemonConfig``), so an
operator edits one file per set; see docs/daemon.md and config/scene.toml.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

from processing import schema
from processing.bake import plan
from processing.errors import InputError

_DAEMON_TYPES: dict[str, dict[str, type | tuple[type, ...]]] = {
    "daemon": {"poll_s": schema.NUMBER, "settle_s": schema.NUMBER, "max_attempts": int, "retry_initial_s": schema.NUMBER,
               "retry_max_s": schema.NUMBER, "heartbeat_s": schema.NUMBER, "dark_fraction": schema.NUMBER,
               "saturated_fraction": schema.NUMBER, "map_frames": bool},
    "http": {"enabled": bool, "port": int},
}


@dataclass(frozen=True)
class DaemonConfig:
    """How the daemon runs (sections [daemon] and [http] of the profile file).

    poll_s: seconds between scans of IN. settle_s: a take directory without ``manifest.json`` is
    waited for this long (in case it is being written in place) before it is quarantined.
    max_attempts: a take on which the daemon died this many times is quarantined (a poison take
    must not keep killing it). retry_initial_s / retry_max_s: backoff after a failed write (disk
    full). heartbeat_s: status refresh while idle. dark_fraction / saturated_fraction: share of the
    probe's footprint that, dark in the longest exposure / saturated in the shortest, makes a
    bracket all-black / all-white. map_frames: uncompressed TIFF frames are mapped under a read
    lease instead of read (``processing.formats.tiff.map_uncompressed``); false reads them, for IN on a
    network or removable filesystem. http: a JSON/preview endpoint on 127.0.0.1:port when enabled
    (port 0 picks a free port; the one used is in the status).
    """

    poll_s: float = 0.25
    settle_s: float = 2.0
    max_attempts: int = 3
    retry_initial_s: float = 1.0
    retry_max_s: float = 60.0
    heartbeat_s: float = 5.0
    dark_fraction: float = 0.99
    saturated_fraction: float = 0.98
    map_frames: bool = True
    http_enabled: bool = False
    http_port: int = 8765

    @classmethod
    def from_dict(cls, doc: dict, source: str = "daemon config") -> DaemonConfig:
        kw: dict[str, Any] = {}
        for section, values in schema.check_sections(doc, _DAEMON_TYPES, source).items():
            kw.update({("http_" + key) if section == "http" else key: v for key, v in values.items()})
        cfg = cls(**kw)
        for name in ("poll_s", "settle_s", "retry_initial_s", "retry_max_s", "heartbeat_s"):
            v = getattr(cfg, name)
            if not (math.isfinite(v) and v >= 0):
                raise InputError(f"{source}: [daemon] {name} must be a finite number >= 0")
        if cfg.max_attempts < 1:
            raise InputError(f"{source}: [daemon] max_attempts must be >= 1")
        for name in ("dark_fraction", "saturated_fraction"):
            if not 0.0 < getattr(cfg, name) <= 1.0:
                raise InputError(f"{source}: [daemon] {name} must be in (0, 1]")
        if not 0 <= cfg.http_port <= 65535:
            raise InputError(f"{source}: [http] port must be in 0..65535")
        return cfg


def load_config(path: str | os.PathLike | None) -> tuple[plan.SceneProfile, DaemonConfig]:
    """Read a profile file (scene sections and [daemon]/[http]); None gives the defaults."""
    doc: dict = {}
    name = "defaults"
    if path is not None:
        name = str(path)
        doc = schema.read_toml(path, "scene profile")
    known = {**{k: {} for k in plan.SCENE_SECTIONS}, **_DAEMON_TYPES}
    for section in doc:
        if section not in known:
            raise InputError(f"{name}: unknown section [{section}] (known: {', '.join(known)})")
    scene = {k: v for k, v in doc.items() if k in plan.SCENE_SECTIONS}
    daemon = {k: v for k, v in doc.items() if k in _DAEMON_TYPES}
    return plan.SceneProfile.from_dict(scene, name), DaemonConfig.from_dict(daemon, name)
