"""Validation of an exposure bracket, shared by the merge and the response calibration.

A bracket is a list of frames of one still scene, each (H, W, 3) uint8 or uint16 RGB codes, with an
exposure time per frame in seconds and an analogue gain per frame as a multiplier (default 1); what
a frame records is proportional to exposure x gain. ``check_bracket`` refuses what no merge or
calibration can use (``InputError``) and records what is odd but usable (warnings): duplicate
exposures, and 16-bit frames that saturate below 65535.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from processing.errors import InputError


@dataclass
class Bracket:
    """A validated bracket.

    Attributes
    ----------
    exposures_s : (J,) float64 exposure time of each frame, seconds.
    gains : (J,) float64 analogue gain of each frame, a multiplier.
    bits : 8 or 16, the frames' bit depth.
    white : the code the frames saturate at (255, 65535, or a lower 16-bit pile-up code).
    warnings : what is odd about the bracket, one sentence each.
    """

    exposures_s: np.ndarray
    gains: np.ndarray
    bits: int
    white: int
    warnings: list[str]

    def usable_range(self, saturation_margin: float = 3) -> tuple[int, int]:
        """(lo, hi): codes lo..hi carry a measurement; the margin is in 8-bit codes, scaled to the depth."""
        margin = int(round(float(saturation_margin) * self.white / 255.0))
        return 1, max(1, self.white - margin)


def check_bracket(images: list[np.ndarray], exposures_s, gains=None) -> Bracket:
    """Validate a bracket; raise ``InputError`` for what cannot be merged, warn for what is odd.

    Parameters
    ----------
    images : frames, each (H, W, 3) uint8 or uint16 RGB codes, all the same size and depth.
    exposures_s : exposure time of each frame in seconds (positive, finite).
    gains : analogue gain multiplier of each frame (default 1).

    Returns
    -------
    Bracket
        The exposures and gains as float64 arrays, the bit depth, the white level and the warnings.
    """
    if len(images) == 0:
        raise InputError("no frames to merge", kind="missing_frame")
    t, g = _per_frame(images, exposures_s, gains)
    _check_frames(images)
    _check_positive(t, g)
    warnings: list[str] = []
    eff = t * g
    _check_not_copies(images, t, g)
    # Frames may come in any order (Memorial's bracket is longest first): each keeps its own time.
    order = np.argsort(eff, kind="stable")
    e = eff[order]
    dup = np.flatnonzero(np.abs(np.diff(e)) <= 1e-9 * e[1:])
    if len(dup):
        pairs = ", ".join(f"{order[k]} and {order[k + 1]}" for k in dup)
        warnings.append(f"frames {pairs} have the same exposure x gain; they are averaged")
    bits = 8 if images[0].dtype == np.uint8 else 16
    white = 255 if bits == 8 else _white_level_16(images, eff)
    if white != (1 << bits) - 1:
        warnings.append(f"the 16-bit frames saturate at code {white}, not 65535 (a sensor of fewer bits, "
                        "scaled?): that code is taken as the white level")
    return Bracket(t, g, bits, white, warnings)


def _check_not_copies(images: list[np.ndarray], t: np.ndarray, g: np.ndarray) -> None:
    """Refuse two frames with identical pixels given different exposures: a camera's frames always
    differ by noise, so this is one file given twice (``a.png a.png``), never a bracket. Frames of a
    single value (all black, all white) are left to the black/white checks."""
    # a regular subsample first: unequal frames are told apart at a tiny fraction of the work
    sub = [im[::13, ::11] for im in images]
    varied = [bool(s.size) and s.min() != s.max() for s in sub]
    for i in range(len(images)):
        for j in range(i + 1, len(images)):
            if not (varied[i] and t[i] * g[i] != t[j] * g[j] and sub[i].shape == sub[j].shape):
                continue
            if np.array_equal(sub[i], sub[j]) and np.array_equal(images[i], images[j]):
                raise InputError(f"frames {i} and {j} are the same image (identical pixels) but are given different "
                                 f"exposures ({t[i] * 1e6:g} us x {g[i]:g} and {t[j] * 1e6:g} us x {g[j]:g}): "
                                 "the same file twice?", kind="exposures")


def _per_frame(images, exposures_s, gains) -> tuple[np.ndarray, np.ndarray]:
    """Exposure times (s) and gains as float64 arrays, one of each per frame."""
    try:
        t = np.asarray(exposures_s, dtype=np.float64).reshape(-1)
        g = np.ones_like(t) if gains is None else np.asarray(gains, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError("exposure times and gains must be numbers") from None
    if len(t) != len(images) or len(g) != len(images):
        raise InputError(f"need one exposure time and gain per frame: {len(images)} frames, "
                         f"{len(t)} exposures, {len(g)} gains")
    return t, g


def _check_positive(t: np.ndarray, g: np.ndarray) -> None:
    """Exposure times and gains positive and finite."""
    if not np.isfinite(t).all() or (t <= 0).any():
        bad = [i for i, v in enumerate(t) if not (math.isfinite(v) and v > 0)]
        raise InputError(f"exposure times must be positive and finite (frame {bad[0]}: {t[bad[0]]!r})")
    if not np.isfinite(g).all() or (g <= 0).any():
        raise InputError("gains must be positive and finite")


def _check_frames(images) -> None:
    """Every frame H x W x 3, all of one size and one integer depth (8 or 16 bits)."""
    for i, im in enumerate(images):
        if not isinstance(im, np.ndarray) or im.ndim != 3 or im.shape[2] != 3 or im.size == 0:
            raise InputError(f"frame {i}: expected an H x W x 3 RGB image, got shape {getattr(im, 'shape', None)}",
                             kind="unreadable_image")
    shapes = {im.shape for im in images}
    if len(shapes) != 1:
        raise InputError(f"frames differ in size: {', '.join(f'{s[1]}x{s[0]}' for s in sorted(shapes))}",
                         kind="unreadable_image")
    dtypes = {im.dtype for im in images}
    if len(dtypes) != 1:
        raise InputError(f"frames differ in bit depth: {', '.join(sorted(str(d) for d in dtypes))}",
                         kind="unreadable_image")
    dt = images[0].dtype
    if dt not in (np.uint8, np.uint16):
        raise InputError(f"frames must be 8- or 16-bit integers, got {dt}", kind="unreadable_image")


def _white_level_16(images: list[np.ndarray], eff: np.ndarray) -> int:
    """The clipping code of 16-bit frames: 65535, or a lower maximum that many pixels pile up at."""
    longest = images[int(np.argmax(eff))]
    top = int(max(int(im.max()) for im in images))
    if top >= 65535 or top < 1:
        return 65535
    at_top = int(np.count_nonzero(longest == top))
    # A real white level collects a spike of pixels; a bracket that never clips has a thin tail.
    if at_top >= max(16, longest.size // 10000):
        return top
    return 65535
