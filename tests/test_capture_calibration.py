"""`capture --calibration` and `[calibration] file` (issue #18): a calibration flows into the take,
and one made for another camera is refused."""
from __future__ import annotations

import copy
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from processing.formats import jsonio
from processing.formats.take import read_take
from processing.pipeline import process_take
from processing.sphere.rotate import euler_deg
from rig.calibration.records import FORMAT, apply_to_manifest
from rig.capture.capture import capture_take
from tests.test_capture import SMALL  # the small simulated rig of the capture tests


def cli(*args):
    return subprocess.run([sys.executable, "-m", "rig.cli", *map(str, args)], capture_output=True, text=True, timeout=300)


def _calibration_from(manifest: dict) -> dict:
    """A calibration.json unlike the simulator's own records (so that applying it shows): the ball
    2% smaller and off by a pixel, the probe turned 20 degrees about the vertical, another response."""
    cams = manifest["cameras"]
    probe = dict(manifest["probe"])
    probe["radius_px"] = probe["radius_px"] * 0.98
    probe["center_px"] = [probe["center_px"][0] + 1.0, probe["center_px"][1]]
    scene_r = np.asarray(cams["scene"]["camera_to_world"], float)[:3, :3]
    turned = euler_deg(0.0, 20.0, 0.0) @ np.asarray(manifest["probe_to_world"], float)
    resp = copy.deepcopy(cams["probe"]["response"])
    inv = np.asarray(resp["inverse"], float)
    top = inv[:, -1:]
    resp["inverse"] = (top * (inv / top) ** 1.1).tolist()  # still increasing, same white
    return {"format": FORMAT, "version": 1, "created": "2026-12-17T00:00:00Z",
            "cameras": {"probe": {"intrinsics": cams["probe"]["intrinsics"], "response": resp},
                        "scene": {"intrinsics": cams["scene"]["intrinsics"]}},
            "probe": probe, "probe_to_scene": (scene_r.T @ turned).tolist(), "complete": True}


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    d = tmp_path_factory.mktemp("rig")
    (d / "rig.toml").write_text(SMALL)
    plain = capture_take(d / "plain", d / "rig.toml").path
    cal = _calibration_from(json.loads((plain / "manifest.json").read_text()))
    (d / "cal").mkdir()
    jsonio.write_json(d / "cal" / "calibration.json", cal)
    return d, plain, cal


def _products(take: Path):
    return process_take(read_take(take))


def test_a_take_captured_with_the_calibration_is_the_take_filled_by_hand(rig):
    d, plain, cal = rig
    r = cli("capture", "--config", d / "rig.toml", "--calibration", d / "cal", "--out", d / "calibrated")
    assert r.returncode == 0, r.stderr
    # by hand: the same frames, the manifest filled by apply_to_manifest
    shutil.copytree(plain, d / "by_hand")
    m = json.loads((plain / "manifest.json").read_text())
    (d / "by_hand" / "manifest.json").write_text(json.dumps(apply_to_manifest(m, cal)))
    got, hand = read_take(d / "calibrated"), read_take(d / "by_hand")
    for a, b in zip(got.role("probe"), hand.role("probe")):  # the simulated rig is deterministic
        assert np.array_equal(got.image(a), hand.image(b))
    gm = got.manifest
    assert gm["source"]["calibration"]["file"] == str(d / "cal")
    assert gm["probe"] == hand.manifest["probe"] and gm["probe_to_world"] == hand.manifest["probe_to_world"]
    assert gm["cameras"]["probe"]["response"] == cal["cameras"]["probe"]["response"]
    p_got, p_hand, p_plain = _products(d / "calibrated"), _products(d / "by_hand"), _products(plain)
    assert np.array_equal(p_got.env.radiance, p_hand.env.radiance)
    assert np.array_equal(p_got.irradiance, p_hand.irradiance)
    assert np.array_equal(p_got.sh_irradiance_over_pi, p_hand.sh_irradiance_over_pi)
    assert not np.allclose(p_got.irradiance, p_plain.irradiance, rtol=1e-3)  # the calibration did change the take


def test_the_rig_config_names_the_calibration(rig):
    d, _, cal = rig
    (d / "with_cal.toml").write_text(SMALL + '[calibration]\nfile = "cal/calibration.json"\n')
    take = capture_take(d / "via_config", d / "with_cal.toml").path
    m = json.loads((take / "manifest.json").read_text())
    assert m["cameras"]["probe"]["response"] == cal["cameras"]["probe"]["response"]
    assert m["source"]["calibration"]["file"] == str(d / "cal" / "calibration.json")


def _one_line(r) -> str:
    assert r.returncode != 0 and "Traceback" not in r.stderr, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("error: ")]
    assert len(lines) == 1, r.stderr
    return lines[0]


def test_a_calibration_for_another_camera_is_refused(rig, tmp_path):
    d, _, cal = rig
    other = copy.deepcopy(cal)
    other["cameras"]["probe"]["intrinsics"].update(width=128, height=128)
    (tmp_path / "other").mkdir()
    jsonio.write_json(tmp_path / "other" / "calibration.json", other)
    line = _one_line(cli("capture", "--config", d / "rig.toml", "--calibration", tmp_path / "other",
                         "--out", tmp_path / "t"))
    assert "128 x 128" in line and "64 x 64" in line
    assert not (tmp_path / "t").exists()
    named = copy.deepcopy(cal)
    named["cameras"]["probe"]["model"] = "Canon EOS R5"
    jsonio.write_json(tmp_path / "other" / "calibration.json", named)
    line = _one_line(cli("capture", "--config", d / "rig.toml", "--calibration", tmp_path / "other",
                         "--out", tmp_path / "t"))
    assert "Canon EOS R5" in line and "lightrig-sim-probe" in line
    (tmp_path / "bad.json").write_text("{}")
    assert "not a lightrig-calibration" in _one_line(cli("capture", "--config", d / "rig.toml", "--calibration",
                                                        tmp_path / "bad.json", "--out", tmp_path / "t"))
    assert not (tmp_path / "t").exists()
