"""Live mode of the daemon: brackets straight from the rig's probe camera instead of a folder.

Each bracket is captured through ``rig.capture.bracket.capture_bracket`` (verified against the frames'
metadata), turned into a take in memory and handed to the same ``Daemon.handle_take`` the folder
mode uses, so products, change detection, quarantine and status are identical. A camera that
disconnects (any ``DeviceError`` while opening or capturing) is closed and reopened with
exponential backoff; its state and the number of reconnects are reported in ``status.json``
under ``live``.
"""
from __future__ import annotations

import datetime as _dt
import logging
import time
from collections.abc import Callable
from pathlib import Path

import drivers
from processing.errors import DeviceError
from processing.formats.take import FORMAT, VERSION, Take, frame_records, parse_manifest, write_take
from rig.capture.bracket import BracketPlan, capture_bracket
from rig.capture.config import load_rig_config

log = logging.getLogger(__name__)


def bracket_plan(cfg: dict) -> BracketPlan:
    """The fixed bracket of a rig configuration (exposures in integer us, gain a multiplier)."""
    b = cfg["bracket"]
    gain = float(cfg.get("gain", {}).get("value", b.get("gain", 1.0)))
    return BracketPlan.geometric(int(b["base_exposure_us"]), int(b["count"]), float(b["ev_step"]), gain)


def take_from_frames(name: str, describe: dict, frames, created: str | None = None, calibration=None) -> Take:
    """A validated in-memory take from a probe camera's description and a captured bracket, with
    ``calibration`` ((calibration.json, its path), ``load_take_calibration``) applied where given:
    the probe camera's intrinsics and response and the probe geometry (``probe_to_world`` stays the
    camera's: a live take has no scene camera pose to carry ``probe_to_scene`` to the world)."""
    records = frame_records("probe", frames)
    manifest = {
        "format": FORMAT, "version": VERSION,
        "created": created or _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "source": {"backend": describe.get("backend"), "id": describe.get("id"), "mode": "live"},
        "probe": describe["probe"],
        "cameras": {"probe": describe.get("camera", {})},
        "frames": [r.to_json() for r, _ in records],
    }
    if "probe_to_world" in describe:
        manifest["probe_to_world"] = describe["probe_to_world"]
    if calibration is not None:
        from rig.capture.capture import apply_calibration

        manifest = apply_calibration(manifest, calibration)
    root = Path("live") / name
    recs = parse_manifest(root, manifest)
    return Take(root, manifest, recs, {r.file: img for r, img in records})


class LiveSource:
    """Feeds a ``processing.daemon.service.Daemon`` from the probe camera until the daemon is asked to stop.

    Parameters
    ----------
    daemon : a started Daemon (``watch`` None).
    rig_config : rig TOML (camera backend, device, options, bracket); None for the packaged one.
    interval_s : seconds between the starts of two brackets.
    max_updates : stop after this many brackets (None: until stopped).
    camera_factory : returns an open camera (default: ``drivers.open_camera`` from the rig config).
    backoff_initial_s, backoff_max_s : reconnect delays, doubling after each failure.
    keep_captures : if set, every bracket is also written there as a take (never overwritten).
    """

    def __init__(self, daemon, rig_config=None, interval_s: float = 2.0, max_updates: int | None = None,
                 camera_factory: Callable[[], object] | None = None, backoff_initial_s: float = 0.5,
                 backoff_max_s: float = 30.0, keep_captures: str | Path | None = None):
        self.daemon = daemon
        self.cfg = load_rig_config(rig_config)
        from rig.capture.capture import load_take_calibration

        self.calibration = load_take_calibration(self.cfg, None)  # [calibration] file, read before any camera opens
        self.plan = bracket_plan(self.cfg)
        self.interval_s = float(interval_s)
        self.max_updates = max_updates
        self.factory = camera_factory or self._open_configured
        self.backoff_initial_s, self.backoff_max_s = float(backoff_initial_s), float(backoff_max_s)
        self.keep_captures = Path(keep_captures) if keep_captures else None
        self.camera = None
        self.state = {"camera": "closed", "backend": self.cfg["probe"]["backend"], "reconnects": 0,
                      "consecutive_failures": 0, "brackets": 0, "last_error": None, "next_retry_s": None}
        self._backoff = 0.0
        self._ever_open = False

    def _open_configured(self):
        p = self.cfg["probe"]
        opts = dict(p.get("options") or {})
        if p.get("device"):
            opts.setdefault("device", p["device"])
        return drivers.open_camera(p["backend"], role="probe", **opts)

    def _report(self) -> None:
        self.daemon.extra_status["live"] = dict(self.state)
        self.daemon.write_status()

    def _failed(self, exc: Exception) -> None:
        """Close the camera, count the failure and wait (interruptibly) before the next try."""
        if self.camera is not None:
            try:
                self.camera.close()
            except Exception:  # a dead device may fail to close; it is abandoned either way
                log.debug("closing a failed camera raised", exc_info=True)
            self.camera = None
        self._backoff = min(self.backoff_max_s, max(self.backoff_initial_s, 2 * self._backoff))
        self.state.update(camera="reconnecting", last_error=str(exc), next_retry_s=self._backoff)
        self.state["consecutive_failures"] += 1
        log.warning("probe camera: %s; reopening in %.3g s", exc, self._backoff)
        self._report()
        self.daemon.stop_event.wait(self._backoff)

    def _ensure_open(self) -> bool:
        if self.camera is not None:
            return True
        try:
            self.state["camera"] = "opening"
            self.camera = self.factory()
        except DeviceError as exc:
            self._failed(exc)
            return False
        if self.calibration is not None:
            from rig.capture.capture import check_calibration_camera

            cal, path = self.calibration
            check_calibration_camera(cal, path, "probe", self.camera, self.camera.describe())
        if self._ever_open:
            self.state["reconnects"] += 1
        self._ever_open = True
        self.state.update(camera="connected", next_retry_s=None)
        self._report()
        return True

    def step(self) -> object | None:
        """Capture and process one bracket; None when the camera failed (retried by the caller)."""
        if not self._ensure_open():
            return None
        try:
            frames = capture_bracket(self.camera, self.plan)
            describe = self.camera.describe()
        except DeviceError as exc:
            self._failed(exc)
            return None
        self._backoff = 0.0
        self.state.update(consecutive_failures=0, camera="connected")
        self.state["brackets"] += 1
        name = f"live-{_dt.datetime.now(_dt.UTC).strftime('%Y%m%dT%H%M%S')}-{self.state['brackets']:06d}"
        take = take_from_frames(name, describe, frames, calibration=self.calibration)
        if self.keep_captures is not None:
            m = {k: v for k, v in take.manifest.items() if k not in ("format", "version", "frames")}
            write_take(self.keep_captures / name, m, frame_records("probe", frames))
        outcome = self.daemon.handle_take(name, take)
        self._report()
        return outcome

    def run(self) -> int:
        """Loop until the daemon is asked to stop (or ``max_updates`` brackets); returns 0."""
        done = 0
        try:
            while not self.daemon.stop_event.is_set():
                if self.max_updates is not None and done >= self.max_updates:
                    break
                t0 = time.monotonic()
                if self.step() is None:
                    continue
                done += 1
                self.daemon.stop_event.wait(max(0.0, self.interval_s - (time.monotonic() - t0)))
        finally:
            if self.camera is not None:
                self.camera.close()
                self.camera = None
            self.state["camera"] = "closed"
            self.daemon.extra_status["live"] = dict(self.state)
        return 0
