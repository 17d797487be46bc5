"""calibration_set.json and the wizard's board flags, and what the interactive wizard keeps (issue #17).

Truths: the set's own board as written; a flag's one field; the frames a fake camera served (a
blank one has no board in it by construction).
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from rig.calibration.board import BallMarker, BoardSpec, CalibrationError
from rig.calibration.calibration_set import load_set
from rig.calibration.interactive import interactive
from tests.test_calib_wizard import _FakeCamera as _Camera  # the wizard tests' camera

SET_BOARD = BoardSpec(6, 5, 0.045, 0.034, "DICT_4X4_50",
                      ball_marker=BallMarker(id=7, length_m=0.05, ball_offset_m=(0.12, 0.01, -0.03), ball_radius_m=0.04))


def _set(tmp_path):
    man = {"format": "lightrig-calibration-set", "version": 1, "board": SET_BOARD.to_dict(), "views": {}}
    (tmp_path / "calibration_set.json").write_text(json.dumps(man))
    return tmp_path


def test_a_board_flag_overrides_only_its_own_field_of_the_sets_board(tmp_path):
    cs = load_set(_set(tmp_path), None, {"square_length_m": 0.05, "dictionary": None})
    assert cs.board.square_length_m == 0.05
    # everything else is the set's, its ball marker included (a flag used to bring in the packaged board)
    assert (cs.board.squares_x, cs.board.squares_y, cs.board.marker_length_m, cs.board.dictionary) == \
        (6, 5, 0.034, "DICT_4X4_50")
    assert cs.board.ball_marker == SET_BOARD.ball_marker


def test_an_unknown_view_list_is_refused_in_one_line(tmp_path):
    from processing.errors import InputError

    man = {"format": "lightrig-calibration-set", "version": 1, "board": SET_BOARD.to_dict(),
           "views": {"scene_intrinsic": ["a.png"]}}
    (tmp_path / "calibration_set.json").write_text(json.dumps(man))
    with pytest.raises(InputError, match="unknown view list 'scene_intrinsic'") as ei:
        load_set(tmp_path)
    assert "\n" not in str(ei.value)


def test_the_cli_passes_the_single_flags_as_overrides_of_the_set(tmp_path, monkeypatch, capsys):
    import rig.calibration.steps as steps
    from rig.cli.main import main

    seen = {}

    def fake_run(cset, th, say):
        seen["board"] = cset.board
        raise CalibrationError("stop here")

    monkeypatch.setattr(steps, "run_calibration", fake_run)
    (tmp_path / "set").mkdir()
    rc = main(["calibrate", "--non-interactive", str(_set(tmp_path / "set")), "--out", str(tmp_path / "cal"),
               "--squares-x", "7"])
    assert rc != 0 and "stop here" in capsys.readouterr().err
    assert seen["board"].squares_x == 7 and seen["board"].squares_y == 5
    assert seen["board"].ball_marker.id == 7 and seen["board"].ball_marker.ball_radius_m == 0.04




def test_a_frame_without_the_board_is_not_kept_as_a_view(tmp_path):
    tex = SET_BOARD.texture(24).astype(np.float32) / 255.0
    board = np.pad(tex, 40, constant_values=1.0)[..., None].repeat(3, axis=2) * 0.8 + 0.1
    blank = np.full_like(board, 0.5)
    said = []
    keys = iter(["", "", "", "q"])  # blank, board, blank, then quit
    with pytest.raises(CalibrationError, match="abandoned"):
        interactive(tmp_path / "cal", SET_BOARD, {"scene": _Camera([blank, board]), "probe": _Camera([board])},
                    input_fn=lambda _: next(keys), say=said.append)
    kept = [p for p in tmp_path.iterdir() if p.name.startswith("cal-views-")]
    assert len(kept) == 1
    # the blank frames are kept as captured, under a name that says what they are, and are no views
    assert [p.name for p in sorted((kept[0] / "scene_intrinsics").glob("*.png"))] == \
        ["000.png", "no-board-000.png", "no-board-001.png"]
    assert sum("view not kept" in s for s in said) == 2
    assert load_set(kept[0]).views["scene_intrinsics"] == ["scene_intrinsics/000.png"]
    (kept[0] / "calibration_set.json").unlink()  # the folder layout alone says the same
    assert load_set(kept[0]).views["scene_intrinsics"] == ["scene_intrinsics/000.png"]
