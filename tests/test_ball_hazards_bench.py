"""The ball-hazard benchmark (benchmarks/ball_hazards.py): its views meet the targets against the
simulator's truth, its summary counts them, and a bad argument is one line and exit 2."""
import json
import math

import pytest

from rig.benchmarks import ball_hazards


def test_a_set_with_sky_and_ground_behind_the_ball_meets_the_targets(tmp_path, capsys):
    # set 108: its views 1 and 2 have the world upright behind the ball (sky behind its top, ground behind
    # its bottom); view 2 was 0.16 px off in the centre and 0.14 px in the radius, passed by the self-check
    out = tmp_path / "hazards.json"
    assert ball_hazards.main(["--sets", "1", "--views", "3", "--first", "108", "--json", str(out)]) == 0
    got = json.loads(out.read_text())
    s = got["summary"]
    assert s["views"] == 3 and s["refused"] == 0 and s["off_target"] == 0 and s["missed"] == 0
    assert s["worst_centre_px"] < 0.15 and s["worst_radius_px"] < 0.1
    assert s["sets"] == 1 and s["sets_off_target"] == 0 and math.isfinite(s["median_seconds_per_view"])
    assert [v["view"] for v in got["views"]] == [0, 1, 2] and got["views"][2]["horizon_inside_px"] is None
    assert "3 views (0 refused): 0 off the targets" in capsys.readouterr().out


def test_bad_arguments_are_one_line_and_exit_2(capsys):
    assert ball_hazards.main(["--sets", "0"]) == 2
    assert ball_hazards.main(["--reflectivity", "0.9", "0.8"]) == 2
    assert ball_hazards.main(["--ball-distance", "4"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("error: ") for line in err)


def test_a_smaller_ball_farther_away_meets_the_targets(tmp_path):
    # set 303 with its ball 1.6 times as far: a 44 px radius instead of 70, the hazards as many pixels inside
    out = tmp_path / "far.json"
    assert ball_hazards.main(["--sets", "1", "--views", "2", "--first", "303", "--ball-distance", "1.6",
                              "--json", str(out)]) == 0
    got = json.loads(out.read_text())
    s, views = got["summary"], got["views"]
    near = ball_hazards.set_views(303, 1)[1][0][2]["radius_px"]
    assert all(v["true_radius_px"] == pytest.approx(near / 1.6, rel=0.02) for v in views)
    assert s["views"] == 2 and s["refused"] == 0 and s["off_target"] == 0 and s["ball_distance_scale"] == 1.6


def test_the_bench_stage_puts_the_locator_beside_the_marker_prediction():
    from rig.bench import STAGE_MODULES

    assert STAGE_MODULES["ball"] == ("rig.benchmarks.ball_hazards", "bench_rows")
    rows = ball_hazards.bench_rows(quick=True)
    assert [r["stage"] for r in rows] == ["ball", "ball"] and rows[1]["peer"]
    assert all(math.isfinite(r["seconds"]) and r["seconds"] > 0 and math.isfinite(r["error"]) for r in rows)
    ours, marker = rows[0], rows[1]
    # the rim fit against the marker's prediction alone, both against the true sphere
    assert ours["error"] < 0.15 and ours["worst_centre_px"] < 0.15 and ours["error"] < marker["error"]
