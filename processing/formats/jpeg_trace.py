"""Whether an image's pixels went through JPEG compression, told from the pixels alone.

A file's magic bytes say whether *it* is a JPEG; they cannot say whether a PNG holds the frames a
webcam sent as MJPG, or a JPEG somebody converted. JPEG quantises the DCT of every 8 x 8 block on
a fixed grid (ITU-T T.81, Annex A and K), and its steps for the high frequencies are coarse, so the
decoded luma, cut into blocks on *that* grid, has almost no high-frequency energy left, while
blocks placed across the grid's seams see the steps between neighbouring blocks. Nothing but a
block codec (JPEG, MJPG, a video stream's) knows where that grid lies: for a camera's own pixels,
or anything resampled, the energy is the same at every placement.

``jpeg_trace`` takes the lower quartile, over the blocks that are not clipped, of the mean squared
high-frequency DCT coefficient (u + v >= 7, 36 of 64) at each of the 64 placements of the grid,
and reports the lowest over the median of all (the median block, or the upper quartile, where
that quartile is flat at most placements, as JPEG at quality 70 and below leaves it).

On views rendered by ``sim.calibration_views`` (encoded by OpenCV's libjpeg), a camera's pixels
gave 0.96-0.99, also demosaiced from a Bayer mosaic, cropped off the grid or halved in
size; JPEG at quality 70-90 gave at most 0.16, at 95-97 0.32-0.60, at 98 0.71-0.82. On the 16 real
frames of Debevec and Malik's Memorial Church bracket the pixels as given gave 0.91-0.99; through
JPEG at 90, 0.00-0.54; at 97, 0.33-0.95 (the textured long exposures keep their fine detail, and
5 of 16 get no verdict). The trace fades as the quality rises, and the damage with it (on 50
ball views, 3 off the calibration's targets at quality 98, 18 at 90, 1 kept lossless). The
luma is taken with JPEG's weights from RGB in that order (BT.601).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

THRESHOLD = 0.8         # a ratio under this: the pixels went through JPEG
MIN_BLOCKS = 64         # fewer usable blocks than this at a placement: no verdict
QUIET = 1e-7            # a typical energy under this (codes^2): too flat to tell at that percentile
PERCENTILES = (25, 50, 75)  # of the blocks' energies, tried in turn until one is not quiet
WINDOW = (480, 640)     # a larger frame is read in a centred window this size, on the 8-pixel lattice


@dataclass(frozen=True)
class JpegTrace:
    """``ratio``: the lowest placement's median high-frequency energy over the median placement's
    (NaN when the frame is too small or too flat to tell); ``offset``: that placement (dy, dx);
    ``found``: ``ratio`` under ``THRESHOLD``."""

    ratio: float
    offset: tuple[int, int]

    @property
    def found(self) -> bool:
        return math.isfinite(self.ratio) and self.ratio < THRESHOLD


def _dct_matrix() -> np.ndarray:
    k = np.arange(8)
    D = np.cos((2 * k[None, :] + 1) * k[:, None] * math.pi / 16) * math.sqrt(2 / 8)
    D[0] /= math.sqrt(2)
    return D


_D = _dct_matrix()
_HIGH = np.add.outer(np.arange(8), np.arange(8)) >= 7
_WEIGHT = _HIGH / _HIGH.sum()   # the mean over the high frequencies


def luma(codes: np.ndarray) -> np.ndarray:
    """Grey (H, W) or RGB (H, W, 3+) 8- or 16-bit codes -> float luma (JPEG's BT.601 weights)."""
    c = np.asarray(codes)
    if c.dtype not in (np.uint8, np.uint16) or c.ndim not in (2, 3) or (c.ndim == 3 and c.shape[2] < 3):
        raise ValueError(f"expected 8- or 16-bit grey (H, W) or RGB (H, W, 3) codes, got {c.dtype} {c.shape}")
    return c.astype(np.float64) if c.ndim == 2 else c[..., :3].astype(np.float64) @ np.array([0.299, 0.587, 0.114])


def _clipped(codes: np.ndarray) -> np.ndarray:
    """Per pixel: whether any channel is at 0 or at its top code."""
    c = np.asarray(codes)
    c = c if c.ndim == 3 else c[..., None]
    return ((c == 0) | (c == np.iinfo(c.dtype).max)).any(axis=2)


def _rows_dct(y: np.ndarray, dx: int) -> np.ndarray:
    """The 8-point DCT along each row of the columns from ``dx`` (H, blocks across, 8)."""
    cols = (y.shape[1] - dx) // 8
    return (y[:, dx:dx + 8 * cols].reshape(-1, 8) @ _D.T).reshape(y.shape[0], cols, 8)


def _energies_at(rows: np.ndarray, clipped: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """The mean squared DCT coefficient with u + v >= 7 of each 8 x 8 block on the grid placed at
    row ``dy``, column ``dx`` (``rows``: ``_rows_dct`` at ``dx``), of the blocks with no
    ``clipped`` pixel (a clipped block is flat wherever the grid lies)."""
    n_r, n_c = (rows.shape[0] - dy) // 8, rows.shape[1]
    if n_r == 0 or n_c == 0:
        return np.zeros(0)
    a = rows[dy:dy + 8 * n_r].reshape(n_r, 8, n_c * 8)
    d = np.tensordot(_D, a, axes=([1], [1])).reshape(8, n_r * n_c, 8)   # (u, block, v)
    e = np.einsum("ubv,ubv,uv->b", d, d, _WEIGHT, optimize=True).reshape(n_r, n_c)
    bad = clipped[dy:dy + 8 * n_r, dx:dx + 8 * n_c].reshape(n_r, 8, n_c, 8).any(axis=(1, 3))
    return e[~bad]


def jpeg_trace(codes: np.ndarray) -> JpegTrace:
    """How strongly ``codes`` show JPEG's 8 x 8 grid (``JpegTrace``; module docstring). A frame
    larger than ``WINDOW`` is read in a centred window that size starting on the 8-pixel lattice
    (so ``offset`` keeps its meaning; a VGA frame takes about 0.25 s)."""
    codes = np.asarray(codes)
    if codes.ndim >= 2:
        y0, x0 = (max(0, (n - m) // 2) // 8 * 8 for n, m in zip(codes.shape[:2], WINDOW))
        codes = codes[y0:y0 + WINDOW[0], x0:x0 + WINDOW[1]]
    y = luma(codes)
    if codes.dtype == np.uint16:
        y = y / 257.0   # energies on the 8-bit scale
    clipped = _clipped(codes)
    placements, energies = [], []
    for dx in range(8):
        rows = _rows_dct(y, dx)
        for dy in range(8):
            placements.append((dy, dx))
            energies.append(_energies_at(rows, clipped, dy, dx))
    if min(len(e) for e in energies) < MIN_BLOCKS:
        return JpegTrace(float("nan"), (0, 0))
    # the lower quartile of blocks: the quieter ones, where JPEG's steps zero the fine detail, even in
    # a textured frame. Where JPEG left them flat at every placement (quality 70 and below), the median,
    # then the upper quartile, which still holds the blocks across the seams in textured parts
    for pct in PERCENTILES:
        at = np.array([np.percentile(e, pct) for e in energies])
        typical = float(np.median(at))
        if typical > QUIET:
            i = int(np.argmin(at))
            return JpegTrace(float(at[i]) / typical, placements[i])
    return JpegTrace(float("nan"), (0, 0))
