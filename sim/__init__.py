"""The simulated rig: synthetic worlds, the cameras that film them, and their ground truth.

It implements the same camera protocol as the hardware (``drivers.sim``), and shares no code with
the processing it is used to test: the mirror ball is ray traced here, unwrapped there.

- ``world``: a sky, a ground, suns and area lights (``World``), with exact radiance and irradiance;
- ``rig``: the simulated rig's geometry, sensors and limits (``SimRig``, ``load_sim_rig``);
- ``sensor``: a camera response, shot and read noise, quantisation (``SensorModel``);
- ``probe_render``, ``scene_render``: the probe (ball or fisheye) and scene images;
- ``ground_truth``: what a take's ``truth/`` holds; ``calibration_*``: calibration views.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from processing._lazy import attach

__getattr__, __dir__, __all__ = attach(__name__, {
    "World": "sim.world", "SimRig": "sim.rig", "load_sim_rig": "sim.rig", "SensorModel": "sim.sensor",
    "render_mirror_ball": "sim.probe_render", "render_fisheye": "sim.probe_render", "render_scene": "sim.scene_render",
    "save_ground_truth": "sim.ground_truth", "write_calibration_set": "sim.calibration_views",
})

if TYPE_CHECKING:
    from sim.calibration_views import write_calibration_set
    from sim.ground_truth import save_ground_truth
    from sim.probe_render import render_fisheye, render_mirror_ball
    from sim.rig import SimRig, load_sim_rig
    from sim.scene_render import render_scene
    from sim.sensor import SensorModel
    from sim.world import World
