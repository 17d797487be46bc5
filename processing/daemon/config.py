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
               "saturated_fraction": schema.NUMBER, "map_frames": bool, "quarantine_copy_mb": int,
               "incomplete_timeout_s": schema.NUMBER, "max_memory_mb": int},
    "http": {"enabled": bool, "address": str, "port": int, "max_connections": int, "timeout_s": schema.NUMBER},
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
    network or removable filesystem. quarantine_copy_mb: how much of a bad take's regular files the
    quarantine copies (the rest is listed). incomplete_timeout_s: how long a take that is still
    arriving (files missing, truncated or changing) is retried before it is quarantined as
    ``incomplete``. max_memory_mb: the memory a take may need (estimated before decoding; 0: half
    the machine's, at most 8192); a take needing more is ``too_large``. http: the operator page
    (``processing.page``) on address:port when enabled (127.0.0.1 by default; port 0 picks a free
    port, the one used is in the status), serving at most ``max_connections`` connections at once
    (event streams at most half of them), each dropped after ``timeout_s`` of silence. Any
    address but loopback needs an access token: ``http_token`` (never read from the file: given on
    the command line), or one generated at start and logged once.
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
    quarantine_copy_mb: int = 256
    incomplete_timeout_s: float = 600.0
    max_memory_mb: int = 0
    http_enabled: bool = False
    http_address: str = "127.0.0.1"
    http_port: int = 8765
    http_max_connections: int = 256
    http_timeout_s: float = 5.0
    http_token: str | None = None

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
        import ipaddress

        try:
            ipaddress.ip_address(cfg.http_address)
        except ValueError:
            raise InputError(f"{source}: [http] address must be an IP address (127.0.0.1, 0.0.0.0, ::1 ...), "
                             f"got {cfg.http_address!r}") from None
        if not (0 <= cfg.quarantine_copy_mb <= 1 << 20 and cfg.max_memory_mb >= 0):
            raise InputError(f"{source}: [daemon] quarantine_copy_mb and max_memory_mb must be >= 0 (megabytes)")
        if not (math.isfinite(cfg.incomplete_timeout_s) and cfg.incomplete_timeout_s >= 0):
            raise InputError(f"{source}: [daemon] incomplete_timeout_s must be a finite number >= 0")
        if not (1 <= cfg.http_max_connections <= 1024 and 0 < cfg.http_timeout_s <= 3600):
            raise InputError(f"{source}: [http] max_connections must be in 1..1024 and timeout_s in (0, 3600]")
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
