"""Issue #15: a take whose probe saw too little of the sphere warns, and its preview marks the
filled (unobserved) region. The truth is the unwrap's own observed mask (``Unwrapped.env.valid``)."""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from processing.formats import preview
from processing.probe import unwrap

WARNING = re.compile(r"the probe did not see (\d+)% of the sphere \(([0-9.]+) sr, over the (\d+)% warning threshold\)")


class _Keep:
    """Hooks that keep the unwrap stage's result (its mask and filled solid angle)."""

    def __init__(self):
        self.u = None

    def unwrapped(self, u):
        self.u = u

    def lights(self, env, extraction):
        return True


def _run(root: Path, probe: str) -> dict:
    from processing.formats.products import write_products
    from processing.formats.take import read_take
    from processing.pipeline import process_take
    from rig.capture.record import record_sim_take

    take = record_sim_take(root / f"take-{probe}", seed=5, probe=probe, probe_size=64, scene_size=(48, 32))
    hooks = _Keep()
    with read_take(take) as t:
        products = process_take(t, hooks=hooks)
    out = root / f"products-{probe}"
    write_products(products, out)
    maps = json.loads((out / "maps.json").read_text())
    return {"take": take, "products": products, "u": hooks.u, "out": out, "maps": maps}


@pytest.fixture(scope="module")
def takes(tmp_path_factory):
    root = tmp_path_factory.mktemp("fill")
    return {probe: _run(root, probe) for probe in ("fisheye", "mirror_ball")}


def _fill_warnings(warnings: list[str]) -> list[re.Match]:
    return [m for m in map(WARNING.search, warnings) if m]


def test_a_fisheye_take_warns_with_the_share_of_the_sphere_it_filled(takes):
    t = takes["fisheye"]
    share = t["maps"]["unobserved_solid_angle_sr"] / (4 * np.pi)
    assert share > unwrap.UNOBSERVED_WARNING_FRACTION  # the case: about 46 %
    found = _fill_warnings(t["maps"].get("warnings", []))
    assert len(found) == 1
    pct, sr, threshold = float(found[0][1]), float(found[0][2]), float(found[0][3])
    assert abs(pct - 100 * share) <= 0.5
    assert abs(sr - t["maps"]["unobserved_solid_angle_sr"]) <= 0.005
    assert abs(sr - t["u"].filled_sr) <= 0.005
    assert threshold == 100 * unwrap.UNOBSERVED_WARNING_FRACTION
    text = found[0].string
    assert "invented by the fill" in text and "mirror ball" in text and "preview.jpg" in text


def test_a_mirror_ball_take_does_not_warn(takes):
    t = takes["mirror_ball"]
    assert 0 < t["u"].filled_sr  # the ball's blind cone is filled too, but it is small
    assert _fill_warnings(t["maps"].get("warnings", [])) == []


def test_the_threshold_is_a_share_of_the_sphere_and_a_parameter():
    quarter = np.pi  # 25 % of 4 pi sr
    assert unwrap.unobserved_warnings(quarter) == []  # "above" the threshold, not at it
    assert len(unwrap.unobserved_warnings(quarter * 1.001)) == 1
    assert unwrap.unobserved_warnings(0.0) == []
    assert unwrap.unobserved_warnings(2 * np.pi, threshold=0.5) == []
    assert WARNING.search(unwrap.unobserved_warnings(2 * np.pi, threshold=0.1)[0])[3] == "10"
    with pytest.raises(ValueError):
        unwrap.unobserved_warnings(1.0, threshold=1.5)


def _changed_blocks(a: np.ndarray, b: np.ndarray, env_hw: tuple[int, int]) -> np.ndarray:
    """Per map pixel, whether any tile pixel it was drawn into differs (the tile is an exact
    integer enlargement of the map here)."""
    h, w = env_hw
    k = a.shape[0] // h
    assert a.shape[:2] == (k * h, k * w) and k >= 4
    diff = (a != b).any(axis=2)
    return diff.reshape(h, k, w, k).any(axis=(1, 3))


def test_the_preview_hatches_exactly_the_filled_region(takes):
    t = takes["fisheye"]
    valid = t["u"].env.valid
    assert valid.shape == (64, 128) and 0.3 < (~valid).mean() < 0.7
    plain, _, env_hw = preview.env_tile(t["products"].env.radiance)
    marked = plain.copy()
    assert preview.mark_filled(marked, valid, env_hw)
    assert env_hw == valid.shape
    np.testing.assert_array_equal(_changed_blocks(marked, plain, env_hw), ~valid)
    region = preview.filled_region(valid, plain.shape[:2], env_hw)
    assert (marked[region] == preview.FILLED_HATCH_RGB).all(axis=1).mean() > 0.2  # the hatch lines
    assert not (marked[~region] == preview.FILLED_HATCH_RGB).all(axis=1).any()
    again = plain.copy()
    assert not preview.mark_filled(again, np.ones_like(valid), env_hw)  # nothing filled: nothing drawn
    np.testing.assert_array_equal(again, plain)


def test_the_contact_sheet_marks_the_filled_region_and_names_it(takes):
    import copy

    import cv2

    t = takes["fisheye"]
    p = t["products"]
    valid = t["u"].env.valid
    seen = copy.copy(p)
    seen.env = copy.copy(p.env)
    seen.env.valid = np.ones_like(valid)
    a, b = preview.contact_sheet(p), preview.contact_sheet(seen)
    y0 = 128  # the brackets' row above the environment tile
    (_, th), base = cv2.getTextSize(preview.ENV_CAPTION_FILLED, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
    band = 2 + th + base + 4  # the caption's darkened band, whose text names the hatch
    diff = (a != b).any(axis=2)
    assert not diff[:y0].any() and not diff[y0 + 256:].any() and not diff[y0:y0 + 256, 512:].any()
    assert diff[y0:y0 + band, :512].any()  # the caption differs: the legend
    tile_a, tile_b = a[y0:y0 + 256, :512].copy(), b[y0:y0 + 256, :512].copy()
    tile_a[:band] = tile_b[:band]
    changed = _changed_blocks(tile_a, tile_b, valid.shape)
    rows = slice(-(-band // 4), None)  # map rows wholly below the caption
    np.testing.assert_array_equal(changed[rows], ~valid[rows])
    # and the file carries it: the hatch's magenta shows inside the region, not outside
    jpg = cv2.cvtColor(cv2.imread(str(t["out"] / "preview.jpg")), cv2.COLOR_BGR2RGB)
    tile = jpg[y0:y0 + 256, :512].astype(int)
    magenta = np.minimum(tile[..., 0], tile[..., 2]) - tile[..., 1] > 40  # JPEG blurs the thin lines' chroma
    region = preview.filled_region(valid, (256, 512), valid.shape)
    region[:band] = False
    assert magenta[region].mean() > 0.25 and magenta[~region].mean() < 0.01


def test_lightrig_process_prints_the_warning_once(takes, tmp_path):
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "rig.cli", "process", str(takes["fisheye"]["take"]), "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    both = r.stdout + r.stderr
    assert len(re.findall(r"warning: the probe did not see \d+% of the sphere", both)) == 1, both
    assert (out / "preview.jpg").is_file()


@pytest.mark.parametrize("height", [1024, 2048])
def test_a_large_maps_hatch_follows_its_mask_where_the_tile_pixel_is_clearly_filled_or_seen(height):
    from processing.sphere import equirect

    d = equirect.directions(height)
    valid = d @ np.array([0.3, 0.5, -0.81]) > -0.2  # a tilted fisheye's circle: an irregular boundary
    tile = np.zeros((256, 512, 3), np.uint8)
    region = preview.filled_region(valid, tile.shape[:2], (256, 512))
    k = height // 256
    seen = valid.reshape(256, k, 512, k).mean(axis=(1, 3))
    clear = (seen < 0.25) | (seen > 0.75)
    assert clear.mean() > 0.9 and 0.2 < region.mean() < 0.8
    agree = region[clear] == (seen[clear] < 0.5)
    if k <= 4:  # an area average of the mask itself: exact
        assert agree.all()
    else:  # past 4x the mask is subsampled first, as the radiance it is drawn on (``_shrink``)
        assert agree.mean() > 0.995
