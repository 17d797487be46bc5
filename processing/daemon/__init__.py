"""The processing daemon: watch a folder of takes (or a live camera) and keep products current.

- ``service``: ``Daemon``, the scheduling, change detection and publishing around the pipeline;
- ``config``: its ``DaemonConfig`` and ``load_config`` (one profile file for scene and daemon);
- ``inbox``: which takes in IN are complete; ``journal``: attempts and outcomes, fsynced;
- ``publish``: the ``latest`` pointer and unchanged products; ``layout``: OUT's names; ``quarantine``: bad takes;
- ``change``: whether the lighting changed; ``status``: ``status.json``; ``http``: the endpoint;
  ``watch``: inotify (or polling) on IN.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from processing._lazy import attach

__getattr__, __dir__, __all__ = attach(__name__, {
    "Daemon": "processing.daemon.service", "Outcome": "processing.daemon.service",
    "DaemonConfig": "processing.daemon.config", "load_config": "processing.daemon.config",
})

if TYPE_CHECKING:
    from processing.daemon.config import DaemonConfig, load_config
    from processing.daemon.service import Daemon, Outcome
