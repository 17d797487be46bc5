"""`lightrig capture` on the simulated rig, judged against the simulator's ground truth."""
import json
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from processing.bake import reference
from processing.formats.image_files import read_exr
from processing.formats.take import read_take
from processing.pipeline import process_take
from processing.sphere import equirect
from rig.cli.main import main

WORLD = Path(str(resources.files("rig.defaults") / "world.toml"))


def _cfg(tmp_path, text, name="rig.toml"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


SMALL = """
[probe]
backend = "sim"
options = {width = 64, height = 64, supersample = 1, seed = 3}
[scene]
backend = "sim"
options = {width = 48, height = 27, supersample = 1, seed = 3}
"""


def _run(capsys, *argv):
    rc = main(list(argv))
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_capture_writes_a_verified_take(tmp_path, capsys):
    out = tmp_path / "take"
    rc, so, se = _run(capsys, "capture", "--config", _cfg(tmp_path, SMALL), "--out", str(out))
    assert rc == 0, se
    assert "wrote take" in so and "metadata 5" in so
    take = read_take(out)
    probe = take.role("probe")
    assert [f.exposure_us for f in probe] == [10, 100, 1000, 10000, 100000]
    assert all(f.extra["verified"] == "metadata" and f.extra["requested_exposure_us"] == f.exposure_us for f in probe)
    # the sky is in the noise at 10 and 100 us, so the short pairs share too few pixels to judge
    checks = [f.extra["brightness_check"]["pass"] for f in probe]
    assert False not in checks and checks[-2:] == [True, True]
    assert len(take.role("scene")) == 1
    b = take.manifest["bracket"]
    assert b["mode"] == "fixed" and b["clipped_at_shortest"] is False and b["verification"] == {"metadata": 5}
    assert (out / "truth" / "lights.json").is_file()
    ts = [f.timestamp_ns for f in probe]
    assert all(y > x for x, y in zip(ts, ts[1:]))
    # a second capture into the same place is refused and leaves the take alone
    before = (out / "manifest.json").read_text()
    rc, _, se = _run(capsys, "capture", "--config", _cfg(tmp_path, SMALL), "--out", str(out))
    assert rc != 0 and se.startswith("error: ") and se.count("\n") == 1
    assert (out / "manifest.json").read_text() == before


def test_capture_can_write_uncompressed_tiff_frames(tmp_path, capsys):
    png, tif = tmp_path / "png", tmp_path / "tif"
    for out, fmt in ((png, "png"), (tif, "tiff")):
        rc, _, se = _run(capsys, "capture", "--config", _cfg(tmp_path, SMALL), "--out", str(out), "--frame-format", fmt)
        assert rc == 0, se
    a, b = read_take(png), read_take(tif)
    assert all(f.file.endswith(".tif") for f in b.frames) and all(f.file.endswith(".png") for f in a.frames)
    for fa, fb in zip(a.frames, b.frames):  # the simulated rig is deterministic: the same pixels either way
        assert np.array_equal(a.image(fa), b.image(fb))


def _noise_free(cam, e, g=1.0):
    return cam.sensor.expose(cam.radiance(), int(e), float(g), None)


def _ball(cam):
    p = cam.describe()["probe"]
    h, w = cam.capabilities().height, cam.capabilities().width
    v, u = np.mgrid[0:h, 0:w]
    return (u - p["center_px"][0]) ** 2 + (v - p["center_px"][1]) ** 2 <= p["radius_px"] ** 2


def _world(tmp_path, sun_scale):
    text = WORLD.read_text().replace("radiance = [30000.0, 28500.0, 25500.0]",
                                     f"radiance = [{30000.0 * sun_scale}, {28500.0 * sun_scale}, {25500.0 * sun_scale}]")
    p = tmp_path / f"world-{sun_scale}.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("sun_scale", [1.0, 0.01])
def test_auto_plan_covers_the_range(tmp_path, sun_scale):
    """Shortest frame: the ball's brightest pixel unclipped (noise-free sensor truth) and not
    needlessly dark; longest: the shadow percentile well exposed."""
    from drivers.sim import SimCamera
    from rig.capture.brightness import camera_inverse
    from rig.capture.metering import meter, plan_from_meter

    world = _world(tmp_path, sun_scale)
    with SimCamera(role="probe", world=str(world), width=64, height=64, supersample=1, seed=2) as cam:
        inv, _ = camera_inverse(cam)
        roi = _ball(cam)
        m = meter(cam, inv, roi)
        plan, info = plan_from_meter(m, cam.capabilities(), ev_step=3.0, max_count=9)
    assert info["clipped_at_shortest"] is False and info["shadows_underexposed"] is False
    short, long_ = plan.exposures_us[0], plan.exposures_us[-1]
    top = 255
    img = _noise_free(cam, short)[roi]
    assert img.max() < top
    lin = inv[1][img[..., 1]]
    if short > cam.capabilities().exposure_min_us:
        assert lin.max() > 0.25  # the shortest frame is not needlessly short
    lin_long = np.stack([inv[c][_noise_free(cam, long_)[roi][..., c]] for c in range(3)], -1).mean(-1)
    assert np.percentile(lin_long, 2) >= 0.18 * 0.7
    steps = np.diff(np.log2(plan.exposures_us))
    assert steps.max() <= 3.0 + 0.05 and len(plan.exposures_us) <= 9


def test_sun_clipped_even_at_the_shortest_exposure_is_said(tmp_path, capsys):
    world = _world(tmp_path, 100.0)
    cfg = _cfg(tmp_path, SMALL.replace("seed = 3}", f"seed = 3, world = \"{world}\"}}") + """
[bracket]
mode = "auto"
""")
    out = tmp_path / "take"
    rc, so, se = _run(capsys, "capture", "--config", cfg, "--out", str(out))
    assert rc == 0, se
    b = read_take(out).manifest["bracket"]
    assert b["clipped_at_shortest"] is True and b["mode"] == "auto"
    assert b["exposures_us"][0] == 10  # the camera's shortest
    assert "clipped even at the shortest exposure" in so
    # the truth: the noise-free sensor clips on the ball at 10 us
    from drivers.sim import SimCamera

    cam = SimCamera(role="probe", world=str(world), width=64, height=64, supersample=1)
    assert (_noise_free(cam, 10)[_ball(cam)] == 255).any()


def test_uvc_like_camera_is_verified_by_brightness(tmp_path, capsys):
    plan = "\n[bracket]\nbase_exposure_us = 2000\nev_step = 2.0\ncount = 4\n"
    cfg = _cfg(tmp_path, SMALL.replace("{width = 64", "{frame_metadata = false, width = 64") + plan)
    rc, so, se = _run(capsys, "capture", "--config", cfg, "--out", str(tmp_path / "t1"))
    assert rc == 0, se
    probe = read_take(tmp_path / "t1").role("probe")
    assert [f.exposure_us for f in probe] == [2000, 8000, 32000, 128000]
    assert [f.extra["verified"] for f in probe] == ["brightness"] * 4
    assert all(f.extra["dropped_frames"] >= 3 for f in probe)  # latency 2 + the stale buffer
    cfg = _cfg(tmp_path, SMALL.replace("{width = 64", "{frame_metadata = false, ignore_exposure_requests = true, width = 64")
               + plan, "bad.toml")
    rc, so, se = _run(capsys, "capture", "--config", cfg, "--out", str(tmp_path / "t2"))
    assert rc == 3 and "failed brightness verification" in se and se.count("\n") == 1
    assert not (tmp_path / "t2").exists()


def _offaxis_rig(tmp_path) -> Path:
    src = Path(str(resources.files("rig.defaults") / "sim_rig.toml")).read_text()
    src = src.replace('world = "world.toml"', f'world = "{WORLD}"')
    src = src.replace("ball_fill = 0.9 ", "ball_fill = 0.55\nball_center = [1.0, -0.6, 12.0]\n")
    p = tmp_path / "offaxis_rig.toml"
    p.write_text(src)
    return p


def test_one_camera_mode_cuts_the_probe_from_the_scene_camera(tmp_path, capsys):
    """The ball stands off-axis in one camera's view; the take's probe is the crop, and processing
    it recovers the sun and the sky as the ground truth has them."""
    from drivers.sim import SimCamera

    rig = _offaxis_rig(tmp_path)
    truth_cam = SimCamera(role="probe", rig=str(rig), width=200, height=150, supersample=2)
    ball = truth_cam.describe()["probe"]
    assert ball["center_px"][0] > 120  # really off-centre
    cfg = _cfg(tmp_path, f"""
[probe]
backend = "sim"
[scene]
backend = "sim"
options = {{role = "probe", rig = "{rig}", width = 200, height = 150, supersample = 2, seed = 4}}
[scene_exposure]
auto = false
exposure_us = 20000
[one_camera]
enabled = true
center_px = [{ball['center_px'][0]}, {ball['center_px'][1]}]
radius_px = {ball['radius_px']}
distance = {ball['distance']}
""")
    out = tmp_path / "take"
    rc, so, se = _run(capsys, "capture", "--config", cfg, "--out", str(out))
    assert rc == 0, se
    take = read_take(out)
    x0, y0, x1, y1 = take.manifest["bracket"]["one_camera"]["crop"]
    p = take.probe
    assert np.allclose(p.center_px, [ball["center_px"][0] - x0, ball["center_px"][1] - y0])
    k = take.camera("probe")["intrinsics"]
    full = truth_cam.describe()["camera"]["intrinsics"]
    assert np.isclose(k["cx"], full["cx"] - x0) and np.isclose(k["cy"], full["cy"] - y0)
    img = take.image(take.role("probe")[0])
    assert img.shape[:2] == (y1 - y0, x1 - x0) and take.image(take.role("scene")[0]).shape[:2] == (150, 200)
    prod = process_take(take)
    lights = json.loads((out / "truth" / "lights.json").read_text())
    sun = max(lights, key=lambda L: L["irradiance"][1])
    assert reference.angle_deg(prod.extraction.lights[0].direction, sun["direction"]) < 3.0
    env_t = equirect.resample_area(read_exr(out / "truth" / "environment.exr"), prod.env.height)
    lum_t = equirect.luminance(env_t.astype(np.float64))
    ok = prod.env.valid & (lum_t < 50)
    ratio = equirect.luminance(prod.env.radiance.astype(np.float64))[ok] / lum_t[ok]
    assert abs(np.median(ratio) - 1) < 0.05


@pytest.mark.parametrize("text, words", [
    ("[bracket]\ncuont = 5\n", ["cuont", "[bracket]"]),
    ("[probe]\nbackend = \"gopro\"\n", ["gopro", "v4l2", "depthai"]),
    ("[one_camera]\nenabled = true\n", ["one_camera", "center_px"]),
    ("[bracket]\nmode = \"smart\"\n", ["smart", "auto"]),
    ("[probe]\noptions = {widht = 3}\n", ["widht", "width"]),
    ("[gain]\npolicy = \"auto\"\nvalue = 2.0\nmax = 1.0\n", ["[gain]"]),
])
def test_config_mistakes_are_one_line(tmp_path, capsys, text, words):
    rc, _, se = _run(capsys, "capture", "--config", _cfg(tmp_path, text), "--out", str(tmp_path / "t"))
    assert rc != 0 and se.startswith("error: ") and se.count("\n") == 1
    for w in words:
        assert w in se
    assert not (tmp_path / "t").exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
