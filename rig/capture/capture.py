"""Capture a take from the configured rig: probe brackets and a scene frame.

Two set-ups share one take format:

- two cameras (the default): the probe camera films the mirror ball (or is a fisheye), the scene
  camera films the scene;
- one camera (``[one_camera] enabled``): the ball stands in the scene camera's own view and the
  probe bracket is the scene camera's bracket cut to a square around it (``rig.capture.one_camera``).

The bracket is either fixed (``base_exposure_us``, ``count``, ``ev_step``) or planned by metering
(``rig.capture.metering``); every frame is verified (``rig.capture.bracket``), and the take's
``bracket`` record says whether the brightest source was clipped even in the shortest frame. The
command line is ``lightrig capture`` (``rig.cli.capture``).
"""
from __future__ import annotations

import datetime as _dt
import logging
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import drivers
from processing.errors import DeviceError, InputError
from processing.formats.take import FRAME_FORMATS, Frame, FrameMetadata, frame_records, write_take
from processing.probe.geometry import ProbeGeometry, probe_from_json
from rig.capture import one_camera
from rig.capture.bracket import BracketPlan, bracket_warnings, capture_bracket, capture_verified
from rig.capture.brightness import camera_inverse
from rig.capture.config import load_rig_config
from rig.capture.metering import frame_stats, meter, plan_from_meter

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]


@dataclass
class CaptureResult:
    """What a capture wrote: the take, its bracket record and the warnings to show the user."""

    path: Path
    bracket: dict
    warnings: list[str] = field(default_factory=list)


# ---------------------------------------------------------------------------------------- cameras
def open_role(stack: ExitStack, cfg: dict, role: str):
    """Open the camera of ``role`` (``[probe]`` or ``[scene]`` of the rig config), closed by ``stack``."""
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


@dataclass
class _Cameras:
    """The opened cameras of one capture and the region the bracket is metered on."""

    scene: object
    scene_desc: dict
    probe: object  # the scene camera itself in one-camera mode
    probe_desc: dict
    roi: np.ndarray
    geometry: ProbeGeometry | None = None  # two cameras: the probe camera's
    ball: dict | None = None  # one camera: ``one_camera.ball_calibration``
    box: tuple[int, int, int, int] | None = None  # one camera: the crop around the ball


def _open_cameras(stack: ExitStack, cfg: dict) -> _Cameras:
    scene_cam = open_role(stack, cfg, "scene")
    sdesc = scene_cam.describe()
    if cfg["one_camera"]["enabled"]:
        ball = one_camera.ball_calibration(cfg["one_camera"])
        caps = scene_cam.capabilities()
        box = one_camera.crop_box(ball["probe"], cfg["one_camera"]["crop_margin"], caps.width, caps.height)
        roi = ball["probe"].footprint(caps.height, caps.width)
        return _Cameras(scene_cam, sdesc, scene_cam, sdesc, roi, ball=ball, box=box)
    probe_cam = open_role(stack, cfg, "probe")
    pdesc = probe_cam.describe()
    geometry = probe_geometry(pdesc, cfg["probe"]["backend"])
    caps = probe_cam.capabilities()
    return _Cameras(scene_cam, sdesc, probe_cam, pdesc, geometry.footprint(caps.height, caps.width), geometry=geometry)


# ---------------------------------------------------------------------------------------- planning
def make_plan(cfg: dict, camera, inverse: np.ndarray, roi: np.ndarray | None,
              progress: Progress | None = None) -> tuple[BracketPlan, dict]:
    """The bracket plan of the configuration: fixed, or metered on ``roi`` and planned."""
    b, g = cfg["bracket"], cfg["gain"]
    caps = camera.capabilities()
    if b["mode"] == "fixed":
        plan = BracketPlan.geometric(b["base_exposure_us"], b["count"], b["ev_step"], g["value"])
        return plan, {"mode": "fixed", "ev_step": b["ev_step"]}
    if progress:
        progress("metering", 0, 1)
    m = meter(camera, inverse, roi, start_us=b["meter_start_us"] or None,
              gain=g["value"] if g["policy"] == "fixed" else float(caps.gain_min),
              shadow_percentile=b["shadow_percentile"], ignore_brightest=b["ignore_brightest_pixels"])
    if progress:
        progress("metering", 1, 1)
    return plan_from_meter(m, caps, b["ev_step"], b["max_count"], b["highlight_headroom"], b["shadow_target"],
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
        f, _ = capture_verified(camera, se["exposure_us"], gain)
    m = f.meta
    verified = "metadata" if camera.capabilities().has_frame_metadata else "control_readback"
    return Frame(f.image, FrameMetadata(m.exposure_us, m.gain, m.sequence, m.timestamp_ns,
                                        {**m.extra, "verified": verified}))


# ---------------------------------------------------------------------------------------- records
def _bracket_record(info: dict, plan: BracketPlan, frames: list[Frame], inverse: np.ndarray, roi: np.ndarray,
                    b: dict, known: bool) -> list[str]:
    """Complete the take's ``bracket`` record from the captured frames; returns the warnings."""
    # the captured shortest frame is the evidence for clipping, whatever the plan predicted
    hl, clipped, _, _ = frame_stats(frames[0].image, inverse, roi, b["shadow_percentile"], b["ignore_brightest_pixels"])
    info.update({"exposures_us": [f.meta.exposure_us for f in frames], "gains": [f.meta.gain for f in frames],
                 "requested_exposures_us": list(plan.exposures_us),
                 "clipped_at_shortest": bool(info.get("clipped_at_shortest", False) or clipped),
                 "shortest_frame_peak": round(float(hl), 6), "response": "known" if known else "assumed sRGB"})
    info.setdefault("shadows_underexposed", False)
    ver = [f.meta.extra.get("verified") for f in frames]
    info["verification"] = {v: ver.count(v) for v in sorted(set(map(str, ver)))}
    warnings: list[str] = []
    if info["clipped_at_shortest"]:
        warnings.append(f"the brightest source is clipped even at the shortest exposure ({frames[0].meta.exposure_us} us): "
                        "its radiance is a lower bound (use an ND filter or a shorter exposure)")
    if info["shadows_underexposed"]:
        warnings.append("the shadows stay under-exposed at the longest exposure the camera allows")
    warnings += bracket_warnings(frames)
    info["warnings"] = list(warnings)
    return warnings


def _manifest(cfg: dict, cams: _Cameras, geometry: ProbeGeometry, rot, cameras: dict, info: dict) -> dict:
    pdesc, sdesc = cams.probe_desc, cams.scene_desc
    return {
        "created": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "source": {"command": "capture", "config": cfg["_source"], "one_camera": bool(cfg["one_camera"]["enabled"]),
                   "probe": {"backend": pdesc["backend"], "id": pdesc.get("id"), "model": pdesc.get("model")},
                   "scene": {"backend": sdesc["backend"], "id": sdesc.get("id"), "model": sdesc.get("model")}},
        "probe": geometry.to_json(),
        "probe_to_world": rot,
        "cameras": cameras,
        "bracket": info,
    }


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



# ---------------------------------------------------------------------------------------- calibration
def load_take_calibration(cfg: dict, calibration: str | Path | None) -> tuple[dict, Path] | None:
    """The calibration a capture applies: ``calibration`` (``--calibration``), else the rig config's
    ``[calibration] file``; None when neither names one. Read and checked before any camera opens."""
    from rig.calibration.records import load_calibration

    src = calibration if calibration not in (None, "") else cfg.get("calibration", {}).get("file") or None
    if src is None:
        return None
    if cfg["one_camera"]["enabled"]:
        raise InputError("--calibration is for two cameras; with [one_camera] enabled the ball comes from "
                         "[one_camera] calibration")
    p = Path(src)
    return load_calibration(p), p


# What calibration.json may record of the camera it was made with, and what describe() calls it.
_IDENTITY = (("model", "model"), ("serial", "id"), ("id", "id"))


def check_calibration_camera(cal: dict, name: Path, role: str, camera, desc: dict) -> None:
    """Refuse a calibration made for another camera than ``role``'s.

    calibration.json records each camera's image size (``intrinsics.width``/``height``) and, when
    the wizard knew them, ``model``/``serial``; the size is always compared (intrinsics in pixels
    are wrong at any other resolution) and the identity wherever both sides have one. The response
    table must also have the camera's bit depth.
    """
    entry = cal.get("cameras", {}).get(role)
    if not entry:
        return
    caps = camera.capabilities()
    intr = entry.get("intrinsics") or {}
    w, h = intr.get("width"), intr.get("height")
    if w is not None and h is not None and (int(w), int(h)) != (int(caps.width), int(caps.height)):
        raise InputError(f"{name}: made for a {role} camera of {w} x {h} pixels, but the {role} camera "
                         f"({desc.get('model')}) gives {caps.width} x {caps.height}: calibrate this camera "
                         "(lightrig calibrate) or set its resolution to match")
    for key, dkey in _IDENTITY:
        if entry.get(key) is not None and desc.get(dkey) is not None and str(entry[key]) != str(desc[dkey]):
            raise InputError(f"{name}: made for the {role} camera {key} {entry[key]!r}, but the {role} camera is "
                             f"{desc[dkey]!r}: calibrate this camera (lightrig calibrate)")
    bits = (entry.get("response") or {}).get("bits")
    if bits is not None and int(bits) != int(caps.bit_depth):
        raise InputError(f"{name}: its {role} response is for {bits}-bit frames, but the {role} camera gives "
                         f"{caps.bit_depth}-bit frames")


def _check_calibration(loaded: tuple[dict, Path], cams: _Cameras) -> None:
    cal, name = loaded
    check_calibration_camera(cal, name, "probe", cams.probe, cams.probe_desc)
    check_calibration_camera(cal, name, "scene", cams.scene, cams.scene_desc)
    if "probe" in cal:
        # the calibrated geometry, not the backend's, is what the bracket is metered on
        cams.geometry = probe_from_json(cal["probe"])
        caps = cams.probe.capabilities()
        cams.roi = cams.geometry.footprint(caps.height, caps.width)


def apply_calibration(manifest: dict, loaded: tuple[dict, Path]) -> dict:
    """The manifest with the calibration's records in (``apply_to_manifest``) and where they came from."""
    from rig.calibration.records import apply_to_manifest

    cal, name = loaded
    m = apply_to_manifest(manifest, cal)
    m["source"]["calibration"] = {"file": str(name), "created": cal.get("created"),
                                  "complete": cal.get("complete")}
    return m


# ---------------------------------------------------------------------------------------- capture
def capture_take(out: str | Path, config: str | Path | None = None, progress: Progress | None = None,
                 frame_format: str = "png", calibration: str | Path | None = None) -> CaptureResult:
    """Capture a take from the rig configured in ``config`` (None: the packaged simulated rig).

    ``frame_format``: ``png`` (compact) or ``tiff`` (uncompressed: about 10x faster for the daemon
    to read, see docs/daemon.md). ``calibration``: a ``lightrig calibrate`` output
    (``CAL/calibration.json`` or ``CAL``; default the config's ``[calibration] file``) whose
    intrinsics, probe geometry, probe-to-scene rotation and response fill the take's manifest
    (``rig.calibration.records.apply_to_manifest``); one made for another camera is refused.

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
    loaded = load_take_calibration(cfg, calibration)
    b = cfg["bracket"]
    with ExitStack() as stack:
        cams = _open_cameras(stack, cfg)
        if loaded is not None:
            _check_calibration(loaded, cams)
        inverse, known = camera_inverse(cams.probe)
        plan, info = make_plan(cfg, cams.probe, inverse, cams.roi, progress)
        step = (lambda i, n: progress("probe bracket", i, n)) if progress else None
        frames = capture_bracket(cams.probe, plan, step, on_fail=b["on_verify_fail"], retries=b["retries"])
        if progress:
            progress("scene frame", 0, 1)
        scene_frame = _scene_frame(cfg, cams.scene, cams.scene_desc)
        if progress:
            progress("scene frame", 1, 1)
        truth = _sim_truth(cams.probe)

    warnings = _bracket_record(info, plan, frames, inverse, cams.roi, b, known)
    if cams.ball is not None:
        geometry, rot, probe_frames, cameras = one_camera.probe_records(cams.ball, cams.box, cams.scene_desc, frames,
                                                                        warnings)
        info["one_camera"] = {"crop": list(cams.box), "source": "scene camera bracket"}
    else:
        geometry, rot = cams.geometry, cams.probe_desc.get("probe_to_world", np.eye(3).tolist())
        probe_frames = frames
        cameras = {"probe": cams.probe_desc["camera"], "scene": cams.scene_desc["camera"]}
    records = (frame_records("probe", probe_frames, frame_format=frame_format)
               + frame_records("scene", [scene_frame], frame_format=frame_format))
    manifest = _manifest(cfg, cams, geometry, rot, cameras, info)
    if loaded is not None:
        manifest = apply_calibration(manifest, loaded)
    path = write_take(out, manifest, records, extras=truth)
    log.info("captured %s: %d probe frames, 1 scene frame", path, len(probe_frames))
    return CaptureResult(path, info, warnings)
