"""Probe-to-scene rotation from a board seen by both cameras at once.

Each shared view gives the board's pose in each camera (PnP on undistorted points, so the two
cameras may use different models: a pinhole scene camera, a fisheye probe). The relative rotation
of one view is R_scene_board @ R_probe_board^T: it maps probe-camera vectors to scene-camera
vectors (OpenCV axes in both). The views' rotations are averaged robustly: the geodesic L1 mean
by Weiszfeld iterations on SO(3) (Hartley, Aftab & Trumpf, "L1 rotation averaging using the
Weiszfeld algorithm", CVPR 2011), started from the chordal L2 mean (the SVD projection of the
summed matrices) and followed by the chordal mean of the views within 3 robust sigmas of it.

The probe camera's centre in the scene frame is t_s - R t_p per view; its component-wise median is
reported too (the rotation is what image-based lighting needs).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from rig.calibration.board import CalibrationError
from rig.calibration.intrinsics import Detection, board_pose_candidates, project_board, within_lens

log = logging.getLogger(__name__)

MIN_SHARED = 3


def project_so3(m: np.ndarray) -> np.ndarray:
    """The rotation nearest to ``m`` in the Frobenius norm (SVD, det +1)."""
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    return u @ np.diag([1.0, 1.0, d]) @ vt


def _log(r: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation (radians)."""
    c = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    th = math.acos(c)
    if th < 1e-12:
        return np.zeros(3)
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    s = math.sin(th)
    if s < 1e-6:  # near 180 degrees: take the axis from the symmetric part
        ax = np.sqrt(np.maximum((np.diag(r) + 1.0) / 2.0, 0.0))
        i = int(np.argmax(ax))
        ax[[j for j in range(3) if j != i]] *= np.sign(r[i, [j for j in range(3) if j != i]] + 1e-300)
        return ax / np.linalg.norm(ax) * th
    return w / (2.0 * s) * th


def _exp(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    if th < 1e-15:
        return np.eye(3)
    k = w / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * kx + (1 - math.cos(th)) * (kx @ kx)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Geodesic angle between two rotations, degrees."""
    return math.degrees(float(np.linalg.norm(_log(np.asarray(a) @ np.asarray(b).T))))


def average_rotations(rs: list[np.ndarray], iters: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """Robust mean of rotations (L1 Weiszfeld on SO(3), then the chordal mean of the inliers).
    Returns the mean and an inlier mask."""
    rs = [np.asarray(r, float) for r in rs]
    if not rs:
        raise ValueError("no rotations to average")
    mean = project_so3(sum(rs))
    for _ in range(iters):
        vs = np.array([_log(r @ mean.T) for r in rs])
        nv = np.linalg.norm(vs, axis=1)
        if (nv < 1e-12).any():
            break
        step = (vs / nv[:, None]).sum(0) / (1.0 / nv).sum()
        mean = _exp(step) @ mean
        if np.linalg.norm(step) < 1e-12:
            break
    dev = np.array([np.linalg.norm(_log(r @ mean.T)) for r in rs])
    sig = 1.4826 * float(np.median(dev))
    inl = dev <= max(3.0 * sig, math.radians(0.05))
    if inl.sum() >= 1:
        mean = project_so3(sum(r for r, k in zip(rs, inl) if k))
    return mean, inl


def weighted_mean(rs: list[np.ndarray], infos: list[np.ndarray], start: np.ndarray, iters: int = 20,
                  outlier_sigma: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """Maximum-likelihood mean of rotations with 3x3 information matrices (inverse covariances of
    each rotation's left perturbation, radians^-2): Gauss-Newton on SO(3) from ``start``, leaving
    out views whose Mahalanobis distance exceeds ``outlier_sigma``. Returns the mean and the mask."""
    mean = np.asarray(start, float)
    keep = np.ones(len(rs), bool)
    for _ in range(3):
        for _ in range(iters):
            vs = [_log(r @ mean.T) for r in rs]
            H = sum(w for w, k in zip(infos, keep) if k)
            g = sum(w @ v for w, v, k in zip(infos, vs, keep) if k)
            step = np.linalg.solve(H, g)
            mean = _exp(step) @ mean
            if np.linalg.norm(step) < 1e-13:
                break
        d = np.array([math.sqrt(max(0.0, float(v @ w @ v))) for v, w in zip((_log(r @ mean.T) for r in rs), infos)])
        new = d <= outlier_sigma
        if new.sum() < 1 or (new == keep).all():
            break
        keep = new
    return mean, keep


def _rotation_information(det: Detection, model: str, K, dist, R, t, sigma_px: float) -> np.ndarray:
    """Information (inverse covariance) of a board pose's rotation, as a left perturbation in the
    camera frame, from the numerical Jacobian of the projections (the translation marginalised)."""
    import cv2

    def proj(Rm, tv):
        return project_board(det.object_points, cv2.Rodrigues(Rm)[0], tv, K, dist, model).reshape(-1)

    h = 1e-6
    cols = []
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        # rotating about the camera origin moves the board's translation too: x -> exp(d) (R x + t)
        ep = _exp(e[:3])
        em = _exp(-e[:3])
        cols.append((proj(ep @ R, ep @ t + e[3:]) - proj(em @ R, em @ t - e[3:])) / (2 * h))
    J = np.stack(cols, axis=1)
    info = J.T @ J / max(sigma_px, 0.05) ** 2
    a, b, c = info[:3, :3], info[:3, 3:], info[3:, 3:]
    return a - b @ np.linalg.solve(c, b.T)


@dataclass
class ExtrinsicsResult:
    probe_to_scene: np.ndarray
    probe_position_m: np.ndarray
    per_view_deg: dict[str, float]      # each view's rotation vs the mean
    used: list[str]
    rejected: list[tuple[str, str]] = field(default_factory=list)
    reprojection_px: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    @property
    def spread_deg(self) -> float:
        vals = [self.per_view_deg[n] for n in self.used]
        return float(np.sqrt(np.mean(np.square(vals)))) if vals else float("nan")

    def summary(self) -> dict:
        return {"views_used": len(self.used), "views_rejected": [{"pair": f, "reason": r} for f, r in self.rejected],
                "rotation_spread_deg": self.spread_deg, "per_view_rotation_deviation_deg": self.per_view_deg,
                "probe_position_in_scene_m": self.probe_position_m.tolist()}


def probe_to_scene(pairs: list[tuple[str, Detection, Detection]], scene_cal: tuple[str, np.ndarray, np.ndarray],
                   probe_cal: tuple[str, np.ndarray, np.ndarray], min_corners: int = 8) -> ExtrinsicsResult:
    """Rotation (and position) of the probe camera in the scene camera's frame.

    pairs: (name, scene detection, probe detection) of simultaneous views of one board.
    scene_cal / probe_cal: (model, K, distortion) of each camera.
    Only corners seen by both cameras are used, so both poses describe the same points.
    """
    rel, pos, names, rejected, reproj, infos, cands, subs = [], [], [], [], {}, [], [], []
    for name, ds, dp in pairs:
        # a fisheye's corners beyond its calibrated range are left out here as by its pose
        ds, dp = within_lens(ds, *scene_cal), within_lens(dp, *probe_cal)
        common = np.intersect1d(ds.ids, dp.ids)
        if len(common) < min_corners:
            rejected.append((name, f"only {len(common)} corners seen by both cameras (need {min_corners}): "
                                   f"hold the board where both cameras see all of it"))
            continue
        sub = []
        for d in (ds, dp):
            k = np.isin(d.ids, common)
            sub.append(Detection(d.name, d.size, d.ids[k], d.image_points[k], d.object_points[k], d.markers))
        try:
            cs = board_pose_candidates(sub[0], *scene_cal)
            cp = board_pose_candidates(sub[1], *probe_cal)
        except CalibrationError as exc:
            rejected.append((name, str(exc)))
            continue
        cands.append([(a, b) for a in cs for b in cp])
        subs.append(sub)
        (Rs, ts, es), (Rp, tp, ep) = cs[0], cp[0]
        reproj[name] = max(es, ep)
        Rrel = Rs @ Rp.T
        # the relative rotation's covariance: the scene pose's plus the probe pose's turned into the
        # scene frame (R_s (exp(d) R_p)^T = exp(-R_rel d) R_rel)
        cov = np.linalg.inv(_rotation_information(sub[0], *scene_cal, Rs, ts, es)) + \
            Rrel @ np.linalg.inv(_rotation_information(sub[1], *probe_cal, Rp, tp, ep)) @ Rrel.T
        infos.append(np.linalg.inv(cov))
        rel.append(Rrel)
        pos.append(ts - Rs @ Rp.T @ tp)
        names.append(name)
    if len(rel) < MIN_SHARED:
        why = "; ".join(f"{f}: {r}" for f, r in rejected[:3])
        raise CalibrationError(f"probe-to-scene: only {len(rel)} usable shared views (need {MIN_SHARED}): show the board "
                               f"to both cameras at once, at several distances and tilts" + (f" ({why})" if why else ""))
    start, inl1 = average_rotations(rel)
    # a nearly ambiguous view may have taken the wrong IPPE twin in one camera: take, per view, the
    # pair of poses that agrees best with the others, and average again
    changed = False
    for i, options in enumerate(cands):
        if len(options) < 2:
            continue
        best = min(options, key=lambda o: angle_deg(o[0][0] @ o[1][0].T, start))
        if best is not options[0]:
            (Rs, ts, es), (Rp, tp, ep) = best
            Rrel = Rs @ Rp.T
            sub_s, sub_p = subs[i]
            cov = np.linalg.inv(_rotation_information(sub_s, *scene_cal, Rs, ts, es)) + \
                Rrel @ np.linalg.inv(_rotation_information(sub_p, *probe_cal, Rp, tp, ep)) @ Rrel.T
            rel[i], infos[i], pos[i] = Rrel, np.linalg.inv(cov), ts - Rrel @ tp
            changed = True
    if changed:
        start, inl1 = average_rotations(rel)
    # weight each view by how well its two board poses pin the rotation down
    mean, inl = weighted_mean(rel, infos, start)
    inl &= inl1 | inl  # a view the L1 stage called an outlier is kept only if the weighted stage agrees
    per = {n: angle_deg(r, mean) for n, r in zip(names, rel)}
    used = [n for n, k in zip(names, inl) if k]
    rejected += [(n, f"rotation {per[n]:.2f} deg away from the others") for n, k in zip(names, inl) if not k]
    p = np.median(np.array([q for q, k in zip(pos, inl) if k]), axis=0)
    res = ExtrinsicsResult(mean, p, per, used, rejected, reproj)
    if res.spread_deg > 1.5:
        res.warnings.append(f"shared views disagree by {res.spread_deg:.2f} deg RMS: check that the cameras did not "
                            f"move and the frames were taken at the same moment")
    return res
