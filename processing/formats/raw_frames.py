"""RAW frames in takes (DNG, CR2, CR3, NEF, ARW): checked before decoding, developed to 16-bit linear RGB.

A take's frame is a RAW file when its name ends in a RAW suffix (``RAW_SUFFIXES``); LibRaw then
says whether it is one. Before any photosite is unpacked the file's size is checked against
``limits.MAX_FRAME_BYTES`` and the sizes LibRaw parses from its metadata against
``limits.MAX_FRAME_PIXELS`` (``check_raw_frame``); a file LibRaw cannot parse is refused in one
line (``unreadable_image``), one over a limit as ``too_large``.

A RAW frame is read once (``decode_raw_frame``). Its Bayer mosaic is kept (``RawDecoded.mosaic``)
with the exposure its file states: the pipeline merges a RAW take's probe bracket per photosite
from these (``processing.hdr.raw_mosaic``, ``processing.pipeline``), and checks it and shows it in
the preview through ``quicklook16`` (a pixel per 2 x 2 block). When a reader asks for the frame's
image (``Take.image``) it is developed (``RawDecoded.image``, ``develop_mosaic16``) to what every
16-bit frame of a take is, (H, W, 3) uint16 linear RGB; the manifest names the probe camera's
response ``{"model": "linear"}``. The development is lightrig's own: black level subtracted, the
file's as-shot white balance (the smallest multiplier 1), a bilinear demosaic, the camera matrix to
linear Rec.709; 65535 is the sensor's full scale (white - black) of the least amplified channel.
Every pixel that a photosite at its clipping point reaches through the demosaic is set to 65535
in every channel, so a merge of these frames treats it as clipped in that frame instead of taking
a spread saturated value for a measurement. A sensor that is not 2 x 2 Bayer (X-Trans, Foveon)
has no mosaic here: it is developed by LibRaw when read (``processing.hdr.raw.read_raw``), its
clip mask as that gives it, and the pipeline merges the developed frames.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from processing.errors import InputError, TakeError
from processing.formats import limits
from processing.formats.members import read_fd

if TYPE_CHECKING:
    from processing.hdr.raw_mosaic import Mosaic

RAW_SUFFIXES = (".dng", ".cr2", ".cr3", ".nef", ".arw")
_DEVELOP = "bilinear"


def is_raw_name(name: str | os.PathLike) -> bool:
    """True for a file name with a RAW suffix (any case)."""
    return Path(str(name)).suffix.lower() in RAW_SUFFIXES


def _take_error(exc: InputError, what: str) -> TakeError:
    msg = str(exc).split(": ", 1)[-1]
    kind = exc.kind if exc.kind in ("too_large",) else "unreadable_image"
    return TakeError(f"{what}: {msg}", kind=kind)


def check_raw_frame(fd: int, what: str) -> tuple[int, int]:
    """Refuse an open RAW file over the limits, read from its metadata only; (decoded bytes, pixels)."""
    import stat

    from processing.hdr.raw import _rawpy

    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        raise TakeError(f"{what}: not a regular file", kind="unreadable_image")
    if st.st_size > limits.MAX_FRAME_BYTES:
        raise TakeError(f"{what}: {st.st_size / 2**20:.0f} MB, over the {limits.MAX_FRAME_BYTES >> 20} MB a frame "
                        "file may be", kind="too_large")
    try:
        rawpy = _rawpy()
    except InputError as exc:
        raise TakeError(f"{what}: {exc}", kind="unreadable_image") from None
    raw = rawpy.RawPy()
    try:
        raw.open_file(f"/proc/self/fd/{fd}")  # parses the metadata; nothing is unpacked
        s = raw.sizes
        w, h = max(s.raw_width, s.width), max(s.raw_height, s.height)
    except (rawpy.LibRawError, OSError) as exc:
        raise TakeError(f"{what}: not a RAW file LibRaw reads ({type(exc).__name__})", kind="unreadable_image") from None
    finally:
        raw.close()
    if w * h > limits.MAX_FRAME_PIXELS:
        raise TakeError(f"{what}: declares {w} x {h} photosites, over the {limits.MAX_FRAME_PIXELS / 1e6:.0f} MP a "
                        "frame may have", kind="too_large")
    # the uint16 mosaic, its float working copies while developing, and the uint16 RGB result
    return w * h * (2 + 4 * 4 + 6), w * h


@dataclass
class RawDecoded:
    """A RAW frame as a take holds it: its Bayer mosaic (None for a sensor that is not 2 x 2 Bayer)
    for the mosaic-domain merge, the exposure its file states, and its linear 16-bit development,
    made when first asked for (``image``): the pipeline merges and checks a Bayer take without it."""

    mosaic: Mosaic | None
    file_exposure_s: float | None  # the file's own exposure time (LibRaw's), None where it gives none
    developed: np.ndarray | None = field(default=None, repr=False)

    @property
    def image(self) -> np.ndarray:
        """(H, W, 3) uint16 linear Rec.709, clipped pixels at 65535 (``develop_mosaic16``)."""
        if self.developed is None:
            self.developed = develop_mosaic16(self.mosaic)
        return self.developed


def develop_linear16(data: bytes, what: str = "RAW frame") -> np.ndarray:
    """A RAW file's bytes developed to (H, W, 3) uint16 linear Rec.709, clipped pixels at 65535."""
    return decode_raw(data, what).image


def decode_raw(data: bytes, what: str = "RAW frame") -> RawDecoded:
    """A RAW file's bytes read once: its mosaic (developed later, if asked), or for a sensor that is
    not Bayer its development by LibRaw."""
    from processing.hdr import raw_mosaic

    try:
        m = raw_mosaic.read_mosaic(data, exposure_s=1.0)  # the take's manifest gives the exposure
    except raw_mosaic.NotBayer:
        return _developed_by_libraw(data, what)
    except InputError as exc:
        raise _take_error(exc, what) from None
    return RawDecoded(m, m.meta.get("file_exposure_s"))


def quicklook16(m: Mosaic) -> np.ndarray:
    """A mosaic's (H // 2, W // 2, 3) uint16 linear Rec.709 quick look: every 2 x 2 block of
    photosites one pixel (its R, the mean of its greens, its B; as-shot white balance; the camera
    matrix), 65535 = full scale, a block holding a clipped photosite at 65535. No interpolation:
    what the bracket checks and the preview need, for a fraction of a development's time."""
    from processing.hdr import raw_mosaic

    h2, w2 = m.raw.shape[0] // 2, m.raw.shape[1] // 2
    wb = raw_mosaic.white_balance(m, "camera")
    rgb = np.zeros((h2, w2, 3), np.float32)
    clipped = np.zeros((h2, w2), bool)
    for dy in (0, 1):
        for dx in (0, 1):
            c = int(m.pattern[dy, dx])
            ch = 1 if c == 3 else c
            v, cl = m.site_values((slice(dy, 2 * h2, 2), slice(dx, 2 * w2, 2)), c)
            rgb[..., ch] += v * np.float32(wb[c] * (0.5 if ch == 1 else 1.0))
            clipped |= cl
    rgb = rgb @ m.rgb_cam.T.astype(np.float32)
    out = np.clip(np.rint(rgb * 65535.0), 0, 65535).astype(np.uint16)
    out[clipped] = 65535
    return out


def develop_mosaic16(m: Mosaic) -> np.ndarray:
    """A mosaic developed to (H, W, 3) uint16 linear Rec.709 (its own as-shot white balance, bilinear),
    every pixel a clipped photosite reaches through the demosaic at 65535."""
    from processing.hdr import raw_mosaic

    wb = raw_mosaic.white_balance(m, "camera")
    v, clipped = m.values(slice(None))
    site = (v * wb[m.colors]).astype(np.float32)
    rgb = raw_mosaic.demosaic(site, m.pattern, _DEVELOP) @ m.rgb_cam.T.astype(np.float32)
    out = np.clip(np.rint(rgb * 65535.0), 0, 65535).astype(np.uint16)
    out[raw_mosaic.grow_mask(clipped, raw_mosaic.DEMOSAICS[_DEVELOP][0])] = 65535
    return out


def _developed_by_libraw(data: bytes, what: str) -> RawDecoded:
    """A sensor that is not 2 x 2 Bayer (X-Trans, Foveon): LibRaw's linear development, clipped pixels at 65535."""
    from processing.hdr.raw import read_raw

    try:
        f = read_raw(data, exposure_s=1.0)
    except InputError as exc:
        raise _take_error(exc, what) from None
    out = np.clip(np.rint(f.linear * 65535.0), 0, 65535).astype(np.uint16)
    out[f.clipped] = 65535
    return RawDecoded(None, f.meta.get("file_exposure_s"), out)


def decode_raw_frame(fd: int, what: str) -> RawDecoded:
    """The open RAW frame file, read within the frame limits and decoded (``decode_raw``)."""
    return decode_raw(read_fd(fd, limits.MAX_FRAME_BYTES, what), what)
