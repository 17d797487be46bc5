"""HDR merge of an exposure bracket with a known camera response (maximum likelihood).

For a shot-noise-limited sensor the maximum-likelihood radiance from samples x_i (linearised
through the inverse response) at exposures t_i and gains g_i is

    L = sum_i x_i / g_i / sum_i t_i          over the unsaturated, non-black samples

(Granados et al. 2010, "Optimal HDR reconstruction with linear digital cameras"; Hasinoff et al.
2010, "Noise-optimal capture for high dynamic range photography"), which weights long exposures by
their larger photon counts instead of a hat function.

A pixel (per channel) with no usable sample gets a value it provably is not below, and is flagged:

- clipped in every frame: the largest ``inverse[code] / (t g)`` over the frames, i.e. the
  saturation level over the shortest exposure (the physical lower bound), never darkened;
- black in every frame: half the smallest detectable signal of the longest exposure
  (``inverse[1] / 2 / (t g)``), the centre of the interval the pixel lies in;
- black in some frames and clipped in the others (motion, noise): the clipped frames' bound, and
  flagged as clipped.

Why not inverse-variance weights per code: for this sensor a sample's variance in linear units is
shot (x / full well) + read noise + quantisation ((dx/dcode)^2 / 12, large at a flat toe or
shoulder), so the optimal weight of a sample as an estimate x_i / t_i is t_i^2 / var(x_i). Shot
noise dominates wherever a sample is usable, and there that weight is proportional to t_i, which is
the formula above. Measured on the simulator's S-curve camera (benchmarks/hdr_bench.py), the merge
with the true response sits on the Cramer-Rao bound of the unclipped samples (within 1%) for 3 to 9
frames; weights using the true per-sample variance gain nothing, and code-dependent weights would
correlate the weight with the noise.

Speed: the merge is one compiled pass (``processing.hdr.merge_compiled`` running the numba kernel
``processing.hdr._merge_kernel``) that reads every frame's code once per sample and writes the
radiance, on bands of rows run on a small thread pool. Without numba (or with
``LIGHTRIG_MERGE=opencv``) 8-bit frames take an OpenCV path (``processing.hdr.merge_opencv``): per
tile of rows that stays in cache, each exposure is a split into channel planes, one 256-entry float
lookup (``cv2.LUT``) and one add per plane, and a threshold that sets the frame's bit in an 8-bit
mask of the frames each sample was usable in; the 1 / sum of exposures is a final lookup of that
mask. 16-bit frames there use numpy gathers of 65536-entry tables (``processing.hdr.merge_numpy``).

Units: exposure times in seconds, gains as multipliers, radiance scene-linear:
``inverse[code] * radiance_per_unit / (t * gain)``.

Bad input (see docs/hdr.md): mismatched sizes or bit depths, zero, negative or non-finite
exposures or gains, float frames (``processing.hdr.bracket.check_bracket``), and brackets with no
usable pixel at all (all black or all clipped) raise ``InputError``. Duplicate and unsorted
exposures are merged (the estimate does not depend on the order, and frames of equal exposure are
averaged) with a recorded warning. A frame whose brightness does not follow its exposure (a camera
that ignored the request) is found from the data (``processing.hdr.exposure_screen``), reported
with its index, and left out (``on_mismatch``).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from processing.errors import InputError
from processing.hdr import exposure_screen, merge_compiled, merge_numpy, merge_opencv
from processing.hdr.bracket import Bracket, check_bracket

log = logging.getLogger(__name__)


@dataclass
class Merged:
    """A merged bracket: scene-linear radiance, the masks of samples with no usable code, warnings, meta."""

    radiance: np.ndarray  # (H, W, 3) float32, scene-linear (radiance_per_unit units)
    clipped: np.ndarray  # (H, W) bool: no unclipped sample (a lower bound) in some channel
    black: np.ndarray  # (H, W) bool: below the first code in every frame in some channel
    warnings: list[str] = field(default_factory=list)  # recorded problems with the bracket
    meta: dict = field(default_factory=dict)  # frames used, white level, response source ...


def merge(
    images: list[np.ndarray],
    exposures_s,
    gains=None,
    inverse: np.ndarray | None = None,
    radiance_per_unit: float = 1.0,
    saturation_margin: float = 3,
    on_mismatch: str = "exclude",
    exposure_tolerance: float = 1.5,
    spans: np.ndarray | None = None,
) -> Merged:
    """Merge frames (each H x W x 3, uint8 or uint16) into radiance.

    Parameters
    ----------
    images : frames of RGB codes, all the same size and bit depth.
    exposures_s : exposure time of each frame in seconds.
    gains : analogue gain multiplier of each frame (default 1).
    inverse : (3, 2**bits) inverse response table (``processing.hdr.response.inverse_table``); sRGB if None.
    radiance_per_unit : absolute calibration: radiance of a normalised value of 1 at 1 s, gain 1.
    saturation_margin : codes within this margin of the white level are treated as saturated, in
        8-bit codes (scaled by white / 255 for 16-bit frames).
    on_mismatch : what to do with a frame whose brightness does not follow its exposure by more than
        ``exposure_tolerance`` (a factor): ``"exclude"`` it (with a warning), only ``"warn"``, or
        raise (``"error"``). Frames are judged against the others, so at least 3 are needed to tell
        which one is wrong and at most half of them are ever left out.
    spans : optional (H, 2) integer columns [x0, x1) to merge in each row (the probe's footprint, from
        ``processing.probe.unwrap.RemapTable.footprint_spans``); outside them the radiance is 0 and no
        pixel is flagged, and the clipped and black counts cover the spans only.

    Returns
    -------
    Merged
        radiance (float32), the clipped and black masks, warnings, and ``meta`` with the frames used
        and each frame's apparent exposure factor (apparent / stated).
    """
    exposure_screen.check_action(on_mismatch)
    if not (math.isfinite(radiance_per_unit) and radiance_per_unit > 0):
        raise InputError(f"radiance_per_unit must be positive, got {radiance_per_unit}")
    br = check_bracket(images, exposures_s, gains)
    inverse = _checked_inverse(inverse, br)
    lo, hi = br.usable_range(saturation_margin)
    images = [np.ascontiguousarray(im) for im in images]
    keep, factors, warnings = _screen(images, br, inverse, lo, hi, on_mismatch, exposure_tolerance)
    ims = [images[i] for i in keep]
    t, g = br.exposures_s[keep], br.gains[keep]
    h, w = images[0].shape[:2]
    spans = _check_spans(spans, h, w)
    rad, clipped, black, unmeasured, scaled = _accumulate(ims, t, g, inverse, radiance_per_unit, br.bits, lo, hi, spans)
    _refuse_unmeasured(spans, black, unmeasured, t, g)
    if radiance_per_unit != 1.0 and not scaled:
        rad *= np.float32(radiance_per_unit)
        if not np.isfinite(rad).all():
            raise InputError("merge produced non-finite radiance (radiance_per_unit out of range)", kind="implausible")
    elif br.bits != 8 and not scaled and not np.isfinite(rad).all():  # the kernel's tables are bounded up front
        raise InputError("merge produced non-finite radiance (check exposures and response)", kind="implausible")
    for msg in warnings:  # returned to the caller, who reports them once (the CLI, the daemon's log)
        log.debug("merge: %s", msg)
    meta = {"frames_used": keep, "exposure_factors": factors, "white_level": br.white,
            "usable_codes": [lo, hi], "clipped_pixels": np.count_nonzero(clipped), "black_pixels": np.count_nonzero(black)}
    return Merged(rad, clipped, black, warnings, meta)


def _checked_inverse(inverse, br: Bracket) -> np.ndarray:
    """The (3, 2**bits) float64 inverse response (sRGB when None), refused unless usable."""
    top = (1 << br.bits) - 1
    if inverse is None:
        from processing.hdr.response import inverse_table

        inverse = inverse_table(None, br.bits)
    inverse = np.asarray(inverse, dtype=np.float64)
    if inverse.shape != (3, top + 1):
        raise InputError(f"inverse response must be 3 x {top + 1} for {br.bits}-bit frames, got {inverse.shape}")
    if not np.isfinite(inverse).all() or (np.diff(inverse, axis=1) < 0).any() or inverse[:, br.white].min() <= 0:
        raise InputError("inverse response must be finite, non-decreasing and positive at the white level")
    return inverse


def _screen(images, br: Bracket, inverse, lo, hi, action, tolerance) -> tuple[list[int], list[float], list[str]]:
    """The frames kept, each frame's apparent exposure factor (NaN: not judged), and the warnings."""
    n = len(images)
    if n < 2:  # nothing to judge a single frame against
        return list(range(n)), [float("nan")] * n, list(br.warnings)

    def measure(keep: list[int]) -> np.ndarray:
        return exposure_screen.exposure_factors([images[i] for i in keep], br.exposures_s[keep], br.gains[keep],
                                                inverse, lo, hi)

    s = exposure_screen.screen(measure, br.exposures_s, tolerance, action, stage="merge",
                               suspect="the response is wrong")
    return s.keep, s.factors, br.warnings + s.warnings


def _accumulate(images, t, g, inverse, radiance_per_unit, bits, lo, hi, spans):
    """Radiance with every sample filled (0 outside the spans), the clipped and black masks, the
    number of samples with no usable code inside the spans, and whether radiance_per_unit is applied."""
    if merge_compiled.use_compiled():
        # radiance_per_unit scales every table (values, bounds, floors): no pass over the result
        return (*merge_compiled.accumulate(images, t, g, inverse * radiance_per_unit, lo, hi, spans), True)
    if bits == 8:
        rad, idx = merge_opencv.accumulate_u8(images, t, g, inverse, lo, hi)
    else:
        rad, idx = merge_numpy.accumulate(images, t, g, inverse, lo, hi)
    clipped, black = merge_numpy.fill_unmeasured(rad, idx, images, t, g, inverse, hi)
    unmeasured = len(idx)
    if _n_samples(spans) < rad.size:  # the same result as the kernel's: nothing outside the spans
        outside = ~_inside_spans(spans, rad.shape[1])
        rad[outside] = 0.0
        unmeasured = int(np.count_nonzero(~outside.reshape(-1)[idx // 3]))
        clipped &= ~outside
        black &= ~outside
    return rad, clipped, black, unmeasured, False


def _refuse_unmeasured(spans, black, unmeasured: int, t, g) -> None:
    """Refuse an empty footprint, and a bracket with no usable sample in it (all black or all clipped)."""
    n_samples = _n_samples(spans)
    if n_samples == 0:
        raise InputError("the footprint to merge is empty")
    if unmeasured == n_samples:
        if black[_inside_spans(spans, black.shape[1])].all() if n_samples < black.size * 3 else black.all():
            raise InputError("every frame is black: the bracket is under-exposed (lengthen the exposures)", kind="all_black")
        shortest = float(np.min(t * g)) * 1e6
        raise InputError("no pixel has an unclipped sample: the bracket is over-exposed "
                         f"(shortest exposure {shortest:.0f} us; shorten the exposures)", kind="all_white")


def _n_samples(spans: np.ndarray) -> int:
    """The samples (pixels x 3 channels) inside the spans."""
    return 3 * int(np.sum(spans[:, 1] - spans[:, 0]))


def _inside_spans(spans: np.ndarray, w: int) -> np.ndarray:
    """(H, W) bool: the pixels inside each row's [x0, x1)."""
    cols = np.arange(w)[None, :]
    return (cols >= spans[:, :1]) & (cols < spans[:, 1:])


def _check_spans(spans, h: int, w: int) -> np.ndarray:
    """(H, 2) int64 column spans, clipped to the frame; whole rows when None."""
    if spans is None:
        out = np.empty((h, 2), np.int64)
        out[:, 0], out[:, 1] = 0, w
        return out
    s = np.asarray(spans)
    if s.shape != (h, 2) or s.dtype.kind not in "iu":
        raise InputError(f"spans must be {h} x 2 integer column ranges, got {s.shape} {s.dtype}")
    s = np.clip(s.astype(np.int64), 0, w)
    s[:, 1] = np.maximum(s[:, 1], s[:, 0])
    return s
