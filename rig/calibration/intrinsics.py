"""Camera intrinsics from ChArUco views: pinhole with distortion, or a fisheye.

Pinhole: Zhang's method ("A flexible new technique for camera calibration", IEEE TPAMI 2000) as
implemented by ``cv2.calibrateCamera``, with the Brown-Conrady distortion k1, k2, p1, p2, k3.
Fisheye: the Kannala-Brandt model ("A generic camera model and calibration method for conventional,
wide-angle, and fish-eye lenses", IEEE TPAMI 2006) in ``cv2.fisheye``: theta_d = theta (1 + k1
theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8), r = f theta_d, so the equidistant lens is k = 0.

Views whose reprojection error stands far above the others (a misdetection, motion blur) are
dropped and the calibration repeated, and the operator is told which ones.

Results use the take manifest's intrinsics record: fx, fy, cx, cy, width, height (pixels),
distortion (OpenCV's order) and ``model`` ("pinhole" or "fisheye").
"""
from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass, field

import numpy as np

from rig.calibration.board import BoardSpec, CalibrationError, make_charuco_detector

log = logging.getLogger(__name__)

MIN_CORNERS = 8          # per view: fewer gives an unstable pose
MIN_VIEWS = 5            # per camera
COVERAGE_GRID = (8, 6)   # image cells counted for field-of-view coverage
MAX_FISHEYE_DEG = 80.0   # corners farther off-axis are left out of a cv2.fisheye calibration
CORNER_TOL_PX = 0.3      # a corner this far from where its neighbours put it may still be kept ...
CORNER_TOL_MAD = 5.0     # ... or this many robust deviations past the view's median
STEEP_DEG = 60.0        # a board seen more than this off its normal is a steep view (reported)
REACH = 2.01            # the neighbours that place a corner: within this many squares of it
PLANE_CHUNK = 1000      # corners resampled together by rectified_corners (n x 21 map rows)


@dataclass
class Detection:
    """ChArUco corners found in one view: ids (N,), image points (N, 2) px, board points (N, 3) m."""

    name: str
    size: tuple[int, int]  # (width, height)
    ids: np.ndarray
    image_points: np.ndarray
    object_points: np.ndarray
    markers: int
    first_points: np.ndarray | None = None  # the detector's own sub-pixel corners, before the second pass
    plane_points: np.ndarray | None = None  # the corners found on the board's plane (``rectified_corners``)

    @property
    def n(self) -> int:
        return int(len(self.ids))


def to_gray(image: np.ndarray) -> np.ndarray:
    """uint8 grey from RGB/grey 8- or 16-bit codes."""
    import cv2

    img = np.asarray(image)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise CalibrationError(f"calibration views must be 8- or 16-bit images, got {img.dtype}")
    if img.ndim == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    return img


def detect_charuco(image: np.ndarray, spec: BoardSpec, name: str = "", detector=None) -> Detection:
    """Detect the board's ChArUco corners (sub-pixel) in one view; zero corners when not found."""
    gray = to_gray(image)
    det = detector or make_charuco_detector(spec)
    corners, ids, mcorners, mids = det.detectBoard(gray)
    h, w = gray.shape
    nm = 0 if mids is None else int(len(mids))
    if ids is None or corners is None or len(ids) == 0:
        return Detection(name, (w, h), np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 3)), nm)
    ids = ids.reshape(-1).astype(int)
    obj = spec.corner_points()[ids]
    first = corners.reshape(-1, 2).astype(np.float64)
    return Detection(name, (w, h), ids, refine_corners(gray, first, ids, spec), obj, nm, first,
                     rectified_corners(gray, first, obj, spec))


def local_prediction(pts: np.ndarray, obj: np.ndarray, reach: float) -> np.ndarray:
    """Each corner where its neighbours put it: a homography (board plane -> image, least squares)
    fitted to the corners within ``reach`` metres of it on the board, itself left out, maps its
    board point. A plane's image is a homography exactly; over a few squares lens distortion
    bends it by far less than a misplaced corner is off. NaN where fewer than 6 neighbours."""
    import cv2

    xy = obj[:, :2]
    out = np.full(pts.shape, np.nan)
    for k in range(len(pts)):
        near = np.max(np.abs(xy - xy[k]), axis=1) <= reach
        near[k] = False
        if near.sum() < 6:
            continue
        H, _ = cv2.findHomography(xy[near], pts[near], 0)
        if H is None:
            continue
        q = H @ np.array([xy[k, 0], xy[k, 1], 1.0])
        out[k] = q[:2] / q[2]
    return out


def choose_corners(first: np.ndarray, second: np.ndarray, obj: np.ndarray, *more: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Per corner the best of its sub-pixel estimates (the detector's, ``refine_corners``' and any
    ``more``, such as ``rectified_corners``'), and which corners to keep.

    "Best" is nearest to where the corner's neighbours (their second estimates) put it
    (``local_prediction``); a corner still farther from that than CORNER_TOL_PX, and than
    CORNER_TOL_MAD robust deviations of the view's others, is dropped: at steep views the
    detector interpolates corners next to a single marker, or the refinement slides along an
    edge, and a whole view's fit is bent by a few such corners.
    """
    if len(first) < 7:
        return second, np.ones(len(second), bool)
    sq = float(np.median(np.diff(np.unique(np.round(obj[:, 0], 9))))) if len(np.unique(obj[:, 0])) > 1 else 1.0
    pred = local_prediction(second, obj, REACH * sq)
    cands = np.stack([first, second, *more])
    dist = np.linalg.norm(cands - pred[None], axis=2)
    best = np.argmin(np.where(np.isfinite(dist), dist, np.inf), axis=0)
    pts = cands[best, np.arange(len(first))]
    pts = np.where(np.isfinite(pred), pts, second)
    # judged again on the chosen corners' own neighbours
    pred = local_prediction(pts, obj, REACH * sq)
    r = np.linalg.norm(pts - pred, axis=1)
    fin = np.isfinite(r)
    if fin.sum() < 6:
        return pts, np.ones(len(pts), bool)
    med = float(np.median(r[fin]))
    mad = 1.4826 * float(np.median(np.abs(r[fin] - med)))
    keep = ~fin | (r <= max(CORNER_TOL_PX, med + CORNER_TOL_MAD * mad))
    return pts, keep


def refine_corners(gray: np.ndarray, pts: np.ndarray, ids: np.ndarray, spec: BoardSpec) -> np.ndarray:
    """A second sub-pixel pass with a window fitted to each corner's size in the image.

    The saddle-point refinement (Foerstner & Guelch 1987, ``cv2.cornerSubPix``) is most accurate
    with the largest window that still holds only the two touching squares: the markers' edges
    start (square - marker) / 2 from the corner, so the half-window is that margin in pixels.
    """
    import cv2

    if len(pts) == 0:
        return pts
    nx = spec.squares_x - 1
    pos = {int(i): p for i, p in zip(ids, pts)}
    local = np.empty(len(pts))
    for k, (i, p) in enumerate(zip(ids, pts)):
        nb = [pos.get(j) for j in ((i - 1) if i % nx else None, (i + 1) if (i + 1) % nx else None, i - nx, i + nx)
              if j is not None]
        dists = [float(np.linalg.norm(q - p)) for q in nb if q is not None]
        local[k] = np.median(dists) if dists else np.nan
    fallback = np.nanmedian(local) if np.isfinite(local).any() else 20.0
    local = np.where(np.isfinite(local), local, fallback)
    margin = (spec.square_length_m - spec.marker_length_m) / 2.0 / spec.square_length_m
    half = np.clip(np.floor(0.75 * margin * local), 2, 8).astype(int)
    out = pts.copy()
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    for hw in np.unique(half):
        sel = half == hw
        c = np.ascontiguousarray(pts[sel], np.float32).reshape(-1, 1, 2)
        c = cv2.cornerSubPix(gray, c, (int(hw), int(hw)), (-1, -1), crit).reshape(-1, 2).astype(np.float64)
        # a corner that wandered more than a window away found something else: keep the first estimate
        moved = np.linalg.norm(c - pts[sel], axis=1) > hw
        c[moved] = pts[sel][moved]
        out[sel] = c
    return out


def rectified_corners(gray: np.ndarray, pts: np.ndarray, obj: np.ndarray, spec: BoardSpec, iters: int = 3,
                      samples: int = 21) -> np.ndarray:
    """Sub-pixel corners found on the board's own plane (after Datta, Kim & Kanade, "Accurate
    camera calibration using iterative refinement of control points", ICCV Workshops 2009).

    Each corner's neighbours (within REACH squares) give the local homography board -> image; the
    image is sampled on a square grid of the board plane about the corner, as wide as the
    margin between the corner and the markers' edges, and the corner is the point where the
    sampled gradients are orthogonal to their offsets (Foerstner & Guelch 1987), weighted by a
    Gaussian of half the margin. On the plane the window is the same clear square at any view
    angle; in the image a steep view compresses it along one direction, where a square pixel
    window either reaches the markers or holds too few pixels. A corner whose first fit is
    singular (no contrast, a single edge) or leaves the margin keeps its given position; one whose
    later fit does keeps its last good estimate."""
    import cv2

    g = np.asarray(gray, np.float32)
    out = np.array(pts, np.float64, copy=True)
    if len(pts) < 7:
        return out
    xy = np.asarray(obj, np.float64)[:, :2]
    sq = spec.square_length_m
    m = (spec.square_length_m - spec.marker_length_m) / 2.0
    s = np.linspace(-0.9 * m, 0.9 * m, samples)
    U, V = np.meshgrid(s, s)
    w = np.exp(-(U ** 2 + V ** 2) / (2 * (m / 2) ** 2))
    Hs, idx = [], []
    for k in range(len(pts)):
        near = np.max(np.abs(xy - xy[k]), axis=1) <= REACH * sq
        if near.sum() < 6:
            continue
        H, _ = cv2.findHomography(xy[near], pts[near], 0)
        if H is not None and np.isfinite(H).all():
            Hs.append(H)
            idx.append(k)
    if not idx:
        return out
    H = np.stack(Hs)                                  # (n, 3, 3), every corner's chart
    idx = np.array(idx)
    q, moved = np.empty((len(idx), 2)), np.zeros(len(idx), bool)
    for c in range(0, len(idx), PLANE_CHUNK):  # cv2.remap's maps are limited to 32767 rows
        sl = slice(c, c + PLANE_CHUNK)
        q[sl], moved[sl] = _plane_fit(g, H[sl], xy[idx[sl]], U, V, s, w, m, iters)
    r = np.einsum("nij,nj->ni", H, np.concatenate([q, np.ones((len(q), 1))], 1))
    ok = moved & (np.abs(r[:, 2]) > 1e-12)
    out[idx[ok]] = r[ok, :2] / r[ok, 2:]
    return out


def _plane_fit(g: np.ndarray, H: np.ndarray, xy0: np.ndarray, U, V, s, w, m: float, iters: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """``rectified_corners``' iterations for corners with charts ``H`` (n, 3, 3) starting at their
    board points ``xy0`` (n, 2): the fitted points on the charts, and which moved (a corner stops
    at its last good estimate when a fit is singular or leaves the margin)."""
    import cv2

    q = xy0.copy()                                    # each corner's estimate on its chart
    live = np.ones(len(q), bool)                      # still iterating
    moved = np.zeros(len(q), bool)
    ones = np.ones(U.size)
    for _ in range(iters):
        if not live.any():
            break
        n = int(live.sum())
        grid = np.stack([q[live, 0, None] + U.ravel(), q[live, 1, None] + V.ravel(), np.broadcast_to(ones, (n, U.size))], 1)
        P = np.einsum("nij,njk->nik", H[live], grid)  # (n, 3, S*S)
        bad = ~(np.abs(P[:, 2]) > 1e-12).all(axis=1)
        P[:, 2] = np.where(np.abs(P[:, 2]) > 1e-12, P[:, 2], 1.0)
        mx = (P[:, 0] / P[:, 2]).reshape(n * U.shape[0], U.shape[1]).astype(np.float32)
        my = (P[:, 1] / P[:, 2]).reshape(n * U.shape[0], U.shape[1]).astype(np.float32)
        vals = cv2.remap(g, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
        gy, gx = np.gradient(vals.reshape(n, *U.shape), s, s, axis=(1, 2))
        gxx, gxy, gyy = w * gx * gx, w * gx * gy, w * gy * gy
        M = np.stack([np.stack([gxx.sum((1, 2)), gxy.sum((1, 2))], -1), np.stack([gxy.sum((1, 2)), gyy.sum((1, 2))], -1)], -2)
        tr = M[:, 0, 0] + M[:, 1, 1]
        det = M[:, 0, 0] * M[:, 1, 1] - M[:, 0, 1] ** 2
        # no contrast (under a grey level across the margin) or a single edge: nothing to fit
        fit = ~bad & np.isfinite(M).all(axis=(1, 2)) & (tr * m * m > w.sum()) & (det > 1e-3 * (tr / 2) ** 2)
        ql = q[live]
        pu, pv = ql[:, 0, None, None] + U, ql[:, 1, None, None] + V
        b = np.stack([(gxx * pu + gxy * pv).sum((1, 2)), (gxy * pu + gyy * pv).sum((1, 2))], -1)
        safe = np.where(fit, det, 1.0)
        # the 2 x 2 systems solved by Cramer's rule
        qn = np.stack([M[:, 1, 1] * b[:, 0] - M[:, 0, 1] * b[:, 1],
                       M[:, 0, 0] * b[:, 1] - M[:, 0, 1] * b[:, 0]], -1) / safe[:, None]
        fit &= np.isfinite(qn).all(axis=1) & (np.max(np.abs(qn - xy0[live]), axis=1) <= m)
        at = np.flatnonzero(live)
        q[at[fit]] = qn[fit]
        moved[at[fit]] = True
        live[at[~fit]] = False
    return q, moved


def coverage(detections: list[Detection], size: tuple[int, int], grid: tuple[int, int] = COVERAGE_GRID,
             circle: bool = False) -> tuple[float, np.ndarray]:
    """Fraction of image cells (grid columns x rows) holding at least one detected corner, and the
    (rows, cols) count map (for the operator's live coverage display). circle: count only the
    cells whose centre lies inside the image's inscribed circle (a circular fisheye sees nothing
    beyond it)."""
    w, h = size
    gx, gy = grid
    counts = np.zeros((gy, gx), int)
    for d in detections:
        if d.n == 0:
            continue
        cx = np.clip((d.image_points[:, 0] / max(w, 1) * gx).astype(int), 0, gx - 1)
        cy = np.clip((d.image_points[:, 1] / max(h, 1) * gy).astype(int), 0, gy - 1)
        np.add.at(counts, (cy, cx), 1)
    if circle:
        yc = (np.arange(gy) + 0.5) / gy * h
        xc = (np.arange(gx) + 0.5) / gx * w
        inside = np.hypot(xc[None, :] - w / 2, yc[:, None] - h / 2) <= min(w, h) / 2
        return float((counts[inside] > 0).mean()), counts
    return float((counts > 0).mean()), counts


def coverage_map_text(counts: np.ndarray) -> str:
    """The coverage grid as text: '#' covered, '.' empty."""
    return "\n".join("".join("#" if c else "." for c in row) for row in counts)


@dataclass
class IntrinsicsResult:
    """A camera's calibration: K (3x3), distortion, reprojection RMS (px), per-view RMS, standard
    deviations of fx and fy (px), coverage fraction, the views used and those rejected."""

    model: str
    K: np.ndarray
    dist: np.ndarray
    size: tuple[int, int]
    rms_px: float
    per_view_rms: dict[str, float]
    std_fx_px: float
    std_fy_px: float
    coverage: float
    coverage_counts: np.ndarray
    used: list[str]
    rejected: list[tuple[str, str]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    steep_views: dict[str, float] = field(default_factory=dict)  # name -> degrees off the board's normal

    def to_dict(self) -> dict:
        """The take manifest's ``cameras.<role>.intrinsics`` record."""
        return {"model": self.model, "fx": float(self.K[0, 0]), "fy": float(self.K[1, 1]), "cx": float(self.K[0, 2]),
                "cy": float(self.K[1, 2]), "width": int(self.size[0]), "height": int(self.size[1]),
                "distortion": [float(v) for v in np.ravel(self.dist)]}

    def summary(self) -> dict:
        return {"model": self.model, "reprojection_px": self.rms_px, "views_used": len(self.used),
                "views_rejected": [{"file": f, "reason": r} for f, r in self.rejected],
                "std_fx_px": self.std_fx_px, "std_fy_px": self.std_fy_px, "coverage": self.coverage,
                "per_view_reprojection_px": self.per_view_rms, "steep_views_deg": self.steep_views}


def usable(detections: list[Detection], role: str) -> tuple[list[Detection], list[tuple[str, str]]]:
    """Views with enough corners, and the reasons for the rest."""
    good, bad = [], []
    for d in detections:
        if d.n == 0:
            bad.append((d.name, "board not found" + (f" ({d.markers} markers but no corners)" if d.markers else "")))
        elif d.n < MIN_CORNERS:
            bad.append((d.name, f"only {d.n} corners (need {MIN_CORNERS}): bring the board closer or face it to the camera"))
        else:
            good.append(d)
    return good, bad


def _check_enough(good: list[Detection], bad, role: str) -> None:
    if len(good) < MIN_VIEWS:
        why = "; ".join(f"{f}: {r}" for f, r in bad[:3])
        raise CalibrationError(f"{role} camera: only {len(good)} usable board views (need {MIN_VIEWS}): capture more "
                               f"views with the whole board sharp and well lit" + (f" ({why})" if why else ""))
    sizes = {d.size for d in good}
    if len(sizes) > 1:
        raise CalibrationError(f"{role} camera: views have different image sizes {sorted(sizes)}: use one resolution")


def _per_view_rms_pinhole(d: Detection, rvec, tvec, K, dist) -> float:
    import cv2

    proj, _ = cv2.projectPoints(d.object_points, rvec, tvec, K, dist)
    e = proj.reshape(-1, 2) - d.image_points
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


def _outliers(rms: dict[str, float]) -> list[str]:
    vals = np.array(list(rms.values()))
    med = float(np.median(vals))
    lim = max(3.0 * med, 1.0)
    return [k for k, v in rms.items() if v > lim]


def calibrate_pinhole(detections: list[Detection], role: str = "scene", rational: bool = False,
                      fix_k3: bool = False) -> IntrinsicsResult:
    """Pinhole intrinsics with Brown-Conrady distortion (k1, k2, p1, p2, k3) from ChArUco views.

    Raises CalibrationError (with what to do) for too few usable views or a failed solve.
    """
    import cv2

    good, bad = usable(detections, role)
    _check_enough(good, bad, role)
    size = good[0].size
    flags = (cv2.CALIB_RATIONAL_MODEL if rational else 0) | (cv2.CALIB_FIX_K3 if fix_k3 else 0)
    first = _solve_pinhole(good, list(bad), role, size, flags)
    if not any(d.first_points is not None for d in first[0]):
        return _pinhole_result(*first, size)
    # the corners judged where lens distortion no longer bends the board's image (a homography there),
    # then the camera solved again on the corners kept
    K, dist = first[1], first[2]
    good2 = [d if d.first_points is None else chosen_corners(d, K, dist) for d in first[0]]
    good2 = [d for d in good2 if d.n >= MIN_CORNERS] or first[0]
    return _pinhole_result(*_solve_pinhole(good2, list(bad), role, size, flags), size)


def chosen_corners(d: Detection, K: np.ndarray, dist: np.ndarray) -> Detection:
    """``d`` with per corner the best of its estimates and the corners its neighbours contradict
    dropped (``choose_corners``), judged on undistorted points in pixel units."""
    f = math.sqrt(K[0, 0] * K[1, 1])
    raw = [d.first_points, d.image_points] + ([d.plane_points] if d.plane_points is not None else [])
    und = [normalised_points(p, "pinhole", K, dist) * f for p in raw]
    pts, keep = choose_corners(und[0], und[1], d.object_points, *und[2:])
    gap = np.stack([np.linalg.norm(u - pts, axis=1) for u in und])
    which = np.argmin(np.where(np.isfinite(gap), gap, np.inf), axis=0)
    img = np.stack(raw)[which, np.arange(d.n)]
    return Detection(d.name, d.size, d.ids[keep], img[keep], d.object_points[keep], d.markers, None)


def _solve_pinhole(good: list[Detection], rejected: list, role: str, size, flags: int) -> tuple:
    """cv2.calibrateCameraExtended with the views far above the others' reprojection left out (up
    to twice): the views used, K, distortion, RMS, per-view RMS, intrinsics' standard deviations,
    the rejected views, and the used views' poses."""
    import cv2

    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    for attempt in range(3):
        obj = [d.object_points.astype(np.float32).reshape(-1, 1, 3) for d in good]
        img = [d.image_points.astype(np.float32).reshape(-1, 1, 2) for d in good]
        try:
            rms, K, dist, rvecs, tvecs, std_int, _, per_view = cv2.calibrateCameraExtended(
                obj, img, size, None, None, flags=flags, criteria=crit)
        except cv2.error as exc:
            raise CalibrationError(f"{role} camera: calibration failed ({str(exc).strip().splitlines()[-1]}): "
                                   f"capture views with the board tilted in different directions") from None
        per = {d.name: float(e) for d, e in zip(good, np.ravel(per_view))}
        out = _outliers(per)
        if not out or attempt == 2 or len(good) - len(out) < MIN_VIEWS:
            break
        rejected += [(n, f"reprojection {per[n]:.2f} px, far above the others (misdetection or blur)") for n in out]
        good = [d for d in good if d.name not in out]
    if not (np.isfinite(K).all() and np.isfinite(dist).all() and K[0, 0] > 0 and K[1, 1] > 0):
        raise CalibrationError(f"{role} camera: calibration diverged: capture more varied views")
    return good, K, dist, rms, per, std_int, rejected, rvecs, tvecs


def _pinhole_result(good, K, dist, rms, per, std_int, rejected, rvecs, tvecs, size) -> IntrinsicsResult:
    cov, counts = coverage(good, size)
    std = np.ravel(std_int)
    res = IntrinsicsResult("pinhole", K, np.ravel(dist), size, float(rms), per, float(std[0]), float(std[1]), cov, counts,
                           [d.name for d in good], rejected)
    res.steep_views = steep_views(good, rvecs, tvecs)
    return res


def steep_views(good: list[Detection], rvecs, tvecs) -> dict[str, float]:
    """The views whose board is seen more than STEEP_DEG off its normal (at its corners' centre),
    by name, in degrees: their corners are the least sure (foreshortened squares, markers read at
    a slant), so the operator hears of them."""
    import cv2

    out = {}
    for d, rv, tv in zip(good, rvecs, tvecs):
        R, _ = cv2.Rodrigues(np.asarray(rv, float))
        c = R @ d.object_points.mean(axis=0) + np.ravel(tv)
        ang = math.degrees(math.acos(min(1.0, abs(float(R[:, 2] @ c)) / float(np.linalg.norm(c)))))
        if ang > STEEP_DEG:
            out[d.name] = round(ang, 1)
    return out


def calibrate_fisheye(detections: list[Detection], role: str = "probe") -> IntrinsicsResult:
    """Kannala-Brandt fisheye intrinsics (cv2.fisheye, k1..k4) from ChArUco views.

    Views are removed one at a time when the solver reports them ill-conditioned, and the operator
    is told which.
    """
    import cv2

    good, bad = usable(detections, role)
    _check_enough(good, bad, role)
    size = good[0].size
    rejected = list(bad)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW | cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
    K0 = _equidistant_guess(good, size)
    # cv2.fisheye works on undistorted pinhole coordinates: corners near 90 degrees off-axis break it
    trimmed = []
    for d in good:
        theta = np.hypot(d.image_points[:, 0] - K0[0, 2], d.image_points[:, 1] - K0[1, 2]) / K0[0, 0]
        k = theta < math.radians(MAX_FISHEYE_DEG)
        if k.sum() >= MIN_CORNERS:
            trimmed.append(Detection(d.name, d.size, d.ids[k], d.image_points[k], d.object_points[k], d.markers))
        else:
            rejected.append((d.name, f"the board lies beyond {MAX_FISHEYE_DEG:.0f} degrees off-axis"))
    good = trimmed
    _check_enough(good, rejected, role)
    for _ in range(12):  # each round leaves out a view the solver failed on or the outliers
        obj = [d.object_points.reshape(-1, 1, 3).astype(np.float64) for d in good]
        img = [d.image_points.reshape(-1, 1, 2).astype(np.float64) for d in good]
        try:
            rms, K, D, rvecs, tvecs = cv2.fisheye.calibrate(obj, img, size, K0.copy(), np.zeros((4, 1)), flags=flags,
                                                            criteria=crit)
        except cv2.error as exc:
            msg = str(exc)
            m = re.search(r"input array (\d+)", msg)
            if m and int(m.group(1)) < len(good) and len(good) > MIN_VIEWS:
                # the solver names the view it cannot start from: drop it and go on
                bad_view = good.pop(int(m.group(1)))
                rejected.append((bad_view.name, "the fisheye solver could not initialise its pose (too oblique or "
                                                "too far off-axis for a first guess)"))
                continue
            if len(good) > MIN_VIEWS:
                # no view named: leave out the one reaching farthest off-axis and try again
                far = int(np.argmax([np.hypot(*(d.image_points - K0[:2, 2]).T).max() for d in good]))
                rejected.append((good.pop(far).name, "left out: the fisheye solver failed with it"))
                continue
            raise CalibrationError(f"{role} camera: fisheye calibration failed ({msg.strip().splitlines()[-1]}): "
                                   f"capture views spread over the whole image circle") from None
        per = {}
        for d, rv, tv in zip(good, rvecs, tvecs):
            proj, _ = cv2.fisheye.projectPoints(d.object_points.reshape(-1, 1, 3), rv, tv, K, D)
            e = proj.reshape(-1, 2) - d.image_points
            per[d.name] = float(np.sqrt(np.mean(np.sum(e * e, axis=1))))
        out = _outliers(per)
        if not out or len(good) - len(out) < MIN_VIEWS:
            break
        rejected += [(n, f"reprojection {per[n]:.2f} px, far above the others (misdetection or blur)") for n in out]
        good = [d for d in good if d.name not in out]
    if not (np.isfinite(K).all() and np.isfinite(D).all() and K[0, 0] > 0):
        raise CalibrationError(f"{role} camera: fisheye calibration diverged: capture more varied views")
    tot, cnt = 0.0, 0
    for d in good:
        tot += per[d.name] ** 2 * d.n
        cnt += d.n
    rms_all = math.sqrt(tot / max(cnt, 1))
    cov, counts = coverage(good, size, circle=True)
    if len(rvecs) != len(good):  # the last round left views out after its solve: poses anew
        poses = [board_pose(d, "fisheye", K, np.ravel(D)) for d in good]
        rvecs = [cv2.Rodrigues(R)[0] for R, _, _ in poses]
        tvecs = [t for _, t, _ in poses]
    std_fx, std_fy = _fisheye_focal_std(good, K, D, rvecs, tvecs)
    return IntrinsicsResult("fisheye", K, np.ravel(D), size, rms_all, per, std_fx, std_fy, cov, counts,
                            [d.name for d in good], rejected)


def _equidistant_guess(good: list[Detection], size: tuple[int, int]) -> np.ndarray:
    """A starting K for the fisheye solver: the equidistant lens (k = 0) centred on the image whose
    focal length best explains the views (board poses by PnP, focal lengths scanned in log steps).
    cv2.fisheye's own start fails when many corners lie far off-axis."""
    import cv2

    w, h = size
    best, best_e = None, np.inf
    for f in np.geomspace(min(w, h) / (2.5 * math.pi), min(w, h) * 1.5, 40):
        K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]], float)
        tot, cnt = 0.0, 0
        for d in good:
            theta = np.hypot(d.image_points[:, 0] - K[0, 2], d.image_points[:, 1] - K[1, 2]) / f
            k = theta < math.radians(75)  # a pinhole PnP cannot start from corners near 90 degrees
            if k.sum() < 6:
                continue
            xy = _fisheye_normalised(d.image_points[k], K, np.zeros(4))
            ok, rv, tv = cv2.solvePnP(d.object_points[k], xy, np.eye(3), None, flags=cv2.SOLVEPNP_IPPE)
            if not ok:
                continue
            proj, _ = cv2.fisheye.projectPoints(d.object_points[k].reshape(-1, 1, 3), rv, tv, K, np.zeros((4, 1)))
            tot += float(np.sum((proj.reshape(-1, 2) - d.image_points[k]) ** 2))
            cnt += int(k.sum())
        # the mean error over the corners a candidate can use, provided it can use most of them
        total = sum(d.n for d in good)
        tot = tot / cnt if cnt >= 0.6 * total else np.inf
        if tot < best_e:
            best, best_e = K, tot
    if best is None:
        return np.array([[min(w, h) / math.pi, 0, (w - 1) / 2], [0, min(w, h) / math.pi, (h - 1) / 2], [0, 0, 1]], float)
    return best


def _fisheye_focal_std(good: list[Detection], K, D, rvecs, tvecs) -> tuple[float, float]:
    """The standard deviations (px) of fx and fy: the Gauss-Newton covariance of the whole fit
    (fx, fy, cx, cy, k1..k4 and every view's pose, at the calibration's solution), s^2 (J^T J)^-1
    with s^2 the residual variance per degree of freedom, marginalised over the rest. The focal
    length trades with k1..k4 and with the boards' distances, the more so for a small board:
    holding those fixed would understate it (cv2.fisheye reports no covariance of its own)."""
    from rig.calibration import kannala_brandt

    K = np.asarray(K, float)
    base = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], *np.ravel(D)[:4]])
    poses = [np.concatenate([np.ravel(rv), np.ravel(tv)]) for rv, tv in zip(rvecs, tvecs)]
    objs = [d.object_points.astype(np.float64) for d in good]

    def project(intr, pose, obj):
        k = np.array([[intr[0], 0.0, intr[2]], [0.0, intr[1], intr[3]], [0.0, 0.0, 1.0]])
        return kannala_brandt.reproject(obj, pose[:3], pose[3:], k, intr[4:8]).ravel()

    n_res = sum(2 * d.n for d in good)
    n_par = 8 + 6 * len(good)
    J = np.zeros((n_res, n_par))
    res = np.empty(n_res)
    row = 0
    for v, (d, pose, obj) in enumerate(zip(good, poses, objs)):
        rows = slice(row, row + 2 * d.n)
        res[rows] = project(base, pose, obj) - d.image_points.ravel()
        for c in range(8):  # central differences, steps relative to each parameter's scale
            h = 1e-6 * max(abs(base[c]), 1.0) if c < 4 else 1e-6
            e = np.zeros(8)
            e[c] = h
            J[rows, c] = (project(base + e, pose, obj) - project(base - e, pose, obj)) / (2 * h)
        for c in range(6):
            e = np.zeros(6)
            e[c] = 1e-7
            J[rows, 8 + 6 * v + c] = (project(base, pose + e, obj) - project(base, pose - e, obj)) / 2e-7
        row += 2 * d.n
    s2 = float(np.sum(res ** 2)) / max(1, n_res - n_par)
    try:
        cov = np.linalg.inv(J.T @ J) * s2
    except np.linalg.LinAlgError:
        return float("inf"), float("inf")
    var = np.diag(cov)[:2]
    if not (np.isfinite(var).all() and (var >= 0).all()):
        return float("inf"), float("inf")
    return float(math.sqrt(var[0])), float(math.sqrt(var[1]))


def _fisheye_normalised(pts: np.ndarray, K, D) -> np.ndarray:
    import cv2

    return cv2.fisheye.undistortPoints(pts.reshape(-1, 1, 2).astype(np.float64), K,
                                       np.asarray(D, float).reshape(-1, 1)).reshape(-1, 2)


def normalised_points(points_px: np.ndarray, model: str, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Undistorted normalised image coordinates (x/z, y/z) of pixels, for either model."""
    import cv2

    pts = np.asarray(points_px, np.float64).reshape(-1, 1, 2)
    if model == "fisheye":
        return cv2.fisheye.undistortPoints(pts, K, np.asarray(dist, float).reshape(-1, 1)).reshape(-1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    return cv2.undistortPoints(pts, K, np.asarray(dist, float), criteria=crit).reshape(-1, 2)



def within_lens(det: Detection, model: str, K: np.ndarray, dist) -> Detection:
    """The view's corners the calibrated lens model covers: for a fisheye, those within
    ``MAX_FISHEYE_DEG`` of the axis (a fisheye's calibration leaves out the corners beyond, so its
    polynomial is not known there); a pinhole view unchanged."""
    if model != "fisheye":
        return det
    from rig.calibration import kannala_brandt

    k = kannala_brandt.angles(det.image_points, np.asarray(K, float), dist) < math.radians(MAX_FISHEYE_DEG)
    if k.all():
        return det
    first = det.first_points[k] if det.first_points is not None else None
    plane = det.plane_points[k] if det.plane_points is not None else None
    return Detection(det.name, det.size, det.ids[k], det.image_points[k], det.object_points[k], det.markers, first,
                     plane)


def _pnp_inputs(det: Detection, model: str, K: np.ndarray, dist) -> tuple:
    """Object points, image points and the camera matrix/distortion to hand to OpenCV's PnP."""
    if det.n < 4:
        raise CalibrationError(f"{det.name}: only {det.n} corners, cannot solve the board pose")
    return det.object_points.astype(np.float64), det.image_points.astype(np.float64), K, np.asarray(dist, float)


def _fisheye_view(det: Detection, K: np.ndarray, dist) -> Detection:
    """A fisheye view's corners within the lens's calibrated range, enough of them for a pose."""
    sub = within_lens(det, "fisheye", K, dist)
    if sub.n < 4:
        raise CalibrationError(f"{det.name}: only {sub.n} corners within {MAX_FISHEYE_DEG:.0f} degrees of the fisheye's "
                               f"axis, cannot solve the board pose")
    xy = sub.object_points[:, :2] - sub.object_points[:, :2].mean(axis=0)
    sv = np.linalg.svd(xy, compute_uv=False)
    if not sv[1] > 1e-6 * max(sv[0], 1e-12):
        raise CalibrationError(f"{det.name}: the corners within {MAX_FISHEYE_DEG:.0f} degrees of the fisheye's axis lie "
                               f"on one line, cannot solve the board pose")
    return sub


def board_pose_candidates(det: Detection, model: str, K: np.ndarray, dist: np.ndarray, slack: float = 1.5
                          ) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """Both IPPE solutions of a planar board's pose (each refined by Levenberg-Marquardt) whose
    reprojection RMS is within ``slack`` x the best (+0.05 px), best first. A small or distant
    board is nearly ambiguous (Collins & Bartoli 2014): the wrong twin can fit the corners as well.

    A fisheye view is solved through ``kannala_brandt`` (valid at any angle off the axis) on its
    corners within the calibrated range (``within_lens``); its RMS is over those corners."""
    import cv2

    if model == "fisheye":
        from rig.calibration import kannala_brandt

        det = _fisheye_view(det, K, dist)
        poses = kannala_brandt.board_poses(det.object_points, det.image_points, np.asarray(K, float), dist)
        out = [(cv2.Rodrigues(rv)[0], tv, _reprojection_rms(det, model, K, dist, det.object_points, rv, tv))
               for rv, tv in poses]
        if not out:
            raise CalibrationError(f"{det.name}: the board pose could not be solved")
    else:
        obj, pts, Kp, Dp = _pnp_inputs(det, model, K, dist)
        try:
            n, rvs, tvs, _ = cv2.solvePnPGeneric(obj, pts, Kp, Dp, flags=cv2.SOLVEPNP_IPPE)
        except cv2.error:
            n = 0
        out = []
        for rv, tv in zip(rvs[:n] if n else [], tvs[:n] if n else []):
            rv, tv = cv2.solvePnPRefineLM(obj, pts, Kp, Dp, rv, tv)
            R, _ = cv2.Rodrigues(rv)
            e = _reprojection_rms(det, model, K, dist, obj, rv, tv)
            if tv.reshape(3)[2] > 0:
                out.append((R, tv.reshape(3), e))
        if not out:
            return [board_pose(det, model, K, dist)]
    out.sort(key=lambda c: c[2])
    return [c for c in out if c[2] <= slack * out[0][2] + 0.05]


def board_pose(det: Detection, model: str, K: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Board-to-camera rotation (3x3), translation (m) and reprojection RMS (px) for one view.

    A pinhole view: OpenCV's IPPE (iterative if that fails), refined by Levenberg-Marquardt. A
    fisheye view: the best of ``board_pose_candidates``.
    """
    import cv2

    if model == "fisheye":
        return board_pose_candidates(det, model, K, dist)[0]
    obj, pts, Kp, Dp = _pnp_inputs(det, model, K, dist)
    ok, rv, tv = cv2.solvePnP(obj, pts, Kp, Dp, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        ok, rv, tv = cv2.solvePnP(obj, pts, Kp, Dp, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise CalibrationError(f"{det.name}: the board pose could not be solved")
    rv, tv = cv2.solvePnPRefineLM(obj, pts, Kp, Dp, rv, tv)
    R, _ = cv2.Rodrigues(rv)
    return R, tv.reshape(3), _reprojection_rms(det, model, K, dist, obj, rv, tv)


def project_board(obj: np.ndarray, rv, tv, K: np.ndarray, dist, model: str) -> np.ndarray:
    """Pixels (N, 2) of board points ``obj`` (N, 3) with the board-to-camera pose (rotation vector
    ``rv``, translation ``tv``), through either model (a fisheye through ``kannala_brandt``, valid
    at any angle off the axis, unlike cv2.fisheye's x/z)."""
    import cv2

    obj = np.asarray(obj, np.float64).reshape(-1, 3)
    if model == "fisheye":
        from rig.calibration import kannala_brandt

        return kannala_brandt.reproject(obj, rv, tv, np.asarray(K, float), dist)
    uv, _ = cv2.projectPoints(obj, np.asarray(rv, np.float64).reshape(3, 1), np.asarray(tv, np.float64).reshape(3, 1),
                              np.asarray(K, float), np.asarray(dist, float))
    return uv.reshape(-1, 2)


def _reprojection_rms(det: Detection, model: str, K: np.ndarray, dist: np.ndarray, obj, rv, tv) -> float:
    """RMS (px) between the detected corners and the board's points projected with pose (rv, tv)."""
    e = project_board(obj, rv, tv, K, dist, model) - det.image_points
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))
