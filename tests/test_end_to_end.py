"""The whole cycle on the simulated rig, judged against the simulator's ground truth."""
import json
from pathlib import Path

import numpy as np
import pytest

from processing.bake import reference
from processing.formats.image_files import read_exr
from processing.formats.take import read_take
from processing.pipeline import process_take
from processing.sphere import equirect
from rig.capture.record import record_sim_take
from rig.cli.main import main


def test_demo_recovers_the_sun(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--seed", "3"]) == 0
    s = json.loads((out / "summary.json").read_text())
    ml = s["comparison"]["main_light"]
    assert ml["direction_error_deg"] < 1.0
    assert abs(ml["irradiance_error_rel"]) < 0.05
    assert s["comparison"]["irradiance_rel_rms_vs_truth"] < 0.05
    maps = json.loads((out / "products" / "maps.json").read_text())
    for k in ("radiance", "irradiance", "sh", "lights", "preview"):
        assert (out / "products" / maps[k]).is_file()
    assert len(maps["specular"]) == 5 and "scene_exposure" in maps
    # the take it names is the demo's own, not the temporary folder it was made in
    assert (Path(maps["source"]["take"]) / "manifest.json").is_file()
    assert Path(maps["source"]["take"]).resolve() == (out / "take").resolve()
    assert (out / "composite.png").is_file() and (out / "composite.exr").is_file()
    # a second demo into the same place is refused unless asked for
    assert main(["demo", "--out", str(out)]) != 0
    assert "already exists" in capsys.readouterr().err


@pytest.mark.parametrize("kind", ["mirror_ball", "fisheye"])
def test_record_and_process_small_takes(tmp_path, kind):
    take_dir = record_sim_take(tmp_path / "take", seed=5, probe=kind, probe_size=256, scene_size=(160, 90))
    take = read_take(take_dir)
    assert [f.exposure_us for f in take.role("probe")] == [10, 100, 1000, 10000, 100000]
    assert all(f.extra["verified"] == "metadata" for f in take.role("probe"))
    p = process_take(take)
    truth = json.loads((take_dir / "truth" / "lights.json").read_text())
    sun = max(truth, key=lambda L: L["irradiance"][1])
    assert reference.angle_deg(p.extraction.lights[0].direction, sun["direction"]) < 1.0
    # the environment matches the truth away from the lights (median per-pixel ratio)
    env_t = read_exr(take_dir / "truth" / "environment.exr")
    env_t = equirect.resample_area(env_t, p.env.height)
    lum_t = equirect.luminance(env_t.astype(np.float64))
    ok = p.env.valid & (lum_t < 50)
    ratio = equirect.luminance(p.env.radiance.astype(np.float64))[ok] / lum_t[ok]
    assert abs(np.median(ratio) - 1) < 0.02
    assert np.isfinite(p.irradiance).all() and (p.irradiance >= 0).all()


def test_render_command_errors_are_one_line(tmp_path, capsys):
    rc = main(["render", str(tmp_path / "none"), "--background", str(tmp_path / "bg.png"), "--out", str(tmp_path / "c.png")])
    err = capsys.readouterr().err
    assert rc != 0 and err.startswith("error: ") and err.count("\n") == 1
    assert not (tmp_path / "c.png").exists()


def test_render_object_specs(tmp_path):
    from processing.render.scene import object_from_table, parse_object_spec

    t = parse_object_spec("sphere radius=0.3 position=0.5,0.3,0 roughness=0.2 metalness=1 albedo=0.9,0.6,0.2")
    o = object_from_table(t, "--object 1", "command line", tmp_path)
    assert o.kind == "sphere" and o.radius == 0.3 and tuple(o.position) == (0.5, 0.3, 0.0)
    assert o.material.roughness == 0.2 and o.material.metalness == 1.0 and o.material.albedo == (0.9, 0.6, 0.2)
    m = object_from_table(parse_object_spec("chair.obj scale=0.5"), "--object 2", "command line", tmp_path)
    assert m.kind == "obj" and m.path == str(tmp_path / "chair.obj") and m.scale == 0.5
    with pytest.raises(Exception, match="key=value"):
        parse_object_spec("sphere radius")


@pytest.mark.parametrize("how", ["reversed", "all_equal"])
def test_exposures_that_contradict_the_frames_are_refused(tmp_path, how, capsys):
    take_dir = record_sim_take(tmp_path / "take", seed=2, probe_size=96, scene_size=(64, 36))
    mp = take_dir / "manifest.json"
    m = json.loads(mp.read_text())
    probe = [f for f in m["frames"] if f["role"] == "probe"]
    ex = [f["exposure_us"] for f in probe]
    for f, e in zip(probe, ex[::-1] if how == "reversed" else [1000] * len(ex)):
        f["exposure_us"] = e
    mp.write_text(json.dumps(m))
    rc = main(["process", str(take_dir), "--out", str(tmp_path / "p")])
    err = capsys.readouterr().err
    assert rc != 0 and "contradicts their exposure times" in err
    assert not (tmp_path / "p").exists()


def test_render_diffuse_only_products(tmp_path):
    from processing.formats import image_files

    image_files.write_exr(tmp_path / "env.exr", np.full((16, 32, 3), 1.0, np.float32))
    assert main(["bake", str(tmp_path / "env.exr"), "--out", str(tmp_path / "p"), "--roughness", ""]) == 0
    image_files.write_png(tmp_path / "bg.png", np.full((60, 80, 3), 128, np.uint8))
    assert main(["render", str(tmp_path / "p"), "--background", str(tmp_path / "bg.png"),
                 "--out", str(tmp_path / "new" / "c.png")]) == 0
    assert (tmp_path / "new" / "c.png").is_file()


def test_default_render_scene_uses_the_take_camera_and_profile_casters():
    from processing.bake.baker import Products
    from processing.render.scene import default_scene, with_products_defaults

    pose = np.eye(4)
    pose[:3, 3] = [0.5, 2.0, 4.0]
    meta = {"scene_camera": {"intrinsics": {"fx": 300.0, "fy": 310.0, "cx": 80.0, "cy": 45.0, "width": 160, "height": 90},
                             "camera_to_world": pose.tolist()}, "plan": {"shadow_casters": 3}}
    p = Products(root=None, irradiance=None, specular=[], dfg=None, sh_irradiance_over_pi=None, lights=[],
                 exposure_scale=None, response=None, meta=meta)
    scene = with_products_defaults(default_scene(), p.meta)
    assert scene.camera.intrinsics(160, 90) == (300.0, 310.0, 80.0, 45.0)
    assert np.allclose(scene.camera.camera_to_world, pose) and scene.shadow_casters == 3
