"""Calibration: the geometry the maps depend on, measured and checked (docs/calibration.md).

- ``calibration_set``: the input, a folder of views (``load_set``, ``CalibrationSet``);
- ``steps``: the five steps (scene and probe intrinsics, the ball, probe-to-scene, the response)
  and ``run_calibration``, each step passing or failing against ``Thresholds``;
- ``records``: ``calibration.json`` and ``report.json`` (``write_outcome``, ``load_calibration``),
  and ``apply_to_manifest``, which fills a take's manifest from a calibration;
- ``interactive``: the guided session at the cameras;
- ``board``, ``intrinsics``, ``extrinsics``, ``ball``: the ChArUco board and the solvers.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from processing._lazy import attach

__getattr__, __dir__, __all__ = attach(__name__, {
    "CalibrationSet": "rig.calibration.calibration_set", "load_set": "rig.calibration.calibration_set",
    "Thresholds": "rig.calibration.steps", "Outcome": "rig.calibration.steps", "StepResult": "rig.calibration.steps",
    "run_calibration": "rig.calibration.steps", "fisheye_probe": "rig.calibration.steps",
    "write_outcome": "rig.calibration.records", "load_calibration": "rig.calibration.records",
    "apply_to_manifest": "rig.calibration.records", "compare_with_truth": "rig.calibration.records",
    "BoardSpec": "rig.calibration.board",
})

if TYPE_CHECKING:
    from rig.calibration.board import BoardSpec
    from rig.calibration.calibration_set import CalibrationSet, load_set
    from rig.calibration.records import apply_to_manifest, compare_with_truth, load_calibration, write_outcome
    from rig.calibration.steps import Outcome, StepResult, Thresholds, fisheye_probe, run_calibration
