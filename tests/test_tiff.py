"""The uncompressed-TIFF fast path against OpenCV's libtiff decoder, and its refusals."""
import struct

import cv2
import numpy as np
import pytest

from processing.formats import image_files, tiff


def _cv_write(path, rgb, compression=1):
    assert cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]) if rgb.ndim == 3 else rgb,
                       [cv2.IMWRITE_TIFF_COMPRESSION, compression])


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("shape", [(37, 53, 3), (200, 301, 3), (64, 64)])
def test_uncompressed_tiffs_read_as_opencv_decodes_them(tmp_path, dtype, shape):
    rng = np.random.default_rng(1)
    img = rng.integers(0, np.iinfo(dtype).max + 1, shape, dtype=dtype)
    p = tmp_path / "f.tif"
    _cv_write(p, img)
    fast = tiff.read_uncompressed(p)
    assert fast is not None and fast.dtype == dtype
    ref = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    ref = np.repeat(ref[..., None], 3, axis=2) if ref.ndim == 2 else ref[..., ::-1]
    np.testing.assert_array_equal(fast, ref)
    np.testing.assert_array_equal(image_files.decode_image(p), ref)


def _big_endian_tiff(path, rgb16, rows_per_strip):
    """A hand-built big-endian RGB 16-bit TIFF with several non-contiguous strips (padding between)."""
    h, w, _ = rgb16.shape
    strips = [rgb16[r:r + rows_per_strip].astype(">u2").tobytes() for r in range(0, h, rows_per_strip)]
    entries = []
    body = bytearray()
    base = 8
    offsets = []
    for s in strips:
        offsets.append(base + len(body))
        body += s + b"\x00" * 6  # gaps: the strips are not contiguous
    n_tags = 10
    ifd_at = base + len(body)
    extra_at = ifd_at + 2 + 12 * n_tags + 4
    extra = bytearray()

    def arr(fmt, vals):
        nonlocal extra
        off = extra_at + len(extra)
        extra += struct.pack(">" + fmt * len(vals), *vals)
        return off

    def tag(t, typ, vals):
        fmt = {3: "H", 4: "I"}[typ]
        if len(vals) * (2 if typ == 3 else 4) <= 4:
            field = struct.pack(">" + fmt * len(vals), *vals).ljust(4, b"\x00")
        else:
            field = struct.pack(">I", arr(fmt, vals))
        entries.append(struct.pack(">HHI", t, typ, len(vals)) + field)

    tag(256, 4, [w]); tag(257, 4, [h]); tag(258, 3, [16, 16, 16]); tag(259, 3, [1]); tag(262, 3, [2])  # noqa: E702
    tag(273, 4, offsets); tag(277, 3, [3]); tag(278, 4, [rows_per_strip])  # noqa: E702
    tag(279, 4, [len(s) for s in strips]); tag(284, 3, [1])  # noqa: E702
    data = b"MM\x00*" + struct.pack(">I", ifd_at) + bytes(body) + struct.pack(">H", n_tags) + b"".join(entries) \
        + b"\x00\x00\x00\x00" + bytes(extra)
    path.write_bytes(data)


def test_big_endian_strips_with_gaps(tmp_path):
    rng = np.random.default_rng(2)
    img = rng.integers(0, 65536, (23, 17, 3), dtype=np.uint16)
    p = tmp_path / "be.tif"
    _big_endian_tiff(p, img, rows_per_strip=5)
    np.testing.assert_array_equal(tiff.read_uncompressed(p), img)
    ref = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)  # libtiff agrees
    np.testing.assert_array_equal(ref[..., ::-1], img)


def test_what_it_does_not_take_goes_to_opencv(tmp_path):
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    lzw = tmp_path / "lzw.tif"
    _cv_write(lzw, img, compression=5)
    assert tiff.read_uncompressed(lzw) is None
    np.testing.assert_array_equal(image_files.decode_image(lzw), img)  # still read, by libtiff
    rgba = tmp_path / "rgba.tif"
    assert cv2.imwrite(str(rgba), np.dstack([img[..., ::-1], np.full(img.shape[:2], 255, np.uint8)]),
                       [cv2.IMWRITE_TIFF_COMPRESSION, 1])
    assert tiff.read_uncompressed(rgba) is None
    np.testing.assert_array_equal(image_files.decode_image(rgba), img)
    cut = tmp_path / "cut.tif"
    good = tmp_path / "good.tif"
    _cv_write(good, img)
    cut.write_bytes(good.read_bytes()[:-100])  # truncated
    assert tiff.read_uncompressed(cut) is None
    (tmp_path / "junk.tif").write_bytes(b"II*\x00\xff\xff\xff\xff")
    assert tiff.read_uncompressed(tmp_path / "junk.tif") is None


def _open_for_writing_in_child(path):
    """Start a process that opens ``path`` for writing (as a program rewriting it would)."""
    import subprocess
    import sys

    code = f"import os; fd = os.open({str(path)!r}, os.O_WRONLY); os.close(fd)"
    return subprocess.Popen([sys.executable, "-c", code])


def _mapped(path, img):
    """``img`` written as an uncompressed TIFF at ``path`` and mapped back, checked against the reader."""
    _cv_write(path, img)
    frame = tiff.map_uncompressed(path)
    assert frame is not None and frame.pixels.dtype == img.dtype and frame.pixels.flags.aligned
    np.testing.assert_array_equal(frame.pixels, tiff.read_uncompressed(path))
    np.testing.assert_array_equal(frame.pixels, img)
    return frame


def test_a_mapped_frame_is_the_read_one_read_only_and_its_file_kept_from_writers(tmp_path):
    import time

    img = np.random.default_rng(4).integers(0, 256, (120, 90, 3), dtype=np.uint8)
    p = tmp_path / "m.tif"
    frame = _mapped(p, img)
    assert not frame.pixels.flags.writeable  # the file's pages: nothing may write to them
    # While the lease is held a writer waits (a truncation would otherwise crash the reader) ...
    child = _open_for_writing_in_child(p)
    time.sleep(0.5)
    assert child.poll() is None, "the writer was not held back by the lease"
    np.testing.assert_array_equal(frame.pixels, img)
    # ... and goes on as soon as it is released; the array stays readable.
    frame.release()
    assert child.wait(30) == 0
    np.testing.assert_array_equal(frame.pixels, img)


def test_16_bit_frames_map_as_they_read(tmp_path):
    _mapped(tmp_path / "w.tif", np.random.default_rng(8).integers(0, 65536, (33, 21, 3), dtype=np.uint16)).release()


def test_what_cannot_be_mapped_is_left_to_the_reader(tmp_path):
    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    good = tmp_path / "good.tif"
    _cv_write(good, img)
    cut = tmp_path / "cut.tif"
    cut.write_bytes(good.read_bytes()[:-100])
    grey = tmp_path / "grey.tif"
    _cv_write(grey, img[..., 0])
    lzw = tmp_path / "lzw.tif"
    _cv_write(lzw, img, compression=5)
    be = tmp_path / "be.tif"
    _big_endian_tiff(be, rng.integers(0, 65536, (23, 17, 3), dtype=np.uint16), rows_per_strip=5)
    for p in (cut, grey, lzw, be, tmp_path / "missing.tif"):
        assert tiff.map_uncompressed(p) is None, p
    with open(good, "r+b"):  # open for writing elsewhere: no lease, so no mapping
        assert tiff.map_uncompressed(good) is None
    assert tiff.map_uncompressed(good) is not None


def _padded_strips_tiff(path, rgb, rows_per_strip, pad):
    """A little-endian RGB 8-bit TIFF whose strips each carry ``pad`` bytes past their rows, counted
    in StripByteCounts and laid end to end (so the bytes form one run that is not the pixels)."""
    h, w, _ = rgb.shape
    strips = [rgb[r:r + rows_per_strip].tobytes() + b"\x00" * pad for r in range(0, h, rows_per_strip)]
    offsets = [8 + sum(len(s) for s in strips[:i]) for i in range(len(strips))]
    body = b"".join(strips)
    ifd_at = 8 + len(body) + (len(body) & 1)
    n_tags = 9
    extra_at = ifd_at + 2 + 12 * n_tags + 4
    extra = struct.pack("<" + "I" * len(strips), *offsets) + struct.pack("<" + "I" * len(strips), *map(len, strips))

    def tag(t, typ, count, value):
        return struct.pack("<HHI", t, typ, count) + value

    short = lambda v: struct.pack("<HH", v, 0)  # noqa: E731
    entries = [tag(256, 4, 1, struct.pack("<I", w)), tag(257, 4, 1, struct.pack("<I", h)),
               tag(258, 3, 1, short(8)), tag(259, 3, 1, short(1)), tag(262, 3, 1, short(2)),
               tag(273, 4, len(strips), struct.pack("<I", extra_at)), tag(277, 3, 1, short(3)),
               tag(278, 4, 1, struct.pack("<I", rows_per_strip)),
               tag(279, 4, len(strips), struct.pack("<I", extra_at + 4 * len(strips)))]
    data = b"II*\x00" + struct.pack("<I", ifd_at) + body
    data = data.ljust(ifd_at, b"\x00") + struct.pack("<H", n_tags) + b"".join(entries) + b"\x00" * 4 + extra
    path.write_bytes(data)


def test_strips_padded_past_their_rows_are_left_to_libtiff(tmp_path):
    rng = np.random.default_rng(6)
    img = rng.integers(0, 256, (9, 7, 3), dtype=np.uint8)
    p = tmp_path / "padded.tif"
    _padded_strips_tiff(p, img, rows_per_strip=2, pad=2)
    assert tiff.read_uncompressed(p) is None and tiff.map_uncompressed(p) is None  # glued, they would be shifted
    np.testing.assert_array_equal(image_files.decode_image(p), img)  # libtiff reads each strip's rows
    exact = tmp_path / "exact.tif"
    _padded_strips_tiff(exact, img, rows_per_strip=2, pad=0)  # the same layout without padding: taken
    np.testing.assert_array_equal(tiff.read_uncompressed(exact), img)
    np.testing.assert_array_equal(tiff.map_uncompressed(exact).pixels, img)
