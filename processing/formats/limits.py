"""Limits checked before work: what a take may hold and what processing it may cost.

Everything from outside is hostile until checked, and checking after decoding is too late (a 2.7 MB
PNG may declare 30000 x 30000 pixels: 2.7 GB decoded). So a frame's declared size is read from its
header before it is decoded, a take's frame count and total pixels are bounded, and the memory a
take will need is estimated and compared with what the caller allows; whatever passes none of
these is refused as ``too_large`` with the figure that failed (docs/take-format.md lists them).
"""
from __future__ import annotations

import os
import stat
import struct

from processing.errors import TakeError

MAX_MANIFEST_BYTES = 16 << 20  # a manifest is a few kilobytes; a bigger one is not read
MAX_FRAMES = 64  # frames in one take (a bracket is 3-16)
MAX_FRAME_PIXELS = 100_000_000  # one frame: 100 MP (a 10000 x 10000 frame)
MAX_FRAME_BYTES = 1 << 30  # one frame file
MAX_MEMORY_MB = 8192  # the default budget's ceiling (the default is half the machine's memory)
# Bytes of working memory per probe pixel while a take is processed: its frames decoded (the
# caller adds them), the merged radiance and masks (float32 RGB plus flags), the unwrap's operator.
_WORK_BYTES_PER_PIXEL = 40
# Bytes per equirect pixel of the environment map while it is baked (radiance, residual, valid and
# clipped masks, supersampled remap tables, the irradiance and specular levels' work grids).
_WORK_BYTES_PER_MAP_PIXEL = 160


def memory_budget(max_memory_mb: int = 0) -> int:
    """The memory (bytes) a take may need: ``max_memory_mb``, or with 0 half the machine's memory,
    at most ``MAX_MEMORY_MB``."""
    if max_memory_mb > 0:
        return int(max_memory_mb) << 20
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        total = 4 << 30
    return min(total // 2, MAX_MEMORY_MB << 20)


EXR_MAGIC = b"\x76\x2f\x31\x01"
TIFF_MAGICS = (b"II*\x00", b"MM\x00*")


def _png_size(head: bytes) -> tuple[int, int, int] | None:
    if len(head) < 26 or head[12:16] != b"IHDR":
        return None
    w, h, depth, colour = struct.unpack(">IIBB", head[16:26])
    channels = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}.get(colour, 4)
    return w, h, max(3, channels) * (2 if depth == 16 else 1)


def _jpeg_size(fd: int) -> tuple[int, int, int] | None:
    pos = 2
    for _ in range(4096):  # markers before the frame header
        b = os.pread(fd, 4, pos)
        if len(b) < 4 or b[0] != 0xFF:
            return None
        marker, length = b[1], struct.unpack(">H", b[2:4])[0]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            sof = os.pread(fd, 5, pos + 4)
            if len(sof) < 5:
                return None
            h, w = struct.unpack(">HH", sof[1:5])
            return w, h, 3
        pos += 2 + length
    return None


def _exr_size(fd: int) -> tuple[int, int, int] | None:
    import OpenEXR

    try:
        with OpenEXR.File(f"/proc/self/fd/{fd}", header_only=True) as f:
            parts = len(f.parts)
            header = f.header()
            (x0, y0), (x1, y1) = header["dataWindow"]
            channels = len(header.get("channels", [])) or 3
        # every channel of every part is decoded as float32, then the RGB image is made of them
        return int(x1) - int(x0) + 1, int(y1) - int(y0) + 1, 4 * (channels * parts + 3)
    except Exception:  # not a readable EXR header
        return None


def _radiance_size(fd: int) -> tuple[int, int, int] | None:
    """A Radiance .hdr's resolution line ("-Y H +X W" after the header's blank line): decoded as
    float32 RGB, 12 bytes a pixel."""
    head = os.pread(fd, 1 << 16, 0)
    end = head.find(b"\n\n")
    if end < 0:
        return None
    line = head[end + 2:end + 2 + 64].split(b"\n", 1)[0].split()
    if len(line) != 4 or line[0][1:] not in (b"Y", b"X") or line[2][1:] not in (b"X", b"Y"):
        return None
    try:
        a, b = int(line[1]), int(line[3])
    except ValueError:
        return None
    h, w = (a, b) if line[0][1:] == b"Y" else (b, a)  # "-Y H +X W" (rows first), or transposed
    return w, h, 12


def declared_size(fd: int) -> tuple[int, int, int] | None:
    """(width, height, bytes per pixel when decoded) that an open PNG, JPEG, TIFF, EXR or Radiance file
    declares in its header, read without decoding; None for any other format, or a header that
    cannot be read. The format is told by its magic bytes, never by the file's name."""
    head = os.pread(fd, 32, 0)
    try:
        if head[:8] == b"\x89PNG\r\n\x1a\n":
            return _png_size(head)
        if head[:2] == b"\xff\xd8":
            return _jpeg_size(fd)
        if head[:4] in TIFF_MAGICS:
            from processing.formats.tiff import declared_size as tiff_size

            return tiff_size(fd)
        if head[:4] == EXR_MAGIC:
            return _exr_size(fd)
        if head[:2] == b"#?":  # "#?RADIANCE", "#?RGBE"
            return _radiance_size(fd)
    except (OSError, struct.error):
        return None
    return None


def check_frame(fd: int, name: str) -> tuple[int, int]:
    """Refuse an open frame file that is larger than ``MAX_FRAME_BYTES``, is not a PNG, JPEG, TIFF
    or EXR file whose header can be read, or declares more than ``MAX_FRAME_PIXELS``; the bytes it
    will take decoded, and its pixels."""
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        raise TakeError(f"{name}: not a regular file", kind="unreadable_image")
    if st.st_size > MAX_FRAME_BYTES:
        raise TakeError(f"{name}: {st.st_size / 2**20:.0f} MB, over the {MAX_FRAME_BYTES >> 20} MB a frame file may be",
                        kind="too_large")
    size = declared_size(fd)
    if size is None:
        raise TakeError(f"{name} is unreadable: not a PNG, JPEG, TIFF or EXR file whose header gives its size",
                        kind="unreadable_image")
    w, h, bpp = size
    if w * h > MAX_FRAME_PIXELS:
        raise TakeError(f"{name}: declares {w} x {h} pixels, over the {MAX_FRAME_PIXELS / 1e6:.0f} MP a frame may have",
                        kind="too_large")
    return w * h * bpp, w * h


def check_take_memory(frame_bytes: list[int], probe_pixels: int, budget: int, name: str) -> None:
    """Refuse a take whose decoded frames and processing would need more than ``budget`` bytes."""
    need = sum(frame_bytes) + probe_pixels * _WORK_BYTES_PER_PIXEL
    if need > budget:
        raise TakeError(f"{name}: would need about {need / 2**20:.0f} MB to process, over the {budget / 2**20:.0f} MB "
                        "allowed ([daemon] max_memory_mb)", kind="too_large")


def check_map_memory(env_height: int, budget: int, name: str) -> None:
    """Refuse an environment map of ``env_height`` rows that would need more than ``budget`` bytes."""
    need = 2 * env_height * env_height * _WORK_BYTES_PER_MAP_PIXEL
    if need > budget:
        raise TakeError(f"{name}: a {env_height}-row environment map would need about {need / 2**20:.0f} MB, over the "
                        f"{budget / 2**20:.0f} MB allowed (lower [output] env_height)", kind="too_large")
