"""RAW takes end to end: the simulator writes the probe bracket as DNG mosaics, `lightrig process`
reads them (size-checked before decoding, developed to linear 16-bit), and the products are judged
against the simulator's ground truth."""
import json
import os

import numpy as np
import pytest

from processing.bake import reference
from processing.errors import TakeError
from processing.formats.image_files import read_exr
from processing.formats.take import read_take
from processing.sphere import equirect
from rig.cli.main import main

pytest.importorskip("rawpy")
pytest.importorskip("tifffile")


def _small_rig(tmp_path):
    rig = tmp_path / "rig.toml"
    rig.write_text("[probe]\nwidth = 256\nheight = 256\n[scene]\nwidth = 160\nheight = 90\n")
    return rig


def _angle_deg(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def test_a_simulated_raw_take_processes_to_the_truth(tmp_path, capsys):
    take, out = tmp_path / "take", tmp_path / "products"
    assert main(["sim", "record", "--raw", "--seed", "5", "--rig", str(_small_rig(tmp_path)), "--out", str(take)]) == 0
    assert "probe bracket" in capsys.readouterr().err  # one progress line per stage, as for PNG takes
    m = json.loads((take / "manifest.json").read_text())
    probe = [f for f in m["frames"] if f["role"] == "probe"]
    assert all(f["file"].endswith(".dng") for f in probe) and m["cameras"]["probe"]["response"] == {"model": "linear"}
    assert main(["process", str(take), "--out", str(out)]) == 0, capsys.readouterr().err
    maps = json.loads((out / "maps.json").read_text())
    env = read_exr(out / maps["radiance"]).astype(np.float64)
    truth = equirect.resample_area(read_exr(take / "truth" / "environment.exr"), env.shape[0]).astype(np.float64)
    lum, lum_t = equirect.luminance(env), equirect.luminance(truth)
    ok = (lum_t < 50) & (lum_t > 0)  # away from the lights, which the unwrap spreads
    ratio = lum[ok] / lum_t[ok]
    assert abs(np.median(ratio) - 1) < 0.02, np.median(ratio)  # the absolute scale from the RAW levels and manifest
    assert np.isfinite(env).all()
    sun = max(json.loads((take / "truth" / "lights.json").read_text()), key=lambda L: L["irradiance"][1])
    lights = json.loads((out / maps["lights"]).read_text())
    first = lights[0] if isinstance(lights, list) else lights["lights"][0]
    assert _angle_deg(first["direction"], sun["direction"]) < 1.0
    # merged per photosite, the sun is measured, not clipped: the developed frames' white balance pushed
    # its red and blue past 65535, so the frame-domain merge flagged it and gave it 7% too much (seeds 1, 2, 5)
    assert maps["merge"]["domain"].startswith("mosaic")
    e_sun = float((np.asarray(sun["irradiance"]) - sun["background_irradiance"]) @ reference.LUMA)
    e_got = float(np.asarray(first["irradiance"]) @ reference.LUMA)
    assert not first["clipped"] and abs(e_got / e_sun - 1) < 0.03, (first, e_sun)
    n = reference.fibonacci_sphere(200)
    irr = equirect.sample(read_exr(out / maps["irradiance"]).astype(np.float64), n)
    full_truth = read_exr(take / "truth" / "environment.exr").astype(np.float64)
    assert reference.rel_rms(irr, reference.irradiance(full_truth, n) / np.pi) < 0.03  # was 0.066-0.076


def test_raw_frames_are_checked_before_decoding(tmp_path):
    from sim.raw_take import record_raw_take

    take = record_raw_take(tmp_path / "take", seed=1, probe_size=64, scene_size=(32, 18))
    img = read_take(take).image(read_take(take, load_images=False).role("probe")[0])
    assert img.shape == (64, 64, 3) and img.dtype == np.uint16
    # a hostile DNG: garbage under a RAW name, refused in one line before any decoding
    (take / "probe_001.dng").write_bytes(b"II*\x00" + os.urandom(200))
    with pytest.raises(TakeError) as exc:
        read_take(take)
    assert exc.value.kind == "unreadable_image" and "not a RAW file LibRaw reads" in str(exc.value)
    assert "\n" not in str(exc.value)


def test_a_raw_frame_declaring_too_many_photosites_is_refused_unread(tmp_path, monkeypatch):
    from processing.formats import limits
    from sim.raw_take import record_raw_take

    take = record_raw_take(tmp_path / "take", seed=1, probe_size=64, scene_size=(32, 18))
    monkeypatch.setattr(limits, "MAX_FRAME_PIXELS", 64 * 64 - 1)
    with pytest.raises(TakeError) as exc:
        read_take(take)
    assert exc.value.kind == "too_large" and "photosites" in str(exc.value)


def test_sim_record_raw_without_tifffile_says_what_to_install(tmp_path, monkeypatch, capsys):
    import sys

    monkeypatch.setitem(sys.modules, "tifffile", None)
    assert main(["sim", "record", "--raw", "--rig", str(_small_rig(tmp_path)), "--out", str(tmp_path / "t")]) != 0
    err = capsys.readouterr().err
    assert "pip install tifffile" in err and err.count("\n") == 1 and not (tmp_path / "t").exists()


def _bracket(tmp_path, base_us: int, ev_step: float, count: int):
    cfg = tmp_path / "bracket.toml"
    cfg.write_text(f"[bracket]\ncount = {count}\nbase_exposure_us = {base_us}\nev_step = {ev_step}\n")
    return cfg


def test_a_sun_clipped_in_every_raw_frame_is_flagged_with_its_physical_bound(tmp_path):
    from processing.hdr.raw import SATURATION_MARGIN
    from processing.pipeline import capture_from_take, process_take, unwrap_capture
    from sim.raw_take import record_raw_take

    # 1, 2 and 4 ms: the sun's photosites clip in every frame
    take = record_raw_take(tmp_path / "take", seed=3, config=_bracket(tmp_path, 1000, 1.0, 3), probe_size=64,
                           scene_size=(32, 18))
    rpu = json.loads((take / "manifest.json").read_text())["cameras"]["probe"]["radiance_per_unit"]
    sun = max(json.loads((take / "truth" / "lights.json").read_text()), key=lambda L: L["irradiance"][1])
    with read_take(take) as t:
        m = unwrap_capture(capture_from_take(t)).merged
        products = process_take(t)
    assert m.meta["domain"].startswith("mosaic") and m.clipped.any()
    # the clipping level (full scale less the margin, the least amplified channel) over the shortest
    # exposure, in every channel: below the sun's true radiance, as a lower bound must be
    bound = (1 - SATURATION_MARGIN) / 1e-3 * rpu
    assert np.allclose(m.radiance[m.clipped], bound, rtol=1e-5)
    assert bound <= min(sun["radiance"])
    assert products.env.clipped.any() and products.extraction.lights[0].clipped
    assert _angle_deg(products.extraction.lights[0].direction, sun["direction"]) < 3.0
    assert np.isfinite(products.env.radiance).all()


def _rewrite_manifest(take, edit):
    m = json.loads((take / "manifest.json").read_text())
    edit(m)
    (take / "manifest.json").write_text(json.dumps(m))


def test_a_raw_frame_whose_own_exposure_contradicts_the_manifest_is_refused(tmp_path):
    from processing.pipeline import process_take
    from sim.raw_take import record_raw_take

    # 1 EV apart (10 to 160 ms): most photosites well exposed in every frame, for the screen to judge by
    take = record_raw_take(tmp_path / "take", seed=1, config=_bracket(tmp_path, 10000, 1.0, 5), probe_size=64,
                           scene_size=(32, 18))

    def quadruple(m):
        m["frames"][2]["exposure_us"] *= 4
    _rewrite_manifest(take, quadruple)
    with read_take(take) as t, pytest.raises(TakeError) as exc:
        process_take(t)
    msg = str(exc.value)
    assert exc.value.kind == "exposures" and "probe_002.dng says 0.04 s, the manifest 160000 us" in msg, msg
    assert "\n" not in msg

    # a manifest whose exposures were taken from the files is not second-guessed: the merge's screen
    # then finds the one frame whose photosites contradict it, and leaves it out
    def from_files(m):
        m["frames"][2]["exposure_source"] = "exif"
    _rewrite_manifest(take, from_files)
    with read_take(take) as t:
        products = process_take(t)
    assert 2 not in products.meta["merge"]["frames_used"]
    assert any("frame 2" in w for w in products.meta["warnings"]), products.meta["warnings"]


def test_raw_takes_keep_the_bracket_checks(tmp_path):
    from processing.pipeline import process_take
    from sim.raw_take import record_raw_take

    dark = record_raw_take(tmp_path / "dark", seed=1, config=_bracket(tmp_path, 1, 1.0, 2), probe_size=64,
                           scene_size=(32, 18))
    with read_take(dark) as t, pytest.raises(TakeError) as exc:
        process_take(t)
    assert exc.value.kind == "all_black", exc.value
    white = record_raw_take(tmp_path / "white", seed=1, config=_bracket(tmp_path, 1_000_000, 1.0, 2), probe_size=64,
                            scene_size=(32, 18))
    with read_take(white) as t, pytest.raises(TakeError) as exc:
        process_take(t)
    assert exc.value.kind == "all_white", exc.value

    # exposures reversed (and said to come from the files, so only the photosites can tell)
    take = record_raw_take(tmp_path / "take", seed=1, probe_size=64, scene_size=(32, 18))

    def reverse(m):
        probe = [f for f in m["frames"] if f["role"] == "probe"]
        for f, us in zip(probe, [f["exposure_us"] for f in probe][::-1]):
            f["exposure_us"], f["exposure_source"] = us, "exif"
    _rewrite_manifest(take, reverse)
    with read_take(take) as t, pytest.raises(TakeError) as exc:
        process_take(t)
    assert exc.value.kind == "exposures" and "contradicts their exposure times" in str(exc.value), exc.value


def test_a_raw_take_merges_with_its_sensor_noise_and_refuses_a_malformed_one(tmp_path):
    from processing.pipeline import capture_from_take, process_take
    from sim.raw_take import record_raw_take

    take = record_raw_take(tmp_path / "take", seed=2, probe_size=64, scene_size=(32, 18))
    noise = json.loads((take / "manifest.json").read_text())["cameras"]["probe"]["raw"]["noise"]
    with read_take(take) as t:
        products = process_take(t)
    assert products.meta["merge"]["noise"] == noise  # the simulated sensor's full well and read noise

    def loud(m):
        m["cameras"]["probe"]["raw"]["noise"] = {"shot": -1.0, "read": 0.0}
    _rewrite_manifest(take, loud)
    with read_take(take) as t, pytest.raises(TakeError) as exc:
        capture_from_take(t)
    assert exc.value.kind == "manifest" and "cameras.probe.raw.noise" in str(exc.value) and "\n" not in str(exc.value)


def test_a_take_of_non_bayer_raw_frames_merges_their_developed_frames_and_checks_their_exposures(tmp_path):
    from fractions import Fraction

    from processing.pipeline import capture_from_take, process_take
    from sim.dng import CFA_XTRANS, dng_bytes
    from sim.raw_take import record_raw_take

    take = record_raw_take(tmp_path / "take", seed=4, probe_size=72, scene_size=(32, 18))
    m = json.loads((take / "manifest.json").read_text())
    with read_take(take) as t:  # the same photosites, said to lie under an X-Trans filter
        for rec in t.role("probe"):
            raw = t.raw_frame(rec).mosaic
            (take / rec.file).write_bytes(dng_bytes(raw.raw, 512, 15600, Fraction(rec.exposure_us, 10**6),
                                                    cfa=CFA_XTRANS))
    with read_take(take) as t:
        cap = capture_from_take(t)
        assert cap.raw is None and all(f.dtype == np.uint16 for f in cap.frames)
        products = process_take(t)
    assert not products.meta["merge"].get("domain") and np.isfinite(products.env.radiance).all()

    m["frames"][1]["exposure_us"] *= 4
    (take / "manifest.json").write_text(json.dumps(m))
    with read_take(take) as t, pytest.raises(TakeError) as exc:
        capture_from_take(t)
    assert exc.value.kind == "exposures" and "probe_001.dng" in str(exc.value)


def test_the_pipeline_checks_a_raw_take_on_quick_looks_and_develops_nothing(tmp_path):
    from fractions import Fraction

    from processing.formats.raw_frames import decode_raw, quicklook16
    from processing.pipeline import process_take
    from sim.dng import dng_bytes
    from sim.raw_take import record_raw_take

    # a flat field: each 2 x 2 block one pixel at (raw - black) / (white - black) of full scale
    flat = np.full((64, 96), 3000, np.uint16)
    flat[10, 20] = 15600  # one clipped photosite: its block is white
    q = quicklook16(decode_raw(dng_bytes(flat, 512, 15600, Fraction(1, 100))).mosaic)
    assert q.shape == (32, 48, 3) and q.dtype == np.uint16
    level = round((3000 - 512) / (15600 - 512) * 65535)
    assert (q[5, 10] == 65535).all() and np.abs(q.astype(int) - level)[np.arange(32) != 5].max() <= 1

    take = record_raw_take(tmp_path / "take", seed=1, probe_size=64, scene_size=(32, 18))
    with read_take(take) as t:
        products = process_take(t)
        assert not any(name.endswith(".dng") for name in t.images)  # no probe frame was developed
        assert t.image(t.role("probe")[0]).shape == (64, 64, 3)  # one is when asked for
    assert products.preview_inputs["brackets"][0][1].shape == (32, 32, 3)
