"""The wizard end to end on small rendered views, against the simulator's ground truth, and its
error paths (too few views, no board, marker not seen): guidance, a non-zero exit, no crash."""
import json
import math
import shutil

import numpy as np
import pytest

from rig import calibration as wiz
from rig.calibration.ball import locate_ball, marker_pose
from rig.calibration.board import BallMarker, BoardSpec, CalibrationError
from rig.calibration.interactive import interactive
from rig.cli.main import main
from sim.calibration_views import write_calibration_set

# a coarse board keeps the markers readable in small test images
SPEC = BoardSpec(6, 5, 0.045, 0.034, "DICT_4X4_50", ball_marker=BallMarker(id=30, length_m=0.04,
                                                                          ball_offset_m=(0.1, 0.0, -0.02)))
COUNTS = dict(n_scene=10, n_probe=10, n_shared=6, n_ball=3, n_response=5, supersample=2)


@pytest.fixture(scope="module")
def small_set(tmp_path_factory):
    return write_calibration_set(tmp_path_factory.mktemp("cal") / "set", SPEC, seed=21, scale=0.8, counts=COUNTS)


def _run(capsys, *argv):
    rc = main(list(argv))
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_wizard_meets_the_targets_on_simulated_views(small_set, tmp_path, capsys):
    rc, out, err = _run(capsys, "calibrate", "--non-interactive", str(small_set), "--out", str(tmp_path / "cal"))
    rep = json.loads((tmp_path / "cal" / "report.json").read_text())
    # few small views: the rotation's own uncertainty may exceed the operator threshold, all else passes
    assert rc == 0 or (rc == 2 and err.count("\n") == 1 and "probe_to_scene" in err), err + out
    for step in ("scene_intrinsics", "probe_intrinsics", "ball", "response"):
        assert rep["steps"][step]["status"] == "pass", rep["steps"][step]
    assert "vs ground truth" in out
    assert rep["reprojection_px"] <= 0.3
    assert rep["focal_error_rel"] <= 0.005
    assert rep["ball_center_error_px"] <= 0.3
    assert rep["probe_to_scene_rotation_error_deg"] <= 0.5  # few, small views here; the full-size set meets 0.3
    # the ball's offset from its marker, as the views measure it, against where the simulator put it
    m = rep["steps"]["ball"]["metrics"]
    board = json.loads((small_set / "calibration_set.json").read_text())["board"]
    assert np.linalg.norm(np.subtract(m["ball_offset_measured_m"], board["ball_marker"]["ball_offset_m"])) < 0.004
    cal = wiz.load_calibration(tmp_path / "cal")
    truth = json.loads((small_set / "truth.json").read_text())
    # manifest-shaped records
    intr = cal["cameras"]["probe"]["intrinsics"]
    assert set(intr) >= {"fx", "fy", "cx", "cy", "width", "height", "distortion"}
    assert cal["probe"]["type"] == "mirror_ball"
    assert cal["probe"]["distance"] == pytest.approx(truth["ball"]["distance"], rel=0.01)
    r = np.asarray(cal["probe_to_scene"])
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-9) and np.linalg.det(r) > 0
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_calibration_fills_a_take_manifest(small_set, tmp_path):
    outcome = wiz.run_calibration(wiz.load_set(small_set), steps=("probe_intrinsics", "ball"))
    scene_pose = np.eye(4)
    scene_pose[:3, :3] = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]
    outcome.calibration["probe_to_scene"] = np.eye(3).tolist()
    m = wiz.apply_to_manifest({"format": "lightrig-take", "version": 1, "probe": {"type": "mirror_ball"},
                               "cameras": {"scene": {"camera_to_world": scene_pose.tolist()}}}, outcome.calibration)
    assert m["probe"]["center_px"] == outcome.calibration["probe"]["center_px"]
    assert m["probe_to_world"] == scene_pose[:3, :3].tolist()
    assert "center_m" not in m["probe"]  # only the manifest's keys go in


def test_ball_marker_pose_uses_opencv_corner_order(small_set):
    truth = json.loads((small_set / "truth.json").read_text())
    ti = truth["probe"]["intrinsics"]
    K = np.array([[ti["fx"], 0, ti["cx"]], [0, ti["fy"], ti["cy"]], [0, 0, 1]])
    img = wiz.load_set(small_set).image("ball/000.png")
    R, t, _ = marker_pose(img, SPEC, K, np.array(ti["distortion"]))
    Rt = np.asarray(truth["ball"]["marker_to_camera_R"])
    assert math.degrees(math.acos(np.clip((np.trace(R @ Rt.T) - 1) / 2, -1, 1))) < 3.0
    assert np.linalg.norm(t - truth["ball"]["marker_to_camera_t"]) < 0.01
    res = locate_ball(img, SPEC, K, np.array(ti["distortion"]))
    # one view at reduced size (the combined views meet 0.3 px in the test above)
    assert np.linalg.norm(res.center_px - truth["ball"]["center_px"]) < 0.5
    assert res.radius_px == pytest.approx(truth["ball"]["radius_px"], abs=0.5)


def test_marker_not_seen_is_guidance(small_set):
    img = wiz.load_set(small_set).image("ball/000.png").copy()
    other = BoardSpec(6, 5, 0.045, 0.034, "DICT_4X4_50", ball_marker=BallMarker(id=31))
    with pytest.raises(CalibrationError, match="ball marker id 31 .* not seen.*keep the marker"):
        locate_ball(img, other, np.diag([500.0, 500.0, 1.0]), np.zeros(5))


def test_board_not_found_and_too_few_views(small_set, tmp_path, capsys):
    bad = tmp_path / "bad"
    shutil.copytree(small_set, bad)
    from processing.formats import image_files, jsonio

    m = json.loads((bad / "calibration_set.json").read_text())
    for f in m["views"]["scene_intrinsics"][:9]:
        image_files.write_png(bad / f, np.full(image_files.read_ldr_image(bad / f).shape, 128, np.uint8))
    m["views"]["shared"] = m["views"]["shared"][:1]
    jsonio.write_json(bad / "calibration_set.json", m)
    rc, out, err = _run(capsys, "calibrate", "--non-interactive", str(bad), "--out", str(tmp_path / "cal"))
    assert rc != 0 and err.startswith("error: ") and err.count("\n") == 1
    rep = json.loads((tmp_path / "cal" / "report.json").read_text())
    assert rep["steps"]["scene_intrinsics"]["status"] == "error"
    assert "board not found" in out and "capture more views" in rep["steps"]["scene_intrinsics"]["message"]
    assert rep["steps"]["ball"]["status"] == "pass"  # the other steps still ran
    assert "need 3" in rep["steps"]["probe_to_scene"]["message"] or \
        rep["steps"]["probe_to_scene"]["status"] == "error"


@pytest.mark.parametrize("case", ["missing", "exists", "not_a_set"])
def test_bad_invocations_are_one_line(tmp_path, capsys, case, small_set):
    out = tmp_path / "cal"
    src = str(small_set)
    if case == "missing":
        src = str(tmp_path / "nope")
    if case == "exists":
        out.mkdir()
        (out / "keep.txt").write_text("mine")
    if case == "not_a_set":
        (tmp_path / "empty").mkdir()
        src = str(tmp_path / "empty")
    rc, _, err = _run(capsys, "calibrate", "--non-interactive", src, "--out", str(out))
    assert rc != 0 and err.startswith("error: ") and err.count("\n") == 1
    if case == "exists":
        assert (out / "keep.txt").read_text() == "mine"
    else:
        assert not out.exists()


def test_board_command_and_sim_refuses_existing(tmp_path, capsys):
    rc, out, err = _run(capsys, "calibrate", "board", "--out", str(tmp_path / "b.pdf"), "--paper", "a4")
    assert rc == 0 and (tmp_path / "b.pdf").read_bytes().startswith(b"%PDF")
    (tmp_path / "set").mkdir()
    rc, _, err = _run(capsys, "sim", "calibration", "--out", str(tmp_path / "set"))
    assert rc != 0 and "already exists" in err


class _FakeCamera:
    """Serves saved views in order, as a camera would (metadata says what was used)."""

    def __init__(self, images):
        from processing.formats.take import Frame, FrameMetadata

        self.frames = [Frame(im, FrameMetadata(1000, 1.0, i, i)) for i, im in enumerate(images)]
        self.i = 0

    def capture(self, timeout_s=2.0):
        fr = self.frames[self.i % len(self.frames)]
        self.i += 1
        return fr


def test_interactive_wizard_keeps_views_and_abandons_cleanly(small_set, tmp_path):
    cs = wiz.load_set(small_set)
    scene = _FakeCamera([cs.image(f) for f in cs.views["scene_intrinsics"][:2]])
    probe = _FakeCamera([cs.image(f) for f in cs.views["probe_intrinsics"][:2]])
    said = []
    keys = iter(["", "", "u", "q"])
    with pytest.raises(CalibrationError, match="abandoned"):
        interactive(tmp_path / "cal", SPEC, {"scene": scene, "probe": probe}, input_fn=lambda _: next(keys),
                        say=said.append)
    assert not (tmp_path / "cal").exists()
    kept = [p for p in tmp_path.iterdir() if p.name.startswith("cal-views-")]
    assert len(kept) == 1 and len(list((kept[0] / "scene_intrinsics").glob("*.png"))) == 2
    assert any("corners" in s for s in said) and any("removed the last view" in s for s in said)


def test_a_wrong_ball_offset_is_answered_with_the_one_the_views_measure(small_set, tmp_path, capsys):
    bad = tmp_path / "set"
    shutil.copytree(small_set, bad)
    m = json.loads((bad / "calibration_set.json").read_text())
    true = list(m["board"]["ball_marker"]["ball_offset_m"])
    m["board"]["ball_marker"]["ball_offset_m"] = [true[0] + 0.012, true[1], true[2]]
    (bad / "calibration_set.json").write_text(json.dumps(m))
    _run(capsys, "calibrate", "--non-interactive", str(bad), "--out", str(tmp_path / "cal"))
    step = json.loads((tmp_path / "cal" / "report.json").read_text())["steps"]["ball"]
    assert np.linalg.norm(np.subtract(step["metrics"]["ball_offset_measured_m"], true)) < 0.004
    said = [g for g in step["guidance"] if "the views place the ball at" in g]
    assert said and "set ball_offset_m to that" in said[0]


def _with_jpeg_ball_views(small_set, tmp_path, quality: int):
    """A copy of the set whose ball views went through JPEG at ``quality`` and were saved again as
    PNG (the frames a webcam sends as MJPG: the file is lossless, its pixels are not); (the copy,
    its ball views)."""
    from benchmarks.ball_hazards import degrade
    from processing.formats.image_files import read_ldr_image, write_png

    bad = tmp_path / "set"
    shutil.copytree(small_set, bad)
    views = json.loads((bad / "calibration_set.json").read_text())["views"]["ball"]
    for rel in views:
        write_png(bad / rel, degrade(read_ldr_image(bad / rel), jpeg=quality))
    return bad, views


def test_ball_views_that_went_through_jpeg_fail_the_ball_step_with_what_to_do(small_set, tmp_path, capsys):
    bad, views = _with_jpeg_ball_views(small_set, tmp_path, 90)
    rc, out, err = _run(capsys, "calibrate", "--non-interactive", str(bad), "--out", str(tmp_path / "cal"))
    step = json.loads((tmp_path / "cal" / "report.json").read_text())["steps"]["ball"]
    assert rc != 0 and step["status"] == "fail"
    said = [g for g in step["guidance"] if "JPEG" in g and "losslessly" in g]
    assert len(said) == len(views)
    assert all(r < 0.8 for r in step["metrics"]["jpeg_ratio"])


def test_the_interactive_wizard_says_at_once_that_a_ball_view_went_through_jpeg(small_set, tmp_path):
    # the probe's true intrinsics stand in for the wizard's running calibration
    from types import SimpleNamespace

    from benchmarks.ball_hazards import degrade
    from processing.formats.image_files import read_ldr_image, write_png
    from rig.calibration.interactive import _live_feedback

    truth = json.loads((small_set / "truth.json").read_text())["probe"]["intrinsics"]
    K = np.array([[truth["fx"], 0, truth["cx"]], [0, truth["fy"], truth["cy"]], [0, 0, 1.0]])
    probe = SimpleNamespace(K=K, dist=np.array(truth["distortion"]), model="pinhole")
    rel = json.loads((small_set / "calibration_set.json").read_text())["views"]["ball"][0]
    (tmp_path / "ball").mkdir()
    said = {}
    for name, codes in (("kept", read_ldr_image(small_set / rel)), ("mjpg", None)):
        if codes is None:
            codes = degrade(read_ldr_image(small_set / rel), jpeg=85)
        write_png(tmp_path / "ball" / f"{name}.png", codes)
        out = []
        assert _live_feedback("ball", [f"ball/{name}.png"], tmp_path, SPEC, "mirror_ball", {"probe_result": probe},
                              out.append)
        said[name] = out
    assert any("ball at" in s for s in said["kept"]) and not any("JPEG" in s for s in said["kept"])
    assert any("JPEG" in s and "losslessly" in s for s in said["mjpg"])


def test_allow_jpeg_lets_jpeg_ball_views_pass_with_a_warning(small_set, tmp_path, capsys):
    bad, _ = _with_jpeg_ball_views(small_set, tmp_path, 95)
    _run(capsys, "calibrate", "--non-interactive", str(bad), "--out", str(tmp_path / "cal"), "--allow-jpeg")
    step = json.loads((tmp_path / "cal" / "report.json").read_text())["steps"]["ball"]
    assert all(r < 0.8 for r in step["metrics"]["jpeg_ratio"])   # seen, and allowed
    assert not any("losslessly" in g for g in step["guidance"])
    assert any("allowed by --allow-jpeg" in g for g in step["guidance"])
    assert not any("JPEG" in f for f in step["metrics"]["self_check"])
