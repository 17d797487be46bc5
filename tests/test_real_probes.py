"""Bake the real probes in ../shared/data and hold the products to the acceptance metric."""
import json

import numpy as np
import pytest

from processing.bake.baker import BakeOptions, bake
from processing.formats import image_files
from processing.formats.products import write_products
from processing.sphere import envmap, equirect
from tests.conftest import brute_ggx, brute_irradiance, fibonacci, rel_rms


@pytest.mark.parametrize("name", ["grace", "uffizi", "ennis"])
def test_real_probe_products_meet_targets(shared_data, tmp_path, name):
    img = image_files.read_hdr_image(shared_data / "probes" / f"{name}.hdr")
    env = envmap.from_array(img)
    p = bake(env, BakeOptions(roughness=(0.0, 0.25, 0.5, 1.0)))
    n = fibonacci(200)
    ref = brute_irradiance(img, n) / np.pi
    assert rel_rms(equirect.sample(p.irradiance.astype(np.float64), n), ref) <= 0.01
    dirs = n[:40]
    for r, lvl in p.specular:
        if r >= 0.25:
            assert rel_rms(equirect.sample(lvl.astype(np.float64), dirs), brute_ggx(img.astype(np.float64), dirs, r)) <= 0.03
    out = write_products(p, tmp_path / "out")
    maps = json.loads((out / "maps.json").read_text())
    for key in ("radiance", "irradiance", "sh", "lights", "preview"):
        assert (out / maps[key]).is_file()
    sh = json.loads((out / maps["sh"]).read_text())
    assert len(sh["webxr"]) == 27 and np.isfinite(sh["webxr"]).all()
    back = image_files.read_exr(out / maps["irradiance"])
    assert np.array_equal(back, p.irradiance)


def test_grace_hot_spots_become_lights(shared_data):
    img = image_files.read_hdr_image(shared_data / "probes" / "grace.hdr")
    p = bake(envmap.from_array(img), BakeOptions(roughness=(0.0,)))
    total = float((equirect.luminance(img.astype(np.float64)) * equirect.solid_angle(img.shape[0])).sum())
    share = sum(L.luminance for L in p.extraction.lights) / total
    assert share > 0.5  # Grace: a handful of pixels carry most of the power
