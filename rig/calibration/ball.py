"""Locate the mirror ball in the probe camera: predicted from an ArUco marker, refined on its outline.

1. Prediction (the seed paper's method): the camera-to-marker pose from the marker's four corners
   (``cv2.solvePnP`` with ``SOLVEPNP_IPPE_SQUARE``, Collins & Bartoli, "Infinitesimal plane-based
   pose estimation", IJCV 2014; corners in OpenCV's order: top-left, top-right, bottom-right,
   bottom-left of a marker frame with x right, y up, z out of the face) times the ball's known offset
   in the marker frame gives the ball centre; with the ball radius that predicts its outline.
   A small marker, or one far off, has two IPPE poses that reproject its corners about equally
   well (``marker_poses``); where they place the ball apart, both are used (below), and the one
   reported is the one that places the ball in the direction it was found. The search starts from
   OpenCV's sub-pixel corners; the ball's offset in the marker's frame (``offset_m``,
   ``measured_offset``) is measured from the corners where the marker's edges meet in linear
   light (``refined_marker_corners``), which put its distance right where OpenCV's put it 1-2% long.
2. Radial edge search: along rays from the predicted centre through the predicted outline, the
   strongest derivative-of-Gaussian response is found to a fraction of a pixel (within
   max(5 px, 15% of the radius) of the predicted outline; when no rim is found round what that
   gives, from the marker's other pose, then twice as wide from each); round that first
   fit the rim itself is then located twice by ``rig.calibration.ball_rim`` (the outermost
   darker-inside edge of each ray, told apart from reflections just inside it, each ray weighted
   by how well it fixes the rim, its blur bounded by the one measured on the marker's edges);
   last, round that, the silhouette is fitted to the pixels in linear light with the step at the
   rim tied to the background by the ball's reflectivity (``rig.calibration.ball_silhouette``).
   When the first fit lies over ``WIDE_SHORTFALL`` (3%) inside the radius the marker predicts (a
   reflected horizon hugging the rim all round can be the strongest edge everywhere, a few pixels
   in), those two stages also run from the predicted radius; when its centre lies over
   ``PREDICTION_OFF`` (max(3 px, 5% of the radius)) from the predicted centre (a bright reflection
   hugging one side of a faint rim can draw the wide search sideways), they also run from the
   prediction itself, and that outline is kept if its centre's standard error is under half the
   others' (``PREDICTION_GAIN``). Otherwise the one whose centre has the smaller standard error is kept.
3. Fit: the outline of a sphere seen by a calibrated camera is a cone of viewing rays, i.e. a small
   circle on the sphere of directions: unit rays r with r . a = cos(alpha). The edge points are
   undistorted to rays and that circle is fitted robustly (RANSAC, then weighted least squares on
   the inliers and Gauss-Newton on the angular residuals; the last fits by iteratively reweighted
   least squares from the one before). This is the ellipse fit constrained to the three
   degrees of freedom a sphere's image has; a free five-parameter ellipse (``cv2.fitEllipseAMS``) is
   fitted as well and reported in the probe record's ``ellipse``.

Results follow the take manifest's probe record: ``center_px`` (the projection of the ball's
centre, through the lens distortion), ``radius_px`` = sqrt(fx fy) tan(alpha), ``distance`` =
1 / sin(alpha) in ball radii, plus ``center_m`` and ``distance_m`` when the ball radius is known.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import convolve1d

from processing.formats.jpeg_trace import JpegTrace, jpeg_trace
from processing.probe.geometry import MirrorBall
from rig.calibration import ball_rim, ball_silhouette
from rig.calibration import outline_cone as cone
from rig.calibration.board import BoardSpec, CalibrationError
from rig.calibration.intrinsics import normalised_points, to_gray

log = logging.getLogger(__name__)


@dataclass
class BallResult:
    name: str
    axis: np.ndarray           # unit direction of the ball centre, camera frame
    alpha: float               # half-angle of the outline cone, radians
    center_px: np.ndarray      # projection of the centre (distorted image)
    radius_px: float
    distance: float            # ball radii
    predicted_center_px: np.ndarray
    prediction_error_px: float  # marker prediction vs the fitted outline's centre
    edge_rms_px: float          # edge points about the fitted outline
    edges_used: int
    edges_searched: int
    ellipse: dict | None
    marker_reprojection_px: float
    warnings: list[str] = field(default_factory=list)
    predicted_radius_px: float = float("nan")  # what the marker's distance and ball_radius_m predict
    sector_bias_px: list[float] = field(default_factory=list)  # per 45-degree sector: mean residual, outward +
    sector_weight: list[float] = field(default_factory=list)   # each sector's share of the fit's weight
    center_sigma_px: float = float("nan")  # the fitted centre's standard error (from the weighted fit)
    reflectivity: float = float("nan")    # the ball's reflectivity at its rim, as this view measured it
    blur_px: float = float("nan")         # the blur sigma of pixel-sampled edges, from the ball marker
    reflectivity_spread: float = float("nan")  # how far its sectors' reflectivities disagree (interquartile range)
    offset_m: list[np.ndarray] = field(default_factory=list)  # the ball's centre in the marker's frame (m) by
                                                              # each of its poses, nearest ball_offset_m first
    jpeg_ratio: float = float("nan")  # processing.formats.jpeg_trace: under its THRESHOLD the pixels went through JPEG

    @property
    def went_through_jpeg(self) -> bool:
        """Whether the view's pixels show JPEG's block grid (``jpeg_ratio`` under its threshold)."""
        return JpegTrace(self.jpeg_ratio, (0, 0)).found


def marker_poses(image: np.ndarray, spec: BoardSpec, K, dist, model: str = "pinhole", name: str = ""
                 ) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """Both marker-to-camera poses (R, t, corners' reprojection RMS in px) that IPPE finds for the ball
    marker's OpenCV corners, the better-fitting first. A small marker, or one far off, is nearly
    ambiguous: its two poses reproject its corners about equally well yet tilt it differently, and the
    ball's offset from the marker turns with that tilt (up to 10-22 px apart on a 40 px ball a metre
    off). (``locate_ball`` also poses the marker from its corners refined in linear light,
    ``refined_marker_corners``.)"""
    return _poses_from_corners(_detect_marker(to_gray(image), spec, name), spec, K, dist, model, name)


def _detect_marker(codes: np.ndarray, spec: BoardSpec, name: str) -> np.ndarray:
    """The ball marker's four corners (px, OpenCV's order) as OpenCV's ArUco detector finds and refines
    them on the grey codes."""
    import cv2

    dp = cv2.aruco.DetectorParameters()
    dp.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det = cv2.aruco.ArucoDetector(spec.aruco_dictionary(), dp)
    corners, ids, _ = det.detectMarkers(codes)
    mid = spec.ball_marker.id
    seen = [] if ids is None else [int(i) for i in np.ravel(ids)]
    if mid not in seen:
        others = f" (saw ids {', '.join(map(str, sorted(seen)[:8]))})" if seen else ""
        raise CalibrationError(f"{name}: ball marker id {mid} ({spec.dictionary}) not seen{others}: keep the marker beside "
                               f"the ball in view, flat, sharp and evenly lit, with its white margin visible")
    return np.asarray(corners[seen.index(mid)], np.float64).reshape(4, 2)


def _poses_from_corners(c: np.ndarray, spec: BoardSpec, K, dist, model: str, name: str
                        ) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """``marker_poses`` from the marker's corners ``c`` (px)."""
    import cv2

    half = spec.ball_marker.length_m / 2.0
    obj = np.array([[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]], np.float64)
    if model == "fisheye":
        pts, Kp, Dp = normalised_points(c, model, K, dist), np.eye(3), None
    else:
        pts, Kp, Dp = c, K, np.asarray(dist, float)
    try:
        n, rvs, tvs, _ = cv2.solvePnPGeneric(obj, pts, Kp, Dp, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    except cv2.error:
        n = 0
    poses = []
    for rv, tv in zip(rvs, tvs) if n else ():
        R, _ = cv2.Rodrigues(rv)
        t = np.asarray(tv, np.float64).reshape(3)
        proj = cone.project(obj @ R.T + t, K, dist, model)
        rms = float(np.sqrt(np.mean(np.sum((proj - c) ** 2, axis=1))))
        if np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and math.isfinite(rms):
            poses.append((R, t, rms))
    if not poses:
        raise CalibrationError(f"{name}: the ball marker's pose could not be solved: show it less obliquely")
    return sorted(poses, key=lambda p: p[2])


REFINE_MAX_PX = 1.5   # a refined marker corner further than this from OpenCV's is not trusted


def refined_marker_corners(lin: np.ndarray, usable_px: np.ndarray, corners_px: np.ndarray) -> np.ndarray:
    """The ball marker's four outer corners (px, OpenCV's order) where its edges, each located as a
    blurred step in linear light (``ball_silhouette.printed_edge_fit``), meet.

    OpenCV refines corners on the codes, and a blurred edge in codes that a response curve has
    bent does not cross half-way where the light does: there the black square reads smaller. On
    290 views of the simulated sensor that made the marker's distance 0.6-1.9% long and the ball's
    predicted centre 1.25-1.89 px off (medians per set); from corners where the edges fitted in
    linear light meet (each through the steps fitted on its two halves), 0.00-0.02% and
    0.06-0.19 px. Returns ``corners_px`` unchanged when an edge cannot be fitted or a corner would
    move over REFINE_MAX_PX."""
    c = np.asarray(corners_px, np.float64).reshape(4, 2)
    lines = []   # per edge, a point on it and its direction: through where its two halves' steps lie
    for i in range(4):
        ends = []
        for span, at in (((0.15, 0.5), 0.325), ((0.5, 0.85), 0.675)):
            fit = ball_silhouette.printed_edge_fit(lin, usable_px, c, i, span=span)
            if fit is None:
                return c
            ends.append(c[i] + at * (c[(i + 1) % 4] - c[i]) + fit[1] * fit[2])
        lines.append((ends[0], ends[1] - ends[0]))
    out = np.empty_like(c)
    for j in range(4):
        (a1, d1), (a2, d2) = lines[(j - 1) % 4], lines[j]
        A = np.array([d1, -d2]).T
        if abs(np.linalg.det(A)) < 1e-6 * float(np.linalg.norm(d1) * np.linalg.norm(d2)):
            return c
        u = np.linalg.solve(A, a2 - a1)[0]
        out[j] = a1 + u * d1
    if not (np.all(np.isfinite(out)) and np.max(np.linalg.norm(out - c, axis=1)) <= REFINE_MAX_PX):
        return c
    return out


def marker_pose(image: np.ndarray, spec: BoardSpec, K, dist, model: str = "pinhole", name: str = ""):
    """Marker-to-camera (R, t) from the ball marker's corners, and the corners' reprojection RMS (px):
    the better-fitting of the two IPPE poses (``marker_poses``)."""
    return marker_poses(image, spec, K, dist, model, name)[0]


def _predicted_ball(R: np.ndarray, t: np.ndarray, bm, K, dist, model: str, f: float):
    """The ball a marker pose predicts: its centre's direction (unit, camera frame), its outline's
    half-angle, its centre projected (px) and its radius (px); None when it falls behind the camera."""
    c = R @ np.asarray(bm.ball_offset_m, float) + t
    d = float(np.linalg.norm(c))
    if not (c[2] > 0 and d > bm.ball_radius_m):
        return None
    a0, alpha0 = c / d, math.asin(bm.ball_radius_m / d)
    return a0, alpha0, cone.project(a0[None], K, dist, model)[0], f * math.tan(alpha0)


def _marker_corners(R: np.ndarray, t: np.ndarray, spec: BoardSpec, K, dist, model: str) -> np.ndarray:
    """The ball marker's four outer corners (px) as its pose projects them."""
    half = spec.ball_marker.length_m / 2.0
    obj = np.array([[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]], np.float64)
    return cone.project(obj @ R.T + t, K, dist, model)


def _marker_blur(gray: np.ndarray, R: np.ndarray, t: np.ndarray, spec: BoardSpec, K, dist, model: str) -> float:
    """The camera's blur at the ball's distance, from the ball marker's outer edges (black border
    on its white margin): a printed step, which the rim's reflections cannot imitate."""
    c = _marker_corners(R, t, spec, K, dist, model)
    ends = np.stack([c, np.roll(c, -1, axis=0)], axis=1)
    d = ends[:, 1] - ends[:, 0]
    nrm = np.stack([d[:, 1], -d[:, 0]], axis=1) / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    nrm *= np.sign(np.sum((ends.mean(axis=1) - c.mean(axis=0)) * nrm, axis=1))[:, None]   # towards the margin
    return ball_rim.edge_blur(gray, ends, nrm)


def _edge_search(gray: np.ndarray, centre_px: np.ndarray, outline_px: np.ndarray, half_width: float,
                 step: float = 0.2, sigma: float = 0.8, outermost: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Along each line from ``centre_px`` through ``outline_px[k]``, the sub-pixel position of the
    strongest derivative-of-Gaussian response within +-half_width px of the outline point.

    outermost: instead, the outermost response of at least 35% of the strongest. Near its rim a
    mirror ball reflects, compressed into a few pixels, what lies just behind its silhouette: the
    sharpest edge there is often such a reflection a pixel inside the rim, never outside it.
    Returns the edge points (K, 2) and their response strength (K,) (0 where none)."""
    import cv2

    n = outline_px - centre_px
    nn = np.linalg.norm(n, axis=1, keepdims=True)
    n = n / np.where(nn > 1e-9, nn, 1.0)
    pad = 4.0 * sigma
    s = np.arange(-half_width - pad, half_width + pad + 1e-9, step)
    q = outline_px[:, None, :] + s[None, :, None] * n[:, None, :]
    prof = cv2.remap(gray, q[..., 0].astype(np.float32), q[..., 1].astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    h, w = gray.shape
    inside = ((q[..., 0] >= 0) & (q[..., 0] <= w - 1) & (q[..., 1] >= 0) & (q[..., 1] <= h - 1)).all(axis=1)
    k = np.arange(-int(round(4 * sigma / step)), int(round(4 * sigma / step)) + 1) * step
    dog = -k * np.exp(-0.5 * (k / sigma) ** 2)
    dog /= np.sum(np.abs(dog)) / 2.0
    gs = convolve1d(prof, dog, axis=1, mode="constant", cval=0.0)  # d/ds of the smoothed profile (np.convolve "same")
    core = np.abs(s) <= half_width
    if outermost:
        g = np.abs(gs)
        gc = np.where(core[None, :], g, -np.inf)
        peak = (gc[:, 1:-1] >= gc[:, :-2]) & (gc[:, 1:-1] >= gc[:, 2:])
        strong = gc[:, 1:-1] >= 0.35 * np.max(gc, axis=1, keepdims=True)
        cand = peak & strong
        last = cand.shape[1] - 1 - np.argmax(cand[:, ::-1], axis=1)
        i = np.where(cand.any(axis=1), last + 1, np.argmax(gc, axis=1))
        inside_ok = cand.any(axis=1)
    else:
        g = np.abs(gs)
        i = np.argmax(np.where(core[None, :], g, -1.0), axis=1)
        inside_ok = np.ones(len(i), bool)
    i = np.clip(i, 1, len(s) - 2)
    rows = np.arange(len(i))
    y0, y1, y2 = g[rows, i - 1], g[rows, i], g[rows, i + 1]
    den = y0 - 2 * y1 + y2
    off = np.where(np.abs(den) > 1e-12, 0.5 * (y0 - y2) / np.where(np.abs(den) > 1e-12, den, 1.0), 0.0)
    off = np.clip(off, -1.0, 1.0)
    pos = s[i] + off * step
    pts = outline_px + pos[:, None] * n
    strength = np.where(inside & inside_ok, np.maximum(y1, 0.0), 0.0)
    return pts, strength


def _circle_lsq(r: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Small circle r . a = cos(alpha) through unit rays: linear least squares for w = a / cos(alpha),
    each ray weighted by ``w`` (None: equally)."""
    sw = np.ones(len(r)) if w is None else np.sqrt(w)
    v, *_ = np.linalg.lstsq(r * sw[:, None], sw, rcond=None)
    nv = float(np.linalg.norm(v))
    if not nv > 1.0:
        raise ValueError("degenerate outline")
    return v / nv, math.acos(min(1.0, 1.0 / nv))


def _circle_gn(r: np.ndarray, a: np.ndarray, alpha: float, iters: int = 10, w: np.ndarray | None = None
               ) -> tuple[np.ndarray, float]:
    """Gauss-Newton on the angular residuals acos(r . a) - alpha over (a on the sphere, alpha),
    weighted by ``w`` (None: equally)."""
    sw = np.ones(len(r)) if w is None else np.sqrt(w)
    for _ in range(iters):
        e1, e2 = cone.basis(a)
        c = np.clip(r @ a, -1.0, 1.0)
        th = np.arccos(c)
        sn = np.sqrt(np.maximum(1 - c * c, 1e-18))
        res = th - alpha
        # d theta / d a along e1, e2: -(r . e) / sin(theta)
        J = np.stack([-(r @ e1) / sn, -(r @ e2) / sn, -np.ones(len(r))], axis=1)
        delta, *_ = np.linalg.lstsq(J * sw[:, None], -res * sw, rcond=None)
        a = a + delta[0] * e1 + delta[1] * e2
        a /= np.linalg.norm(a)
        alpha += float(delta[2])
        if np.abs(delta).max() < 1e-12:
            break
    return a, alpha


def _fit_outline(rays: np.ndarray, px_per_rad: float, rng: np.random.Generator, tol_px: float,
                 w: np.ndarray | None = None) -> tuple[np.ndarray, float, np.ndarray]:
    """Robust small-circle fit: RANSAC over triples, least squares and Gauss-Newton on the inliers
    (weighted by ``w``, 1/px^2, when given), then trimming at 3 robust sigmas of the residuals in
    units of each point's own uncertainty. Returns axis, alpha and the inlier mask."""
    n = len(rays)
    sw = np.ones(n) if w is None else np.sqrt(w / np.median(w))
    best_in = None
    # the 300 triples' circles at once: each is r v = 1 for its three rays (a = v / |v|, cos(alpha) = 1 / |v|)
    idx = np.array([rng.choice(n, 3, replace=False) for _ in range(300)])
    tri = rays[idx]                                                    # (300, 3, 3)
    solvable = np.abs(np.linalg.det(tri)) > 1e-12
    v = np.zeros((len(idx), 3))
    v[solvable] = np.linalg.solve(tri[solvable], np.ones((int(solvable.sum()), 3, 1)))[..., 0]
    nv = np.linalg.norm(v, axis=1)
    fine = solvable & (nv > 1.0)
    if fine.any():
        a_all = v[fine] / nv[fine, None]
        al_all = np.arccos(np.minimum(1.0, 1.0 / nv[fine]))
        err = np.abs(np.arccos(np.clip(rays @ a_all.T, -1, 1)) - al_all[None, :]) * px_per_rad   # (n, T)
        counts = (err < tol_px).sum(axis=0)
        best_in = err[:, int(np.argmax(counts))] < tol_px             # the first triple with the most inliers
    if best_in is None or best_in.sum() < max(12, n // 4):
        raise ValueError("no consistent outline")
    inl = best_in
    for _ in range(4):
        ww = None if w is None else w[inl]
        a, al = _circle_lsq(rays[inl], ww)
        a, al = _circle_gn(rays[inl], a, al, w=ww)
        z = (np.arccos(np.clip(rays @ a, -1, 1)) - al) * px_per_rad * sw
        sig = 1.4826 * np.median(np.abs(z[inl]))
        new = np.abs(z) < max(3.0 * sig, 0.1)
        if (new == inl).all():
            break
        inl = new
        if inl.sum() < 12:
            raise ValueError("too few outline points")
    return a, al, inl


def _fit_outline_robust(rays: np.ndarray, px_per_rad: float, w: np.ndarray, a: np.ndarray, alpha: float,
                        iters: int = 12, c: float = 4.685) -> tuple[np.ndarray, float, np.ndarray]:
    """The small circle refined from (a, alpha) by iteratively reweighted least squares with
    Tukey's biweight on the residuals in units of each point's own uncertainty (``w``, 1/px^2):
    deterministic (no random triples), for an outline already within a fraction of a pixel.
    Returns axis, alpha and the points that keep weight."""
    sw = np.sqrt(w / np.median(w))
    keep = np.ones(len(rays), bool)
    for _ in range(iters):
        z = (np.arccos(np.clip(rays @ a, -1, 1)) - alpha) * px_per_rad * sw
        scale = max(1.4826 * float(np.median(np.abs(z - np.median(z)))), 0.02)
        u = z / (c * scale)
        tukey = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
        keep = tukey > 0
        if keep.sum() < 12:
            raise ValueError("too few outline points")
        a_new, al_new = _circle_gn(rays[keep], a, alpha, w=(w * tukey)[keep])
        moved = float(np.linalg.norm(a_new - a)) + abs(al_new - alpha)
        a, alpha = a_new, al_new
        if moved * px_per_rad < 1e-4:
            break
    return a, alpha, keep


def _centre_sigma(r: np.ndarray, a: np.ndarray, alpha: float, w: np.ndarray, err_px: np.ndarray, f: float) -> float:
    """Standard error (px) of the outline's centre: the weighted Gauss-Newton normal matrix at the
    fit, scaled by the residuals' own weighted variance (so a rim seen along only part of the
    outline, whose centre the points hardly fix, shows here)."""
    e1, e2 = cone.basis(a)
    c = np.clip(r @ a, -1.0, 1.0)
    sn = np.sqrt(np.maximum(1 - c * c, 1e-18))
    J = np.stack([-(r @ e1) / sn, -(r @ e2) / sn, -np.ones(len(r))], axis=1) * f  # px per radian
    N = J.T @ (J * w[:, None])
    dof = max(1, len(r) - 3)
    s2 = float(np.sum(w * err_px ** 2)) / dof
    try:
        cov = np.linalg.inv(N) * s2
    except np.linalg.LinAlgError:
        return float("inf")
    return float(f * math.sqrt(max(cov[0, 0] + cov[1, 1], 0.0)))


def _fit_or_fail(rays, f, rng, tol, w, name, r_px0):
    try:
        return _fit_outline(rays, f, rng, tol, w)
    except (ValueError, np.linalg.LinAlgError):
        raise CalibrationError(f"{name}: no ball outline found near the marker's prediction ({r_px0:.0f} px radius): "
                               f"check ball_radius_m and ball_offset_m, and give the ball a contrasting backdrop") from None


def _require_rim(ok: np.ndarray, name: str) -> None:
    """The rim must stand out along 24 rays or bins at least."""
    if ok.sum() < 24:
        raise CalibrationError(f"{name}: too little of the ball's rim stands out from its background: give the "
                               f"ball a plain backdrop and keep its whole outline inside the image")


WIDE_SHORTFALL = 0.03  # a first outline this much (relative) inside the marker's prediction is searched from both
PREDICTION_OFF = (3.0, 0.05)  # a first outline whose centre lies over max(3 px, 5% of the radius) from the marker's
                              # prediction is searched from the prediction too ...
PREDICTION_GAIN = 2.0         # ... and that outline kept if its centre's standard error is under half the others'


def _rim_outline(gray, lin, usable_px, a, alpha, K, dist, model, f, blur, sigma, rng, name, r_px0, phi):
    """From a first outline (axis ``a``, half-angle ``alpha``): the rim located twice by ``ball_rim``,
    then the silhouette twice by ``ball_silhouette``, each round the last fit (the reflectivity
    measured round the first outline, then again round the second). Returns the outline (a, alpha),
    its rim rays and their residuals (px, outward), the silhouette's edges, the inliers, the bins,
    the reflectivity (``ball_silhouette.Reflectivity``, as measured round the second outline) and
    the centre's standard error."""
    for _ in range(2):
        ctr = cone.project(a[None], K, dist, model)[0]
        outline = cone.project(cone.outline_dirs(a, alpha, phi), K, dist, model)
        s, prof, nrm, valid = ball_rim.profiles(gray, ctr, outline)
        rim = ball_rim.locate_rim(s, prof, valid, blur)
        ok = rim.ok
        _require_rim(ok, name)
        pts = outline + rim.offset[:, None] * nrm
        rays = cone.rays(pts[ok], K, dist, model)
        a, alpha = _fit_or_fail(rays, f, rng, 1.0, rim.weight[ok], name, r_px0)[:2]
    bins = ball_silhouette.binned_profiles(lin, usable_px, a, alpha, K, dist, model)
    refl = ball_silhouette.rim_reflectivity(bins, sigma)
    if not refl.found:
        raise CalibrationError(f"{name}: the ball's rim is nowhere darker than the background beside it: give the ball "
                               f"a plain, evenly lit backdrop")
    for search in (1.0, 0.6):
        edges = ball_silhouette.locate_silhouette(bins, sigma, refl.per_bin(bins, sigma), search)
        ok = edges.ok
        _require_rim(ok, name)
        rays = ball_silhouette.edge_rays(bins, edges, a, alpha)[ok]
        try:
            a, alpha, inl_ok = _fit_outline_robust(rays, f, edges.weight[ok], a, alpha)
        except (ValueError, np.linalg.LinAlgError):
            raise CalibrationError(f"{name}: the ball's rim does not fit one outline: give the ball a plain backdrop "
                                   f"and keep bright reflections off its rim") from None
        if search > 0.6:
            bins = ball_silhouette.binned_profiles(lin, usable_px, a, alpha, K, dist, model)
            # and the reflectivity measured again round it: the first outline (ball_rim's) can lie a few
            # tenths of a pixel inside the rim, which moves the ratio's window towards the rim's blur
            again = ball_silhouette.rim_reflectivity(bins, sigma)
            if again.found:
                refl = again
    err = (np.arccos(np.clip(rays @ a, -1, 1)) - alpha) * f
    csig = _centre_sigma(rays[inl_ok], a, alpha, edges.weight[edges.ok][inl_ok], err[inl_ok], f)
    return a, alpha, rays, err, edges, inl_ok, bins, refl, csig


def _wide_search(gray, a0, alpha0, pred_px, K, dist, model, f, rng, name, r_px0, phi, half_width):
    """The first outline (axis, half-angle): the strongest edge per ray within +-``half_width`` px of
    the marker's predicted outline (its centre projected at ``pred_px``), fitted robustly."""
    outline = cone.project(cone.outline_dirs(a0, alpha0, phi), K, dist, model)
    pts, strength = _edge_search(gray, pred_px, outline, half_width)
    ok = strength > 0
    if ok.sum() < 24:
        raise CalibrationError(f"{name}: the ball's outline is mostly outside the image: centre the ball in the "
                               f"probe camera's view")
    # weak responses (flat regions) are not edges: keep those above a robust floor
    ok &= strength > 0.25 * np.median(strength[ok])
    return _fit_or_fail(cone.rays(pts[ok], K, dist, model), f, rng, 1.5, None, name, r_px0)[:2]


def locate_ball(image: np.ndarray, spec: BoardSpec, K: np.ndarray, dist: np.ndarray, model: str = "pinhole",
                name: str = "", n_rays: int = 360, seed: int = 0, inverse: np.ndarray | None = None) -> BallResult:
    """Find the ball in one probe view (see the module docstring). ``inverse``: the probe camera's
    inverse response (``linear_table``; None: sRGB). Raises CalibrationError with guidance when the
    marker is not seen or no outline is found near its prediction."""
    import cv2

    K = np.asarray(K, float)
    dist = np.asarray(dist, float)
    codes = to_gray(image)
    corners = _detect_marker(codes, spec, name)
    twins = _poses_from_corners(corners, spec, K, dist, model, name)
    R, t, _ = twins[0]
    gray = codes.astype(np.float32)
    blur = _marker_blur(gray, R, t, spec, K, dist, model)
    bm = spec.ball_marker
    f = math.sqrt(K[0, 0] * K[1, 1])
    # (the ball's predicted direction, half-angle, centre (px) and radius (px), and the corners' RMS) per pose
    preds = []
    for Rk, tk, rms in twins:
        p = _predicted_ball(Rk, tk, bm, K, dist, model, f)
        if p is not None:
            preds.append((*p, rms))
    if not preds:
        raise CalibrationError(f"{name}: the marker places the ball behind the camera: check [ball_marker] "
                               f"ball_offset_m (marker frame: x right, y up, z out of the face)")
    # the second pose counts only where it places the ball apart from the first
    apart = max(PREDICTION_OFF[0], PREDICTION_OFF[1] * preds[0][3])
    preds = preds[:2 if len(preds) == 2 and np.linalg.norm(preds[1][2] - preds[0][2]) > apart else 1]
    phi = np.arange(n_rays) * (2 * math.pi / n_rays)
    rng = np.random.default_rng(seed)
    warnings: list[str] = []
    lin = linear_table(inverse)[codes]
    usable_px = codes < ball_silhouette.SATURATED
    sigma = ball_silhouette.printed_edge_blur(lin, usable_px, _marker_corners(R, t, spec, K, dist, model))
    if not math.isfinite(sigma):
        sigma = blur if math.isfinite(blur) else 0.5
        warnings.append(f"{name}: the ball marker's edges gave no blur measurement; {sigma:.2f} px assumed")
    # a wide search round the marker's prediction (the strongest edge per ray) finds the ball. Where it
    # finds no rim, the search runs from the marker's other pose (a small marker, or one far off, has two
    # that reproject its corners about equally well, and the better-fitting one placed a 40 px ball's
    # centre 8-22 px off in 9 of 50 views a metre away), then again twice as wide from each: the marker's
    # corners, found to a few tenths of a pixel, predict the centre less well from afar
    found, failure = [], None
    for wider in range(2):
        for k_search in range(len(preds)):
            a0, alpha0, pred, r_px0 = preds[k_search][:4]
            half_width = (max(5.0, 0.15 * r_px0), max(10.0, 0.3 * r_px0))[wider]   # px
            try:
                a, alpha = _wide_search(gray, a0, alpha0, pred, K, dist, model, f, rng, name, r_px0, phi, half_width)
            except CalibrationError as exc:
                failure = failure or exc
                continue
            # what follows starts from the pose whose prediction lies nearest that first outline
            first = cone.project(a[None], K, dist, model)[0]
            first_off, k = min((float(np.linalg.norm(first - p[2])), j) for j, p in enumerate(preds))
            a0, alpha0, pred, r_px0 = preds[k][:4]
            # (start, and how many times better its centre's standard error must be to be kept over the others)
            starts = [(a, alpha, 1.0)]
            # the strongest edges can be a reflection all round a few pixels inside the rim (a horizon hugging
            # it on a bright ball), out of the rim search's reach: then the rim is also looked for from the
            # radius the marker predicts, and the outline whose centre is better fixed kept
            if f * math.tan(alpha) < (1.0 - WIDE_SHORTFALL) * r_px0:
                starts.append((a, math.atan(r_px0 / f), 1.0))
            # and a bright reflection hugging part of the rim, where the rim's own step is faint, can draw the
            # first outline sideways, several pixels from the marker's prediction (whose worst error was 4.9 px
            # on 30 views of a 60 px ball): then the rim is looked for from the prediction as well, kept only
            # when it fixes the centre clearly better (between outlines about as good the choice is noise)
            if first_off > max(PREDICTION_OFF[0], PREDICTION_OFF[1] * r_px0):
                starts.append((a0, alpha0, PREDICTION_GAIN))
            for a_s, alpha_s, gain in starts:
                try:
                    found.append((gain, _rim_outline(gray, lin, usable_px, a_s, alpha_s, K, dist, model, f, blur,
                                                     sigma, rng, name, r_px0, phi)))
                except CalibrationError as exc:
                    failure = failure or exc
            if found:
                break
        if found:
            if wider:
                warnings.append(f"{name}: the marker's prediction lay so far from the ball that it was found only by a "
                                f"search {half_width:.0f} px wide: check ball_offset_m, or show the marker larger "
                                f"(nearer the camera)")
            break
    if not found:
        raise failure
    gain, kept = min(found, key=lambda g_r: g_r[0] * g_r[1][-1] if math.isfinite(g_r[1][-1]) else math.inf)
    a, alpha, rays, err, edges, inl_ok, bins, refl, csig = kept
    if gain != 1.0:
        warnings.append(f"{name}: the strongest edges drew the first outline {first_off:.1f} px from the marker's "
                        f"prediction (a bright reflection along part of the rim); the rim was found from the prediction")
    ok = edges.ok
    # weighted as in the fit: the bins whose rim is sharp say how well the outline fits
    wi = edges.weight[ok][inl_ok]
    edge_rms = float(np.sqrt(np.sum(wi * err[inl_ok] ** 2) / np.sum(wi)))
    used, searched = int(inl_ok.sum()), len(bins.phi)
    if used < searched // 3:
        warnings.append(f"{name}: only {used} of {searched} outline sectors agree: part of the rim has no contrast "
                        f"(a darker or lighter backdrop behind the ball helps)")
    ctr = cone.project(a[None], K, dist, model)[0]
    ellipse = None
    # the rim rays' own undistorted normalised coordinates (x/z, y/z), through the camera matrix
    used_rays = rays[inl_ok]
    ideal = used_rays[:, :2] / used_rays[:, 2:3] * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
    if len(ideal) >= 6:
        (ex, ey), (ew, eh), ang = cv2.fitEllipseAMS(ideal.astype(np.float32))
        major, minor = max(ew, eh) / 2.0, min(ew, eh) / 2.0
        ang = ang if ew >= eh else ang + 90.0
        ellipse = {"center_px": [float(ex), float(ey)], "semi_axes_px": [float(major), float(minor)],
                   "angle_deg": float(ang % 180.0), "coordinates": "undistorted"}
    bias, share = ball_rim.sector_bias(bins.phi[ok][inl_ok], err[inl_ok], wi)
    # the marker's pose is the one that places the ball in the direction it was found (the two poses
    # differ chiefly in that direction): its prediction is the one reported and checked against
    a0, alpha0, pred, r_px0, mk_rms = max(preds, key=lambda p: float(p[0] @ a))
    # where the ball lies in the marker's frame (``ball_offset_m`` measured) by each pose from the corners
    # refined in linear light, which place the marker's distance right (see refined_marker_corners), nearest
    # ball_offset_m first. The search above still starts from OpenCV's corners: started from these, every
    # view's outline moved at the level of its noise, and on 490 simulated views those off the targets that the
    # self-check passed went from 3 to 6 (views at its limits, flipping either way)
    centre_m = a * (bm.ball_radius_m / math.sin(alpha))
    try:
        refined = _poses_from_corners(refined_marker_corners(lin, usable_px, corners), spec, K, dist, model, name)
    except CalibrationError:
        refined = twins
    offset_m = sorted((Rk.T @ (centre_m - tk) for Rk, tk, _ in refined),
                      key=lambda o: float(np.linalg.norm(o - np.asarray(bm.ball_offset_m, float))))
    return BallResult(name, a, float(alpha), ctr, float(f * math.tan(alpha)), float(1.0 / math.sin(alpha)), pred,
                      float(np.linalg.norm(pred - ctr)), edge_rms, used, searched, ellipse, mk_rms, warnings,
                      float(r_px0), bias.tolist(), share.tolist(), csig, float(refl.median), float(sigma),
                      float(refl.spread), offset_m, jpeg_trace(image).ratio)


def linear_table(inverse: np.ndarray | None) -> np.ndarray:
    """The 256-code table to linear light for a grey view: the probe camera's inverse response
    (``processing.hdr.response.inverse_table``; (256,) or its green row of (3, 256)), or sRGB's when
    none is calibrated."""
    from processing.hdr.response import inverse_table

    table = inverse_table(None, 8)[1] if inverse is None else np.asarray(inverse, np.float64)
    if table.ndim == 2:
        table = table[1]
    if table.shape != (256,) or not np.all(np.isfinite(table)):
        raise CalibrationError("the probe camera's response must map the 256 codes of an 8-bit view to finite values")
    return table


def measured_offset(results: list[BallResult], support_m: float = 0.005) -> tuple[np.ndarray, float] | None:
    """Where the views place the ball's centre in the marker's frame (m; ``ball_offset_m`` as
    measured), and the median distance of the views' from it; None when no view has one.

    Each view places it by each of its marker's two poses (its fitted outline and ``ball_radius_m``
    give the centre; the pose, from the marker's corners refined in linear light, the frame). Which
    pose is the marker's cannot be told from ``ball_offset_m`` when that is what is wrong, so the
    poses are chosen by the views' agreement: from the candidate that most others
    lie within ``support_m`` of, each view takes its nearest, and the median of those is taken,
    twice. On the simulated sets 200-209 (5 views each, a 60 px ball) that lay within 1.2 mm of
    the true offset, on sets 300-309 at 1.6 times the distance within 3.3 mm."""
    cands = [[np.asarray(o, float) for o in r.offset_m if np.all(np.isfinite(o))] for r in results]
    cands = [c for c in cands if c]
    if not cands:
        return None
    every = np.array([o for c in cands for o in c])
    near = np.linalg.norm(every[:, None] - every[None], axis=2) <= support_m
    med = every[int(np.argmax(near.sum(axis=1)))]
    for _ in range(2):
        chosen = np.array([min(c, key=lambda o: float(np.linalg.norm(o - med))) for c in cands])
        med = np.median(chosen, axis=0)
    return med, float(np.median(np.linalg.norm(chosen - med, axis=1)))


def combine(results: list[BallResult], K, dist, model: str, radius_m: float | None) -> tuple[MirrorBall, dict]:
    """The ball from several views of it (median axis and angle), and what else the views tell:
    its centre and distance in metres (given its radius) and how far the views' centres spread."""
    axes = np.array([r.axis for r in results])
    a = np.median(axes, axis=0)
    a /= np.linalg.norm(a)
    alpha = float(np.median([r.alpha for r in results]))
    ctr = cone.project(a[None], np.asarray(K, float), np.asarray(dist, float), model)[0]
    f = math.sqrt(K[0][0] * K[1][1])
    best = min(results, key=lambda r: r.edge_rms_px)
    ball = MirrorBall((float(ctr[0]), float(ctr[1])), float(f * math.tan(alpha)), float(1.0 / math.sin(alpha)),
                      best.ellipse)
    rec: dict = {}
    if radius_m:
        d_m = radius_m / math.sin(alpha)
        rec["center_m"] = (a * d_m).tolist()
        rec["distance_m"] = float(d_m)
        rec["radius_m"] = float(radius_m)
    spread = max(float(np.linalg.norm(r.center_px - ctr)) for r in results)
    rec["center_spread_px"] = spread
    return ball, rec


RADIUS_TOL = 0.06     # fitted radius against the marker's prediction, relative
# the fitted centre against the marker's prediction: max(8 px, a quarter of the radius). With the
# marker's pose that places the ball in the direction it was found, the prediction was at worst 4.9 px
# off on 30 views of a 60 px ball and 4.8 px on 50 views of a 40 px ball a metre off; a ball_offset_m
# 3 cm wrong put it 9-30 px off in 13 of 15 views (7 of which took another round edge near the
# prediction for the rim: this line cannot see those, the others caught them)
PREDICTION_TOL = (8.0, 0.25)
SECTOR_TOL_PX = 0.25   # a sector's mean residual about the fitted outline ...
SECTOR_SHARE = 0.08    # ... in a sector that carries this share of the fit's weight (1/8 is an even share)
# the centre's standard error: on 93 simulated hazard views (horizons 0.5-3 px and lights 0.4-3 px inside the
# rim, reflectivity 0.7-0.94, with and without the camera's response) those within the targets scored 0.006-0.061
# and their centre errors ran to 1.4 times it (median; 3.2 at the 90th percentile: the error is mostly bias the
# residuals do not show); the three over the targets 0.076-0.189. At 0.04, 3.2 times is 0.13 px, within the target.
# That bias is correlated round the rim, so fewer bins do not average it down as they do the noise: on 490 views
# of sets 100-117, 200-219 (with and without the lens's blur) and 300-309 (0.6, 1 and 1.6 times as far) the
# centre error of those within the targets ran to 1.22 / 1.35 / 1.72 times its standard error (median; 1.82 /
# 2.82 / 3.36 at the 90th percentile) with 180 / 90 / 60 bins, and at 0.04 px three of the 60-bin views off
# the targets passed. Below CENTRE_SIGMA_BINS bins the limit is therefore on the standard error the view's
# scatter would give with that many: CENTRE_SIGMA_PX times sqrt(bins / CENTRE_SIGMA_BINS)
CENTRE_SIGMA_PX = 0.04
CENTRE_SIGMA_BINS = 90
# the sectors' reflectivities, interquartile range: 0.013-0.092 on 186 simulated hazard views within the
# targets (the benchmark's sets 100-117 and 200-219; 0.40 on one more, where a horizon hugs part of the rim);
# 0.65 where the reflection of a horizon 0.8 px inside the rim, the ground beyond it, sat in the ratio's
# window along half the rim (the median then read 0.18 on a 0.78 ball)
REFLECTIVITY_SPREAD = 0.15
# the blur sigma on the marker's printed edges: 0.25-0.46 px on the 390 benchmark views as rendered, 0.43-0.51
# on the 100 through a lens's PSF. On sets 300-309 (50 views, 62 px ball) blurred further in linear light, 6
# views were off the targets at 0.67 px (a Gaussian) and 8 at 0.73 px (a 1 px defocus disk), 1-2 of them
# missed, against 1 and none as rendered; at 1.06 px (a 1.5 px disk) 12, 3 missed: a horizon a few pixels
# inside merges with the rim
BLUR_LIMIT_PX = 0.9
_SIDES = ("right", "lower right", "lower", "lower left", "left", "upper left", "upper", "upper right")


def centre_sigma_limit(bins: int) -> float:
    """The self-check's limit on the centre's standard error (px) for an outline of ``bins`` angular
    bins: CENTRE_SIGMA_PX, tightened as sqrt(bins / CENTRE_SIGMA_BINS) below CENTRE_SIGMA_BINS."""
    return CENTRE_SIGMA_PX * math.sqrt(min(1.0, max(int(bins), 1) / CENTRE_SIGMA_BINS))


def capture_findings(r: BallResult, allow_jpeg: bool = False) -> list[str]:
    """The self-check's lines about how the view was captured, not where the ball is: a soft view
    (blur over ``BLUR_LIMIT_PX``) and pixels that went through JPEG (unless ``allow_jpeg``). They
    need no calibrated response, so the interactive wizard says them at once, after each capture."""
    out = []
    if r.blur_px > BLUR_LIMIT_PX:
        out.append(f"{r.name}: the view is soft (the marker's edges blur by {r.blur_px:.2f} px, over "
                   f"{BLUR_LIMIT_PX} px; sharp views measure 0.25-0.5): reflections a few pixels inside the rim "
                   f"merge with it; focus on the ball's rim (or stop the lens down) and hold the camera still")
    if r.went_through_jpeg and not allow_jpeg:
        out.append(f"{r.name}: the view's pixels went through JPEG or another 8x8 block codec (MJPG, a video "
                   f"stream): on its block grid they keep {r.jpeg_ratio:.2f} of the fine detail they have "
                   f"elsewhere, and its blocks move the rim by tenths of a pixel; save the ball views losslessly "
                   f"(PNG or TIFF, a camera's RAW; a webcam's YUYV, not MJPG)")
    return out


def self_check(results: list[BallResult], radius_tol: float = RADIUS_TOL, sector_tol_px: float = SECTOR_TOL_PX,
               allow_jpeg: bool = False) -> list[str]:
    """What in the ball views says the outline is biased, one line each (empty: nothing).

    - the fitted centre against the one the marker predicts (a wrong ``ball_offset_m``, or another
      round edge taken for the rim);
    - the fitted radius against the one the marker predicts from its distance and ``ball_radius_m``
      (an outline taken inside the rim, a wrong ball size or offset);
    - per 45-degree sector of the outline that carries weight in the fit, the mean residual of the
      rim points it used: the outline has three degrees of freedom, so a rim pulled in along one
      side (a reflection taken for it) cannot be fitted there and leaves that sector inside it;
    - the centre's standard error from the weighted fit, which the rim's residuals scale: a rim
      sharp along too little of the outline, or disturbed by reflections just inside it (a horizon,
      a light) that the model could not separate from it, fixes the centre and radius poorly;
    - how far the reflectivities measured on the outline's sectors disagree: the rim has one, so
      sectors that read another saw an edge between the rim and their window (a horizon hugging
      the rim), and the median of the two groups may be neither;
    - the blur measured on the marker's edges over ``BLUR_LIMIT_PX``: the view is too soft for the
      rim to be told from reflections a few pixels inside it;
    - whether the view's pixels went through JPEG (``processing.formats.jpeg_trace``): its 8 x 8
      blocks quantise the rim's faint step, which moved it by up to 0.33 px at quality 90, and
      the other lines miss much of that (not checked with ``allow_jpeg``).
    """
    out = []
    for r in results:
        out += capture_findings(r, allow_jpeg)
        tol = max(PREDICTION_TOL[0], PREDICTION_TOL[1] * r.radius_px)
        if not r.prediction_error_px <= tol:
            out.append(f"{r.name}: the ball was found {r.prediction_error_px:.1f} px from where the marker places it "
                       f"(over {tol:.0f} px): check ball_offset_m and the marker's id; if they are right, another "
                       f"round edge near the ball was taken for its rim")
        if math.isfinite(r.predicted_radius_px) and abs(r.radius_px / r.predicted_radius_px - 1.0) > radius_tol:
            out.append(f"{r.name}: the marker predicts a {r.predicted_radius_px:.1f} px radius, the rim fits "
                       f"{r.radius_px:.1f} px: check ball_radius_m and ball_offset_m; if they are right, an edge inside "
                       f"the rim was taken for it")
        bad = [(b, _SIDES[j]) for j, (b, w) in enumerate(zip(r.sector_bias_px, r.sector_weight))
               if w >= SECTOR_SHARE and math.isfinite(b) and abs(b) > sector_tol_px]
        if bad:
            worst = max(bad, key=lambda x: abs(x[0]))
            out.append(f"{r.name}: the rim does not fit one outline: the {worst[1]} sector lies {abs(worst[0]):.2f} px "
                       f"{'inside' if worst[0] < 0 else 'outside'} it (a reflection near the rim taken for it)")
        if r.reflectivity_spread > REFLECTIVITY_SPREAD:
            out.append(f"{r.name}: the rim's reflectivity reads differently round the ball (its sectors' middle half "
                       f"spans {r.reflectivity_spread:.2f}): an edge just inside the rim on some sides (a horizon "
                       f"hugging it) was taken for the ball's own reflection")
        limit = centre_sigma_limit(r.edges_searched)
        if not r.center_sigma_px <= limit:
            out.append(f"{r.name}: the rim's points fix the centre only to {r.center_sigma_px:.3f} px (limit {limit:.3f} "
                       f"px): reflections just inside the rim (a horizon, a light) or a backdrop matching the ball "
                       f"disturb too much of it")
    return out
