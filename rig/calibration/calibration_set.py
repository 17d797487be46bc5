"""The calibration set: the views the wizard's steps calibrate from.

A calibration set is a directory with ``calibration_set.json`` listing the views of each step
(``lightrig sim calibration`` writes one with ground truth; the interactive wizard writes one from
what it captured), or, without that file, the layout ``scene_intrinsics/*.png``,
``probe_intrinsics/*.png``, ``ball/*.png``, ``shared/scene_NNN.png`` + ``shared/probe_NNN.png`` and
``response/*_<exposure>us.png``. See docs/calibration.md.
"""
from __future__ import annotations

import json
import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from processing.errors import InputError
from processing.formats import image_files
from rig.calibration.board import BoardSpec

log = logging.getLogger(__name__)

STEPS = ("scene_intrinsics", "probe_intrinsics", "ball", "probe_to_scene", "response")
SET_FORMAT = "lightrig-calibration-set"
# the keys calibration_set.json may hold at its top level (anything else is a mistake, refused)
SET_KEYS = ("board", "format", "probe_type", "source", "truth", "version", "views")
# the view lists under "views" (probe_to_scene's views are the "shared" pairs)
VIEW_KEYS = ("scene_intrinsics", "probe_intrinsics", "ball", "shared", "response")


@dataclass
class CalibrationSet:
    """A set's root, board, probe type (``mirror_ball`` or ``fisheye``), view lists per step and,
    for a simulated set, its ground truth."""

    root: Path
    board: BoardSpec
    probe_type: str
    views: dict
    truth: dict | None = None

    def image(self, rel: str) -> np.ndarray:
        """The view ``rel`` (a path relative to the root, which it may not leave)."""
        p = (self.root / rel).resolve()
        if self.root.resolve() not in p.parents:
            raise InputError(f"{rel}: a view must lie inside {self.root}")
        return image_files.read_ldr_image(p)


def load_set(root: str | Path, board: BoardSpec | None = None, overrides: dict | None = None) -> CalibrationSet:
    """Read a calibration set (see the module docstring). ``board`` replaces the set's board (a
    ``--board`` file); ``overrides`` (field -> value, None values ignored: the single board flags)
    then replace only their own fields of whichever board holds, its ball marker included."""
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
        unknown = sorted(set(d) - set(SET_KEYS))
        if "ball_marker" in unknown:
            raise InputError(f"{man}: 'ball_marker' belongs under 'board' (board.ball_marker), not at the top level")
        if unknown:
            raise InputError(f"{man}: unknown key{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} "
                             f"(known: {', '.join(SET_KEYS)})")
        if board is None and "board" in d:
            b = dict(d["board"])
            bm = b.pop("ball_marker", {})
            board = BoardSpec.from_dict({"board": b, "ball_marker": bm}, str(man))
        views = d.get("views", {})
        if not isinstance(views, dict):
            raise InputError(f"{man}: 'views' must be an object")
        odd = sorted(set(views) - set(VIEW_KEYS))
        if odd:
            raise InputError(f"{man}: unknown view list{'s' if len(odd) > 1 else ''} {', '.join(map(repr, odd))} "
                             f"under 'views' (known: {', '.join(VIEW_KEYS)})")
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
    board = (board or BoardSpec.from_toml(None)).with_overrides(**(overrides or {}))
    return CalibrationSet(root, board, probe_type, views, truth)


def _views_from_layout(root: Path) -> dict:
    def pngs(sub):
        d = root / sub
        # the wizard keeps frames in which no board was found as no-board-*.png: not views
        return sorted(str(p.relative_to(root)) for p in d.glob("*.png")
                      if not p.name.startswith("no-board-")) if d.is_dir() else []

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
