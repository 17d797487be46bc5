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

Speed: the merge is one compiled pass (``processing.hdr._merge_kernel``, numba) that reads every frame's
code once per sample and writes the radiance, on bands of rows run on a small thread pool. Without
numba (or with ``LIGHTRIG_MERGE=opencv``) 8-bit frames take an OpenCV path: per tile of rows that
stays in cache, each exposure is a split into channel planes, one 256-entry float lookup
(``cv2.LUT``) and one add per plane, and a threshold that sets the frame's bit in an 8-bit mask of
the frames each sample was usable in; the 1 / sum of exposures is a final lookup of that mask.
16-bit frames there use numpy gathers of 65536-entry tables.

Bad input (see docs/hdr.md): mismatched sizes or bit depths, zero, negative or non-finite
exposures or gains, float frames, and brackets with no usable pixel at all (all black or all clipped)
raise ``InputError``. Duplicate and unsorted exposures are merged (the estimate does not depend on the
order, and frames of equal exposure are averaged) with a recorded warning. A frame whose brightness
does not follow its exposure (a camera that ignored the request) is found from the data, reported
with its index, and left out (``on_mismatch``).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from processing.errors import InputError
from processing.threads import pool, run_bands, workers

log = logging.getLogger(__name__)

MISMATCH_ACTIONS = ("exclude", "warn", "error")


@dataclass
class Merged:
    radiance: np.ndarray  # (H, W, 3) float32, scene-linear (radiance_per_unit units)
    clipped: np.ndarray  # (H, W) bool: no unclipped sample (a lower bound) in some channel
    black: np.ndarray  # (H, W) bool: below the first code in every frame in some channel
    warnings: list[str] = field(default_factory=list)  # recorded problems with the bracket
    meta: dict = field(default_factory=dict)  # frames used, white level, response source ...


@dataclass
class Bracket:
    """A validated bracket: exposure times (s), gains, bit depth, white level (code) and warnings."""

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
    """
    if len(images) == 0:
        raise InputError("no frames to merge")
    try:
        t = np.asarray(exposures_s, dtype=np.float64).reshape(-1)
        g = np.ones_like(t) if gains is None else np.asarray(gains, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError("exposure times and gains must be numbers") from None
    if len(t) != len(images) or len(g) != len(images):
        raise InputError(f"need one exposure time and gain per frame: {len(images)} frames, "
                         f"{len(t)} exposures, {len(g)} gains")
    for i, im in enumerate(images):
        if not isinstance(im, np.ndarray) or im.ndim != 3 or im.shape[2] != 3 or im.size == 0:
            raise InputError(f"frame {i}: expected an H x W x 3 RGB image, got shape {getattr(im, 'shape', None)}")
    shapes = {im.shape for im in images}
    if len(shapes) != 1:
        raise InputError(f"frames differ in size: {', '.join(f'{s[1]}x{s[0]}' for s in sorted(shapes))}")
    dtypes = {im.dtype for im in images}
    if len(dtypes) != 1:
        raise InputError(f"frames differ in bit depth: {', '.join(sorted(str(d) for d in dtypes))}")
    dt = images[0].dtype
    if dt not in (np.uint8, np.uint16):
        raise InputError(f"frames must be 8- or 16-bit integers, got {dt}")
    if not np.isfinite(t).all() or (t <= 0).any():
        bad = [i for i, v in enumerate(t) if not (math.isfinite(v) and v > 0)]
        raise InputError(f"exposure times must be positive and finite (frame {bad[0]}: {t[bad[0]]!r})")
    if not np.isfinite(g).all() or (g <= 0).any():
        raise InputError("gains must be positive and finite")
    warnings: list[str] = []
    eff = t * g
    if (np.diff(t) < 0).any():
        warnings.append("exposure times are not in increasing order; each frame keeps the time given at "
                        "its position (the merge does not depend on the order)")
    order = np.argsort(eff, kind="stable")
    e = eff[order]
    dup = np.flatnonzero(np.abs(np.diff(e)) <= 1e-9 * e[1:])
    if len(dup):
        pairs = ", ".join(f"{order[k]} and {order[k + 1]}" for k in dup)
        warnings.append(f"frames {pairs} have the same exposure x gain; they are averaged")
    bits = 8 if dt == np.uint8 else 16
    white = 255 if bits == 8 else _white_level_16(images, eff)
    if white != (1 << bits) - 1:
        warnings.append(f"the 16-bit frames saturate at code {white}, not 65535 (a sensor of fewer bits, "
                        "scaled?): that code is taken as the white level")
    return Bracket(t, g, bits, white, warnings)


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
    if on_mismatch not in MISMATCH_ACTIONS:
        raise InputError(f"on_mismatch must be one of {', '.join(MISMATCH_ACTIONS)}, got {on_mismatch!r}")
    if not (math.isfinite(radiance_per_unit) and radiance_per_unit > 0):
        raise InputError(f"radiance_per_unit must be positive, got {radiance_per_unit}")
    br = check_bracket(images, exposures_s, gains)
    top = (1 << br.bits) - 1
    if inverse is None:
        from processing.hdr.response import inverse_table

        inverse = inverse_table(None, br.bits)
    inverse = np.asarray(inverse, dtype=np.float64)
    if inverse.shape != (3, top + 1):
        raise InputError(f"inverse response must be 3 x {top + 1} for {br.bits}-bit frames, got {inverse.shape}")
    if not np.isfinite(inverse).all() or (np.diff(inverse, axis=1) < 0).any() or inverse[:, br.white].min() <= 0:
        raise InputError("inverse response must be finite, non-decreasing and positive at the white level")
    lo, hi = br.usable_range(saturation_margin)
    warnings = list(br.warnings)
    images = [np.ascontiguousarray(im) for im in images]
    keep = list(range(len(images)))
    factors = [float("nan")] * len(images)
    if len(images) >= 2:
        keep, factors = _screen_exposures(images, br, inverse, lo, hi, on_mismatch, exposure_tolerance, warnings)
    ims = [images[i] for i in keep]
    t, g = br.exposures_s[keep], br.gains[keep]
    h, w = images[0].shape[:2]
    spans = _check_spans(spans, h, w)
    n_samples = 3 * int(np.sum(spans[:, 1] - spans[:, 0]))
    scaled = False
    if _use_kernel():
        # radiance_per_unit scales every table (values, bounds, floors): no pass over the result
        rad, clipped, black, unmeasured = _accumulate_kernel(ims, t, g, inverse * radiance_per_unit, lo, hi, spans)
        scaled = True
    else:
        if br.bits == 8:
            rad, idx = _accumulate_u8(ims, t, g, inverse, lo, hi)
        else:
            rad, idx = _accumulate_np(ims, t, g, inverse, lo, hi)
        clipped, black = _fill_unmeasured(rad, idx, ims, t, g, inverse, hi)
        unmeasured = len(idx)
        if n_samples < rad.size:  # the same result as the kernel's: nothing outside the spans
            outside = ~_inside_spans(spans, w)
            rad[outside] = 0.0
            unmeasured = int(np.count_nonzero(~outside.reshape(-1)[idx // 3]))
            clipped &= ~outside
            black &= ~outside
    if n_samples == 0:
        raise InputError("the footprint to merge is empty")
    if unmeasured == n_samples:
        if black[_inside_spans(spans, w)].all() if n_samples < rad.size else black.all():
            raise InputError("every frame is black: the bracket is under-exposed (lengthen the exposures)")
        shortest = float(np.min(t * g)) * 1e6
        raise InputError("no pixel has an unclipped sample: the bracket is over-exposed "
                         f"(shortest exposure {shortest:.0f} us; shorten the exposures)")
    if radiance_per_unit != 1.0 and not scaled:
        rad *= np.float32(radiance_per_unit)
        if not np.isfinite(rad).all():
            raise InputError("merge produced non-finite radiance (radiance_per_unit out of range)")
    elif br.bits != 8 and not scaled and not np.isfinite(rad).all():  # the kernel's tables are bounded up front
        raise InputError("merge produced non-finite radiance (check exposures and response)")
    for w in warnings:
        log.warning("%s", w)
    meta = {"frames_used": keep, "exposure_factors": factors, "white_level": br.white,
            "usable_codes": [lo, hi], "clipped_pixels": np.count_nonzero(clipped), "black_pixels": np.count_nonzero(black)}
    return Merged(rad, clipped, black, warnings, meta)


def _use_kernel() -> bool:
    """The compiled single-pass merge, unless numba is missing or LIGHTRIG_MERGE=opencv asks for the
    OpenCV path (the two give the same result to float32 rounding; tests run both)."""
    import os

    from processing.hdr import _merge_kernel

    return _merge_kernel.AVAILABLE and os.environ.get("LIGHTRIG_MERGE", "").lower() != "opencv"


def _kernel_tables(t, g, inv, lo, hi):
    """The compiled merge's tables (see ``processing.hdr._merge_kernel``), checked to keep float32 finite."""
    codes = np.arange(inv.shape[1])
    usable = (codes >= lo) & (codes <= hi)
    over = codes > hi
    value = np.stack([np.where(usable, inv / gj, 0.0) for gj in g]).astype(np.float32)
    expo = np.stack([np.where(usable, tj, 0.0) for tj in t]).astype(np.float32)
    bound = np.stack([np.where(over, inv / (tj * gj), -1.0) for tj, gj in zip(t, g)]).astype(np.float32)
    i_long = int(np.argmax(t * g))
    floor = (0.5 * inv[:, 1] / (t[i_long] * g[i_long])).astype(np.float32)
    # sum x / sum t <= n max(x) / min(t): bounding it bounds every merged value
    vmax = float(np.abs(value).max())
    tmin = float(expo[expo > 0].min()) if (expo > 0).any() else 1.0
    worst = max(vmax * len(t) / tmin, float(np.abs(bound).max()), float(np.abs(floor).max()))
    if not (np.isfinite(worst) and worst < 1e37 and np.isfinite(value).all()):
        raise InputError("exposures, gains and response give radiance out of the float32 range")
    return value, expo, bound, floor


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


def _kernel_frames(images) -> tuple:
    """The frames as the compiled kernels take them: C-contiguous and all read-only.

    numba types a read-only array (a frame mapped from its file) apart from a writable one, and a
    tuple mixing the two cannot be indexed by frame number: a take with some frames mapped and some
    decoded (an LZW or grey TIFF among plain ones) would not compile. Read-only views of them all
    make one type, whatever was mapped.
    """
    out = []
    for im in images:
        v = np.ascontiguousarray(im).view()
        v.flags.writeable = False
        out.append(v)
    return tuple(out)


def _accumulate_kernel(images, t, g, inv, lo, hi, spans):
    """Radiance (H, W, 3) float32 with every sample filled, the clipped and black masks, and the
    number of samples with no usable code; bands of rows run on the thread pool."""
    from processing.hdr._merge_kernel import merge_rows

    value, expo, bound, floor = _kernel_tables(t, g, inv, lo, hi)
    frames = _kernel_frames(images)
    h, w, _ = images[0].shape
    rad = np.empty((h, w, 3), np.float32)
    clipped = np.zeros((h, w), bool)
    black = np.zeros((h, w), bool)
    unmeasured = sum(run_bands(merge_rows, h, frames, value, expo, bound, floor, spans, out=(rad, clipped, black),
                               min_rows=16))
    return rad, clipped, black, unmeasured


def _u8_tables(t, g, inv, lo, hi):
    """Per-frame, per-channel float value tables and per-group 1/den (one group) or den tables."""
    usable = (np.arange(256) >= lo) & (np.arange(256) <= hi)
    # vts[j][c][code]: the linear value of code in channel c of frame j over its gain, 0 if unusable
    vts = [[np.where(usable, inv[c] / gj, 0.0).astype(np.float32) for c in range(3)] for gj in g]
    masks = np.arange(256)
    dens = []
    for k in range(0, len(t), 8):
        tk = t[k:k + 8]
        dens.append(np.array([sum(tk[b] for b in range(len(tk)) if m >> b & 1) for m in masks], np.float64))
    if len(dens) == 1:
        d = dens[0]
        dens = [np.divide(1.0, d, out=np.zeros_like(d), where=d > 0).astype(np.float32)]
    else:
        dens = [d.astype(np.float32) for d in dens]
    # Bounds the products too, so the merged values are finite without checking every pixel.
    vmax = max(float(np.abs(v).max()) for vt in vts for v in vt)
    dmax = max(float(np.abs(d).max()) for d in dens)
    if not (np.isfinite(vmax) and np.isfinite(dmax) and vmax * max(dmax, 1.0) * len(t) < 1e37):
        raise InputError("exposures, gains and response give radiance out of the float32 range")
    dmin = min(float(d[d > 0].min()) for d in dens) if len(dens) > 1 else 1.0
    return vts, dens, lo, hi, dmin


def _u8_rows(images, tables, num, r0, r1):
    """Merge rows r0:r1 into num (float32); return the flat indices of samples with no usable code.

    The float lookups work on channel planes (OpenCV's lookup with a one-channel table is about twice
    as fast as with a three-channel one); the usable-frame masks and the final scaling work on the
    interleaved samples, the same for every channel. A tile stays in cache across the frames.
    """
    import cv2

    vts, dens, lo, hi, dmin = tables
    n, w = r1 - r0, num.shape[1]
    acc = [np.empty((n, w), np.float32) for _ in range(3)]
    tmp = np.empty((n, w), np.float32)
    planes = [np.empty((n, w), np.uint8) for _ in range(3)]
    ok = np.empty((n, w * 3), np.uint8)
    groups: list[np.ndarray] = []  # one per 8 frames: bit j set where frame j was usable
    for j, im in enumerate(images):
        rows = im[r0:r1]
        cv2.split(rows, planes)
        for c in range(3):
            if j == 0:
                cv2.LUT(planes[c], vts[j][c], dst=acc[c])
            else:
                cv2.LUT(planes[c], vts[j][c], dst=tmp)
                cv2.add(acc[c], tmp, dst=acc[c])
        bit = 1 << (j % 8)
        codes = rows.reshape(n, w * 3)
        dst = np.empty_like(ok) if bit == 1 else ok
        if lo == 1 and cv2.countNonZero(codes) == codes.size:  # no black sample: usable = not clipped
            cv2.threshold(codes, hi, bit, cv2.THRESH_BINARY_INV, dst=dst)
        else:
            cv2.inRange(codes, lo, hi, dst=dst)  # 255 where usable
            cv2.bitwise_and(dst, bit, dst=dst)
        if bit == 1:
            groups.append(dst)
        else:
            cv2.bitwise_or(groups[-1], dst, dst=groups[-1])
    out = num[r0:r1]
    cv2.merge(acc, dst=out)
    flat_out = out.reshape(n, w * 3)
    scale = cv2.LUT(groups[0], dens[0])
    if len(groups) == 1:  # scale is 1 / the sum of the usable frames' exposures
        cv2.multiply(flat_out, scale, dst=flat_out)
        if cv2.countNonZero(groups[0]) == n * w * 3:
            return np.zeros(0, np.int64)
        none = groups[0] == 0
    else:  # more than 8 frames: scale is the sum of the exposures
        none = groups[0] == 0
        for grp, den in zip(groups[1:], dens[1:]):
            cv2.add(scale, cv2.LUT(grp, den), dst=scale)
            none &= grp == 0
        cv2.max(scale, dmin * 0.5, dst=scale)  # no usable frame: 0 / something, not 0 / 0
        cv2.divide(flat_out, scale, dst=flat_out)
    return np.flatnonzero(none) + r0 * w * 3  # flat (pixel, channel) indices of the (H, W, 3) image


def _accumulate_u8(images, t, g, inv, lo, hi, tile_bytes: int = 1 << 19):
    """8-bit fast path: radiance (H, W, 3) float32 (0 where unmeasured) and the flat indices of the
    samples with no usable code.

    Rows are merged in tiles of about ``tile_bytes`` of float output so that a tile's planes stay in
    cache across the frames. The tiles are dealt out in one contiguous band per thread (the caller's
    thread takes the first band): few hand-overs, since every OpenCV call releases and retakes the GIL.
    """
    tables = _u8_tables(t, g, inv, lo, hi)
    h, w, _ = images[0].shape
    num = np.empty((h, w, 3), np.float32)
    step = max(1, tile_bytes // (w * 12))
    spans = [(r, min(h, r + step)) for r in range(0, h, step)]
    n_workers = min(len(spans), workers())
    bands = [spans[k * len(spans) // n_workers:(k + 1) * len(spans) // n_workers] for k in range(n_workers)]
    futures = [pool().submit(_u8_band, images, tables, num, b) for b in bands[1:]]
    idx = _u8_band(images, tables, num, bands[0])
    idx += [i for f in futures for i in f.result()]
    return num, np.concatenate(idx)


def _u8_band(images, tables, num, spans) -> list[np.ndarray]:
    return [_u8_rows(images, tables, num, a, b) for a, b in spans]


def _accumulate_np(images, t, g, inv, lo, hi):
    """Any depth: radiance (H, W, 3) float32 (0 where unmeasured) and the unmeasured mask."""
    shape = images[0].shape
    num = np.zeros(shape, np.float32)
    den = np.zeros(shape, np.float32)
    n = inv.shape[1]
    usable = (np.arange(n) >= lo) & (np.arange(n) <= hi)
    for im, ti, gi in zip(images, t, g):
        for c in range(3):
            vt = np.where(usable, inv[c] / gi, 0.0).astype(np.float32)
            tt = np.where(usable, ti, 0.0).astype(np.float32)
            code = im[..., c]
            num[..., c] += np.take(vt, code)
            den[..., c] += np.take(tt, code)
    zero = den <= 0
    np.divide(num, den, out=num, where=~zero)
    num[zero] = 0.0
    return num, np.flatnonzero(zero)


def _fill_unmeasured(rad, idx, images, t, g, inv, hi):
    """Give the samples at flat (pixel, channel) indices ``idx``, which have no usable sample, their
    bound (in place); return the clipped and black masks."""
    h, w, _ = rad.shape
    if len(idx) == 0:
        return np.zeros((h, w), bool), np.zeros((h, w), bool)
    cs = idx % 3
    bound = np.zeros(len(idx), np.float64)
    clipped_any = np.zeros(len(idx), bool)
    for im, ti, gi in zip(images, t, g):
        code = im.reshape(-1)[idx]
        over = code > hi
        # a clipped sample says the radiance is at least its code's value over its exposure
        np.maximum(bound, np.where(over, inv[cs, code] / (ti * gi), 0.0), out=bound)
        clipped_any |= over
    i_long = int(np.argmax(t * g))
    floor = 0.5 * inv[cs, 1] / (t[i_long] * g[i_long])
    fill = np.where(clipped_any, bound, floor)
    if not (np.isfinite(fill).all() and (np.abs(fill) < 3e38).all()):
        raise InputError("exposures and response give clipped-pixel bounds out of the float32 range")
    rad.reshape(-1)[idx] = fill.astype(np.float32)
    clipped = np.zeros(h * w, bool)
    black = np.zeros(h * w, bool)
    pix = idx // 3
    clipped[pix[clipped_any]] = True
    black[pix[~clipped_any]] = True
    return clipped.reshape(h, w), black.reshape(h, w)


def exposure_factors(images, exposures_s, gains, inverse, lo: int, hi: int, max_pixels: int = 6000) -> np.ndarray:
    """Each frame's apparent exposure over its stated one, judged against the other frames.

    For the pixels usable both in frame j and in some other frame, the ratio of frame j's radiance
    to the maximum-likelihood radiance of the other frames; the factor is that ratio's median (on a
    regular subsample of at most ``max_pixels`` pixels). NaN where fewer than 50 pixels qualify.
    """
    t = np.asarray(exposures_s, np.float64)
    g = np.asarray(gains, np.float64)
    h, w, _ = images[0].shape
    step = max(1, int(math.ceil(math.sqrt(h * w / max_pixels))))
    judge_lo = max(lo, (hi + 1) // 10)
    if _use_kernel():
        from processing.hdr._merge_kernel import exposure_ratios

        n_samples = 3 * len(range(step // 2, h, step)) * len(range(step // 2, w, step))
        ratios = np.empty((len(images), n_samples), np.float64)
        n_sel = np.zeros(len(images), np.int64)
        n_good = np.zeros(len(images), np.int64)
        exposure_ratios(_kernel_frames(images), np.ascontiguousarray(inverse, np.float64),
                        g, t, lo, hi, judge_lo, step, ratios, n_sel, n_good)
        return np.array([float(np.exp(np.median(ratios[j, :n_good[j]]))) if n_sel[j] >= 50 and n_good[j] >= 50
                         else np.nan for j in range(len(images))])
    sub = np.stack([im[step // 2::step, step // 2::step].reshape(-1, 3) for im in images])  # (J, N, 3)
    ch = np.broadcast_to(np.arange(3), sub.shape)
    x = inverse[ch, sub] / g[:, None, None]
    ok = (sub >= lo) & (sub <= hi) & (x > 0)
    # judge frame j only where it is well exposed: the darkest codes carry black-level offsets,
    # flare and quantisation that say nothing about the exposure
    judged = ok & (sub >= judge_lo)
    num = np.where(ok, x, 0.0).sum(axis=0)
    den = np.where(ok, t[:, None, None], 0.0).sum(axis=0)
    out = np.full(len(images), np.nan)
    for j in range(len(images)):
        rest_den = den - t[j]
        sel = judged[j] & (rest_den > 0)
        if np.count_nonzero(sel) < 50:
            continue
        others = (num[sel] - x[j][sel]) / rest_den[sel]
        good = others > 0
        if np.count_nonzero(good) < 50:
            continue
        r = np.log(x[j][sel][good] / t[j]) - np.log(others[good])
        out[j] = float(np.exp(np.median(r)))
    return out


def _screen_exposures(images, br: Bracket, inverse, lo, hi, action, tol, warnings):
    """Leave out (or report) frames whose brightness contradicts their stated exposure."""
    if not (math.isfinite(tol) and tol > 1):
        raise InputError(f"exposure_tolerance must be a factor above 1, got {tol}")
    keep = list(range(len(images)))
    factors = [float("nan")] * len(images)
    for _ in range(len(images) // 2 + 1):
        f = exposure_factors([images[i] for i in keep], br.exposures_s[keep], br.gains[keep], inverse, lo, hi)
        for i, fi in zip(keep, f):
            factors[i] = float(fi)
        # only departures from the others count: a factor shared by every frame is the scale
        fin = np.isfinite(f) & (f > 0)
        f = f / float(np.exp(np.median(np.log(f[fin])))) if fin.sum() >= 3 else f
        dev = np.where(fin, np.abs(np.log(np.where(fin, f, 1.0))), 0.0)
        k = int(np.argmax(dev))
        if dev[k] <= math.log(tol):
            break
        i = keep[k]
        stated = br.exposures_s[i] * 1e6
        msg = (f"frame {i} (exposure {stated:.0f} us) is exposed like {stated * f[k]:.0f} us (x{f[k]:.2f} against "
               "the other frames): the camera may have ignored the exposure request, or the response is wrong")
        if action == "error":
            raise InputError(msg)
        excluded = len(images) - len(keep)
        if action == "warn" or len(keep) < 3 or excluded + 1 > len(images) // 2:
            warnings.append(msg + "; kept")
            break
        warnings.append(msg + "; left out of the merge")
        keep.pop(k)
    return keep, factors
