"""JPEG's 8 x 8 grid told from the pixels (processing.formats.jpeg_trace).

Truths: frames with sensor-like noise encoded by OpenCV's libjpeg at known qualities and grid
placements, against the same frames kept lossless, demosaiced, cropped or resized; and frames
built block by block with no high frequencies inside the blocks (what coarse quantisation leaves),
independent of any codec.
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from processing.formats.jpeg_trace import THRESHOLD, jpeg_trace


def _camera_frame(seed: int = 0, h: int = 480, w: int = 640, noise: float = 1.2) -> np.ndarray:
    """RGB codes: a smooth lit room with a few hard-edged shapes, and sensor noise."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    base = 90 + 60 * np.sin(3 * xx + 1) * np.cos(2 * yy) + 30 * yy
    base = base + 50 * ((xx - 0.5) ** 2 + (yy - 0.35) ** 2 < 0.02) - 40 * (np.abs(xx - 0.2) + np.abs(yy - 0.5) < 0.08)
    rgb = np.stack([base * 1.05, base, base * 0.85], axis=-1) + rng.normal(0, noise, (h, w, 3))
    return np.clip(np.round(rgb), 0, 255).astype(np.uint8)


def _jpeg(codes: np.ndarray, quality: int) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(codes[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])


@pytest.mark.parametrize("quality", [30, 70, 90, 95])
def test_a_jpeg_s_pixels_show_its_grid(quality):
    t = jpeg_trace(_jpeg(_camera_frame(), quality))
    assert t.found and t.ratio < THRESHOLD
    assert t.offset == (0, 0)


def test_a_jpeg_cropped_off_its_grid_shows_it_where_it_moved():
    t = jpeg_trace(np.ascontiguousarray(_jpeg(_camera_frame(1), 90)[3:, 5:]))
    assert t.found
    assert t.offset == (5, 3)


@pytest.mark.parametrize("how", ["lossless", "grey", "demosaiced", "cropped", "halved", "16-bit"])
def test_a_camera_s_own_pixels_show_no_grid(how):
    c = _camera_frame(2)
    if how == "grey":
        c = cv2.cvtColor(c, cv2.COLOR_RGB2GRAY)
    elif how == "demosaiced":
        raw = np.empty(c.shape[:2], np.uint8)
        raw[0::2, 0::2], raw[0::2, 1::2], raw[1::2, 0::2], raw[1::2, 1::2] = (
            c[0::2, 0::2, 0], c[0::2, 1::2, 1], c[1::2, 0::2, 1], c[1::2, 1::2, 2])
        c = cv2.cvtColor(raw, cv2.COLOR_BayerBG2RGB)
    elif how == "cropped":
        c = np.ascontiguousarray(c[3:, 5:])
    elif how == "halved":
        c = cv2.resize(c, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    elif how == "16-bit":
        c = (c.astype(np.uint16) * 257 + np.random.default_rng(3).integers(0, 257, c.shape)).astype(np.uint16)
    t = jpeg_trace(c)
    assert np.isfinite(t.ratio) and not t.found
    assert t.ratio > 0.9


def test_blocks_without_fine_detail_on_a_grid_are_found_without_any_codec():
    # every 8 x 8 block a plane of its own (what coarse steps at the high frequencies leave),
    # with a step between blocks: detail only across the grid's seams, which sits at (2, 6)
    rng = np.random.default_rng(4)
    h, w = 256, 320
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    by, bx = (yy - 2) // 8, (xx - 6) // 8
    a, gx, gy = (rng.uniform(60, 190, (h // 8 + 1, w // 8 + 1)), rng.uniform(-2, 2, (h // 8 + 1, w // 8 + 1)),
                 rng.uniform(-2, 2, (h // 8 + 1, w // 8 + 1)))
    iy, ix = by.astype(int) + 1, bx.astype(int) + 1
    img = a[iy, ix] + gx[iy, ix] * ((xx - 6) % 8 - 3.5) + gy[iy, ix] * ((yy - 2) % 8 - 3.5)
    t = jpeg_trace(np.clip(np.round(img), 1, 254).astype(np.uint8))
    assert t.found and t.ratio < 0.2
    assert t.offset == (2, 6)


def test_a_flat_or_tiny_frame_gets_no_verdict():
    for c in (np.full((240, 320, 3), 128, np.uint8), np.zeros((20, 20), np.uint8)):
        t = jpeg_trace(c)
        assert np.isnan(t.ratio) and not t.found


@pytest.mark.parametrize("bad", [np.zeros((64, 64), np.float32), np.zeros((64, 64, 2), np.uint8), np.zeros(64, np.uint8)])
def test_what_is_not_8_or_16_bit_grey_or_rgb_is_refused(bad):
    with pytest.raises(ValueError):
        jpeg_trace(bad)


def test_a_real_camera_s_frames_show_no_grid_until_they_go_through_jpeg():
    # Debevec & Malik's Memorial Church bracket: 16 real exposures, saved losslessly
    from pathlib import Path

    from processing.formats.image_files import read_ldr_image

    frames = sorted((Path(__file__).resolve().parents[1].parent / "shared" / "data" / "memorial").glob("*.png"))
    if not frames:
        pytest.skip("../shared/data/memorial is absent (the project's shared real data)")
    for f in frames:
        c = read_ldr_image(f)
        kept, lossy = jpeg_trace(c), jpeg_trace(_jpeg(c, 90))
        assert not kept.found and kept.ratio > 0.85, f.name
        assert lossy.found, f.name
