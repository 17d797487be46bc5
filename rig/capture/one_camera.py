"""One-camera mode: the mirror ball stands in the scene camera's own view.

The probe bracket is the scene camera's bracket cut to a square around the calibrated ball, with
the ball geometry re-expressed in crop pixels and the intrinsics' principal point shifted by the
crop offset, so processing treats it exactly like a probe camera's frames. The ball comes from a
calibration file (``lightrig calibrate``) overlaid with the ``[one_camera]`` table's own keys.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from processing.errors import InputError
from processing.formats.take import Frame, FrameMetadata
from processing.probe.geometry import MirrorBall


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


def crop_frames(frames: list[Frame], box) -> list[Frame]:
    """The frames cut to ``box``, each recording the crop in its ``extra``."""
    x0, y0, x1, y1 = box
    out = []
    for f in frames:
        m = f.meta
        out.append(Frame(np.ascontiguousarray(f.image[y0:y1, x0:x1]),
                         FrameMetadata(m.exposure_us, m.gain, m.sequence, m.timestamp_ns,
                                       {**m.extra, "crop": [x0, y0, x1, y1]})))
    return out


def probe_records(ball: dict, box: tuple[int, int, int, int], scene_desc: dict, frames: list[Frame],
                  warnings: list[str]) -> tuple[MirrorBall, list, list[Frame], dict]:
    """The take's probe from the scene camera's bracket: (ball in crop pixels, probe_to_world,
    the cropped frames, the ``cameras`` records). A missing probe_to_world is a warning."""
    scene_cam = scene_desc["camera"]
    geometry, intr = crop_probe(ball["probe"], ball.get("intrinsics") or scene_cam.get("intrinsics"), box)
    pcam = {k: v for k, v in scene_cam.items() if k not in ("intrinsics", "camera_to_world")}
    if intr:
        pcam["intrinsics"] = intr
    rot = ball.get("probe_to_world")
    if rot is None and "camera_to_world" in scene_cam:
        rot = [row[:3] for row in scene_cam["camera_to_world"][:3]]
    if rot is None:
        rot = scene_desc.get("probe_to_world")
    if rot is None:
        warnings.append("one-camera mode: no probe_to_world known; the identity is used")
        rot = np.eye(3).tolist()
    return geometry, rot, crop_frames(frames, box), {"probe": pcam, "scene": scene_cam}
