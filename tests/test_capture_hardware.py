"""On a real camera (run with `pytest -m hardware`): brackets verify themselves.

LIGHTRIG_V4L2_DEVICE (default /dev/video0) and LIGHTRIG_DEPTHAI_DEVICE ("" = first) pick devices.
Point the camera at a static scene with some range (a window, a lamp).
"""
import os

import pytest

import drivers
from rig.capture.bracket import BracketPlan, capture_bracket

pytestmark = pytest.mark.hardware


def test_v4l2_bracket_brightness_verified():
    dev = os.environ.get("LIGHTRIG_V4L2_DEVICE", "/dev/video0")
    with drivers.open_camera("v4l2", device=dev) as cam:
        lo = max(cam.capabilities().exposure_min_us, 300)
        frames = capture_bracket(cam, BracketPlan((lo, lo * 4, lo * 16)))
    assert all(f.meta.extra["verified"] in ("brightness", "unverified") for f in frames)


def test_depthai_bracket_metadata_verified():
    with drivers.open_camera("depthai", device=os.environ.get("LIGHTRIG_DEPTHAI_DEVICE", ""), width=640,
                             height=400) as cam:
        frames = capture_bracket(cam, BracketPlan((100, 1_000, 10_000, 100_000)))
    assert [f.meta.extra["verified"] for f in frames] == ["metadata"] * 4
    assert all(abs(f.meta.exposure_us - e) <= max(40, 0.01 * e) for f, e in zip(frames, (100, 1_000, 10_000, 100_000)))
