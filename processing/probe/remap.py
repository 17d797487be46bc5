"""Remap tables: for every sample of the equirect output, the probe-image pixel it reads.

A table depends only on the probe geometry, the probe-to-world rotation and the output size, so
tables are built once per rig and cached (``cached``); applying one is ``processing.probe.unwrap``.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from processing.sphere import equirect


@dataclass(frozen=True)
class RemapTable:
    map_x: np.ndarray  # (H', W') float32 pixel x for each output sample
    map_y: np.ndarray
    valid: np.ndarray  # (H', W') bool
    supersample: int
    _prepared: dict = field(default_factory=dict, compare=False, repr=False)

    def prepared(self, width: int, height: int) -> tuple:
        """Fixed-point maps for cv2.remap and the mask of samples inside the image, per image size.

        Samples that see nothing (blind cone, outside the frame) are pointed off the image so that
        remap's constant border writes 0 there: one remap call then does the whole job.
        """
        key = (width, height)
        hit = self._prepared.get(key)
        if hit is None:
            import cv2

            inside = (self.valid & (self.map_x >= -0.5) & (self.map_x <= width - 0.5)
                      & (self.map_y >= -0.5) & (self.map_y <= height - 0.5))
            mx = np.where(inside, np.clip(self.map_x, 0, width - 1), -8.0).astype(np.float32)
            my = np.where(inside, np.clip(self.map_y, 0, height - 1), -8.0).astype(np.float32)
            m1, m2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
            cov = None
            if self.supersample > 1:
                cov = equirect.resample_area(inside.astype(np.float32), inside.shape[0] // self.supersample)
            hit = (m1, m2, inside, cov, self._area_scale(cov))
            self._prepared[key] = hit
        return hit

    def operator(self, width: int, height: int, max_entries: int = 8_000_000) -> tuple | None:
        """The unwrap of a width x height image as a sparse matrix (``processing.probe._unwrap_kernel``):
        (indptr, indices, weights, order) in CSR form, row r being output pixel order[r], cached
        per image size.

        The same linear map as remap + the coverage-normalised area average: for every sample that
        sees the image, its four bilinear taps weighted by the sample's row solid angle over the
        block's mean weight and coverage (``_area_scale``), merged per (output, input) pixel pair.
        None where the table's blocks are not whole (the remap path handles those) or the matrix
        would be too large (more than ``max_entries`` taps; a 1024^2 ball at 3 x 3 samples is 4.7
        million, and its operator takes 17 MB). The build works on bands of output rows, so its
        temporaries stay near a sixteenth of the taps' size.
        """
        key = ("operator", width, height)
        if key in self._prepared:
            return self._prepared[key]
        _, _, inside, cov, scale = self.prepared(width, height)
        op = None
        if (self.supersample == 1 or scale is not None) and 4 * int(np.count_nonzero(inside)) <= max_entries:
            op = self._build_operator(width, height, inside, scale)
        self._prepared[key] = op
        return op

    def _taps(self, ys: np.ndarray, xs: np.ndarray, width: int, height: int) -> tuple:
        """The four bilinear taps of the samples at (ys, xs): integer corners x0, y0, x1, y1 (clamped
        to the image) and the fractions fx, fy, as ``apply``'s remap reads them."""
        x = np.clip(self.map_x[ys, xs].astype(np.float64), 0, width - 1)
        y = np.clip(self.map_y[ys, xs].astype(np.float64), 0, height - 1)
        x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
        return x0, y0, np.minimum(x0 + 1, width - 1), np.minimum(y0 + 1, height - 1), x - x0, y - y0

    def footprint_spans(self, width: int, height: int) -> np.ndarray:
        """Per image row, the columns [x0, x1) the unwrap reads (every bilinear tap of every sample
        that sees the image), cached: the merge needs nothing else (``merge.merge(spans=...)``)."""
        key = ("spans", width, height)
        hit = self._prepared.get(key)
        if hit is None:
            _, _, inside, _, _ = self.prepared(width, height)
            touched = np.zeros((height, width), bool)
            x0, y0, x1, y1, _, _ = self._taps(*np.nonzero(inside), width, height)
            for ty, tx in ((y0, x0), (y0, x1), (y1, x0), (y1, x1)):
                touched[ty, tx] = True
            hit = np.zeros((height, 2), np.int64)
            rows = touched.any(axis=1)
            hit[rows, 0] = np.argmax(touched[rows], axis=1)
            hit[rows, 1] = width - np.argmax(touched[rows, ::-1], axis=1)
            hit.setflags(write=False)
            self._prepared[key] = hit
        return hit

    def _build_operator(self, width: int, height: int, inside: np.ndarray, scale: np.ndarray | None) -> tuple:
        f = self.supersample
        hs, ws = self.map_x.shape
        out_w = ws // f
        n_px = width * height
        row_sa = equirect.row_solid_angle(hs)
        flat_scale = scale[..., 0].reshape(-1) if f > 1 else None
        parts_rows, parts_cols, parts_w = [], [], []
        band = max(1, (hs // f) // 16)  # output rows per chunk: bounds the build's temporaries
        for r0 in range(0, hs // f, band):
            ys, xs = np.nonzero(inside[r0 * f:(r0 + band) * f])
            ys = ys + r0 * f
            o = (ys // f) * out_w + xs // f
            sw = row_sa[ys] / (f * f) * flat_scale[o] if f > 1 else np.ones(len(ys))
            x0, y0, x1, y1, fx, fy = self._taps(ys, xs, width, height)
            taps = [(y0, x0, (1 - fx) * (1 - fy)), (y0, x1, fx * (1 - fy)), (y1, x0, (1 - fx) * fy), (y1, x1, fx * fy)]
            keys = np.concatenate([o * n_px + ty * width + tx for ty, tx, _ in taps])
            wts = np.concatenate([sw * tw for _, _, tw in taps])
            uniq, inv = np.unique(keys, return_inverse=True)  # sorted by output pixel, then image pixel
            w = np.bincount(inv, weights=wts)
            keep = w > 0
            parts_rows.append(uniq[keep] // n_px)
            parts_cols.append((uniq[keep] % n_px).astype(np.int32))
            parts_w.append(w[keep].astype(np.float32))
        rows = np.concatenate(parts_rows) if parts_rows else np.zeros(0, np.int64)
        cols = np.concatenate(parts_cols) if parts_cols else np.zeros(0, np.int32)
        w = np.concatenate(parts_w) if parts_w else np.zeros(0, np.float32)
        n_out = (hs // f) * out_w
        counts = np.bincount(rows, minlength=n_out)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        # Rows in the order of the image pixels they read (their first tap), not the map's: the
        # kernel then walks the image nearly sequentially (about 1.5x faster from a cold cache).
        first = np.full(n_out, np.iinfo(np.int32).max, np.int64)
        taps = counts > 0
        first[taps] = cols[starts[taps]]
        order = np.argsort(first, kind="stable")
        lens = counts[order]
        indptr = np.zeros(n_out + 1, np.int64)
        np.cumsum(lens, out=indptr[1:])
        gather = np.repeat(starts[order] - indptr[:-1], lens) + np.arange(indptr[-1])
        return indptr, cols[gather], w[gather], order.astype(np.int32)

    def _area_scale(self, cov: np.ndarray | None) -> np.ndarray | None:
        """For ``apply``'s fast path: 1 / (mean block weight x coverage) per output pixel (0 where
        nothing was seen), so that weighting rows by solid angle, an area resize and one multiply
        give the coverage-normalised area average."""
        f = self.supersample
        hs, ws = self.map_x.shape
        if cov is None or hs % f or ws % f or ws != 2 * hs:
            return None
        den = equirect.row_solid_angle(hs).reshape(hs // f, f).mean(axis=1)[:, None] * cov
        return np.divide(1.0, den, out=np.zeros_like(den), where=cov > 1e-6).astype(np.float32)[..., None]


_TABLES: OrderedDict[tuple, RemapTable] = OrderedDict()


def cached(key: tuple, build) -> RemapTable:
    t = _TABLES.get(key)
    if t is None:
        t = build()
        _TABLES[key] = t
        if len(_TABLES) > 8:
            _TABLES.popitem(last=False)
    else:
        _TABLES.move_to_end(key)
    return t
