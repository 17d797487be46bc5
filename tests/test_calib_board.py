"""The board definition and true-size printing, checked against the physical numbers of the spec."""
import re
import struct
import zlib

import numpy as np
import pytest

from processing.errors import InputError
from rig.calibration.board import BallMarker, BoardSpec, board_image, write_board
from rig.calibration.intrinsics import detect_charuco


def test_packaged_default_board_is_valid():
    spec = BoardSpec.from_toml(None)
    assert spec.n_corners == (spec.squares_x - 1) * (spec.squares_y - 1)
    assert spec.ball_marker.id >= spec.n_markers  # not one of the board's own markers


@pytest.mark.parametrize("text, words", [
    ("[board]\nsquares_x = 2\n", "at least 3"),
    ("[board]\nmarker_length_m = 0.05\n", "smaller than"),
    ("[board]\nsquares_x = 20\nsquares_y = 20\ndictionary = 'DICT_4X4_50'\n", "larger dictionary"),
    ("[board]\ncolour = 'red'\n", "unknown key 'colour'"),
    ("[board]\ndictionary = 'DICT_9X9_1'\n", "unknown ArUco dictionary"),
    ("[ball_marker]\nball_offset_m = [0.1, 0.2]\n", "ball_offset_m"),
    ("[board]\nsquares_x = 'eight'\n", "wrong type"),
    ("[boards]\n", "unknown table"),
])
def test_bad_board_files_are_one_line_errors(tmp_path, text, words):
    p = tmp_path / "b.toml"
    p.write_text(text)
    with pytest.raises(InputError, match=words) as e:
        BoardSpec.from_toml(p)
    assert "\n" not in str(e.value)


def _png_chunks(data: bytes) -> dict:
    out, i = {}, 8
    while i < len(data):
        n = struct.unpack(">I", data[i:i + 4])[0]
        out[data[i + 4:i + 8]] = data[i + 8:i + 8 + n]
        i += 12 + n
    return out


def test_png_is_true_size_and_detectable(tmp_path):
    spec = BoardSpec(5, 4, 0.02, 0.015, "DICT_4X4_50", ball_marker=BallMarker(id=40))
    dpi = 150.0
    p = write_board(spec, tmp_path / "b.png", dpi=dpi, margin_mm=5.0)
    data = p.read_bytes()
    ppm = struct.unpack(">IIB", _png_chunks(data)[b"pHYs"])
    assert ppm[0] == ppm[1] == round(dpi / 0.0254) and ppm[2] == 1
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    px_per_m = dpi / 0.0254
    margin = round(0.005 * px_per_m)
    assert img.shape == (round(0.08 * px_per_m) + 2 * margin, round(0.10 * px_per_m) + 2 * margin)
    det = detect_charuco(img, spec)
    assert det.n == spec.n_corners
    # corner spacing on the print is the square length at this resolution
    k = np.argsort(det.ids)
    pts = det.image_points[k]
    step = np.linalg.norm(np.diff(pts[:spec.squares_x - 1], axis=0), axis=1)
    assert np.allclose(step, 0.02 * px_per_m, atol=0.6)


def test_pdf_page_and_image_have_physical_size(tmp_path):
    spec = BoardSpec.from_toml(None)
    p = write_board(spec, tmp_path / "b.pdf", dpi=200, paper="a4", margin_mm=10)
    data = p.read_bytes()
    assert data.startswith(b"%PDF-1.4") and data.rstrip().endswith(b"%%EOF")
    media = [float(v) for v in re.search(rb"/MediaBox \[([^\]]+)\]", data).group(1).split()]
    # the 240 x 180 mm board plus margins fits A4 only in landscape
    assert media[2:] == pytest.approx([297 / 25.4 * 72, 210 / 25.4 * 72], abs=0.01)
    a, _, _, d, _, _ = (float(v) for v in re.search(rb"q ([-\d. ]+) cm", data).group(1).split())
    img_px = board_image(spec, 200, 10)
    assert a == pytest.approx(img_px.shape[1] / 200 * 72) and d == pytest.approx(img_px.shape[0] / 200 * 72)
    assert a / 72 * 25.4 == pytest.approx(240 + 20, abs=0.2)
    # the xref offsets point at the objects
    xref = int(re.search(rb"startxref\n(\d+)", data).group(1))
    offs = [int(m) for m in re.findall(rb"(\d{10}) 00000 n", data[xref:])]
    for i, off in enumerate(offs, start=1):
        assert data[off:].startswith(f"{i} 0 obj".encode())
    stream = re.search(rb"/Length (\d+) >>\nstream\n", data)
    n = int(stream.group(1))
    raw = zlib.decompress(data[stream.end():stream.end() + n])
    assert len(raw) == img_px.size


def test_board_that_does_not_fit_the_paper_is_refused(tmp_path):
    spec = BoardSpec(12, 9, 0.04, 0.03, "DICT_5X5_100")
    with pytest.raises(InputError, match="does not fit a4"):
        write_board(spec, tmp_path / "b.pdf", paper="a4")
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "keep.png").write_bytes(b"mine")
    with pytest.raises(InputError, match="already exists"):
        write_board(spec, tmp_path / "keep.png")
    assert (tmp_path / "keep.png").read_bytes() == b"mine"
