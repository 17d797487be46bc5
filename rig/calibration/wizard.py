"""The calibration wizard: five steps, live feedback for the operator, the files the rest of lightrig reads.

Steps (each reports pass or fail against ``Thresholds`` and tells the operator what to do next):

1. ``scene_intrinsics``  pinhole with distortion from ChArUco views of the scene camera;
2. ``probe_intrinsics``  pinhole (mirror-ball rig) or fisheye (fisheye probe) for the probe camera;
3. ``ball``              the mirror ball's centre, radius and distance (mirror-ball rigs only);
4. ``probe_to_scene``    the probe-to-scene rotation from boards seen by both cameras at once;
5. ``response``          the probe camera's response curve from a bracket of a still scene
                         (``processing.hdr.debevec1997.calibrate``).

The input is a calibration set: a directory with ``calibration_set.json`` listing the views of each
step (``lightrig sim calibration`` writes one with ground truth; the interactive wizard writes one
from what it captured), or, without that file, the layout ``scene_intrinsics/*.png``,
``probe_intrinsics/*.png``, ``ball/*.png``, ``shared/scene_NNN.png`` + ``shared/probe_NNN.png`` and
``response/*_<exposure>us.png``. The output directory holds ``calibration.json`` (manifest-shaped
records) and ``report.json`` (metrics, pass/fail, guidance; errors against ground truth when the set
has it). See docs/calibration.md.
"""
from __future__ import annotations

import json
import logging
import math
import re
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from processing.errors import InputError, LightrigError
from processing.formats import atomic, image_files, jsonio
from processing.probe.geometry import MirrorBall, OpenCVFisheye, probe_from_json
from processing.probe.intrinsics import Intrinsics
from rig.calibration.board import BoardSpec, CalibrationError

log = logging.getLogger(__name__)

STEPS = ("scene_intrinsics", "probe_intrinsics", "ball", "probe_to_scene", "response")
FORMAT = "lightrig-calibration"
SET_FORMAT = "lightrig-calibration-set"


@dataclass(frozen=True)
class Thresholds:
    """Pass/fail limits shown to the operator.

    reprojection_px: RMS reprojection error of an intrinsic calibration. coverage: fraction of the
    image's 8 x 6 cells holding a corner. focal_std_rel: standard deviation of the focal length
    relative to it. ball_edge_px: RMS distance of the ball's edge points from the fitted outline.
    ball_views_px: largest disagreement between the ball views' centres. rotation_uncertainty_deg:
    standard error of the averaged rotation (the views' RMS deviation over the square root of
    their number).
    """

    reprojection_px: float = 0.5
    coverage: float = 0.6
    focal_std_rel: float = 0.005
    ball_edge_px: float = 0.5
    ball_views_px: float = 0.5
    rotation_uncertainty_deg: float = 0.3


@dataclass
class CalibrationSet:
    root: Path
    board: BoardSpec
    probe_type: str
    views: dict
    truth: dict | None = None

    def image(self, rel: str) -> np.ndarray:
        p = (self.root / rel).resolve()
        if self.root.resolve() not in p.parents:
            raise InputError(f"{rel}: a view must lie inside {self.root}")
        return image_files.read_ldr_image(p)


def load_set(root: str | Path, board: BoardSpec | None = None) -> CalibrationSet:
    """Read a calibration set (see the module docstring). ``board`` overrides the set's board."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: no such calibration directory")
    man = root / "calibration_set.json"
    if man.is_file():
        try:
            d = json.loads(man.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise InputError(f"{man}: not valid JSON ({exc})") from None
        if not isinstance(d, dict) or d.get("format") != SET_FORMAT:
            raise InputError(f"{man}: not a {SET_FORMAT} file")
        if d.get("version") != 1:
            raise InputError(f"{man}: unknown version {d.get('version')!r} (this lightrig reads version 1)")
        if board is None and "board" in d:
            b = dict(d["board"])
            bm = b.pop("ball_marker", {})
            board = BoardSpec.from_dict({"board": b, "ball_marker": bm}, str(man))
        views = d.get("views", {})
        if not isinstance(views, dict):
            raise InputError(f"{man}: 'views' must be an object")
        truth = None
        if d.get("truth"):
            tp = root / d["truth"]
            if tp.is_file():
                try:
                    truth = json.loads(tp.read_text(encoding="utf-8"))
                except (OSError, ValueError):
                    log.warning("%s: unreadable ground truth, ignored", tp)
        probe_type = d.get("probe_type", "mirror_ball")
    else:
        views = _views_from_layout(root)
        truth = None
        probe_type = "fisheye" if not views["ball"] else "mirror_ball"
    if probe_type not in ("mirror_ball", "fisheye"):
        raise InputError(f"{root}: unknown probe type {probe_type!r} (mirror_ball or fisheye)")
    for k in STEPS:
        views.setdefault({"ball": "ball", "probe_to_scene": "shared"}.get(k, k), [])
    return CalibrationSet(root, board or BoardSpec.from_toml(None), probe_type, views, truth)


def _views_from_layout(root: Path) -> dict:
    def pngs(sub):
        d = root / sub
        return sorted(str(p.relative_to(root)) for p in d.glob("*.png")) if d.is_dir() else []

    views = {"scene_intrinsics": pngs("scene_intrinsics"), "probe_intrinsics": pngs("probe_intrinsics"),
             "ball": pngs("ball"), "shared": [], "response": []}
    for s in pngs("shared"):
        m = re.fullmatch(r"shared/scene_(.+)\.png", s)
        if m and (root / f"shared/probe_{m.group(1)}.png").is_file():
            views["shared"].append({"scene": s, "probe": f"shared/probe_{m.group(1)}.png"})
    for s in pngs("response"):
        m = re.search(r"_(\d+)us\.png$", s)
        if m:
            views["response"].append({"file": s, "exposure_us": int(m.group(1)), "gain": 1.0})
    if not any(views.values()):
        raise InputError(f"{root}: no calibration_set.json and none of the view folders (scene_intrinsics/, "
                         f"probe_intrinsics/, ball/, shared/, response/): see docs/calibration.md")
    return views


# ------------------------------------------------------------------------------------- the run
@dataclass
class StepResult:
    name: str
    status: str                 # "pass", "fail", "error", "skipped"
    message: str = ""
    metrics: dict = field(default_factory=dict)
    guidance: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"status": self.status, "message": self.message, "metrics": self.metrics, "guidance": self.guidance}


@dataclass
class Outcome:
    calibration: dict
    report: dict
    steps: list[StepResult]

    @property
    def ok(self) -> bool:
        return all(s.status in ("pass", "skipped") for s in self.steps)


Progress = Callable[[str], None]


def _model_of(res) -> tuple[str, np.ndarray, np.ndarray]:
    return res.model, res.K, res.dist


def run_calibration(cset: CalibrationSet, thresholds: Thresholds = Thresholds(), progress: Progress | None = None,
                    steps: tuple[str, ...] = STEPS, use_shared: bool = True, fix_k3: bool = False) -> Outcome:
    """Run the steps on a calibration set; a failing step never stops the others that do not need it."""
    from rig.calibration import intrinsics as ci

    say = progress or (lambda s: None)
    spec = cset.board
    detector = None
    results: list[StepResult] = []
    cal: dict = {"format": FORMAT, "version": 1, "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                 "board": spec.to_dict(), "cameras": {}}
    intr: dict = {}
    dets_cache: dict[str, object] = {}

    def detect(rel):
        nonlocal detector
        if rel not in dets_cache:
            from rig.calibration.board import make_charuco_detector

            detector = detector or make_charuco_detector(spec)
            dets_cache[rel] = ci.detect_charuco(cset.image(rel), spec, rel, detector)
        return dets_cache[rel]

    for role in ("scene", "probe"):
        name = f"{role}_intrinsics"
        if name not in steps:
            continue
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
            res = ci.calibrate_fisheye(dets, role) if fisheye else ci.calibrate_pinhole(dets, role, fix_k3=fix_k3)
        except CalibrationError as exc:
            results.append(StepResult(name, "error", str(exc), guidance=[str(exc)]))
            say(f"  FAIL {exc}")
            continue
        intr[role] = res
        cal["cameras"][role] = {"intrinsics": res.to_dict()}
        m = res.summary()
        fstd = max(res.std_fx_px / res.K[0, 0], res.std_fy_px / res.K[1, 1])
        m["focal_std_rel"] = fstd
        guide = [f"{f}: {r}" for f, r in res.rejected]
        fails = []
        if res.rms_px > thresholds.reprojection_px:
            fails.append(f"reprojection {res.rms_px:.3f} px > {thresholds.reprojection_px} px")
            guide.append("refocus, avoid motion blur, and check the board is flat and its square size right")
        if res.coverage < thresholds.coverage:
            fails.append(f"coverage {res.coverage:.0%} < {thresholds.coverage:.0%}")
            guide.append("capture views with the board near the image corners and edges:\n"
                         + ci.coverage_map_text(res.coverage_counts))
        if not fstd <= thresholds.focal_std_rel:
            fails.append(f"focal uncertainty {fstd:.2%} > {thresholds.focal_std_rel:.2%}")
            guide.append("add views with the board tilted 20-45 degrees in different directions")
        status = "fail" if fails else "pass"
        msg = (f"{res.model}: fx {res.K[0, 0]:.2f} fy {res.K[1, 1]:.2f} cx {res.K[0, 2]:.2f} cy {res.K[1, 2]:.2f} px, "
               f"reprojection {res.rms_px:.3f} px, coverage {res.coverage:.0%}, {len(res.used)} views"
               + (f" ({len(res.rejected)} rejected)" if res.rejected else "") + ("; " + "; ".join(fails) if fails else ""))
        results.append(StepResult(name, status, msg, m, guide))
        say(f"  {status.upper()} {msg}")

    if "ball" in steps:
        results.append(_ball_step(cset, intr.get("probe"), thresholds, cal, say))
    if "probe_to_scene" in steps:
        results.append(_extrinsics_step(cset, intr, thresholds, cal, say, detect))
    if "response" in steps:
        results.append(_response_step(cset, cal, say))

    cal["steps"] = {s.name: s.status for s in results}
    cal["complete"] = all(s.status in ("pass", "skipped") for s in results)
    report = {"format": "lightrig-calibration-report", "version": 1, "source": str(cset.root),
              "thresholds": thresholds.__dict__, "steps": {s.name: s.to_dict() for s in results}}
    report.update(_summary_metrics(results))
    if cset.truth:
        report["ground_truth"] = compare_with_truth(cal, cset.truth)
        report.update({k: v for k, v in report["ground_truth"].items() if not isinstance(v, dict)})
    return Outcome(cal, report, results)


def _summary_metrics(results: list[StepResult]) -> dict:
    rp = [s.metrics["reprojection_px"] for s in results if s.name.endswith("_intrinsics") and s.metrics]
    return {"reprojection_px": max(rp) if rp else None}


def _ball_step(cset, probe_res, th: Thresholds, cal: dict, say) -> StepResult:
    from rig.calibration import ball as calib_ball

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
    for f in files:
        try:
            r = calib_ball.locate_ball(cset.image(f), cset.board, probe_res.K, probe_res.dist, probe_res.model, f)
            found.append(r)
            say(f"  {f}: centre ({r.center_px[0]:.2f}, {r.center_px[1]:.2f}) px, radius {r.radius_px:.2f} px, "
                f"distance {r.distance:.2f} radii, edge RMS {r.edge_rms_px:.3f} px, marker predicted it "
                f"{r.prediction_error_px:.2f} px away")
        except CalibrationError as exc:
            errors.append(str(exc))
            say(f"  {exc}")
    if not found:
        return StepResult("ball", "error", errors[0] if errors else "ball not found", guidance=errors)
    ball, facts = calib_ball.combine(found, probe_res.K, probe_res.dist, probe_res.model, cset.board.ball_marker.ball_radius_m)
    cal["probe"] = {**ball.to_json(), **facts}
    # the camera that sees the ball, for readers of a one-camera calibration (rig.capture)
    cal["intrinsics"] = cal["cameras"]["probe"]["intrinsics"]
    edge = max(r.edge_rms_px for r in found)
    spread = facts["center_spread_px"]
    m = {"views_used": len(found), "edge_rms_px": edge, "center_spread_px": spread,
         "marker_prediction_error_px": [r.prediction_error_px for r in found],
         "marker_reprojection_px": [r.marker_reprojection_px for r in found], "center_px": list(ball.center_px),
         "radius_px": ball.radius_px, "distance": ball.distance}
    guide = errors + [w for r in found for w in r.warnings]
    fails = []
    if edge > th.ball_edge_px:
        fails.append(f"edge RMS {edge:.3f} px > {th.ball_edge_px} px")
        guide.append("give the ball a plain backdrop that contrasts with its reflection, and focus on its rim")
    if spread > th.ball_views_px:
        fails.append(f"views disagree by {spread:.2f} px")
        guide.append("the ball or the camera moved between views: fix both and capture again")
    pe = max(r.prediction_error_px for r in found)
    if pe > 0.25 * ball.radius_px:
        guide.append(f"the marker predicted the ball {pe:.1f} px away from its outline: re-measure ball_offset_m")
    status = "fail" if fails else "pass"
    msg = (f"centre ({ball.center_px[0]:.2f}, {ball.center_px[1]:.2f}) px, radius {ball.radius_px:.2f} px, "
           f"distance {ball.distance:.2f} ball radii" + ("; " + "; ".join(fails) if fails else ""))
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
    from rig.calibration import extrinsics as calib_extrinsics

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
        res = calib_extrinsics.probe_to_scene(dets, _model_of(intr["scene"]), _model_of(intr["probe"]))
    except CalibrationError as exc:
        say(f"  FAIL {exc}")
        return StepResult("probe_to_scene", "error", str(exc), guidance=[str(exc)])
    cal["probe_to_scene"] = res.probe_to_scene.tolist()
    cal["probe_position_in_scene_m"] = res.probe_position_m.tolist()
    m = res.summary()
    guide = [f"{f}: {r}" for f, r in res.rejected] + res.warnings
    fails = []
    sem = res.spread_deg / math.sqrt(max(1, len(res.used)))
    m["rotation_uncertainty_deg"] = sem
    if not sem <= th.rotation_uncertainty_deg:
        fails.append(f"uncertainty {sem:.2f} deg > {th.rotation_uncertainty_deg} deg")
        guide.append("capture more shared views, with the board large in both images")
    status = "fail" if fails else "pass"
    ang = math.degrees(math.acos(np.clip((np.trace(res.probe_to_scene) - 1) / 2, -1, 1)))
    msg = (f"{len(res.used)} views, probe turned {ang:.2f} deg from the scene camera, spread "
           f"{res.spread_deg:.3f} deg, uncertainty {sem:.3f} deg" + ("; " + "; ".join(fails) if fails else ""))
    say(f"  {status.upper()} {msg}")
    return StepResult("probe_to_scene", status, msg, m, guide)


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


# ------------------------------------------------------------------------------------- truth
def compare_with_truth(cal: dict, truth: dict) -> dict:
    """Errors of a calibration against a simulated set's ground truth."""
    out: dict = {}
    ferr = []
    for role in ("scene", "probe"):
        est = cal["cameras"].get(role, {}).get("intrinsics")
        tru = truth.get(role, {}).get("intrinsics")
        if est and tru:
            e = {k: abs(est[k] - tru[k]) / tru[k] for k in ("fx", "fy")}
            e["principal_point_px"] = math.hypot(est["cx"] - tru["cx"], est["cy"] - tru["cy"])
            out[f"{role}_intrinsics"] = e
            ferr += [e["fx"], e["fy"]]
    out["focal_error_rel"] = max(ferr) if ferr else None
    ball = probe_from_json(cal["probe"]) if "probe" in cal else None
    if isinstance(ball, MirrorBall) and "ball" in truth:
        c, tb = ball.center_px, truth["ball"]
        out["ball_center_error_px"] = math.hypot(c[0] - tb["center_px"][0], c[1] - tb["center_px"][1])
        out["ball"] = {"radius_error_px": ball.radius_px - tb["radius_px"],
                       "distance_error_rel": (ball.distance - tb["distance"]) / tb["distance"]}
    else:
        out["ball_center_error_px"] = None
    if "probe_to_scene" in cal and "probe_to_scene" in truth:
        from rig.calibration.extrinsics import angle_deg

        out["probe_to_scene_rotation_error_deg"] = angle_deg(np.array(cal["probe_to_scene"]), np.array(truth["probe_to_scene"]))
    else:
        out["probe_to_scene_rotation_error_deg"] = None
    resp = cal["cameras"].get("probe", {}).get("response")
    if resp and "response" in truth:
        out["response_error_rel"] = response_error(resp["inverse"], truth["response"]["inverse"])
    return out


def response_error(est, truth, lo: int = 16, hi: int = 240) -> float:
    """Largest relative error of an inverse response over codes lo..hi, after the per-channel
    scale that a bracket cannot observe (absolute level and white balance; least squares in log)."""
    from processing.hdr.response import inverse_table

    e = inverse_table({"model": "table", "inverse": est})[:, lo:hi + 1]
    t = np.asarray(truth, float)[:, lo:hi + 1]
    worst = 0.0
    for ec, tc in zip(e, t):
        ok = (ec > 0) & (tc > 0)
        if not ok.any():
            return float("inf")
        k = math.exp(float(np.mean(np.log(tc[ok]) - np.log(ec[ok]))))
        worst = max(worst, float(np.max(np.abs(ec[ok] * k / tc[ok] - 1.0))))
    return worst


# ------------------------------------------------------------------------------------- output
def write_outcome(outcome: Outcome, out: str | Path, overwrite: bool = False, views_from: Path | None = None) -> Path:
    """Write ``calibration.json`` and ``report.json`` into a new directory ``out`` (atomically).

    views_from: a captured set to keep alongside (``out/views/``), for the interactive wizard.
    """
    out = Path(out)
    if out.exists() and not overwrite:
        raise InputError(f"{out} already exists (choose another --out, or pass --overwrite)")
    if out.exists() and (out / "views").is_dir() and views_from is None:
        raise InputError(f"{out} holds captured views: it is never replaced (choose another --out)")
    if not out.parent.is_dir():
        raise InputError(f"{out.parent}: no such directory")
    tmp = atomic.temp_dir_beside(out)
    try:
        jsonio.write_json(tmp / "calibration.json", outcome.calibration)
        jsonio.write_json(tmp / "report.json", outcome.report)
        if views_from is not None:
            shutil.move(str(views_from), str(tmp / "views"))
        atomic.publish_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def load_calibration(path: str | Path) -> dict:
    """Read ``calibration.json`` (a file or the directory holding it), checking its format."""
    p = Path(path)
    if p.is_dir():
        p = p / "calibration.json"
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{p}: no such calibration file") from None
    except (OSError, ValueError) as exc:
        raise InputError(f"{p}: not valid JSON ({exc})") from None
    if not isinstance(d, dict) or d.get("format") != FORMAT or d.get("version") != 1:
        raise InputError(f"{p}: not a {FORMAT} version 1 file")
    if "probe" in d:
        try:
            probe_from_json(d["probe"])
        except InputError as exc:
            raise InputError(f"{p}: {exc}") from None
    return d


def apply_to_manifest(manifest: dict, cal: dict, scene_camera_to_world=None) -> dict:
    """A take manifest with the calibration's records filled in: ``cameras.<role>.intrinsics``,
    the probe camera's ``response``, ``probe`` and, when the scene camera's pose is known,
    ``probe_to_world`` = scene rotation @ probe_to_scene."""
    m = json.loads(json.dumps(manifest))
    for role, c in cal.get("cameras", {}).items():
        dst = m.setdefault("cameras", {}).setdefault(role, {})
        for k in ("intrinsics", "response"):
            if k in c:
                dst[k] = c[k]
    if "probe" in cal:
        m["probe"] = probe_from_json(cal["probe"]).to_json()  # the model's own keys, K and D included
    if "probe_to_scene" in cal:
        pose = scene_camera_to_world
        if pose is None:
            pose = m.get("cameras", {}).get("scene", {}).get("camera_to_world")
        if pose is not None:
            r = np.asarray(pose, float)[:3, :3]
            m["probe_to_world"] = (r @ np.asarray(cal["probe_to_scene"], float)).tolist()
    return m


# ------------------------------------------------------------------------------------- interactive
INSTRUCTIONS = {
    "scene_intrinsics": "Hold the board in front of the SCENE camera. Capture 10-20 views: near the centre, "
                        "in every corner and along the edges, tilted 20-45 degrees in different directions. "
                        "Keep the board flat, sharp and evenly lit.",
    "probe_intrinsics": "Now the PROBE camera, the same way (for a fisheye: views all round the image circle, "
                        "out to its rim).",
    "ball": "Mount the mirror ball with its marker beside it, in view of the probe camera. Capture 2-3 views "
            "without moving ball or camera (a plain backdrop behind the ball helps).",
    "probe_to_scene": "Hold the board where BOTH cameras see all of it. Capture 5-10 views at different "
                      "distances and tilts; hold still for each.",
    "response": "Point the probe camera at a still, varied scene (the ball is fine). One capture records "
                "a 7-frame bracket, one stop apart.",
}


def _live_feedback(step: str, rel: list[str], vdir: Path, spec: BoardSpec, probe_type: str, state: dict,
                   say: Progress) -> None:
    """What the operator sees after each capture: corners found, coverage, a running calibration."""
    from rig.calibration import ball as calib_ball
    from rig.calibration import intrinsics as ci

    if step.endswith("_intrinsics"):
        role = step.split("_")[0]
        d = ci.detect_charuco(image_files.read_ldr_image(vdir / rel[0]), spec, rel[0])
        state.setdefault(step, []).append(d)
        if d.n == 0:
            say(f"  board not found ({d.markers} markers): move it closer, light it evenly, avoid glare")
        elif d.n < ci.MIN_CORNERS:
            say(f"  only {d.n} corners: show more of the board")
        else:
            say(f"  {d.n} corners")
        good = [x for x in state[step] if x.n >= ci.MIN_CORNERS]
        if good:
            cov, counts = ci.coverage(good, good[0].size)
            say(f"  coverage {cov:.0%} ({len(good)} usable views):\n" + ci.coverage_map_text(counts))
        if len(good) >= ci.MIN_VIEWS:
            try:
                fish = role == "probe" and probe_type == "fisheye"
                res = ci.calibrate_fisheye(good, role) if fish else ci.calibrate_pinhole(good, role)
                state[f"{role}_result"] = res
                ok = res.rms_px <= Thresholds().reprojection_px and cov >= Thresholds().coverage
                say(f"  reprojection {res.rms_px:.3f} px, fx {res.K[0, 0]:.1f} px -> {'PASS' if ok else 'not yet'}")
            except CalibrationError as exc:
                say(f"  {exc}")
    elif step == "ball":
        res = state.get("probe_result")
        if res is None:
            say("  (the probe camera is not calibrated yet: the ball is checked at the end)")
            return
        try:
            r = calib_ball.locate_ball(image_files.read_ldr_image(vdir / rel[0]), spec, res.K, res.dist, res.model, rel[0])
            say(f"  ball at ({r.center_px[0]:.2f}, {r.center_px[1]:.2f}) px, radius {r.radius_px:.2f} px, "
                f"edge RMS {r.edge_rms_px:.3f} px")
        except CalibrationError as exc:
            say(f"  {exc}")
    elif step == "probe_to_scene":
        ds = ci.detect_charuco(image_files.read_ldr_image(vdir / rel[0]), spec, rel[0])
        dp = ci.detect_charuco(image_files.read_ldr_image(vdir / rel[1]), spec, rel[1])
        common = len(np.intersect1d(ds.ids, dp.ids))
        say(f"  scene {ds.n} corners, probe {dp.n} corners, {common} seen by both"
            + ("" if common >= 8 else ": hold the board where both cameras see it"))


def _grab(cam, exposure_us: int | None = None, tries: int = 12):
    """A frame, after the requested exposure has really taken effect (the metadata says so)."""
    if exposure_us is not None:
        cam.set_exposure(int(exposure_us), 1.0)
    for _ in range(tries):
        fr = cam.capture()
        if exposure_us is None or fr.meta.exposure_us == cam_round(cam, exposure_us):
            return fr
    raise CalibrationError(f"the camera did not apply exposure {exposure_us} us: check it is in manual mode")


def cam_round(cam, exposure_us: int) -> int:
    caps = cam.capabilities()
    step = max(1, caps.exposure_step_us)
    return int(min(caps.exposure_max_us, max(caps.exposure_min_us, round(exposure_us / step) * step)))


def _codes(img: np.ndarray) -> np.ndarray:
    a = np.asarray(img)
    if a.dtype in (np.uint8, np.uint16):
        return a
    return (np.clip(a, 0, 1) * 255 + 0.5).astype(np.uint8)


def interactive(out: str | Path, spec: BoardSpec, cameras: dict, probe_type: str = "mirror_ball",
                thresholds: Thresholds = Thresholds(), input_fn: Callable[[str], str] = input,
                say: Progress = print, overwrite: bool = False) -> Outcome:
    """The guided wizard: captures each step's views from ``cameras`` ({"scene": cam, "probe": cam},
    opened), with live feedback, then runs the calibration and writes ``out`` (with the captured
    views kept in ``out/views/``). Typing q abandons it and writes nothing."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise InputError(f"{out} already exists (choose another --out, or pass --overwrite)")
    if not out.parent.is_dir():
        raise InputError(f"{out.parent}: no such directory")
    vdir = atomic.temp_dir_beside(out.with_name(out.name + "-views"))
    views: dict = {"scene_intrinsics": [], "probe_intrinsics": [], "ball": [], "shared": [], "response": []}
    state: dict = {}
    try:
        for step in STEPS:
            if step == "ball" and probe_type == "fisheye":
                continue
            key = "shared" if step == "probe_to_scene" else step
            say(f"\n== step {STEPS.index(step) + 1}: {step.replace('_', ' ')} ==\n{INSTRUCTIONS[step]}")
            while True:
                cmd = input_fn("[Enter] capture  u undo  n next step  s skip  q quit > ").strip().lower()
                if cmd == "q":
                    raise CalibrationError("calibration abandoned: nothing was written")
                if cmd in ("n", "s"):
                    if cmd == "s":
                        views[key] = []
                    break
                if cmd == "u":
                    if views[key]:
                        views[key].pop()
                        if step.endswith("_intrinsics") and state.get(step):
                            state[step].pop()
                        say(f"  removed the last view ({len(views[key])} left)")
                    continue
                if cmd:
                    say("  type Enter, u, n, s or q")
                    continue
                k = len(views[key])
                (vdir / key).mkdir(exist_ok=True)
                if step == "response":
                    cam = cameras["probe"]
                    base = _grab(cam).meta.exposure_us
                    for j in range(7):
                        e = cam_round(cam, max(1, int(round(base * 2.0 ** (j - 3)))))
                        fr = _grab(cam, e)
                        rel = f"response/{k:03d}_{j}_{fr.meta.exposure_us}us.png"
                        image_files.write_png(vdir / rel, _codes(fr.image))
                        views["response"].append({"file": rel, "exposure_us": int(fr.meta.exposure_us),
                                                  "gain": float(fr.meta.gain)})
                    say(f"  bracket of 7 frames around {base} us")
                    continue
                if step == "probe_to_scene":
                    rel = [f"shared/scene_{k:03d}.png", f"shared/probe_{k:03d}.png"]
                    frames = [_grab(cameras["scene"]), _grab(cameras["probe"])]
                    views["shared"].append({"scene": rel[0], "probe": rel[1]})
                else:
                    role = "scene" if step == "scene_intrinsics" else "probe"
                    rel = [f"{key}/{k:03d}.png"]
                    frames = [_grab(cameras[role])]
                    views[key].append(rel[0])
                for r, fr in zip(rel, frames):
                    image_files.write_png(vdir / r, _codes(fr.image))
                _live_feedback(step, rel, vdir, spec, probe_type, state, say)
        jsonio.write_json(vdir / "calibration_set.json", {"format": SET_FORMAT, "version": 1, "source": {"backend": "wizard"},
                                                      "board": spec.to_dict(), "probe_type": probe_type, "views": views})
        outcome = run_calibration(load_set(vdir, spec), thresholds, say)
        write_outcome(outcome, out, overwrite=overwrite, views_from=vdir)
        return outcome
    finally:
        if vdir.exists():
            if any(views.values()):
                # what the operator captured is kept, under a visible name, whatever went wrong
                keep = out.with_name(f"{out.name}-views-{time.strftime('%Y%m%d-%H%M%S')}")
                vdir.rename(keep)
                say(f"captured views kept in {keep} (rerun with: lightrig calibrate --non-interactive {keep} --out CAL)")
            else:
                shutil.rmtree(vdir, ignore_errors=True)
