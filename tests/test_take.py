import json

import numpy as np
import pytest

from processing.errors import TakeError
from processing.formats.take import FrameRecord, read_take, write_take

R_PW = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]
PROBE = {"type": "mirror_ball", "center_px": [16.0, 16.0], "radius_px": 14.0, "distance": 12.0}


def _frames(n=3):
    rng = np.random.default_rng(0)
    return [(FrameRecord("probe", f"probe_{i:03d}.png", 100 * 10**i, 1.0, i, 1000 * i),
             rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)) for i in range(n)]


def test_roundtrip(tmp_path):
    fr = _frames()
    write_take(tmp_path / "t", {"probe": PROBE, "probe_to_world": R_PW}, fr)
    take = read_take(tmp_path / "t")
    assert [f.exposure_us for f in take.frames] == [100, 1000, 10000]
    assert np.array_equal(take.image(take.frames[1]), fr[1][1])
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())


def test_existing_take_never_overwritten(tmp_path):
    write_take(tmp_path / "t", {"probe": PROBE, "probe_to_world": R_PW}, _frames())
    before = (tmp_path / "t" / "manifest.json").read_bytes()
    with pytest.raises(TakeError, match="already exists"):
        write_take(tmp_path / "t", {"probe": PROBE, "probe_to_world": R_PW}, _frames(2))
    assert (tmp_path / "t" / "manifest.json").read_bytes() == before


def _edit(tmp_path, fn):
    write_take(tmp_path / "t", {"probe": PROBE, "probe_to_world": R_PW}, _frames())
    p = tmp_path / "t" / "manifest.json"
    m = json.loads(p.read_text())
    fn(m)
    p.write_text(json.dumps(m))
    return tmp_path / "t"


@pytest.mark.parametrize("edit,match", [
    (lambda m: m.update(version=2), "unsupported take version 2"),
    (lambda m: m.update(format="other"), "format"),
    (lambda m: m["frames"][0].update(file="../escape.png"), "leaves the take directory"),
    (lambda m: m["frames"][0].update(file="/etc/passwd"), "leaves the take directory"),
    (lambda m: m["frames"][0].update(exposure_us=1.5), "exposure_us"),
    (lambda m: m["frames"][0].update(gain=-1), "gain"),
    (lambda m: m["frames"][0].update(role="side"), "role"),
    (lambda m: m["frames"][1].update(file="probe_000.png"), "listed twice"),
    (lambda m: m["frames"][0].update(file="nothere.png"), "missing"),
    (lambda m: m.update(probe={"type": "cube"}), "unknown probe type"),
    (lambda m: m.update(probe_to_world=[[2, 0, 0], [0, 1, 0], [0, 0, 1]]), "rotation"),
])
def test_malformed_manifests_rejected_in_one_line(tmp_path, edit, match):
    root = _edit(tmp_path, edit)
    with pytest.raises(TakeError, match=match) as ei:
        read_take(root)
    assert "\n" not in str(ei.value)


def test_unreadable_frame_and_bad_json(tmp_path):
    root = _edit(tmp_path, lambda m: None)
    (root / "probe_001.png").write_bytes(b"not a png")
    with pytest.raises(TakeError, match="unreadable"):
        read_take(root)
    (root / "manifest.json").write_text("{truncated")
    with pytest.raises(TakeError, match="not valid JSON"):
        read_take(root)


@pytest.mark.parametrize("edit,match", [
    (lambda m: m.pop("probe_to_world"), "probe_to_world"),
    (lambda m: m.update(cameras={"probe": {"intrinsics": {"fx": 0, "fy": 500, "cx": 1, "cy": 1}}}), "positive"),
    (lambda m: m.update(cameras={"probe": {"intrinsics": {"fx": 500, "cx": 1, "cy": 1}}}), "fx, fy, cx, cy"),
    (lambda m: m["frames"][0].update(exposure_us=10**30), "at most"),
])
def test_geometry_and_exposure_sanity(tmp_path, edit, match):
    root = _edit(tmp_path, edit)
    with pytest.raises(TakeError, match=match):
        read_take(root)


def test_json_is_strict_nan_and_inf_become_null_and_numpy_values_serialise(tmp_path):
    from processing.formats.jsonio import write_json

    doc = {"a": float("nan"), "b": [1.0, float("inf"), np.float32(2.5)], "c": np.array([np.nan, 3.0]),
           "d": {"e": np.int64(4), "f": (np.bool_(True), -float("inf"))}, "g": "NaN is a word here",
           "h": 'a "quoted" NaN, a backslash \\" and -Infinity'}
    write_json(tmp_path / "x.json", doc)
    text = (tmp_path / "x.json").read_text()
    back = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))
    assert back == {"a": None, "b": [1.0, None, 2.5], "c": [None, 3.0], "d": {"e": 4, "f": [True, None]},
                    "g": "NaN is a word here", "h": 'a "quoted" NaN, a backslash \\" and -Infinity'}
    write_json(tmp_path / "y.json", {"plain": [1, 2.0, "x"]})  # the fast path: no non-finite value
    assert json.loads((tmp_path / "y.json").read_text()) == {"plain": [1, 2.0, "x"]}
