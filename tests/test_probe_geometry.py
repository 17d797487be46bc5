"""The typed probe geometry: records round-trip, bad records get one line, and each model's
footprint is the set of pixels its own unwrap reads."""
from __future__ import annotations

import math

import numpy as np
import pytest

from processing.errors import InputError
from processing.probe.geometry import EquidistantFisheye, MirrorBall, Omnidir, OpenCVFisheye, probe_from_json

R_PW = np.diag([1.0, -1.0, -1.0])  # camera looking along world -Z
RECORDS = {
    "mirror_ball": {"type": "mirror_ball", "center_px": [60.5, 58.0], "radius_px": 50.0, "distance": 9.0},
    "orthographic": {"type": "mirror_ball", "center_px": [60.0, 60.0], "radius_px": 40.0, "distance": None},
    "equidistant": {"type": "fisheye", "model": "equidistant", "center_px": [64.0, 60.0], "focal_px": 36.0,
                    "fov_deg": 190.0},
    "opencv_fisheye": {"type": "fisheye", "model": "opencv_fisheye", "K": {"fx": 37.0, "fy": 35.0, "cx": 63.0, "cy": 61.0,
                                                                           "alpha": 0.01},
                       "D": [0.05, -0.01, 0.002, -0.0005], "fov_deg": 200.0},
    "omnidir": {"type": "fisheye", "model": "omnidir", "K": {"fx": 30.0, "fy": 31.0, "cx": 64.0, "cy": 60.0, "s": 0.2},
                "D": [-0.05, 0.01, 0.001, -0.001], "xi": 0.8, "fov_deg": 220.0},
}
TYPES = {"mirror_ball": MirrorBall, "orthographic": MirrorBall, "equidistant": EquidistantFisheye,
         "opencv_fisheye": OpenCVFisheye, "omnidir": Omnidir}


@pytest.mark.parametrize("name", RECORDS)
def test_records_round_trip_to_equal_objects(name):
    g = probe_from_json(RECORDS[name])
    assert type(g) is TYPES[name]
    assert probe_from_json(g.to_json()) == g and hash(probe_from_json(g.to_json())) == hash(g)
    assert g.to_json()["type"] == RECORDS[name]["type"]


@pytest.mark.parametrize("name", RECORDS)
def test_the_footprint_is_what_the_unwrap_reads(name):
    g = probe_from_json(RECORDS[name])
    h, w = 120, 128
    fp = g.footprint(h, w)
    table = g.remap_table(R_PW, 48, 3)
    spans = table.footprint_spans(w, h)
    read = np.zeros((h, w), bool)
    for y, (x0, x1) in enumerate(spans):
        read[y, x0:x1] = True
    # every pixel the unwrap's samples land in is in the footprint, up to the bilinear taps' one
    # pixel beyond it; and the footprint holds little the unwrap never reads
    grown = np.zeros_like(fp)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            grown |= np.roll(np.roll(fp, dy, 0), dx, 1)
    assert not (read & ~grown).any()
    assert np.count_nonzero(fp & ~read) <= 0.03 * np.count_nonzero(fp)


def test_an_equidistant_lens_is_an_opencv_fisheye_without_distortion():
    eq = probe_from_json(RECORDS["equidistant"])
    kb = OpenCVFisheye(36.0, 36.0, 64.0, 60.0, 0.0, (0.0, 0.0, 0.0, 0.0), 190.0)
    rng = np.random.default_rng(1)
    d = rng.normal(size=(400, 3))
    for a, b in zip(eq.project(d), kb.project(d)):
        assert np.allclose(a, b)
    assert np.count_nonzero(eq.footprint(120, 128) ^ kb.footprint(120, 128)) <= 2 * math.pi * 36 * math.radians(95)
    assert eq.default_env_height() == kb.default_env_height() and eq.pixels_per_sr == kb.pixels_per_sr


def test_cropping_moves_the_probe_and_nothing_else():
    for name in RECORDS:
        g = probe_from_json(RECORDS[name])
        c = g.cropped(10, 4)
        fp, fc = g.footprint(120, 128), c.footprint(120, 128)
        assert np.array_equal(fp[4:, 10:], fc[:-4, :-10]) or np.count_nonzero(fp[4:, 10:] ^ fc[:-4, :-10]) <= 3
        assert c.pixels_per_radian == g.pixels_per_radian


def test_a_ball_leaving_the_frame_is_named():
    g = probe_from_json(RECORDS["mirror_ball"])
    g.check_frame(128, 120)
    with pytest.raises(InputError, match="leaves the 100x100 frame"):
        g.check_frame(100, 100)


@pytest.mark.parametrize("record, words", [
    ([1, 2], "must be an object"),
    ({"type": "cube"}, "unknown probe type"),
    ({"type": "mirror_ball", "center_px": [1, 2], "radius_px": -1}, "radius_px"),
    ({"type": "mirror_ball", "center_px": [1], "radius_px": 5}, "center_px"),
    ({"type": "mirror_ball", "center_px": [1, 2], "radius_px": 5, "distance": 0.5}, "distance"),
    ({"type": "fisheye", "model": "pinhole", "fov_deg": 100}, "unknown fisheye model"),
    ({"type": "fisheye", "model": "equidistant", "center_px": [1, 2], "focal_px": 10, "fov_deg": 400}, "fov_deg"),
    ({"type": "fisheye", "model": "opencv_fisheye", "fov_deg": 180, "D": []}, "needs 'K'"),
    ({"type": "fisheye", "model": "opencv_fisheye", "fov_deg": 180, "K": {"fx": 1, "fy": 1, "cx": 0, "cy": 0},
      "D": [1, 2, 3, 4, 5]}, "'D'"),
    ({"type": "fisheye", "model": "omnidir", "fov_deg": 180, "K": {"fx": 1, "fy": 1, "cx": 0, "cy": 0}}, "xi"),
    ({"type": "fisheye", "model": "omnidir", "fov_deg": 180, "K": {"fx": -1, "fy": 1, "cx": 0, "cy": 0}, "xi": 1},
     "positive"),
])
def test_bad_records_are_one_line(record, words):
    with pytest.raises(InputError, match=words) as e:
        probe_from_json(record)
    assert "\n" not in str(e.value)
