"""The calibration's steps and ``run_calibration``, which runs them on a calibration set.

Steps (each reports pass or fail against ``Thresholds`` and tells the operator what to do next):

1. ``scene_intrinsics``  pinhole with distortion from ChArUco views of the scene camera;
2. ``probe_intrinsics``  pinhole (mirror-ball rig) or fisheye (fisheye probe) for the probe camera;
3. ``ball``              the mirror ball's centre, radius and distance (mirror-ball rigs only);
4. ``probe_to_scene``    the probe-to-scene rotation from boards seen by both cameras at once;
5. ``response``          the probe camera's response curve from a bracket of a still scene
                         (``processing.hdr.debevec1997.calibrate``).

The result (``Outcome``) holds the manifest-shaped records of ``calibration.json``, the metrics
and guidance of ``report.json`` (``rig.calibration.records`` writes both) and each step's result.
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from processing.errors import LightrigError
from processing.probe.geometry import OpenCVFisheye
from processing.probe.intrinsics import Intrinsics
from rig.calibration import ball, extrinsics, intrinsics
from rig.calibration.board import CalibrationError, make_charuco_detector
from rig.calibration.calibration_set import STEPS, CalibrationSet
from rig.calibration.records import FORMAT, compare_with_truth

# the ball step tells the operator the offset its views measure when it lies this far (m) from
# ball_offset_m, and three times further than the views' own scatter
OFFSET_TOL_M = 0.003


@dataclass(frozen=True)
class Thresholds:
    """Pass/fail limits shown to the operator.

    reprojection_px: RMS reprojection error of an intrinsic calibration. coverage: fraction of the
    image's 8 x 6 cells holding a corner. focal_std_rel: standard deviation of the focal length
    relative to it. ball_edge_px: RMS distance of the ball's edge points from the fitted outline.
    ball_views_px: largest disagreement between the ball views' centres. rotation_uncertainty_deg:
    standard error of the averaged rotation (the views' RMS deviation over the square root of
    their number). allow_jpeg_ball: ball views whose pixels went through JPEG may pass (that
    finding becomes a warning in the guidance; ``ball.capture_findings``).
    """

    reprojection_px: float = 0.5
    coverage: float = 0.6
    focal_std_rel: float = 0.005
    ball_edge_px: float = 0.5
    ball_views_px: float = 0.5
    rotation_uncertainty_deg: float = 0.3
    allow_jpeg_ball: bool = False


@dataclass
class StepResult:
    """One step's result: its status, a one-line message, its metrics and what to do next."""

    name: str
    status: str                 # "pass", "fail", "error", "skipped"
    message: str = ""
    metrics: dict = field(default_factory=dict)
    guidance: list[str] = field(default_factory=list)
    seconds: float | None = None  # how long the step took (set by run_calibration)

    def to_dict(self) -> dict:
        return {"status": self.status, "message": self.message, "metrics": self.metrics, "guidance": self.guidance,
                "seconds": self.seconds}


@dataclass
class Outcome:
    """A calibration run: the records of ``calibration.json``, the ``report.json`` and the steps' results."""

    calibration: dict
    report: dict
    steps: list[StepResult]

    @property
    def ok(self) -> bool:
        return all(s.status in ("pass", "skipped") for s in self.steps)


Progress = Callable[[str], None]


class _Detections:
    """ChArUco detections of a set's views, each detected once (the shared views serve three steps)."""

    def __init__(self, cset: CalibrationSet):
        self.cset, self.detector, self.cache = cset, None, {}

    def __call__(self, rel: str) -> intrinsics.Detection:
        if rel not in self.cache:
            self.detector = self.detector or make_charuco_detector(self.cset.board)
            self.cache[rel] = intrinsics.detect_charuco(self.cset.image(rel), self.cset.board, rel, self.detector)
        return self.cache[rel]


def run_calibration(cset: CalibrationSet, thresholds: Thresholds = Thresholds(), progress: Progress | None = None,
                    steps: tuple[str, ...] = STEPS, use_shared: bool = True, fix_k3: bool = False) -> Outcome:
    """Run the steps on a calibration set; a failing step never stops the others that do not need it."""
    say = progress or (lambda s: None)
    detect = _Detections(cset)
    results: list[StepResult] = []
    cal: dict = {"format": FORMAT, "version": 1, "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                 "board": cset.board.to_dict(), "cameras": {}}
    intr: dict = {}

    def timed(fn, *a):
        t0 = time.perf_counter()
        out = fn(*a)
        step = out[0] if isinstance(out, tuple) else out
        results.append(replace(step, seconds=time.perf_counter() - t0))
        return out

    for role in ("scene", "probe"):
        if f"{role}_intrinsics" in steps:
            _, res = timed(_intrinsics_step, cset, role, thresholds, cal, say, detect, use_shared, fix_k3)
            if res is not None:
                intr[role] = res
    # the probe-to-scene step refines both cameras with the pose (joint.py), and the response
    # linearises the ball's views, so both run before the ball is traced through the probe camera
    if "probe_to_scene" in steps:
        timed(_extrinsics_step, cset, intr, thresholds, cal, say, detect)
    if "response" in steps:
        timed(_response_step, cset, cal, say)
    if "ball" in steps:
        timed(_ball_step, cset, intr.get("probe"), thresholds, cal, say)
    results.sort(key=lambda r: STEPS.index(r.name))  # the report keeps the steps' own order

    cal["steps"] = {s.name: s.status for s in results}
    cal["complete"] = all(s.status in ("pass", "skipped") for s in results)
    report = {"format": "lightrig-calibration-report", "version": 1, "source": str(cset.root),
              "thresholds": thresholds.__dict__, "steps": {s.name: s.to_dict() for s in results}}
    report.update(_summary_metrics(results))
    if cset.truth:
        report["ground_truth"] = compare_with_truth(cal, cset.truth)
        report.update({k: v for k, v in report["ground_truth"].items() if not isinstance(v, dict)})
    return Outcome(cal, report, results)


def _intrinsics_step(cset: CalibrationSet, role: str, th: Thresholds, cal: dict, say: Progress, detect: _Detections,
                     use_shared: bool, fix_k3: bool) -> tuple[StepResult, intrinsics.IntrinsicsResult | None]:
    """Step 1 or 2: one camera's intrinsics; also the result the later steps need (None if it failed)."""
    name = f"{role}_intrinsics"
    files = list(cset.views.get(name, []))
    # the shared views are board views of this camera too: more views, better intrinsics
    extra = [p[role] for p in cset.views.get("shared", []) if isinstance(p, dict) and role in p] if use_shared else []
    files += [f for f in extra if f not in files]
    say(f"step {STEPS.index(name) + 1}: {role} camera intrinsics from {len(files)} board views"
        + (f" ({len(extra)} of them shared views)" if extra else ""))
    try:
        dets = [detect(f) for f in files]
        for d in dets:
            say(f"  {d.name}: {d.n} corners, {d.markers} markers")
        fisheye = role == "probe" and cset.probe_type == "fisheye"
        res = (intrinsics.calibrate_fisheye(dets, role) if fisheye
               else intrinsics.calibrate_pinhole(dets, role, fix_k3=fix_k3))
    except CalibrationError as exc:
        say(f"  FAIL {exc}")
        return StepResult(name, "error", str(exc), guidance=[str(exc)]), None
    cal["cameras"][role] = {"intrinsics": res.to_dict()}
    m = res.summary()
    fstd = max(res.std_fx_px / res.K[0, 0], res.std_fy_px / res.K[1, 1])
    m["focal_std_rel"] = fstd
    guide = [f"{f}: {r}" for f, r in res.rejected]
    if res.steep_views:
        say(f"  steep views (board seen more than {intrinsics.STEEP_DEG:.0f} deg off its normal): "
            + ", ".join(f"{n} {a:.0f} deg" for n, a in res.steep_views.items()))
    fails = []
    if res.rms_px > th.reprojection_px:
        fails.append(f"reprojection {res.rms_px:.3f} px > {th.reprojection_px} px")
        guide.append("refocus, avoid motion blur, and check the board is flat and its square size right")
    if res.coverage < th.coverage:
        fails.append(f"coverage {res.coverage:.0%} < {th.coverage:.0%}")
        guide.append("capture views with the board near the image corners and edges:\n"
                     + intrinsics.coverage_map_text(res.coverage_counts))
    if not fstd <= th.focal_std_rel:
        fails.append(f"focal uncertainty {fstd:.2%} > {th.focal_std_rel:.2%}")
        guide.append("add views with the board tilted 20-45 degrees in different directions")
    status = "fail" if fails else "pass"
    msg = (f"{res.model}: fx {res.K[0, 0]:.2f} fy {res.K[1, 1]:.2f} cx {res.K[0, 2]:.2f} cy {res.K[1, 2]:.2f} px, "
           f"reprojection {res.rms_px:.3f} px, coverage {res.coverage:.0%}, {len(res.used)} views"
           + (f" ({len(res.rejected)} rejected)" if res.rejected else "") + ("; " + "; ".join(fails) if fails else ""))
    say(f"  {status.upper()} {msg}")
    return StepResult(name, status, msg, m, guide), res


def _model_of(res) -> tuple[str, np.ndarray, np.ndarray]:
    return res.model, res.K, res.dist


def _summary_metrics(results: list[StepResult]) -> dict:
    rp = [s.metrics["reprojection_px"] for s in results if s.name.endswith("_intrinsics") and s.metrics]
    return {"reprojection_px": max(rp) if rp else None}


def _ball_step(cset, probe_res, th: Thresholds, cal: dict, say) -> StepResult:
    files = cset.views.get("ball", [])
    if cset.probe_type == "fisheye":
        if "probe" in cal["cameras"]:
            intr = cal["cameras"]["probe"]["intrinsics"]
            cal["probe"] = fisheye_probe(intr, image_circle_fov(cset, intr)).to_json()
        return StepResult("ball", "skipped", "fisheye probe: no ball to locate")
    say(f"step 3: mirror ball from {len(files)} views (marker id {cset.board.ball_marker.id})")
    if probe_res is None:
        return StepResult("ball", "error", "needs the probe camera's intrinsics (step 2 failed)",
                          guidance=["fix step 2 first: the ball is traced through the probe camera's calibration"])
    if not files:
        return StepResult("ball", "error", "no ball views", guidance=[
            "capture the mirror ball with its marker beside it, both in full view of the probe camera"])
    found, errors = [], []
    # the ball's rim is fitted in linear light: through the response step's curve, or sRGB's
    response = cal["cameras"].get("probe", {}).get("response")
    inverse = None
    if response is not None:
        from processing.hdr.response import inverse_table

        inverse = inverse_table(response, 8)
    say(f"  codes to linear light through {'the calibrated response' if response is not None else 'the sRGB curve'}")
    for f in files:
        try:
            r = ball.locate_ball(cset.image(f), cset.board, probe_res.K, probe_res.dist, probe_res.model, f,
                                 inverse=inverse)
            found.append(r)
            say(f"  {f}: centre ({r.center_px[0]:.2f}, {r.center_px[1]:.2f}) px, radius {r.radius_px:.2f} px, "
                f"distance {r.distance:.2f} radii, edge RMS {r.edge_rms_px:.3f} px, marker predicted it "
                f"{r.prediction_error_px:.2f} px away")
        except CalibrationError as exc:
            errors.append(str(exc))
            say(f"  {exc}")
    if not found:
        return StepResult("ball", "error", errors[0] if errors else "ball not found", guidance=errors)
    # a view its own self-check finds suspect is set aside while two or more views pass it (as a board
    # view whose corners do not fit is); with fewer, the step fails on the findings below
    own = {r.name: ball.self_check([r], allow_jpeg=th.allow_jpeg_ball) for r in found}
    passing = [r for r in found if not own[r.name]]
    aside = [r for r in found if own[r.name]] if len(passing) >= 2 else []
    if aside:
        found = passing
        for r in aside:
            say(f"  {r.name}: set aside: {own[r.name][0]}")
    fitted, facts = ball.combine(found, probe_res.K, probe_res.dist, probe_res.model, cset.board.ball_marker.ball_radius_m)
    cal["probe"] = {**fitted.to_json(), **facts}
    # the camera that sees the ball, for readers of a one-camera calibration (rig.capture)
    cal["intrinsics"] = cal["cameras"]["probe"]["intrinsics"]
    edge = max(r.edge_rms_px for r in found)
    spread = facts["center_spread_px"]
    m = {"views_used": len(found), "edge_rms_px": edge, "center_spread_px": spread,
         "marker_prediction_error_px": [r.prediction_error_px for r in found],
         "marker_reprojection_px": [r.marker_reprojection_px for r in found], "center_px": list(fitted.center_px),
         "radius_px": fitted.radius_px, "distance": fitted.distance}
    m["views_set_aside"] = {r.name: own[r.name] for r in aside}
    offset = ball.measured_offset(found)
    configured = np.asarray(cset.board.ball_marker.ball_offset_m, float)
    if offset is not None:
        m["ball_offset_measured_m"], m["ball_offset_spread_m"] = offset[0].tolist(), offset[1]
    guide = errors + [w for r in found for w in r.warnings] + [
        f"{r.name} was left out of the ball's fit: {own[r.name][0]}" for r in aside]
    fails = []
    if edge > th.ball_edge_px:
        fails.append(f"edge RMS {edge:.3f} px > {th.ball_edge_px} px")
        guide.append("give the ball a plain backdrop that contrasts with its reflection, and focus on its rim")
    if spread > th.ball_views_px:
        fails.append(f"views disagree by {spread:.2f} px")
        guide.append("the ball or the camera moved between views: fix both and capture again")
    if offset is not None and np.linalg.norm(offset[0] - configured) > max(OFFSET_TOL_M, 3.0 * offset[1]):
        x, y, z = offset[0]
        guide.append(f"the views place the ball at ({x:.4f}, {y:.4f}, {z:.4f}) m in the marker's frame, "
                     f"{1000 * np.linalg.norm(offset[0] - configured):.0f} mm from ball_offset_m "
                     f"({', '.join(f'{v:g}' for v in configured)}): if neither was moved, set ball_offset_m to that")
    bias = ball.self_check(found, allow_jpeg=th.allow_jpeg_ball)
    m["self_check"] = bias
    m["radius_vs_marker_rel"] = [r.radius_px / r.predicted_radius_px - 1.0 for r in found]
    m["sector_bias_px"] = [r.sector_bias_px for r in found]
    m["reflectivity"] = [r.reflectivity for r in found]
    m["reflectivity_spread"] = [r.reflectivity_spread for r in found]
    m["blur_px"] = [r.blur_px for r in found]
    m["center_sigma_px"] = [r.center_sigma_px for r in found]
    m["jpeg_ratio"] = [r.jpeg_ratio for r in found]
    # findings about the capture (a soft view, JPEG's pixels) say what to do themselves
    self_told = sum(len(ball.capture_findings(r, th.allow_jpeg_ball)) for r in found)
    lossy = [r.name for r in found if r.went_through_jpeg]
    if th.allow_jpeg_ball and lossy:
        guide.append(f"{len(lossy)} ball view{'s' if len(lossy) > 1 else ''} went through JPEG, allowed by "
                     f"--allow-jpeg: on simulated views through JPEG at quality 90, 18 of 50 were off the targets "
                     f"(radius up to 0.33 px) and 7 of those passed every other check")
    if bias:
        fails.append(f"the outline looks biased ({len(bias)} finding{'s' if len(bias) > 1 else ''})")
        guide += bias
    if len(bias) > self_told:
        guide.append("move the ball (or tilt the camera) so that the horizon's reflection lies well inside the rim, "
                     "not within a few pixels of it; light the background behind the ball evenly; keep bright lights "
                     "from grazing its rim; add views from other positions")
    status = "fail" if fails else "pass"
    msg = (f"centre ({fitted.center_px[0]:.2f}, {fitted.center_px[1]:.2f}) px, radius {fitted.radius_px:.2f} px, "
           f"distance {fitted.distance:.2f} ball radii" + ("; " + "; ".join(fails) if fails else ""))
    say(f"  {status.upper()} {msg}")
    return StepResult("ball", status, msg, m, guide)


def fisheye_probe(intr: dict, fov_deg: float | None = None) -> OpenCVFisheye:
    """The fisheye probe from cv2.fisheye intrinsics: the ``opencv_fisheye`` model (Kannala-Brandt,
    K and D = k1..k4), which the unwrap evaluates exactly, also past 180 deg. ``fov_deg``: the image
    circle's (``image_circle_fov``); None takes the widest angle the sensor reaches."""
    k = Intrinsics.from_json(intr)
    lens = OpenCVFisheye(k.fx, k.fy, k.cx, k.cy, 0.0, tuple((list(k.distortion) + [0.0] * 4)[:4]), 360.0)
    if fov_deg is None:
        # the widest angle the sensor reaches: the farthest image corner from the centre, through r = f theta
        # (a circular fisheye's image circle is smaller than the sensor: the caller may know better)
        far = max(math.hypot(x - k.cx, y - k.cy) for x in (0, k.width - 1) for y in (0, k.height - 1))
        fov_deg = min(360.0, 2.0 * math.degrees(far / lens.focal))
    return replace(lens, fov_deg=float(fov_deg))


def image_circle_fov(cset, intr: dict, dark: float = 4.0) -> float | None:
    """A circular fisheye's field of view from its image circle: the farthest pixel from the centre
    that is lit in any probe view, turned into an angle by r = f theta. None if the circle fills
    the sensor (then the sensor's corners bound the view)."""
    files = list(cset.views.get("probe_intrinsics", []))[:6]
    if not files:
        return None
    lit = None
    for f in files:
        g = np.asarray(cset.image(f), float)
        g = g.mean(axis=2) if g.ndim == 3 else g
        lit = g > dark if lit is None else lit | (g > dark)
    h, w = lit.shape
    yy, xx = np.mgrid[0:h, 0:w]
    r = np.hypot(xx - intr["cx"], yy - intr["cy"])
    rmax = float(r[lit].max()) if lit.any() else 0.0
    corner = float(r.max())
    if rmax >= corner - 2.0:
        return None
    f = math.sqrt(intr["fx"] * intr["fy"])
    return min(360.0, 2.0 * math.degrees(rmax / f))


def _extrinsics_step(cset, intr: dict, th: Thresholds, cal: dict, say, detect) -> StepResult:
    pairs = cset.views.get("shared", [])
    say(f"step 4: probe-to-scene rotation from {len(pairs)} shared views")
    missing = [r for r in ("scene", "probe") if r not in intr]
    if missing:
        return StepResult("probe_to_scene", "error", f"needs the {' and '.join(missing)} camera intrinsics",
                          guidance=["fix the intrinsics steps first"])
    try:
        dets = []
        for p in pairs:
            if not isinstance(p, dict) or "scene" not in p or "probe" not in p:
                raise CalibrationError("each shared view needs a 'scene' and a 'probe' image")
            dets.append((p["scene"], detect(p["scene"]), detect(p["probe"])))
        res = extrinsics.probe_to_scene(dets, _model_of(intr["scene"]), _model_of(intr["probe"]))
    except CalibrationError as exc:
        say(f"  FAIL {exc}")
        return StepResult("probe_to_scene", "error", str(exc), guidance=[str(exc)])
    m = res.summary()
    _refine_jointly(cset, intr, res, cal, m, say, detect)
    cal["probe_to_scene"] = res.probe_to_scene.tolist()
    cal["probe_position_in_scene_m"] = res.probe_position_m.tolist()
    guide = [f"{f}: {r}" for f, r in res.rejected] + res.warnings
    fails = []
    # the joint fit's own standard error when it was taken (it uses every corner at once, where the
    # per-view spread measures how well each view alone pins the rotation), else the spread's
    sigma = (m.get("joint_refinement") or {}).get("rotation_sigma_deg")
    from_joint = sigma is not None and math.isfinite(sigma)
    sem = sigma if from_joint else res.spread_deg / math.sqrt(max(1, len(res.used)))
    m["rotation_uncertainty_deg"] = sem
    m["rotation_uncertainty_from"] = "joint fit" if from_joint else "spread of the views"
    if not sem <= th.rotation_uncertainty_deg:
        fails.append(f"uncertainty {sem:.2f} deg > {th.rotation_uncertainty_deg} deg")
        guide.append("capture more shared views, with the board large in both images")
    status = "fail" if fails else "pass"
    ang = math.degrees(math.acos(np.clip((np.trace(res.probe_to_scene) - 1) / 2, -1, 1)))
    msg = (f"{len(res.used)} views, probe turned {ang:.2f} deg from the scene camera, spread "
           f"{res.spread_deg:.3f} deg, uncertainty {sem:.3f} deg ({m['rotation_uncertainty_from']})"
           + ("; " + "; ".join(fails) if fails else ""))
    say(f"  {status.upper()} {msg}")
    return StepResult("probe_to_scene", status, msg, m, guide)


def _refine_jointly(cset, intr: dict, res, cal: dict, m: dict, say, detect) -> None:
    """Both cameras' intrinsics and the probe-to-scene pose refined together from every board view
    (``rig.calibration.joint``); ``intr``, ``res`` and the calibration's camera records take the
    result, which ``m`` (the step's metrics) describes. Kept separate if the joint fit is worse."""
    import cv2

    from rig.calibration import joint

    def corners(r, f):  # a pinhole's corners as its calibration chose them (intrinsics.chosen_corners)
        d = detect(f)
        if intr[r].model == "pinhole" and d.first_points is not None:
            d = intrinsics.chosen_corners(d, intr[r].K, intr[r].dist)
        return d

    own = {r: [corners(r, f) for f in intr[r].used if f not in {p[r] for p in cset.views.get("shared", [])}]
           for r in ("scene", "probe")}
    pairs = [(corners("scene", p["scene"]), corners("probe", p["probe"])) for p in cset.views.get("shared", [])
             if p["scene"] in res.used]
    try:
        j = joint.refine(own["scene"], own["probe"], pairs, intr["scene"].K, intr["scene"].dist, intr["probe"].K,
                         intr["probe"].dist, res.probe_to_scene, res.probe_position_m,
                         models=(intr["scene"].model, intr["probe"].model),
                         sigma_px=(intr["scene"].rms_px, intr["probe"].rms_px))
    except (CalibrationError, ValueError, np.linalg.LinAlgError, cv2.error) as exc:
        # a view the joint fit cannot start from (a board pose that does not solve): the separate
        # calibrations stand, and the step goes on with them
        res.warnings.append(f"the joint refinement could not run ({exc}): kept the cameras apart")
        return
    worst = max(intr["scene"].rms_px, intr["probe"].rms_px)
    if not j.rms_after_px <= 1.5 * worst:
        res.warnings.append(f"the joint refinement fitted worse ({j.rms_after_px:.3f} px) than the cameras alone: "
                            f"kept them apart")
        return
    moved = {}
    for r, K, d in (("scene", j.K_scene, j.dist_scene), ("probe", j.K_probe, j.dist_probe)):
        moved[r] = {k: float(v) for k, v in zip(("fx", "fy", "cx", "cy"), (K[0, 0] - intr[r].K[0, 0], K[1, 1] - intr[r].K[1, 1],
                                                                       K[0, 2] - intr[r].K[0, 2], K[1, 2] - intr[r].K[1, 2]))}
        intr[r].K, intr[r].dist = K, d
        cal["cameras"][r] = {"intrinsics": intr[r].to_dict()}
    turn = extrinsics.angle_deg(j.probe_to_scene, res.probe_to_scene)
    res.probe_to_scene, res.probe_position_m = j.probe_to_scene, j.probe_position_m
    m["joint_refinement"] = {"reprojection_px": j.rms_after_px, "intrinsics_change_px": moved, "rotation_change_deg": turn,
                             "rotation_sigma_deg": j.rotation_sigma_deg if math.isfinite(j.rotation_sigma_deg) else None}
    say(f"  both cameras and the pose refined together: reprojection {j.rms_after_px:.3f} px, principal points moved "
        + ", ".join(f"{r} ({v['cx']:+.2f}, {v['cy']:+.2f}) px" for r, v in moved.items()) + f", rotation {turn:.3f} deg")


def _response_step(cset, cal: dict, say) -> StepResult:
    frames = cset.views.get("response", [])
    say(f"step 5: probe response curve from a bracket of {len(frames)} frames")
    if not frames:
        return StepResult("response", "skipped", "no bracket given",
                          guidance=["capture 5-9 frames of a still scene, 1 stop apart, to calibrate the response"])
    try:
        from processing.hdr import debevec1997
    except ImportError:
        return StepResult("response", "skipped", "the HDR calibrator (processing.hdr.debevec1997) is not installed")
    try:
        images, exps, gains = [], [], []
        for fr in frames:
            e = fr.get("exposure_us") if isinstance(fr, dict) else None
            if isinstance(e, bool) or not isinstance(e, int) or e <= 0:
                raise CalibrationError(f"{fr}: each bracket frame needs an integer exposure_us > 0")
            images.append(cset.image(fr["file"]))
            exps.append(e * 1e-6)
            gains.append(float(fr.get("gain", 1.0)))
        resp = debevec1997.calibrate(images, exps, gains)
    except LightrigError as exc:
        say(f"  FAIL {exc}")
        return StepResult("response", "error", str(exc), guidance=[str(exc)])
    cal["cameras"].setdefault("probe", {})["response"] = resp
    m = {"frames_used": resp.get("frames_used"), "residual_rms": resp.get("residual_rms")}
    msg = f"{len(frames)} frames, residual {resp.get('residual_rms')}"
    say(f"  PASS {msg}")
    return StepResult("response", "pass", msg, m, list(resp.get("warnings", [])))
