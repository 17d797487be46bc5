"""The calibration's records: ``calibration.json`` and ``report.json``, read back and applied to takes.

``write_outcome`` publishes a calibration's output directory whole (or not at all), under the
rule of ``check_output`` (which the command line also applies before any work);
``load_calibration`` reads ``calibration.json`` back, checking its format; ``apply_to_manifest``
fills a take manifest with its records; ``compare_with_truth`` measures a calibration against a
simulated set's ground truth. See docs/calibration.md.
"""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from processing.errors import InputError
from processing.formats import jsonio
from processing.formats.atomic import atomic_dir
from processing.probe.geometry import MirrorBall, probe_from_json

if TYPE_CHECKING:
    from rig.calibration.steps import Outcome

FORMAT = "lightrig-calibration"


# ------------------------------------------------------------------------------------- output
def check_output(out: str | Path, overwrite: bool = False) -> Path:
    """Refuse an output directory that may not be written, before any work and again when writing.

    A new directory is fine; an existing one only with ``overwrite``, and only if it is an earlier
    calibration output (it holds ``calibration.json``) without captured views: nothing else a user
    made is ever replaced.
    """
    out = Path(out)
    if not out.parent.is_dir():
        raise InputError(f"{out.parent}: no such directory (the parent of --out {out})")
    if not (out.exists() or out.is_symlink()):
        return out
    if out.is_symlink() or not out.is_dir():
        raise InputError(f"{out} exists and is not a directory: choose another --out (it is never replaced)")
    if not overwrite:
        raise InputError(f"{out} already exists (choose another --out, or pass --overwrite)")
    if (out / "views").is_dir():
        raise InputError(f"{out} holds captured views: it is never replaced (choose another --out)")
    if not (out / "calibration.json").is_file():
        raise InputError(f"{out} is not a calibration output (no calibration.json): it is never replaced, "
                         "--overwrite or not (choose another --out)")
    return out


def write_outcome(outcome: Outcome, out: str | Path, overwrite: bool = False, views_from: Path | None = None) -> Path:
    """Write ``calibration.json`` and ``report.json`` into a new directory ``out`` (atomically),
    under ``check_output``'s rule.

    views_from: a captured set to keep alongside (``out/views/``), for the interactive wizard.
    """
    out = check_output(out, overwrite)
    with atomic_dir(out, replace=overwrite) as tmp:
        jsonio.write_json(tmp / "calibration.json", outcome.calibration)
        jsonio.write_json(tmp / "report.json", outcome.report)
        if views_from is not None:
            shutil.move(str(views_from), str(tmp / "views"))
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
