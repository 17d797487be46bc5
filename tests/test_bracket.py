"""Bracket plans, the brightness check (analytic cases) and self-verification against the sim."""
import numpy as np
import pytest

from drivers.base import Capabilities
from drivers.sim import SimCamera
from processing.errors import DeviceError
from processing.formats.take import Frame, FrameMetadata
from processing.hdr.response import inverse_table
from rig.capture.bracket import BracketPlan, capture_bracket, quantise
from rig.capture.brightness import brightness_ratio, check_pair
from rig.capture.metering import MeterResult, plan_from_meter


def test_plan_validation():
    assert BracketPlan.geometric(10, 3, 1.0).exposures_us == (10, 20, 40)
    assert BracketPlan((100, 100), gains=(1.0, 2.0)).gain_for(1) == 2.0
    for bad in [dict(exposures_us=()), dict(exposures_us=(100, 50)), dict(exposures_us=(100, 100)),
                dict(exposures_us=(10.5,)), dict(exposures_us=(10, 20), gains=(1.0,)),
                dict(exposures_us=(10,), gain=float("nan"))]:
        with pytest.raises(DeviceError):
            BracketPlan(**bad)


def test_quantise_respects_step_and_range():
    caps = Capabilities(15, 1000, 10, 1.0, 1.0, 8, 8, 8, True)
    assert quantise(1, caps) == 20 and quantise(1234, caps) == 1000 and quantise(154, caps) == 150


def test_brightness_ratio_is_exact_on_a_linear_camera():
    """Codes c and 4c through a linear response: the ratio is 4 whatever the clipping of b."""
    rng = np.random.default_rng(0)
    a = rng.integers(3, 120, (40, 50, 3)).astype(np.uint8)
    b = np.minimum(a.astype(int) * 4, 255).astype(np.uint8)  # many clipped in b: they must be ignored
    inv = inverse_table({"model": "linear"})
    r, n = brightness_ratio(a, b, inv)
    assert r == pytest.approx(4.0, rel=0.02) and n > 500
    # through a gamma response the codes differ, the ratio of linear values must not
    inv_g = inverse_table({"model": "gamma", "gamma": 2.2})
    lin = rng.uniform(0.02, 0.2, (40, 50, 3))
    enc = lambda x: np.round(np.clip(x, 0, 1) ** (1 / 2.2) * 255).astype(np.uint8)  # noqa: E731
    r, _ = brightness_ratio(enc(lin), enc(lin * 3.0), inv_g)
    assert r == pytest.approx(3.0, rel=0.03)
    assert brightness_ratio(np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4, 3), np.uint8), inv)[0] is None


def test_check_pair_always_fails_a_frame_that_did_not_move():
    inv = inverse_table({"model": "linear"})
    img = np.random.default_rng(1).integers(10, 200, (20, 20, 3)).astype(np.uint8)
    for ratio in (1.5, 2.0, 10.0):  # even small steps: tolerance is at most half the step
        a = Frame(img, FrameMetadata(1000, 1.0, 0, 0))
        b = Frame(img.copy(), FrameMetadata(int(1000 * ratio), 1.0, 1, 1))
        assert check_pair(a, b, inv, response_known=False).passed is False


def _uvc_sim(**kw):
    return SimCamera(role="probe", width=48, height=48, supersample=1, frame_metadata=False, seed=5, **kw)


def _exposure_of(cam, img, cands):
    err = [np.abs(cam.sensor.expose(cam.radiance(), e, 1.0, None).astype(float) - img).mean() for e in cands]
    return cands[int(np.argmin(err))]


def test_sim_without_metadata_verified_against_its_pixels():
    """A UVC-like sim (late controls, stale first frame, metadata = the request): the bracket's frames
    really have their exposures (judged from the pixels against noise-free renderings)."""
    plan = BracketPlan((2000, 8000, 32000, 128000))
    with _uvc_sim(latency_frames=3) as cam:
        frames = capture_bracket(cam, plan)
    for f, e in zip(frames, plan.exposures_us):
        assert f.meta.extra["verified"] == "brightness"
        assert _exposure_of(cam, f.image, list(plan.exposures_us) + [10000]) == e


def test_sim_that_drains_too_little_is_caught_then_fixed_by_retries():
    from dataclasses import replace

    with _uvc_sim(latency_frames=3) as cam:
        cam._caps = replace(cam._caps, drain_frames=0)  # a driver that underestimates its latency
        frames = capture_bracket(cam, BracketPlan((2000, 8000, 32000)), retries=3)
    assert [_exposure_of(cam, f.image, [2000, 8000, 32000, 10000]) for f in frames] == [2000, 8000, 32000]
    assert any(f.meta.extra.get("attempts", 1) > 1 for f in frames)


def test_metadata_camera_that_ignores_requests_never_settles():
    with SimCamera(role="probe", width=32, height=32, supersample=1, ignore_exposure_requests=True) as cam:
        with pytest.raises(DeviceError, match="never settled"):
            capture_bracket(cam, BracketPlan((1000, 4000)), timeout_s=1.0)


def test_plan_from_meter_analytic():
    """Rates chosen by hand: brightest 1e5 /s, shadows 10 /s: 8 us .. 18 ms at <= 3 EV steps."""
    caps = Capabilities(1, 1_000_000, 1, 1.0, 8.0, 8, 8, 8, True)
    plan, info = plan_from_meter(MeterResult(1e5, False, 10.0), caps, ev_step=3.0, max_count=9,
                                 highlight_headroom=0.8, shadow_target=0.18)
    assert plan.exposures_us[0] == 8 and plan.exposures_us[-1] == pytest.approx(18_000, rel=0.01)
    assert np.diff(np.log2(plan.exposures_us)).max() <= 3.05 and not info["clipped_at_shortest"]
    # a source too bright for 1 us: said, and the shortest is the camera's shortest
    plan, info = plan_from_meter(MeterResult(5e6, True, 10.0), caps)
    assert info["clipped_at_shortest"] and plan.exposures_us[0] == 1
    # shadows beyond the longest exposure: the auto gain policy raises the gain of the long frames
    plan, info = plan_from_meter(MeterResult(1e3, False, 0.02), caps, gain_policy="auto", gain_max=4.0)
    assert plan.exposures_us[-1] == 1_000_000 and plan.gain_for(len(plan.exposures_us) - 1) == 4.0
    assert info["shadows_underexposed"]  # 9 s needed, 4 s-equivalent reachable
    assert plan.gain_for(0) == 1.0
