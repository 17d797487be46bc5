"""Both cameras' intrinsics and the probe-to-scene pose refined together (bundle adjustment).

Each camera's intrinsics come first from its own board views; the probe-to-scene pose then from
the shared views, one view at a time. But a shared view ties the two cameras: the board's one pose
seen through both. Refining everything at once (Triggs, McLauchlan, Hartley & Fitzgibbon,
"Bundle adjustment -- a modern synthesis", Vision Algorithms 1999) lets the shared views correct
what each camera's own views left loose -- chiefly the principal points, which turn the rotation
between the cameras -- and fixes the rotation from all the corners, not from per-view averages.

Parameters: per camera fx, fy, cx, cy and its distortion (a pinhole's Brown-Conrady k1, k2, p1, p2,
k3; a fisheye's Kannala-Brandt k1..k4, projected by ``kannala_brandt`` so that corners 90 degrees
or more off the axis count too); the probe camera's
pose in the scene frame (rotation vector, centre); the board's pose per view (in its camera for a
one-camera view, in the scene camera for a shared one). Residuals: every corner's reprojection
(px) divided by the camera's own corner noise, under a soft-L1 loss that turns at 3 of those
sigmas so that a stray corner cannot pull. A fisheye's corners all count, beyond the 80 degrees
its separate calibration keeps: here its k1..k4 are fitted over them, not extrapolated. Solved by
``scipy.optimize.least_squares`` (trust region reflective) with the Jacobian's sparsity given:
a view's pose moves only that view's corners.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rig.calibration.intrinsics import Detection, board_pose, project_board


@dataclass
class JointResult:
    """Refined K (3x3) and distortion (5 pinhole, 4 fisheye) of both cameras, the probe-to-scene rotation (probe
    vectors to scene vectors) and the probe's centre in the scene frame (m), the reprojection RMS
    before and after (px)."""

    K_scene: np.ndarray
    dist_scene: np.ndarray
    K_probe: np.ndarray
    dist_probe: np.ndarray
    probe_to_scene: np.ndarray
    probe_position_m: np.ndarray
    rms_before_px: float
    rms_after_px: float
    rotation_sigma_deg: float = float("nan")  # the rotation's standard error (RMS angle, from the fit's covariance)


N_DIST = {"pinhole": 5, "fisheye": 4}
F_SCALE = 3.0  # the soft-L1 loss turns from squares to absolute values at 3 sigma
GROSS = 9.0    # residuals beyond 9 sigma are gross errors, left out of the rotation's variance


def _pose(det: Detection, K: np.ndarray, dist: np.ndarray, model: str) -> np.ndarray:
    import cv2

    R, t, _ = board_pose(det, model, K, dist)
    return np.concatenate([cv2.Rodrigues(R)[0].ravel(), np.ravel(t)])


def _cam(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.array([[p[0], 0.0, p[2]], [0.0, p[1], p[3]], [0.0, 0.0, 1.0]]), p[4:]


def refine(scene_views: list[Detection], probe_views: list[Detection], shared: list[tuple[Detection, Detection]],
           K_scene, dist_scene, K_probe, dist_probe, probe_to_scene, probe_position_m,
           models: tuple[str, str] = ("pinhole", "pinhole"), sigma_px: tuple[float, float] = (1.0, 1.0)) -> JointResult:
    """Refine both cameras and the probe-to-scene pose from each camera's own board views and the
    shared pairs (scene detection, probe detection of one board at one moment), started from the
    separate calibrations given (see the module docstring). ``models``: the scene and probe
    cameras' models ("pinhole" or "fisheye"); ``sigma_px``: each camera's corner noise (its own
    calibration's RMS), which weights its residuals, so that a coarse camera cannot pull a fine one."""
    import cv2
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix

    for m in models:
        if m not in N_DIST:
            raise ValueError(f"unknown camera model {m!r}")

    def flat(K, d, model):
        n = N_DIST[model]
        d = list(np.ravel(d)[:n])
        return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], *d, *[0.0] * (n - len(d))])

    cs = flat(np.asarray(K_scene, float), dist_scene, models[0])
    cp = flat(np.asarray(K_probe, float), dist_probe, models[1])
    blocks = (slice(0, len(cs)), slice(len(cs), len(cs) + len(cp)))
    nc = len(cs) + len(cp)
    rig = np.concatenate([cv2.Rodrigues(np.asarray(probe_to_scene, float))[0].ravel(), np.asarray(probe_position_m, float)])
    poses = [_pose(d, *_cam(cs), models[0]) for d in scene_views] + [_pose(d, *_cam(cp), models[1]) for d in probe_views] + \
        [_pose(ds, *_cam(cs), models[0]) for ds, _ in shared]
    x0 = np.concatenate([cs, cp, rig, *poses])
    # (view index, camera 0 scene / 1 probe, through the rig?, detection)
    obs = [(i, 0, False, d) for i, d in enumerate(scene_views)] + \
        [(len(scene_views) + i, 1, False, d) for i, d in enumerate(probe_views)]
    base = len(scene_views) + len(probe_views)
    for i, (ds, dp) in enumerate(shared):
        obs += [(base + i, 0, False, ds), (base + i, 1, True, dp)]
    objs = [d.object_points.astype(np.float64) for *_, d in obs]
    weight = [1.0 / max(float(s), 0.02) if math.isfinite(float(s)) else 1.0 for s in sigma_px]
    p0 = nc + 6

    def residuals(x):
        cams = (_cam(x[blocks[0]]), _cam(x[blocks[1]]))
        Rr, _ = cv2.Rodrigues(x[nc:nc + 3])
        c = x[nc + 3:nc + 6]
        out = []
        for (v, which, through, d), obj in zip(obs, objs):
            p = x[p0 + 6 * v: p0 + 6 * v + 6]
            rv, tv = p[:3], p[3:]
            if through:  # the board's scene pose seen from the probe: X_p = R^T (X_s - c)
                Rs, _ = cv2.Rodrigues(rv)
                rv = cv2.Rodrigues(Rr.T @ Rs)[0].ravel()
                tv = Rr.T @ (tv - c)
            uv = project_board(obj, rv, tv, *cams[which], models[which])
            out.append((uv - d.image_points).ravel() * weight[which])
        return np.concatenate(out)

    n_res = sum(2 * d.n for *_, d in obs)
    sparsity = lil_matrix((n_res, len(x0)), dtype=int)
    row = 0
    w_rows = np.empty(n_res)
    for v, which, through, d in obs:
        rows = slice(row, row + 2 * d.n)
        w_rows[rows] = weight[which]
        sparsity[rows, blocks[which]] = 1
        if through:
            sparsity[rows, nc:nc + 6] = 1
        sparsity[rows, p0 + 6 * v: p0 + 6 * v + 6] = 1
        row += 2 * d.n
    r0 = residuals(x0)
    sol = least_squares(residuals, x0, jac_sparsity=sparsity, loss="soft_l1", f_scale=F_SCALE, x_scale="jac",
                        method="trf", max_nfev=60)
    x = sol.x
    Ks, ds = _cam(x[blocks[0]])
    Kp, dp = _cam(x[blocks[1]])
    R = cv2.Rodrigues(x[nc:nc + 3])[0]
    rms = lambda r: float(np.sqrt(np.mean((r / w_rows).reshape(-1, 2) ** 2) * 2))  # noqa: E731  (in pixels)
    return JointResult(Ks, ds.copy(), Kp, dp.copy(), R, x[nc + 3:nc + 6].copy(), rms(r0), rms(sol.fun),
                       _rotation_sigma_deg(sol, slice(nc, nc + 3)))


def _rotation_sigma_deg(sol, rot: slice) -> float:
    """The RMS angle (degrees) of the rotation's error from the Gauss-Newton covariance of the fit,
    s^2 (J^T J)^-1 with s^2 the residual variance per degree of freedom, gross errors left out."""
    J = sol.jac.toarray() if hasattr(sol.jac, "toarray") else np.asarray(sol.jac)
    # the residuals' variance per degree of freedom without the gross errors (beyond GROSS of a
    # camera's own RMS: misdetections, which the robust loss already keeps from pulling the fit);
    # the rest counts in full, heavy tails and all, which a median-based scale would understate
    r = np.abs(sol.fun)
    kept = r <= GROSS
    s2 = float(np.sum(r[kept] ** 2)) / max(1, int(kept.sum()) - J.shape[1])
    H = J.T @ J
    try:
        cov = np.linalg.inv(H)[rot, rot] * s2
    except np.linalg.LinAlgError:
        return float("nan")
    # from the rotation vector's covariance to the rotation's own (its right Jacobian): the two
    # differ by up to theta / (2 sin(theta / 2)) across the axis
    Jr = _right_jacobian(sol.x[rot])
    tr = float(np.trace(Jr @ cov @ Jr.T))
    return float(np.degrees(np.sqrt(tr))) if np.isfinite(tr) and tr >= 0 else float("nan")


def _right_jacobian(w: np.ndarray) -> np.ndarray:
    """SO(3)'s right Jacobian at rotation vector ``w``: a small change dw of the vector turns the
    rotation by J_r(w) dw in its own frame."""
    th = float(np.linalg.norm(w))
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-8:
        return np.eye(3) - 0.5 * W
    return np.eye(3) - (1 - np.cos(th)) / th ** 2 * W + (th - np.sin(th)) / th ** 3 * (W @ W)
