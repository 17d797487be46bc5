"""``lightrig capture``: probe brackets and scene frame(s) from the configured rig, written as a take.

Two set-ups share one take format:

- two cameras (the default): the probe camera films the mirror ball (or is a fisheye), the scene
  camera films the scene;
- one camera (``[one_camera] enabled``): the ball stands in the scene camera's own view; the probe
  bracket is the scene camera's bracket cut to a square around the calibrated ball, with the ball
  geometry re-expressed in crop pixels and the intrinsics' principal point shifted by the crop
  offset, so processing treats it exactly like a probe camera's frames.

The bracket is either fixed (``base_exposure_us``, ``count``, ``ev_step``) or planned by metering
(``rig.capture.bracket.meter`` + ``plan_from_meter``); every frame is verified (``rig.capture.bracket``), and the
take's ``bracket`` record says whether the brightest source was clipped even in the shortest frame.
"""
from __future__ import annotations

import datetime as _dt
import json
import logging
import math
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import drivers
from processing.errors import DeviceError, InputError
from processing.formats.take import FRAME_FORMATS, Frame, FrameMetadata, frame_records, write_take
from processing.probe.geometry import MirrorBall, ProbeGeometry, probe_from_json
from rig.capture import bracket as br
from rig.capture.config import load_rig_config

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]


@dataclass
class CaptureResult:
    """What a capture wrote: the take, its bracket record and the warnings to show the user."""

    path: Path
    bracket: dict
    warnings: list[str] = field(default_factory=list)


# ---------------------------------------------------------------------------------------- cameras
def _open(stack: ExitStack, cfg: dict, role: str):
    c = cfg[role]
    opts = dict(c.get("options", {}))
    if c.get("device"):
        opts["device"] = c["device"]
    known = drivers.backend_options(c["backend"])
    if "role" in known and "role" not in opts:
        opts["role"] = role
    try:
        cam = drivers.open_camera(c["backend"], **opts)
    except TypeError as exc:  # a wrongly typed option the backend could not take
        raise DeviceError(f"[{role}] backend {c['backend']!r}: {exc}") from None
    stack.callback(cam.close)
    return cam


def probe_geometry(desc: dict, backend: str) -> ProbeGeometry:
    """The probe geometry a probe camera's backend reports (``describe()["probe"]``)."""
    if "probe" not in desc:
        raise InputError(f"[probe] backend {backend!r} does not know the probe geometry: give it as "
                         "options.probe = {type = \"mirror_ball\", center_px = [u, v], radius_px = r, distance = D}")
    try:
        return probe_from_json(desc["probe"])
    except InputError as exc:
        raise InputError(f"[probe] backend {backend!r}: {exc}") from None


# ---------------------------------------------------------------------------------------- one camera
def ball_calibration(oc: dict) -> dict:
    """The ball for one-camera mode: ``probe`` (a ``MirrorBall``), optional ``intrinsics`` and
    ``probe_to_world``, from the calibration file (if named) overlaid with the config's keys."""
    out: dict = {}
    probe: dict = {"type": "mirror_ball"}
    if oc.get("calibration"):
        p = Path(oc["calibration"])
        try:
            d = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise InputError(f"[one_camera] calibration {p}: cannot read it ({exc})") from None
        if not isinstance(d, dict):
            raise InputError(f"[one_camera] calibration {p}: not a JSON object")
        src = d.get("probe", d)
        for k in ("center_px", "radius_px", "distance", "ellipse"):
            if k in src:
                probe[k] = src[k]
        for k in ("intrinsics", "probe_to_world"):
            if k in d:
                out[k] = d[k]
    for k in ("center_px", "radius_px", "distance"):
        if k in oc:
            probe[k] = oc[k]
    if "center_px" not in probe or "radius_px" not in probe:
        raise InputError("[one_camera] the ball needs center_px and radius_px (in the config or the calibration file)")
    try:
        out["probe"] = MirrorBall.from_json(probe)
    except InputError as exc:
        raise InputError(f"[one_camera] {exc}") from None
    if "probe_to_world" in oc:
        out["probe_to_world"] = oc["probe_to_world"]
    return out


def crop_box(ball: MirrorBall, margin: float, width: int, height: int) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1), x1/y1 exclusive: a square of side ``2 radius margin`` around the ball,
    clipped to the frame; InputError when the ball itself leaves the frame."""
    try:
        ball.check_frame(width, height)
    except InputError as exc:
        raise InputError(f"[one_camera] {exc}") from None
    (u, v), half = ball.center_px, ball.radius_px * float(margin)
    x0, y0 = max(0, int(math.floor(u - half))), max(0, int(math.floor(v - half)))
    x1, y1 = min(width, int(math.ceil(u + half)) + 1), min(height, int(math.ceil(v + half)) + 1)
    return x0, y0, x1, y1


def crop_probe(ball: MirrorBall, intrinsics: dict | None, box: tuple[int, int, int, int]) -> tuple[MirrorBall, dict | None]:
    """The ball and pinhole intrinsics re-expressed in the crop's pixel coordinates."""
    x0, y0, x1, y1 = box
    k = None
    if intrinsics:
        k = dict(intrinsics)
        k["cx"], k["cy"] = float(k["cx"]) - x0, float(k["cy"]) - y0
        k["width"], k["height"] = x1 - x0, y1 - y0
    return ball.cropped(x0, y0), k


def _crop_frames(frames: list[Frame], box) -> list[Frame]:
    x0, y0, x1, y1 = box
    out = []
    for f in frames:
        m = f.meta
        out.append(Frame(np.ascontiguousarray(f.image[y0:y1, x0:x1]),
                         FrameMetadata(m.exposure_us, m.gain, m.sequence, m.timestamp_ns,
                                       {**m.extra, "crop": [x0, y0, x1, y1]})))
    return out


# ---------------------------------------------------------------------------------------- planning
def make_plan(cfg: dict, camera, inverse: np.ndarray, roi: np.ndarray | None,
              progress: Progress | None = None) -> tuple[br.BracketPlan, dict]:
    """The bracket plan of the configuration: fixed, or metered on ``roi`` and planned."""
    b, g = cfg["bracket"], cfg["gain"]
    caps = camera.capabilities()
    if b["mode"] == "fixed":
        plan = br.BracketPlan.geometric(b["base_exposure_us"], b["count"], b["ev_step"], g["value"])
        return plan, {"mode": "fixed", "ev_step": b["ev_step"]}
    if progress:
        progress("metering", 0, 1)
    m = br.meter(camera, inverse, roi, start_us=b["meter_start_us"] or None,
                 gain=g["value"] if g["policy"] == "fixed" else float(caps.gain_min),
                 shadow_percentile=b["shadow_percentile"], ignore_brightest=b["ignore_brightest_pixels"])
    if progress:
        progress("metering", 1, 1)
    return br.plan_from_meter(m, caps, b["ev_step"], b["max_count"], b["highlight_headroom"], b["shadow_target"],
                              g["policy"], g["value"], g["max"])


def _scene_frame(cfg: dict, camera, desc: dict) -> Frame:
    from processing.hdr.response import inverse_table
    from rig.capture.record import meter_scene

    se = cfg["scene_exposure"]
    gain = float(cfg["gain"]["value"]) if cfg["gain"]["policy"] == "fixed" else float(camera.capabilities().gain_min)
    if se["auto"]:
        bits = camera.capabilities().bit_depth
        inv = inverse_table(desc["camera"].get("response"), bits if bits in (8, 16) else 8)
        f = meter_scene(camera, se["exposure_us"], float(se["target"]), inv)
    else:
        f, _ = br.capture_verified(camera, se["exposure_us"], gain)
    m = f.meta
    verified = "metadata" if camera.capabilities().has_frame_metadata else "control_readback"
    return Frame(f.image, FrameMetadata(m.exposure_us, m.gain, m.sequence, m.timestamp_ns,
                                        {**m.extra, "verified": verified}))


# ---------------------------------------------------------------------------------------- capture
def capture_take(out: str | Path, config: str | Path | None = None, progress: Progress | None = None,
                 frame_format: str = "png") -> CaptureResult:
    """Capture a take from the rig configured in ``config`` (None: the packaged simulated rig).

    ``frame_format``: ``png`` (compact) or ``tiff`` (uncompressed: about 10x faster for the daemon
    to read, see docs/daemon.md).

    Returns the take's path, its ``bracket`` record and warnings (unverified frames, a source
    clipped in the shortest frame, shadows under-exposed). Nothing is written unless the whole take
    is captured; an existing ``out`` is refused.
    """
    out = Path(out)
    if frame_format not in FRAME_FORMATS:
        raise InputError(f"frame format must be one of {', '.join(FRAME_FORMATS)}, got {frame_format!r}")
    if out.exists():
        raise InputError(f"take {out} already exists; choose another --out (takes are never overwritten)")
    cfg = load_rig_config(config)
    one = bool(cfg["one_camera"]["enabled"])
    b = cfg["bracket"]
    warnings: list[str] = []
    with ExitStack() as stack:
        scene_cam = _open(stack, cfg, "scene")
        sdesc = scene_cam.describe()
        if one:
            ball = ball_calibration(cfg["one_camera"])
            probe_cam, pdesc = scene_cam, sdesc
            caps = scene_cam.capabilities()
            box = crop_box(ball["probe"], cfg["one_camera"]["crop_margin"], caps.width, caps.height)
            roi = ball["probe"].footprint(caps.height, caps.width)
        else:
            probe_cam = _open(stack, cfg, "probe")
            pdesc = probe_cam.describe()
            geometry = probe_geometry(pdesc, cfg["probe"]["backend"])
            caps = probe_cam.capabilities()
            roi = geometry.footprint(caps.height, caps.width)
        inverse, known = br.camera_inverse(probe_cam)
        plan, info = make_plan(cfg, probe_cam, inverse, roi, progress)
        step = (lambda i, n: progress("probe bracket", i, n)) if progress else None
        frames = br.capture_bracket(probe_cam, plan, step, on_fail=b["on_verify_fail"], retries=b["retries"])
        if progress:
            progress("scene frame", 0, 1)
        scene_frame = _scene_frame(cfg, scene_cam, sdesc)
        if progress:
            progress("scene frame", 1, 1)
        truth = _sim_truth(probe_cam)

    # the captured shortest frame is the evidence for clipping, whatever the plan predicted
    hl, clipped, _, _ = br.frame_stats(frames[0].image, inverse, roi, b["shadow_percentile"], b["ignore_brightest_pixels"])
    info.update({"exposures_us": [f.meta.exposure_us for f in frames], "gains": [f.meta.gain for f in frames],
                 "requested_exposures_us": list(plan.exposures_us),
                 "clipped_at_shortest": bool(info.get("clipped_at_shortest", False) or clipped),
                 "shortest_frame_peak": round(float(hl), 6), "response": "known" if known else "assumed sRGB"})
    info.setdefault("shadows_underexposed", False)
    ver = [f.meta.extra.get("verified") for f in frames]
    info["verification"] = {v: ver.count(v) for v in sorted(set(map(str, ver)))}
    if info["clipped_at_shortest"]:
        warnings.append(f"the brightest source is clipped even at the shortest exposure ({frames[0].meta.exposure_us} us): "
                        "its radiance is a lower bound (use an ND filter or a shorter exposure)")
    if info["shadows_underexposed"]:
        warnings.append("the shadows stay under-exposed at the longest exposure the camera allows")
    warnings += br.bracket_warnings(frames)
    info["warnings"] = list(warnings)

    if one:
        geometry, intr = crop_probe(ball["probe"], ball.get("intrinsics") or sdesc["camera"].get("intrinsics"), box)
        pcam = {k: v for k, v in sdesc["camera"].items() if k not in ("intrinsics", "camera_to_world")}
        if intr:
            pcam["intrinsics"] = intr
        rot = ball.get("probe_to_world")
        if rot is None and "camera_to_world" in sdesc["camera"]:
            rot = [row[:3] for row in sdesc["camera"]["camera_to_world"][:3]]
        if rot is None:
            rot = sdesc.get("probe_to_world")
        if rot is None:
            warnings.append("one-camera mode: no probe_to_world known; the identity is used")
            rot = np.eye(3).tolist()
        probe_frames = _crop_frames(frames, box)
        info["one_camera"] = {"crop": list(box), "source": "scene camera bracket"}
        cameras = {"probe": pcam, "scene": sdesc["camera"]}
    else:
        rot = pdesc.get("probe_to_world", np.eye(3).tolist())
        probe_frames = frames
        cameras = {"probe": pdesc["camera"], "scene": sdesc["camera"]}
    manifest = {
        "created": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "source": {"command": "capture", "config": cfg["_source"], "one_camera": one,
                   "probe": {"backend": pdesc["backend"], "id": pdesc.get("id"), "model": pdesc.get("model")},
                   "scene": {"backend": sdesc["backend"], "id": sdesc.get("id"), "model": sdesc.get("model")}},
        "probe": geometry.to_json(),
        "probe_to_world": rot,
        "cameras": cameras,
        "bracket": info,
    }
    records = (frame_records("probe", probe_frames, frame_format=frame_format)
               + frame_records("scene", [scene_frame], frame_format=frame_format))
    path = write_take(out, manifest, records, extras=truth)
    log.info("captured %s: %d probe frames, 1 scene frame", path, len(probe_frames))
    return CaptureResult(path, info, warnings)


def _sim_truth(camera):
    """For a simulated probe, a function writing the simulator's ground truth into the take."""
    from drivers.sim import SimCamera

    if not isinstance(camera, SimCamera):
        return None
    world, rig = camera.world, camera.rig

    def write(tmp: Path) -> None:
        from sim.ground_truth import save_ground_truth

        save_ground_truth(tmp, world, rig)

    return write


# ---------------------------------------------------------------------------------------- CLI
def cmd_capture(args) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn
    from rich.progress import Progress as RichProgress

    if Path(args.out).exists():  # before any progress output: a refusal is one line
        raise InputError(f"take {args.out} already exists; choose another --out (takes are never overwritten)")
    load_rig_config(args.config)
    console = Console(stderr=True)
    if not console.is_terminal:  # a log or a pipe gets the summary only
        res = capture_take(args.out, args.config, frame_format=args.frame_format)
    else:
        with RichProgress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), console=console,
                          transient=True) as bar:
            tasks: dict[str, int] = {}

            def progress(stage: str, i: int, n: int) -> None:
                if stage not in tasks:
                    tasks[stage] = bar.add_task(stage, total=n)
                bar.update(tasks[stage], completed=i, total=n)

            res = capture_take(args.out, args.config, progress, frame_format=args.frame_format)
    b = res.bracket
    ex = b["exposures_us"]
    print(f"wrote take {res.path}: {len(ex)} probe frames ({ex[0]}..{ex[-1]} us, {b['mode']} bracket), 1 scene frame; "
          f"verification {', '.join(f'{k} {v}' for k, v in b['verification'].items())}")
    for w in res.warnings:
        print(f"warning: {w}")
    return 0


def add_parser(subparsers, sim_subparsers=None) -> None:
    p = subparsers.add_parser("capture", help="capture probe brackets and a scene frame from the rig into a take")
    p.add_argument("--config", help="rig TOML (default: the packaged simulated rig; see docs/rig-config.md)")
    p.add_argument("--out", required=True, help="take directory to create (never overwritten)")
    p.add_argument("--frame-format", choices=FRAME_FORMATS, default="png",
                   help="png (compact, default) or tiff (uncompressed: fastest for the daemon to read)")
    p.set_defaults(func=cmd_capture)
