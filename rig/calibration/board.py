"""The ChArUco calibration board and the ball marker: definition, validation and true-size printing.

A board is given by flags or a TOML file (``config/board.toml`` is the packaged default)::

    [board]
    squares_x = 8            # squares across
    squares_y = 6            # squares down
    square_length_m = 0.030  # chessboard square side, metres (as printed)
    marker_length_m = 0.022  # ArUco marker side inside a white square, metres
    dictionary = "DICT_5X5_100"
    legacy_pattern = false   # boards made with OpenCV < 4.6

    [ball_marker]            # the ArUco marker fixed beside the mirror ball (calibration step 3)
    id = 50
    length_m = 0.040
    ball_offset_m = [0.1, 0.0, -0.02]   # ball centre in the marker frame (x right, y up, z out of the marker)
    ball_radius_m = 0.05

Board frame (OpenCV's): origin at the outer top-left corner of the printed board, x along the
squares across, y down the page, z into the page. ChArUco corners are the inner chessboard
corners.

Printing: PNG at a chosen DPI (the pHYs chunk records the DPI so "actual size" printing is exact)
and a minimal single-image PDF whose page is in points (1/72 inch), written here without any
PDF library.
"""
from __future__ import annotations

import logging
import math
import struct
import tomllib
import zlib
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path

import numpy as np

from processing.errors import InputError
from processing.schema import NUMBER, check_table, number_list, read_toml

log = logging.getLogger(__name__)

METRES_PER_INCH = 0.0254
PAPER_MM = {"a4": (210.0, 297.0), "a3": (297.0, 420.0), "letter": (215.9, 279.4)}

_BOARD_KEYS = {"squares_x": int, "squares_y": int, "square_length_m": NUMBER, "marker_length_m": NUMBER,
               "dictionary": str, "legacy_pattern": bool}
_MARKER_KEYS = {"id": int, "length_m": NUMBER, "ball_offset_m": list, "ball_radius_m": NUMBER}


def dictionary_names() -> list[str]:
    import cv2

    return sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_"))


def _dictionary(name: str):
    import cv2

    if not name.startswith("DICT_") or not hasattr(cv2.aruco, name):
        raise InputError(f"unknown ArUco dictionary {name!r} (e.g. DICT_4X4_50, DICT_5X5_100, DICT_6X6_250, "
                         f"DICT_APRILTAG_36h11)")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def _dictionary_size(name: str) -> int:
    return int(_dictionary(name).bytesList.shape[0])


@dataclass(frozen=True)
class BallMarker:
    """The ArUco marker beside the ball: id, side length (m), the ball centre in the marker frame (m)
    and the ball radius (m). Marker frame: x right, y up, z out of the printed face (OpenCV's
    SOLVEPNP_IPPE_SQUARE convention)."""

    id: int = 50
    length_m: float = 0.04
    ball_offset_m: tuple[float, float, float] = (0.1, 0.0, -0.02)
    ball_radius_m: float = 0.05

    def to_dict(self) -> dict:
        return {"id": self.id, "length_m": self.length_m, "ball_offset_m": list(self.ball_offset_m),
                "ball_radius_m": self.ball_radius_m}


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: squares across and down, square and marker side in metres, dictionary name."""

    squares_x: int = 8
    squares_y: int = 6
    square_length_m: float = 0.03
    marker_length_m: float = 0.022
    dictionary: str = "DICT_5X5_100"
    legacy_pattern: bool = False
    ball_marker: BallMarker = field(default_factory=BallMarker)

    def __post_init__(self) -> None:
        if self.squares_x < 3 or self.squares_y < 3:
            raise InputError(f"board needs at least 3 x 3 squares, got {self.squares_x} x {self.squares_y}")
        for name in ("square_length_m", "marker_length_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 < v < 10):
                raise InputError(f"board {name} must be a positive length in metres, got {v}")
        if not self.marker_length_m < self.square_length_m:
            raise InputError(f"board marker_length_m ({self.marker_length_m}) must be smaller than "
                             f"square_length_m ({self.square_length_m})")
        need = self.n_markers
        have = _dictionary_size(self.dictionary)
        if need > have:
            raise InputError(f"a {self.squares_x} x {self.squares_y} board needs {need} markers but "
                             f"{self.dictionary} has only {have}: choose a larger dictionary")
        bm = self.ball_marker
        if not 0 <= bm.id < have:
            raise InputError(f"ball marker id {bm.id} is not in {self.dictionary} (ids 0..{have - 1})")
        if not (math.isfinite(bm.length_m) and bm.length_m > 0 and math.isfinite(bm.ball_radius_m)
                and bm.ball_radius_m > 0):
            raise InputError("ball marker length_m and ball_radius_m must be positive lengths in metres")
        if len(bm.ball_offset_m) != 3 or not all(math.isfinite(v) for v in bm.ball_offset_m):
            raise InputError("ball marker ball_offset_m must be three finite numbers (metres)")

    # ---------------------------------------------------------------- construction
    @classmethod
    def from_dict(cls, d: dict, ctx: str = "board") -> BoardSpec:
        """A board from its tables (``[board]``, ``[ball_marker]``, both optional); ``ctx`` names the source."""
        kw = dict(check_table(d.get("board", {}), _BOARD_KEYS, "[board]", ctx))
        unknown = set(d) - {"board", "ball_marker"}
        if unknown:
            raise InputError(f"{ctx}: unknown table [{sorted(unknown)[0]}] (known: board, ball_marker)")
        mk = dict(check_table(d.get("ball_marker", {}), _MARKER_KEYS, "[ball_marker]", ctx))
        if "ball_offset_m" in mk:
            mk["ball_offset_m"] = tuple(number_list(mk["ball_offset_m"], 3, "[ball_marker] ball_offset_m", ctx))
        for key in ("square_length_m", "marker_length_m"):
            if key in kw:
                kw[key] = float(kw[key])
        for key in ("length_m", "ball_radius_m"):
            if key in mk:
                mk[key] = float(mk[key])
        return cls(**kw, ball_marker=BallMarker(**mk))

    @classmethod
    def from_toml(cls, path: str | Path | None = None) -> BoardSpec:
        """The packaged default board (``path`` None) or a user TOML file."""
        if path is None:
            text = (resources.files("rig.defaults") / "board.toml").read_text(encoding="utf-8")
            return cls.from_dict(tomllib.loads(text), "board.toml (packaged default)")
        return cls.from_dict(read_toml(path, "board file"), str(Path(path)))

    def with_overrides(self, **kw) -> BoardSpec:
        """Flags override the file: only keys whose value is not None."""
        kw = {k: v for k, v in kw.items() if v is not None}
        return replace(self, **kw) if kw else self

    def to_dict(self) -> dict:
        return {"squares_x": self.squares_x, "squares_y": self.squares_y, "square_length_m": self.square_length_m,
                "marker_length_m": self.marker_length_m, "dictionary": self.dictionary,
                "legacy_pattern": self.legacy_pattern, "ball_marker": self.ball_marker.to_dict()}

    # ---------------------------------------------------------------- OpenCV objects
    @property
    def n_markers(self) -> int:
        return (self.squares_x * self.squares_y) // 2

    @property
    def n_corners(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)

    @property
    def size_m(self) -> tuple[float, float]:
        return self.squares_x * self.square_length_m, self.squares_y * self.square_length_m

    def aruco_dictionary(self):
        return _dictionary(self.dictionary)

    def cv_board(self):
        import cv2

        b = cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), float(self.square_length_m),
                                   float(self.marker_length_m), self.aruco_dictionary())
        if self.legacy_pattern:
            b.setLegacyPattern(True)
        return b

    def corner_points(self) -> np.ndarray:
        """(N, 3) float64 ChArUco corner positions in the board frame (metres), index = corner id."""
        return np.asarray(self.cv_board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    def texture(self, px_per_square: int) -> np.ndarray:
        """uint8 (rows, cols) image of the board, exactly ``px_per_square`` pixels per square, no margin."""
        return self.cv_board().generateImage((self.squares_x * px_per_square, self.squares_y * px_per_square),
                                             marginSize=0, borderBits=1)


# ------------------------------------------------------------------------------------ printing
DPI_RANGE = (50.0, 2400.0)       # below, markers blur; above, the image outgrows memory for no printer's gain
MARGIN_MM_RANGE = (0.0, 200.0)
MAX_PIXELS = 600e6  # an A0 sheet at 600 dpi; past this the image would only exhaust memory
_FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX (cv2 is imported only where it is used)


def check_print_options(dpi: float, margin_mm: float) -> None:
    """One-line errors for a print resolution or margin outside the documented ranges."""
    if not (math.isfinite(dpi) and DPI_RANGE[0] <= dpi <= DPI_RANGE[1]):
        raise InputError(f"dpi must be in [{DPI_RANGE[0]:g}, {DPI_RANGE[1]:g}], got {dpi:g}")
    if not (math.isfinite(margin_mm) and MARGIN_MM_RANGE[0] <= margin_mm <= MARGIN_MM_RANGE[1]):
        raise InputError(f"margin must be in [{MARGIN_MM_RANGE[0]:g}, {MARGIN_MM_RANGE[1]:g}] mm, got {margin_mm:g}")


def _check_pixels(w: int, h: int, dpi: float) -> None:
    if w * h > MAX_PIXELS:
        raise InputError(f"the print would be {w} x {h} px at {dpi:g} dpi (over {MAX_PIXELS / 1e6:.0f} Mpx): "
                         "lower --dpi or the board size")


def board_caption(spec: BoardSpec) -> str:
    return (f"ChArUco {spec.squares_x}x{spec.squares_y} {spec.dictionary}: square "
            f"{spec.square_length_m * 1e3:.1f} mm, marker {spec.marker_length_m * 1e3:.1f} mm "
            f"- measure a square after printing")


@dataclass(frozen=True)
class Caption:
    """Text laid out in a box: each line's text and baseline origin (x, y) in pixels, the font scale
    and stroke thickness for ``cv2.putText``, and each line's extent (x0, y0, x1, y1) as OpenCV
    measures it."""

    lines: tuple[str, ...]
    origins: tuple[tuple[int, int], ...]
    scale: float
    thickness: int
    boxes: tuple[tuple[int, int, int, int], ...]


def _wrap(text: str, n_lines: int) -> list[str]:
    """``text`` broken at spaces into at most ``n_lines`` lines of about equal length."""
    import textwrap

    width = max(1, math.ceil(len(text) / n_lines))
    while True:
        lines = textwrap.wrap(text, width) or [text]
        if len(lines) <= n_lines:
            return lines
        width += 1


def _line_sizes(lines: list[str], scale: float, thickness: int) -> list[tuple[int, int, int]]:
    import cv2

    return [(w, h, b) for (w, h), b in (cv2.getTextSize(t, _FONT, scale, thickness) for t in lines)]


def caption_layout(text: str, box: tuple[int, int, int, int], max_lines: int = 4) -> Caption | None:
    """The largest caption of ``text`` inside ``box`` (x, y, width, height, pixels), wrapped into up
    to ``max_lines`` lines, measured with OpenCV's own text metrics; None if no legible size fits."""
    x, y, bw, bh = box
    best = None
    for n in range(1, max_lines + 1):
        lines = _wrap(text, n)
        sizes = _line_sizes(lines, 1.0, 1)
        pitch = 1.6 * max(h for _, h, _ in sizes)  # baseline to baseline, at scale 1
        height = pitch * (len(lines) - 1) + max(h + b for _, h, b in sizes)
        scale = min(bw / max(w for w, _, _ in sizes), bh / height)
        if best is None or scale > best[1]:
            best = (lines, scale, pitch)
    lines, scale, pitch = best
    # thicker strokes widen the text: shrink until OpenCV's measure fits the box
    while scale >= 0.2:
        t = max(1, int(round(scale)))
        sizes = _line_sizes(lines, scale, t)
        step = int(math.ceil(pitch * scale))
        top = sizes[0][1]
        height = step * (len(lines) - 1) + top + sizes[-1][2]
        if max(w for w, _, _ in sizes) <= bw and height <= bh:
            y0 = y + (bh - height) // 2 + top
            origins = tuple((x, y0 + i * step) for i in range(len(lines)))
            boxes = tuple((ox, oy - h, ox + w, oy + b) for (ox, oy), (w, h, b) in zip(origins, sizes))
            return Caption(tuple(lines), origins, scale, t, boxes)
        scale *= 0.95
    return None


def board_image(spec: BoardSpec, dpi: float, margin_mm: float = 10.0, label: bool = True) -> np.ndarray:
    """uint8 grey image of the board at ``dpi`` with a white margin (and a size label in it).

    The board occupies exactly round(size x dpi / 25.4 mm) pixels; the label states the square size
    the print must measure, inside the bottom margin under the board (``caption_box``).
    """
    import cv2

    check_print_options(dpi, margin_mm)
    ppm = dpi / METRES_PER_INCH
    bw, bh = (int(round(s * ppm)) for s in spec.size_m)
    m = int(round(margin_mm * 1e-3 * ppm))
    _check_pixels(bw + 2 * m, bh + 2 * m, dpi)
    board = spec.cv_board().generateImage((bw, bh), marginSize=0, borderBits=1)
    img = np.full((bh + 2 * m, bw + 2 * m), 255, np.uint8)
    img[m:m + bh, m:m + bw] = board[:bh, :bw]
    cap = caption_layout(board_caption(spec), caption_box(bw, bh, m)) if label and m >= 12 else None
    if cap is not None:
        for line, org in zip(cap.lines, cap.origins):
            cv2.putText(img, line, org, _FONT, cap.scale, 0, cap.thickness, cv2.LINE_AA)
    return img


def caption_box(board_w: int, board_h: int, margin: int) -> tuple[int, int, int, int]:
    """Where the label goes (x, y, width, height): under the board, as wide as it, in the middle
    70% of the bottom margin (anti-aliased strokes reach a pixel or two past OpenCV's measure)."""
    pad = max(2, int(round(0.15 * margin)))
    return margin + 2, margin + board_h + pad, board_w - 4, margin - 2 * pad


def marker_image(spec: BoardSpec, dpi: float, margin_mm: float = 10.0) -> np.ndarray:
    """uint8 image of the ball marker at true size with a white margin (the quiet zone it needs)."""
    import cv2

    check_print_options(dpi, margin_mm)
    ppm = dpi / METRES_PER_INCH
    side = int(round(spec.ball_marker.length_m * ppm))
    m = int(round(margin_mm * 1e-3 * ppm))
    _check_pixels(side + 2 * m, side + 2 * m, dpi)
    mk = cv2.aruco.generateImageMarker(spec.aruco_dictionary(), spec.ball_marker.id, side, borderBits=1)
    img = np.full((side + 2 * m, side + 2 * m), 255, np.uint8)
    img[m:m + side, m:m + side] = mk
    return img


def png_with_dpi(gray: np.ndarray, dpi: float) -> bytes:
    """Encode a grey uint8 image as PNG carrying a pHYs chunk (pixels per metre), so printers and
    viewers know its physical size."""
    import cv2

    ok, buf = cv2.imencode(".png", gray)
    if not ok:
        raise InputError("could not encode the board image as PNG")
    data = buf.tobytes()
    ppm = int(round(dpi / METRES_PER_INCH))
    body = b"pHYs" + struct.pack(">IIB", ppm, ppm, 1)
    chunk = struct.pack(">I", 9) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
    # pHYs must come before the first IDAT: right after IHDR (8-byte signature + 25-byte IHDR chunk).
    return data[:33] + chunk + data[33:]


def pdf_single_image(gray: np.ndarray, width_pt: float, height_pt: float, page_pt: tuple[float, float]) -> bytes:
    """A one-page PDF (1.4) holding one grey image drawn ``width_pt`` x ``height_pt`` points,
    centred on a page of ``page_pt`` points. Written from the PDF specification's object syntax."""
    h, w = gray.shape
    pw, ph = page_pt
    x0, y0 = (pw - width_pt) / 2.0, (ph - height_pt) / 2.0
    img = zlib.compress(np.ascontiguousarray(gray, np.uint8).tobytes(), 9)
    content = f"q {width_pt:.4f} 0 0 {height_pt:.4f} {x0:.4f} {y0:.4f} cm /Im0 Do Q".encode()
    objs = [
        b"<< /Type /Catalog /Pages 2 0 R >>",
        b"<< /Type /Pages /Kids [3 0 R] /Count 1 >>",
        (f"<< /Type /Page /Parent 2 0 R /MediaBox [0 0 {pw:.4f} {ph:.4f}] "
         f"/Resources << /XObject << /Im0 4 0 R >> >> /Contents 5 0 R >>").encode(),
        (f"<< /Type /XObject /Subtype /Image /Width {w} /Height {h} /ColorSpace /DeviceGray "
         f"/BitsPerComponent 8 /Interpolate false /Filter /FlateDecode /Length {len(img)} >>\nstream\n").encode()
        + img + b"\nendstream",
        f"<< /Length {len(content)} >>\nstream\n".encode() + content + b"\nendstream",
    ]
    out = bytearray(b"%PDF-1.4\n%\xe2\xe3\xcf\xd3\n")
    offsets = []
    for i, body in enumerate(objs, start=1):
        offsets.append(len(out))
        out += f"{i} 0 obj\n".encode() + body + b"\nendobj\n"
    xref = len(out)
    out += f"xref\n0 {len(objs) + 1}\n0000000000 65535 f \n".encode()
    for off in offsets:
        out += f"{off:010d} 00000 n \n".encode()
    out += f"trailer\n<< /Size {len(objs) + 1} /Root 1 0 R >>\nstartxref\n{xref}\n%%EOF\n".encode()
    return bytes(out)


def check_board_output(out: str | Path, overwrite: bool = False) -> Path:
    """Refuse a board output that may not be written, before any work: a name not ending in .png
    or .pdf, a missing directory, anything but a file in the way, a file unless ``overwrite``."""
    p = Path(out)
    if p.suffix.lower() not in (".png", ".pdf"):
        raise InputError(f"{p}: choose a .png or .pdf output")
    if not p.parent.is_dir():
        raise InputError(f"{p.parent}: no such directory (the parent of --out {p})")
    if p.is_symlink() or (p.exists() and not p.is_file()):
        raise InputError(f"{p} exists and is not a file: choose another --out (it is never replaced)")
    if p.exists() and not overwrite:
        raise InputError(f"{p} already exists (choose another name, or pass --overwrite)")
    return p


def print_size_px(spec: BoardSpec, dpi: float, margin_mm: float, what: str = "board") -> tuple[int, int]:
    """Width and height in pixels of ``board_image`` (or ``marker_image``) at ``dpi``, margins included."""
    ppm = dpi / METRES_PER_INCH
    m = int(round(margin_mm * 1e-3 * ppm))
    if what == "marker":
        side = int(round(spec.ball_marker.length_m * ppm))
        return side + 2 * m, side + 2 * m
    bw, bh = (int(round(v * ppm)) for v in spec.size_m)
    return bw + 2 * m, bh + 2 * m


def pdf_page(size_pt: tuple[float, float], paper: str, what: str = "board") -> tuple[float, float]:
    """The PDF page (points) for an image of ``size_pt``: the image itself ('fit'), or the paper
    either way up; a paper too small is refused rather than the board scaled (a scaled board is a
    wrong board)."""
    wpt, hpt = size_pt
    if paper == "fit":
        return wpt, hpt
    if paper not in PAPER_MM:
        raise InputError(f"unknown paper {paper!r} (fit, {', '.join(PAPER_MM)})")
    a, b = (v / 25.4 * 72.0 for v in PAPER_MM[paper])
    if wpt <= a and hpt <= b:
        return a, b
    if wpt <= b and hpt <= a:
        return b, a
    raise InputError(f"the {what} ({wpt / 72 * 25.4:.0f} x {hpt / 72 * 25.4:.0f} mm with margins) does "
                     f"not fit {paper}: use --paper fit, a larger paper or smaller squares")


def write_board(spec: BoardSpec, out: str | Path, dpi: float = 300.0, paper: str = "fit",
                margin_mm: float = 10.0, what: str = "board", overwrite: bool = False) -> Path:
    """Write the board (or the ball marker, ``what="marker"``) at true size to ``out`` (.png or .pdf).

    paper: 'fit' (the page is the image), or a4/a3/letter (either orientation, the one it fits);
    a board too large for the paper is refused rather than scaled (a scaled board is a wrong board).
    """
    import os

    from processing.formats.atomic import temp_path_beside

    p = check_board_output(out, overwrite)
    check_print_options(dpi, margin_mm)
    # the size and the page are known before any rendering: a refusal costs nothing
    w, h = print_size_px(spec, dpi, margin_mm, what)
    _check_pixels(w, h, dpi)
    size_pt = (w * 72.0 / dpi, h * 72.0 / dpi)
    page = pdf_page(size_pt, paper, what) if p.suffix.lower() == ".pdf" else None
    img = marker_image(spec, dpi, margin_mm) if what == "marker" else board_image(spec, dpi, margin_mm)
    data = png_with_dpi(img, dpi) if page is None else pdf_single_image(img, *size_pt, page)
    tmp = temp_path_beside(p)
    try:
        tmp.write_bytes(data)
        os.replace(tmp, p)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    log.info("wrote %s (%d x %d px at %g dpi)", p, img.shape[1], img.shape[0], dpi)
    return p


class CalibrationError(InputError):
    """A calibration step cannot go on (too few views, no board, marker not seen): the message says
    what the operator should do."""


def make_charuco_detector(spec: BoardSpec):
    """A ChArUco detector for ``spec`` with sub-pixel marker corners."""
    import cv2

    dp = cv2.aruco.DetectorParameters()
    dp.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    cp = cv2.aruco.CharucoParameters()
    cp.minMarkers = 1
    return cv2.aruco.CharucoDetector(spec.cv_board(), cp, dp)
