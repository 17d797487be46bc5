"""Unwrap a probe image (mirror ball or fisheye) into an equirect environment map.

Mirror ball at a finite distance: for each output direction we solve for the point on the sphere
whose reflection of the real camera ray leaves in that direction (the reflection law in the plane
of the camera, the ball centre and the direction), then project it through the camera
intrinsics. Directions inside the blind cone behind the ball (half-angle asin(1/D)) are masked.
The orthographic formula (pixel at radius r reflects 2 asin(r) from the view axis) is used only
when the distance is unknown (``distance: null``). Camera frame: OpenCV (x right, y down, z forward).
The probe-to-world rotation is applied to the output directions once, exactly.

Remap tables depend only on the geometry and are cached, so a repeated unwrap is one
``cv2.remap`` per map.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from processing.errors import InputError
from processing.sphere import equirect

DISTORTION_LENGTHS = (0, 4, 5, 8, 12, 14)  # the coefficient counts OpenCV's camera models accept


@dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] = ()

    @classmethod
    def from_json(cls, d: dict, width: int, height: int) -> Intrinsics:
        try:
            k = cls(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), int(d.get("width", width)),
                    int(d.get("height", height)), tuple(float(v) for v in d.get("distortion", ()) or ()))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"camera intrinsics need fx, fy, cx, cy: {exc}") from None
        if len(k.distortion) not in DISTORTION_LENGTHS:
            raise InputError(f"camera intrinsics: {len(k.distortion)} distortion coefficients; OpenCV's models take "
                             "4, 5, 8, 12 or 14, or none")
        return k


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

            inside = self.valid & (self.map_x >= -0.5) & (self.map_x <= width - 0.5) & (self.map_y >= -0.5) & (self.map_y <= height - 0.5)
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


def _cached(key: tuple, build) -> RemapTable:
    t = _TABLES.get(key)
    if t is None:
        t = build()
        _TABLES[key] = t
        if len(_TABLES) > 8:
            _TABLES.popitem(last=False)
    else:
        _TABLES.move_to_end(key)
    return t


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _project(p: np.ndarray, k: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    if any(k.distortion):
        import cv2

        pts = p.reshape(-1, 1, 3).astype(np.float64)
        kmat = np.array([[k.fx, 0, k.cx], [0, k.fy, k.cy], [0, 0, 1]], dtype=np.float64)
        uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), kmat, np.asarray(k.distortion, dtype=np.float64))
        uv = uv.reshape(p.shape[:-1] + (2,))
        return uv[..., 0], uv[..., 1]
    z = np.where(p[..., 2] > 1e-12, p[..., 2], 1e-12)
    return k.fx * p[..., 0] / z + k.cx, k.fy * p[..., 1] / z + k.cy


def _pixel_ray(u: float, v: float, k: Intrinsics) -> np.ndarray:
    """The camera ray through an image point, undoing lens distortion when the intrinsics have it."""
    if any(k.distortion):
        import cv2

        kmat = np.array([[k.fx, 0, k.cx], [0, k.fy, k.cy], [0, 0, 1]], dtype=np.float64)
        x, y = cv2.undistortPoints(np.array([[[u, v]]], dtype=np.float64), kmat, np.asarray(k.distortion, dtype=np.float64)).reshape(2)
        return np.array([x, y, 1.0])
    return np.array([(u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0])


def _outside_blind_cone(cos_a: np.ndarray, dist: float) -> np.ndarray:
    """False for directions within asin(1/D) of straight behind the ball: never reflected to the camera.

    ``cos_a``: cosine of the angle between each direction and the ball-to-camera direction.
    """
    return np.arccos(np.clip(cos_a, -1.0, 1.0)) < np.pi - np.arcsin(1.0 / dist)


def _ball_points(d: np.ndarray, c: np.ndarray, iters: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Sphere points (unit radius, centre c, camera at the origin) reflecting the camera ray to d."""
    dist = float(np.linalg.norm(c))
    a = -c / dist  # from the ball centre towards the camera
    cos_a = d @ a
    e = d - cos_a[..., None] * a
    sin_a = np.linalg.norm(e, axis=-1)
    # Where d is along a the normal is a itself; any perpendicular serves as e.
    perp = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    perp /= np.linalg.norm(perp)
    e = np.where(sin_a[..., None] > 1e-12, e / np.maximum(sin_a, 1e-12)[..., None], perp)
    theta_rim = np.arccos(1.0 / dist)  # 24 halvings of this bracket: under 1e-7 rad
    lo = np.zeros(d.shape[:-1])
    hi = np.full(d.shape[:-1], theta_rim)
    for _ in range(iters):
        th = 0.5 * (lo + hi)
        n = np.cos(th)[..., None] * a + np.sin(th)[..., None] * e
        w = _unit(dist * a - n)
        # Reflection law: the normal makes equal angles with the ray back to the camera and with d.
        pos = (n * d).sum(-1) - (n * w).sum(-1) > 0
        hi = np.where(pos, th, hi)
        lo = np.where(pos, lo, th)
    th = 0.5 * (lo + hi)
    n = np.cos(th)[..., None] * a + np.sin(th)[..., None] * e
    return c + n, _outside_blind_cone(cos_a, dist)


def ball_table(probe: dict, intr: Intrinsics | None, probe_to_world: np.ndarray, out_h: int, supersample: int = 2) -> RemapTable:
    """Remap table from equirect directions (world) to pixels of a mirror-ball image."""
    cu, cv = (float(v) for v in probe["center_px"])
    rpx = float(probe["radius_px"])
    dist = probe.get("distance")
    if dist is not None and intr is None:
        # No calibration: an on-axis ball of apparent radius r px at distance D implies f.
        f = rpx / np.tan(np.arcsin(1.0 / float(dist)))
        intr = Intrinsics(f, f, cu, cv, 0, 0)
    rot = np.asarray(probe_to_world, dtype=np.float64)
    key = ("ball", cu, cv, rpx, dist, intr, rot.tobytes(), out_h, supersample)

    def build() -> RemapTable:
        hs = out_h * supersample
        d = equirect.directions(hs) @ rot  # world -> camera: R^T d for row vectors
        if dist is None:
            n = _unit(d + np.array([0.0, 0.0, -1.0]))
            valid = (d[..., 2] < 1.0 - 1e-9)
            mx, my = cu + rpx * n[..., 0], cv + rpx * n[..., 1]
        else:
            if not float(dist) > 1.0:
                raise InputError(f"ball distance must exceed 1 ball radius, got {dist}")
            ray = _pixel_ray(cu, cv, intr)
            c = float(dist) * ray / np.linalg.norm(ray)
            if supersample > 1:
                # Solve the reflection on the output grid and interpolate the (smooth) sphere points
                # to the sub-samples: ss^2 times less root finding, exact projection and masking after.
                p0, _ = _ball_points(equirect.directions(out_h) @ rot, c)
                p = equirect.upsample_wrapped(p0, hs) - c
                p = c + p / np.linalg.norm(p, axis=-1, keepdims=True)
                valid = _outside_blind_cone(d @ (-c / np.linalg.norm(c)), float(dist))
            else:
                p, valid = _ball_points(d, c)
            mx, my = _project(p, intr)
        return RemapTable(mx.astype(np.float32), my.astype(np.float32), valid, supersample)

    return _cached(key, build)


FISHEYE_MODELS = ("equidistant", "opencv_fisheye", "omnidir")


def fisheye_project(d: np.ndarray, probe: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel coordinates (u, v) of camera-frame directions through a fisheye model, and validity.

    - ``equidistant``: r = focal_px * theta about ``center_px`` (any field of view up to 360 deg).
    - ``opencv_fisheye``: the Kannala-Brandt model of ``cv2.fisheye`` (K = fx, fy, cx, cy, skew
      ``alpha``; D = k1..k4): theta_d = theta (1 + k1 theta^2 + ... + k4 theta^8). Evaluated from
      theta itself, so it also serves lenses past 180 deg, where cv2.fisheye cannot go.
    - ``omnidir``: the unified (Mei) model of ``cv2.omnidir``: the unit ray is shifted by ``xi``
      along the axis, projected, then radial-tangential distortion D = (k1, k2, p1, p2) and K with
      skew ``s``.
    Directions beyond ``fov_deg`` / 2 from the optical axis are invalid.
    """
    model = probe.get("model", "equidistant")
    n = np.linalg.norm(d, axis=-1)
    d = d / np.where(n > 0, n, 1.0)[..., None]
    theta = np.arccos(np.clip(d[..., 2], -1.0, 1.0))
    valid = theta <= np.radians(float(probe["fov_deg"])) / 2.0
    rxy = np.hypot(d[..., 0], d[..., 1])
    cphi = np.where(rxy > 1e-12, d[..., 0] / np.maximum(rxy, 1e-12), 1.0)
    sphi = np.where(rxy > 1e-12, d[..., 1] / np.maximum(rxy, 1e-12), 0.0)
    if model == "equidistant":
        cu, cv = (float(v) for v in probe["center_px"])
        r = float(probe["focal_px"]) * theta
        return cu + r * cphi, cv + r * sphi, valid
    k = probe["K"]
    fx, fy, cx, cy = (float(k[key]) for key in ("fx", "fy", "cx", "cy"))
    if model == "opencv_fisheye":
        k1, k2, k3, k4 = (list(probe.get("D", [])) + [0.0] * 4)[:4]
        t2 = theta * theta
        td = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
        x, y = td * cphi, td * sphi
        alpha = float(k.get("alpha", 0.0))
        return fx * (x + alpha * y) + cx, fy * y + cy, valid
    if model == "omnidir":
        xi = float(probe["xi"])
        k1, k2, p1, p2 = (list(probe.get("D", [])) + [0.0] * 4)[:4]
        den = d[..., 2] + xi
        valid = valid & (den > 1e-9)
        den = np.where(den > 1e-9, den, 1.0)
        x, y = d[..., 0] / den, d[..., 1] / den
        r2 = x * x + y * y
        rad = 1 + k1 * r2 + k2 * r2 * r2
        xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        skew = float(k.get("s", 0.0))
        return fx * xd + skew * yd + cx, fy * yd + cy, valid
    raise InputError(f"unknown fisheye model {model!r} (known: {', '.join(FISHEYE_MODELS)})")


def _freeze(obj):
    if isinstance(obj, dict):
        return tuple(sorted((k, _freeze(v)) for k, v in obj.items()))
    if isinstance(obj, (list, tuple)):
        return tuple(_freeze(v) for v in obj)
    return obj


def fisheye_table(probe: dict, probe_to_world: np.ndarray, out_h: int, supersample: int = 2) -> RemapTable:
    """Remap table for a fisheye probe (see ``fisheye_project`` for the models)."""
    rot = np.asarray(probe_to_world, dtype=np.float64)
    key = ("fisheye", _freeze(probe), rot.tobytes(), out_h, supersample)

    def build() -> RemapTable:
        d = equirect.directions(out_h * supersample) @ rot
        u, v, valid = fisheye_project(d, probe)
        return RemapTable(u.astype(np.float32), v.astype(np.float32), valid, supersample)

    return _cached(key, build)


def apply(table: RemapTable, image: np.ndarray, out_h: int) -> tuple[np.ndarray, np.ndarray]:
    """Resample ``image`` (H, W, C) through ``table``; returns (map, valid) at out_h x 2 out_h."""
    import cv2

    h, w = image.shape[:2]
    m1, m2, inside, cov, scale = table.prepared(w, h)
    img = np.ascontiguousarray(image, dtype=np.float32)
    from processing.probe import _unwrap_kernel

    # With supersampling, one pass of the cached sparse operator (the same linear map as the remap
    # path below, about 3x faster at 3x3 samples); one sample per pixel is OpenCV's remap's best case.
    op = table.operator(w, h) if _unwrap_kernel.AVAILABLE and table.supersample > 1 else None
    if op is not None:
        from processing.threads import run_bands

        indptr, indices, weights, order = op
        if len(indptr) - 1 != out_h * 2 * out_h:  # the kernel writes one row per output pixel, unchecked
            raise ValueError(f"remap table is for {len(indptr) - 1} output pixels, not {out_h} x {2 * out_h}")
        src = img.reshape(h * w, -1)
        out = np.empty((out_h * 2 * out_h, src.shape[1]), np.float32)
        run_bands(_unwrap_kernel.sparse_rows, len(indptr) - 1, indptr, indices, weights, order, src, out=out,
                  min_rows=256)
        return out.reshape(out_h, 2 * out_h, -1), cov > 0.5
    out = cv2.remap(img, m1, m2, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if out.ndim == 2:
        out = out[..., None]
    if scale is not None and out.shape[2] <= 4:
        # The same area average as below in three passes over the supersamples (weights applied in
        # place, one area resize, one multiply by the cached scale) instead of five.
        hs = out.shape[0]
        np.multiply(out, equirect.row_solid_angle(hs).astype(np.float32)[:, None, None], out=out)
        acc = cv2.resize(out, (2 * out_h, out_h), interpolation=cv2.INTER_AREA).reshape(out_h, 2 * out_h, -1)
        np.multiply(acc, scale, out=acc)
        return acc, cov > 0.5
    if table.supersample > 1:
        # Area-average the supersamples, counting only those that saw the probe.
        acc = equirect.resample_area(out, out_h)
        out = np.divide(acc, cov[..., None], out=np.zeros_like(acc), where=cov[..., None] > 1e-6)
        valid = cov > 0.5
    else:
        valid = inside
    return out, valid


def apply_mask(table: RemapTable, mask: np.ndarray, out_h: int) -> np.ndarray:
    """Where a boolean image mask (H, W) reaches the map: (out_h, 2 out_h) bool, True at every output
    pixel whose bilinear samples (``apply``) touch a True pixel.

    A 2 x 2 dilation then a nearest lookup at each sample's integer position (the top-left of its
    bilinear footprint) and a block maximum: a few passes over bytes instead of a float unwrap.
    """
    import cv2

    h, w = mask.shape
    m1, _, _, _, _ = table.prepared(w, h)
    marks = np.ascontiguousarray(mask, dtype=np.uint8) * np.uint8(255)
    grown = cv2.dilate(marks, np.ones((2, 2), np.uint8), anchor=(0, 0), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    hit = cv2.remap(grown, m1, None, interpolation=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if hit.shape[0] != out_h:
        # block "any": the rounded block mean of 0/255 marks is non-zero iff a mark is in the block
        # (255 / 16 rounds to 16 at the largest supersampling)
        hit = cv2.resize(hit, (2 * out_h, out_h), interpolation=cv2.INTER_AREA)
    return hit > 0


def auto_supersample(pixels_per_sr: float, out_h: int, max_ss: int = 4) -> int:
    """Supersampling needed so each output pixel averages the input pixels it covers.

    ``pixels_per_sr``: the probe image's sampling density (a mirror ball of radius r px covers
    4 pi sr with pi r^2 pixels). Where the output is coarser than the input we take enough
    sub-samples per output pixel (area resampling, against aliasing); otherwise one.
    """
    out_px_sr = (np.pi / out_h) ** 2  # an equator pixel of the equirect map
    ratio = pixels_per_sr * out_px_sr
    return int(np.clip(np.round(np.sqrt(max(ratio, 1.0))), 1, max_ss))


_FILL_PLANS: OrderedDict[bytes, list] = OrderedDict()


def _fill_plan(valid: np.ndarray, small_sr: float) -> list[tuple]:
    """The holes of a valid mask and how to fill each, cached: a rig's mask is the same every take."""
    import cv2

    key = valid.tobytes() + bytes(str((valid.shape, small_sr)), "ascii")
    hit = _FILL_PLANS.get(key)
    if hit is not None:
        _FILL_PLANS.move_to_end(key)
        return hit
    h, w = valid.shape
    sa = equirect.solid_angle(h, w)
    n, lab = cv2.connectedComponents((~valid).astype(np.uint8), connectivity=8)
    k = np.ones((3, 3), np.uint8)
    plan = []
    for i in range(1, n):
        comp = lab == i
        ys, xs = np.nonzero(comp)
        ring = cv2.dilate(comp.astype(np.uint8), k, iterations=2).astype(bool) & valid
        ry, rx = np.nonzero(ring)
        plan.append((ys, xs, ry, rx, sa[ry, rx], bool(sa[comp].sum() < small_sr), float(sa[comp].sum())))
    _FILL_PLANS[key] = plan
    if len(_FILL_PLANS) > 8:
        _FILL_PLANS.popitem(last=False)
    return plan


def fill_unobserved(rad: np.ndarray, valid: np.ndarray, small_sr: float = 0.1) -> tuple[np.ndarray, float]:
    """Fill unobserved regions so every stage gets a finite, plausible map.

    A small hole (the mirror ball's blind cone) takes the solid-angle-weighted mean of the ring
    around it; a large one (the back of a fisheye) takes, row by row, the median of the observed
    pixels at the same elevation, which keeps sky above and ground below. Returns the filled map and
    the solid angle (sr) that was filled in.
    """
    if valid.all():
        return rad, 0.0
    out = rad.copy()
    filled = 0.0
    glob = None
    for ys, xs, ry, rx, rw, small, omega in _fill_plan(valid, small_sr):
        filled += omega
        if len(ry):
            ring_mean = (rad[ry, rx] * rw[:, None]).sum(0) / rw.sum()
        else:
            if glob is None:
                sa = equirect.solid_angle(*valid.shape)
                glob = (rad[valid] * sa[valid][:, None]).sum(0) / max(sa[valid].sum(), 1e-30) if valid.any() else np.zeros(rad.shape[2])
            ring_mean = glob
        if small:
            out[ys, xs] = ring_mean
            continue
        # The median, not the mean: a sun in the row must not be smeared into an invented light.
        for y in np.unique(ys):
            sel = ys == y
            row_valid = valid[y]
            out[y, xs[sel]] = np.median(rad[y, row_valid], axis=0) if row_valid.any() else ring_mean
    return out, filled


def ball_pixel_directions(probe: dict, intr: Intrinsics, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward map: reflected directions (camera frame) of image points (u, v) on the ball, and hit mask."""
    cu, cv = (float(x) for x in probe["center_px"])
    dist = float(probe["distance"])
    ray_c = np.array([(cu - intr.cx) / intr.fx, (cv - intr.cy) / intr.fy, 1.0])
    c = dist * ray_c / np.linalg.norm(ray_c)
    r = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, dtype=np.float64)], axis=-1)
    r /= np.linalg.norm(r, axis=-1, keepdims=True)
    b = r @ c
    disc = b * b - (c @ c - 1.0)
    hit = disc >= 0
    t = b - np.sqrt(np.maximum(disc, 0.0))
    n = t[..., None] * r - c
    return r - 2.0 * (r * n).sum(-1, keepdims=True) * n, hit


def _triangle_solid_angle(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    # Van Oosterom & Strackee (1983): tan(omega / 2) = a.(b x c) / (1 + a.b + b.c + c.a)
    num = np.abs(np.einsum("...i,...i->...", a, np.cross(b, c)))
    den = 1.0 + (a * b).sum(-1) + (b * c).sum(-1) + (c * a).sum(-1)
    return 2.0 * np.arctan2(num, den)


def ball_pixel_solid_angles(probe: dict, intr: Intrinsics) -> np.ndarray:
    """Solid angle (sr) of the environment each pixel of a mirror-ball image sees, (H, W).

    Exact for the finite-distance geometry: the pixel's four corners are reflected off the sphere
    and the spherical quadrilateral they span is measured. Pixels not wholly on the ball get 0, so
    the sum is the solid angle the image actually covers (4 pi less the blind cone and the thin
    rim that only partial pixels see).
    """
    if probe.get("distance") is None:
        raise InputError("per-pixel solid angles need the ball's distance")
    uu, vv = np.meshgrid(np.arange(intr.width + 1) - 0.5, np.arange(intr.height + 1) - 0.5)
    d, hit = ball_pixel_directions(probe, intr, uu, vv)
    a, b, c, e = d[:-1, :-1], d[:-1, 1:], d[1:, 1:], d[1:, :-1]
    sa = _triangle_solid_angle(a, b, c) + _triangle_solid_angle(a, c, e)
    full = hit[:-1, :-1] & hit[:-1, 1:] & hit[1:, 1:] & hit[1:, :-1]
    return np.where(full, sa, 0.0)
