"""The interactive calibration wizard: guides the operator through each step at the cameras.

Each step shows its instructions, then captures views on Enter (u undoes the last, n moves on, s
skips the step, q abandons the wizard) with live feedback after each capture: corners found,
coverage, a running calibration. The captured views become a calibration set, calibrated by
``rig.calibration.steps.run_calibration`` and written with the results (``out/views/``); whatever
goes wrong, what the operator captured is kept under a visible name.
"""
from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from processing.formats import image_files, jsonio
from processing.formats.atomic import temp_dir_beside
from rig.calibration import ball, intrinsics
from rig.calibration.board import BoardSpec, CalibrationError
from rig.calibration.calibration_set import SET_FORMAT, STEPS, load_set
from rig.calibration.records import check_output, write_outcome
from rig.calibration.steps import Outcome, Progress, Thresholds, run_calibration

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

NO_BOARD = "no-board-"  # the name prefix of a captured frame in which no board was found (not a view)
PROMPT = "[Enter] capture  u undo  n next step  s skip  q quit > "
DEFAULT_THRESHOLDS = Thresholds()


def _live_feedback(step: str, rel: list[str], vdir: Path, spec: BoardSpec, probe_type: str, state: dict,
                   say: Progress) -> bool:
    """What the operator sees after each capture: corners found, coverage, a running calibration.
    Returns whether the view is worth keeping (False: a board step's view in which no board was found)."""
    if step.endswith("_intrinsics"):
        role = step.split("_")[0]
        d = intrinsics.detect_charuco(image_files.read_ldr_image(vdir / rel[0]), spec, rel[0])
        if d.n == 0:
            say(f"  board not found ({d.markers} markers), view not kept: move it closer, light it evenly, "
                f"avoid glare")
            return False
        state.setdefault(step, []).append(d)
        if d.n < intrinsics.MIN_CORNERS:
            say(f"  only {d.n} corners: show more of the board")
        else:
            say(f"  {d.n} corners")
        good = [x for x in state[step] if x.n >= intrinsics.MIN_CORNERS]
        if good:
            cov, counts = intrinsics.coverage(good, good[0].size)
            say(f"  coverage {cov:.0%} ({len(good)} usable views):\n" + intrinsics.coverage_map_text(counts))
        if len(good) >= intrinsics.MIN_VIEWS:
            try:
                fish = role == "probe" and probe_type == "fisheye"
                res = intrinsics.calibrate_fisheye(good, role) if fish else intrinsics.calibrate_pinhole(good, role)
                state[f"{role}_result"] = res
                ok = res.rms_px <= Thresholds().reprojection_px and cov >= Thresholds().coverage
                say(f"  reprojection {res.rms_px:.3f} px, fx {res.K[0, 0]:.1f} px -> {'PASS' if ok else 'not yet'}")
            except CalibrationError as exc:
                say(f"  {exc}")
    elif step == "ball":
        res = state.get("probe_result")
        if res is None:
            say("  (the probe camera is not calibrated yet: the ball is checked at the end)")
            return True
        try:
            r = ball.locate_ball(image_files.read_ldr_image(vdir / rel[0]), spec, res.K, res.dist, res.model, rel[0])
            say(f"  ball at ({r.center_px[0]:.2f}, {r.center_px[1]:.2f}) px, radius {r.radius_px:.2f} px, "
                f"edge RMS {r.edge_rms_px:.3f} px")
            # what the operator can mend before the next capture
            for line in ball.capture_findings(r, state.get("allow_jpeg_ball", False)):
                say(f"  {line}")
        except CalibrationError as exc:
            say(f"  {exc}")
    elif step == "probe_to_scene":
        ds = intrinsics.detect_charuco(image_files.read_ldr_image(vdir / rel[0]), spec, rel[0])
        dp = intrinsics.detect_charuco(image_files.read_ldr_image(vdir / rel[1]), spec, rel[1])
        common = len(np.intersect1d(ds.ids, dp.ids))
        if common == 0:
            say(f"  scene {ds.n} corners, probe {dp.n} corners, none seen by both: pair not kept; hold the board "
                f"where both cameras see it")
            return False
        say(f"  scene {ds.n} corners, probe {dp.n} corners, {common} seen by both"
            + ("" if common >= 8 else ": hold the board where both cameras see it"))
    return True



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



@dataclass
class _Session:
    """What the wizard has captured so far: the views on disk, their lists and the running results."""

    vdir: Path
    spec: BoardSpec
    cameras: dict
    probe_type: str
    say: Progress
    views: dict = field(default_factory=lambda: {"scene_intrinsics": [], "probe_intrinsics": [], "ball": [],
                                                 "shared": [], "response": []})
    state: dict = field(default_factory=dict)

    def run_step(self, step: str, input_fn: Callable[[str], str]) -> None:
        """Capture the views of one step until the operator moves on."""
        key = "shared" if step == "probe_to_scene" else step
        while True:
            cmd = input_fn(PROMPT).strip().lower()
            if cmd == "q":
                raise CalibrationError("calibration abandoned: nothing was written")
            if cmd in ("n", "s"):
                if cmd == "s":
                    self.views[key] = []
                return
            if cmd == "u":
                self.undo(step, key)
            elif cmd:
                self.say("  type Enter, u, n, s or q")
            elif step == "response":
                self.capture_bracket()
            else:
                self.capture(step, key)

    def undo(self, step: str, key: str) -> None:
        if self.views[key]:
            self.views[key].pop()
            if step.endswith("_intrinsics") and self.state.get(step):
                self.state[step].pop()
            self.say(f"  removed the last view ({len(self.views[key])} left)")

    def capture(self, step: str, key: str) -> None:
        """One board view (a pair for ``probe_to_scene``), written and given feedback."""
        k = len(self.views[key])
        (self.vdir / key).mkdir(exist_ok=True)
        if step == "probe_to_scene":
            rel = [f"shared/scene_{k:03d}.png", f"shared/probe_{k:03d}.png"]
            frames = [_grab(self.cameras["scene"]), _grab(self.cameras["probe"])]
            self.views["shared"].append({"scene": rel[0], "probe": rel[1]})
        else:
            role = "scene" if step == "scene_intrinsics" else "probe"
            rel = [f"{key}/{k:03d}.png"]
            frames = [_grab(self.cameras[role])]
            self.views[key].append(rel[0])
        for r, fr in zip(rel, frames):
            image_files.write_png(self.vdir / r, _codes(fr.image))
        if not _live_feedback(step, rel, self.vdir, self.spec, self.probe_type, self.state, self.say):
            # a frame without the board is no view: not listed in the set, and kept on disk only under a
            # name that says so (what the operator captured is never thrown away)
            self.views[key].pop()
            n = len(list((self.vdir / key).glob(f"{NO_BOARD}*")))
            for r in rel:
                side = f"-{Path(r).stem.split('_')[0]}" if step == "probe_to_scene" else ""
                (self.vdir / r).rename(self.vdir / key / f"{NO_BOARD}{n // len(rel):03d}{side}.png")

    def capture_bracket(self) -> None:
        """A 7-frame bracket of the probe camera, one stop apart around its current exposure."""
        k = len(self.views["response"])
        (self.vdir / "response").mkdir(exist_ok=True)
        cam = self.cameras["probe"]
        base = _grab(cam).meta.exposure_us
        for j in range(7):
            e = cam_round(cam, max(1, int(round(base * 2.0 ** (j - 3)))))
            fr = _grab(cam, e)
            rel = f"response/{k:03d}_{j}_{fr.meta.exposure_us}us.png"
            image_files.write_png(self.vdir / rel, _codes(fr.image))
            self.views["response"].append({"file": rel, "exposure_us": int(fr.meta.exposure_us),
                                           "gain": float(fr.meta.gain)})
        self.say(f"  bracket of 7 frames around {base} us")

    def write_set(self) -> None:
        """``calibration_set.json`` listing the views captured so far (and so not the frames set aside)."""
        jsonio.write_json(self.vdir / "calibration_set.json",
                          {"format": SET_FORMAT, "version": 1, "source": {"backend": "wizard"},
                           "board": self.spec.to_dict(), "probe_type": self.probe_type, "views": self.views})

    def keep_views(self, out: Path) -> None:
        """What the operator captured is kept, under a visible name, whatever went wrong."""
        if not self.vdir.exists():
            return
        if any(self.views.values()) or any(p.is_file() for p in self.vdir.rglob("*")):
            self.write_set()
            keep = out.with_name(f"{out.name}-views-{time.strftime('%Y%m%d-%H%M%S')}")
            self.vdir.rename(keep)
            self.say(f"captured views kept in {keep} (rerun with: lightrig calibrate --non-interactive {keep} --out CAL)")
        else:
            shutil.rmtree(self.vdir, ignore_errors=True)


def interactive(out: str | Path, spec: BoardSpec, cameras: dict, probe_type: str = "mirror_ball",
                thresholds: Thresholds = DEFAULT_THRESHOLDS, input_fn: Callable[[str], str] = input,
                say: Progress = print, overwrite: bool = False) -> Outcome:
    """The guided wizard: captures each step's views from ``cameras`` ({"scene": cam, "probe": cam},
    opened), with live feedback, then runs the calibration and writes ``out`` (with the captured
    views kept in ``out/views/``). Typing q abandons it and writes nothing."""
    out = check_output(out, overwrite)
    # not atomic_dir: on failure the views are kept, not removed (``keep_views``)
    session = _Session(temp_dir_beside(out.with_name(out.name + "-views")), spec, cameras, probe_type, say)
    session.state["allow_jpeg_ball"] = thresholds.allow_jpeg_ball
    try:
        for step in STEPS:
            if step == "ball" and probe_type == "fisheye":
                continue
            say(f"\n== step {STEPS.index(step) + 1}: {step.replace('_', ' ')} ==\n{INSTRUCTIONS[step]}")
            try:
                session.run_step(step, input_fn)
            except EOFError:  # Ctrl-D, or standard input closed: an abandon, not a crash
                raise CalibrationError("standard input closed: calibration abandoned, no calibration written "
                                       "(the wizard prompts at a terminal; to calibrate from saved views: "
                                       "lightrig calibrate --non-interactive DIR --out CAL)") from None
        session.write_set()
        outcome = run_calibration(load_set(session.vdir, spec), thresholds, say)
        write_outcome(outcome, out, overwrite=overwrite, views_from=session.vdir)
        return outcome
    finally:
        session.keep_views(out)
