"""A fisheye probe rig through the wizard's camera steps (issue #17): the fisheye's board poses
through the lens model at any angle off the axis, and the joint refinement of both cameras and
the probe-to-scene pose, whose own standard error becomes the step's uncertainty.

Truth: the simulator's set (its 190-degree equidistant lens, its probe-to-scene rotation).
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from rig import calibration as wiz
from rig.calibration import joint
from rig.calibration.board import CalibrationError
from rig.calibration.extrinsics import angle_deg
from sim.calibration_views import write_calibration_set
from tests.test_calib_wizard import COUNTS, SPEC

STEPS = ("scene_intrinsics", "probe_intrinsics", "probe_to_scene")


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    return write_calibration_set(tmp_path_factory.mktemp("fish") / "set", SPEC, seed=21, probe="fisheye", scale=0.8,
                                 counts=COUNTS)


def test_a_fisheye_probe_is_refined_jointly_and_its_uncertainty_holds_the_error(views):
    out = wiz.run_calibration(wiz.load_set(views), steps=STEPS)
    step = next(s for s in out.steps if s.name == "probe_to_scene")
    j = step.metrics["joint_refinement"]
    assert step.metrics["rotation_uncertainty_from"] == "joint fit"
    sigma = j["rotation_sigma_deg"]
    assert math.isfinite(sigma) and step.metrics["rotation_uncertainty_deg"] == sigma
    assert j["reprojection_px"] < 0.4
    truth = json.loads((views / "truth.json").read_text())
    err = angle_deg(np.asarray(out.calibration["probe_to_scene"]), np.asarray(truth["probe_to_scene"]))
    # few small views: the rotation is known to a few tenths of a degree, and the fit says so
    assert err < 0.4 and err < 2.0 * sigma
    probe = out.calibration["cameras"]["probe"]["intrinsics"]
    assert probe["model"] == "fisheye" and len(probe["distortion"]) == 4
    assert abs(probe["fx"] / truth["probe"]["intrinsics"]["fx"] - 1) < 0.01


def test_a_joint_fit_that_cannot_start_leaves_the_cameras_apart_and_says_so(views, monkeypatch):
    def cannot(*args, **kwargs):
        raise CalibrationError("probe_intrinsics/003.png: the board pose could not be solved")

    monkeypatch.setattr(joint, "refine", cannot)
    out = wiz.run_calibration(wiz.load_set(views), steps=STEPS)
    step = next(s for s in out.steps if s.name == "probe_to_scene")
    assert step.status in ("pass", "fail") and "joint_refinement" not in step.metrics
    assert step.metrics["rotation_uncertainty_from"] == "spread of the views"
    assert any("joint refinement could not run" in g and "003.png" in g for g in step.guidance)
    truth = json.loads((views / "truth.json").read_text())
    assert angle_deg(np.asarray(out.calibration["probe_to_scene"]), np.asarray(truth["probe_to_scene"])) < 1.0
