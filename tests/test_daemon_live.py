"""Live mode: brackets from the (simulated) probe camera; a camera that drops out is reopened with backoff."""
from __future__ import annotations

import json

import drivers
from processing.daemon.service import Daemon, load_config
from processing.errors import DeviceError
from rig.capture.live import LiveSource
from tests.test_daemon import FAST, assert_complete


class Flaky:
    """Wraps a camera; raises DeviceError (as an unplugged device does) on one chosen capture."""

    def __init__(self, cam, fail_at: int | None):
        self.cam, self.fail_at, self.n = cam, fail_at, 0

    def capture(self, timeout_s: float = 2.0):
        self.n += 1
        if self.n == self.fail_at:
            raise DeviceError("probe camera disconnected (USB reset)")
        return self.cam.capture(timeout_s)

    def __getattr__(self, name):
        return getattr(self.cam, name)


def test_live_reconnects_with_backoff_and_reports(tmp_path):
    cfg = tmp_path / "scene.toml"
    cfg.write_text(FAST)
    profile, config = load_config(cfg)
    opened = {"n": 0}

    def factory():
        opened["n"] += 1
        if opened["n"] == 1:
            raise DeviceError("no camera on port 1-2")  # not plugged in yet
        cam = drivers.open_camera("sim", role="probe", width=64, height=64, seed=opened["n"])
        return Flaky(cam, fail_at=3 if opened["n"] == 2 else None)

    d = Daemon(None, tmp_path / "out", profile, config)
    with d:
        src = LiveSource(d, interval_s=0.0, max_updates=2, camera_factory=factory, backoff_initial_s=0.01,
                         backoff_max_s=0.05, keep_captures=tmp_path / "captures")
        assert src.run() == 0
    st = json.loads((tmp_path / "out" / "status.json").read_text())
    live = st["live"]
    assert live["brackets"] == 2 and live["reconnects"] == 1 and live["consecutive_failures"] == 0
    assert "disconnected" in live["last_error"] and opened["n"] == 3
    assert st["counts"]["products"] + st["counts"]["unchanged"] == 2 and st["counts"]["quarantined"] == 0
    assert_complete(tmp_path / "out")
    latest = tmp_path / "out" / "latest"
    maps = json.loads((latest / "maps.json").read_text())
    assert maps["source"]["take"].startswith("live/live-")
    assert len(list((tmp_path / "captures").iterdir())) == 2  # what was captured is kept


def test_live_takes_carry_the_rig_configs_calibration(tmp_path):
    """[calibration] file in the rig config reaches the live daemon's takes (probe intrinsics,
    response, ball), as it reaches `lightrig capture`'s; one for another resolution is refused."""
    import pytest

    from processing.errors import InputError
    from processing.formats import jsonio
    from rig.capture.capture import capture_take
    from tests.test_capture_calibration import SMALL, _calibration_from

    (tmp_path / "rig.toml").write_text(SMALL)
    plain = capture_take(tmp_path / "plain", tmp_path / "rig.toml").path
    cal = _calibration_from(json.loads((plain / "manifest.json").read_text()))
    jsonio.write_json(tmp_path / "calibration.json", cal)
    (tmp_path / "live.toml").write_text(SMALL + '[calibration]\nfile = "calibration.json"\n')
    cfg = tmp_path / "scene.toml"
    cfg.write_text(FAST)
    profile, config = load_config(cfg)
    d = Daemon(None, tmp_path / "out", profile, config)
    with d:
        src = LiveSource(d, rig_config=tmp_path / "live.toml", interval_s=0.0, max_updates=1,
                         keep_captures=tmp_path / "captures")
        assert src.run() == 0
    kept = next((tmp_path / "captures").iterdir())
    m = json.loads((kept / "manifest.json").read_text())
    assert m["probe"]["radius_px"] == cal["probe"]["radius_px"] and m["probe"]["center_px"] == cal["probe"]["center_px"]
    assert m["cameras"]["probe"]["response"]["inverse"] == cal["cameras"]["probe"]["response"]["inverse"]
    assert m["source"]["calibration"]["file"].endswith("calibration.json")
    # a calibration made at another resolution is refused when the camera opens, in one line
    bad = json.loads(json.dumps(cal))
    bad["cameras"]["probe"]["intrinsics"]["width"] = 128
    jsonio.write_json(tmp_path / "calibration.json", bad)
    d = Daemon(None, tmp_path / "out2", profile, config)
    with d:
        src = LiveSource(d, rig_config=tmp_path / "live.toml", interval_s=0.0, max_updates=1)
        with pytest.raises(InputError, match="128"):
            src.run()
