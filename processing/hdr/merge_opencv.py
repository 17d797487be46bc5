"""The merge's OpenCV path for 8-bit frames (without numba, or with ``LIGHTRIG_MERGE=opencv``).

Per tile of rows that stays in cache, each frame is split into channel planes, looked up in a
256-entry float table of its linear value over its gain (``cv2.LUT``, 0 where the code is unusable)
and added; a threshold sets the frame's bit in an 8-bit mask of the frames each sample was usable
in, and a last lookup of that mask gives 1 / the sum of the usable frames' exposures (s). The result
is the maximum-likelihood radiance ``sum x / g / sum t`` of ``processing.hdr.merge`` (Granados et
al. 2010), equal to the compiled kernel's to float32 rounding.
"""
from __future__ import annotations

import numpy as np

from processing.errors import InputError
from processing.threads import pool, workers


def accumulate_u8(images, t, g, inv, lo, hi, tile_bytes: int = 1 << 19):
    """Merge 8-bit frames on tiles of rows.

    Parameters
    ----------
    images : 8-bit frames (H, W, 3), C-contiguous.
    t, g : exposure times (s) and gains of the frames.
    inv : (3, 256) inverse response.
    lo, hi : the usable codes.
    tile_bytes : about how much float output a tile holds, so that its planes stay in cache across
        the frames.

    Returns
    -------
    rad, idx
        Radiance (H, W, 3) float32, 0 where unmeasured, and the flat (pixel, channel) indices of
        the samples with no usable code.

    Notes
    -----
    The tiles are dealt out in one contiguous band per thread (the caller's thread takes the first
    band): few hand-overs, since every OpenCV call releases and retakes the GIL.
    """
    tables = _tables(t, g, inv, lo, hi)
    h, w, _ = images[0].shape
    num = np.empty((h, w, 3), np.float32)
    step = max(1, tile_bytes // (w * 12))
    spans = [(r, min(h, r + step)) for r in range(0, h, step)]
    n_workers = min(len(spans), workers())
    bands = [spans[k * len(spans) // n_workers:(k + 1) * len(spans) // n_workers] for k in range(n_workers)]
    futures = [pool().submit(_band, images, tables, num, b) for b in bands[1:]]
    idx = _band(images, tables, num, bands[0])
    idx += [i for f in futures for i in f.result()]
    return num, np.concatenate(idx)


def _band(images, tables, num, spans) -> list[np.ndarray]:
    return [_rows(images, tables, num, a, b) for a, b in spans]


def _tables(t, g, inv, lo, hi):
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
        raise InputError("exposures, gains and response give radiance out of the float32 range", kind="implausible")
    dmin = min(float(d[d > 0].min()) for d in dens) if len(dens) > 1 else 1.0
    return vts, dens, lo, hi, dmin


def _rows(images, tables, num, r0, r1):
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
    return _scale_rows(out.reshape(n, w * 3), groups, dens, dmin) + r0 * w * 3


def _scale_rows(flat_out, groups, dens, dmin) -> np.ndarray:
    """Divide the summed values by the usable frames' summed exposure, in place; return the indices
    (within the tile) of the samples with no usable frame."""
    import cv2

    scale = cv2.LUT(groups[0], dens[0])
    if len(groups) == 1:  # scale is 1 / the sum of the usable frames' exposures
        cv2.multiply(flat_out, scale, dst=flat_out)
        if cv2.countNonZero(groups[0]) == flat_out.size:
            return np.zeros(0, np.int64)
        none = groups[0] == 0
    else:  # more than 8 frames: scale is the sum of the exposures
        none = groups[0] == 0
        for grp, den in zip(groups[1:], dens[1:]):
            cv2.add(scale, cv2.LUT(grp, den), dst=scale)
            none &= grp == 0
        cv2.max(scale, dmin * 0.5, dst=scale)  # no usable frame: 0 / something, not 0 / 0
        cv2.divide(flat_out, scale, dst=flat_out)
    return np.flatnonzero(none)  # flat (pixel, channel) indices of the tile
