"""Both cameras' intrinsics and the probe-to-scene pose refined together (bundle adjustment).

Each camera's intrinsics come first from its own board views; the probe-to-scene pose then from
the shared views, one view at a time. But a shared view ties the two cameras: the board's one pose
seen through both. Refining everything at once (Triggs, McLauchlan, Hartley & Fitzgibbon,
"Bundle adjustment -- a modern synthesis", Vision Algorithms 1999) lets the shared views correct
what each camera's own views left loose -- chiefly the principal points, which turn the rotation
between the cameras -- and fixes the rotation from all the corners, not from per-view averages.

Parameters: per camera fx, fy, cx, cy and Brown-Conrady k1, k2, p1, p2, k3; the probe camera's
pose in the scene frame (rotation vector, centre); the board's pose per view (in its camera for a
one-camera view, in the scene camera for a shared one). Residuals: every corner's reprojection
(px), under a soft-L1 loss of 1 px scale so that a stray corner cannot pull. Solved by
``scipy.optimize.least_squares`` (trust region reflective) with the Jacobian's sparsity given:
a view's pose moves only that view's corners. Pinhole cameras only (a fisheye probe keeps its
separate calibration).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rig.calibration.intrinsics import Detection


@dataclass
class JointResult:
    """Refined K (3x3) and distortion (5,) of both cameras, the probe-to-scene rotation (probe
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


def _pose(det: Detection, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    import cv2

    ok, rv, tv = cv2.solvePnP(det.object_points.astype(np.float64), det.image_points.astype(np.float64), K, dist)
    return np.concatenate([np.ravel(rv), np.ravel(tv)])


def _cam(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.array([[p[0], 0.0, p[2]], [0.0, p[1], p[3]], [0.0, 0.0, 1.0]]), p[4:9]


def refine(scene_views: list[Detection], probe_views: list[Detection], shared: list[tuple[Detection, Detection]],
           K_scene, dist_scene, K_probe, dist_probe, probe_to_scene, probe_position_m) -> JointResult:
    """Refine both cameras and the probe-to-scene pose from each camera's own board views and the
    shared pairs (scene detection, probe detection of one board at one moment), started from the
    separate calibrations given (see the module docstring)."""
    import cv2
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix

    def flat(K, d):
        return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], *np.ravel(d)[:5], *[0.0] * (5 - len(np.ravel(d)[:5]))])

    cs, cp = flat(np.asarray(K_scene, float), dist_scene), flat(np.asarray(K_probe, float), dist_probe)
    rig = np.concatenate([cv2.Rodrigues(np.asarray(probe_to_scene, float))[0].ravel(), np.asarray(probe_position_m, float)])
    poses = [_pose(d, *_cam(cs)) for d in scene_views] + [_pose(d, *_cam(cp)) for d in probe_views] + \
        [_pose(ds, *_cam(cs)) for ds, _ in shared]
    x0 = np.concatenate([cs, cp, rig, *poses])
    # (view index, camera 0 scene / 1 probe, through the rig?, detection)
    obs = [(i, 0, False, d) for i, d in enumerate(scene_views)] + \
        [(len(scene_views) + i, 1, False, d) for i, d in enumerate(probe_views)]
    base = len(scene_views) + len(probe_views)
    for i, (ds, dp) in enumerate(shared):
        obs += [(base + i, 0, False, ds), (base + i, 1, True, dp)]

    def residuals(x):
        cams = (_cam(x[0:9]), _cam(x[9:18]))
        Rr, _ = cv2.Rodrigues(x[18:21])
        c = x[21:24]
        out = []
        for v, which, through, d in obs:
            p = x[24 + 6 * v: 30 + 6 * v]
            rv, tv = p[:3], p[3:]
            if through:  # the board's scene pose seen from the probe: X_p = R^T (X_s - c)
                Rs, _ = cv2.Rodrigues(rv)
                rv = cv2.Rodrigues(Rr.T @ Rs)[0].ravel()
                tv = Rr.T @ (tv - c)
            uv, _ = cv2.projectPoints(d.object_points.astype(np.float64), rv, tv, *cams[which])
            out.append((uv.reshape(-1, 2) - d.image_points).ravel())
        return np.concatenate(out)

    n_res = sum(2 * d.n for *_, d in obs)
    sparsity = lil_matrix((n_res, len(x0)), dtype=int)
    row = 0
    for v, which, through, d in obs:
        rows = slice(row, row + 2 * d.n)
        sparsity[rows, 9 * which: 9 * which + 9] = 1
        if through:
            sparsity[rows, 18:24] = 1
        sparsity[rows, 24 + 6 * v: 30 + 6 * v] = 1
        row += 2 * d.n
    r0 = residuals(x0)
    sol = least_squares(residuals, x0, jac_sparsity=sparsity, loss="soft_l1", f_scale=1.0, x_scale="jac",
                        method="trf", max_nfev=60)
    x = sol.x
    Ks, ds = _cam(x[0:9])
    Kp, dp = _cam(x[9:18])
    R = cv2.Rodrigues(x[18:21])[0]
    rms = lambda r: float(np.sqrt(np.mean(r.reshape(-1, 2) ** 2) * 2))  # noqa: E731
    return JointResult(Ks, ds.copy(), Kp, dp.copy(), R, x[21:24].copy(), rms(r0), rms(sol.fun))
