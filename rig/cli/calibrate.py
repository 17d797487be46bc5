"""Commands: ``lightrig calibrate`` (the wizard), ``lightrig calibrate board`` (print the target) and
``lightrig sim calibration`` (a synthetic calibration set with ground truth)."""
from __future__ import annotations

import logging
import time
from contextlib import ExitStack
from pathlib import Path

from processing.errors import DeviceError, InputError
from rig.calibration.board import BoardSpec, CalibrationError

log = logging.getLogger(__name__)


def _board(args) -> BoardSpec:
    spec = BoardSpec.from_toml(getattr(args, "board", None))
    kw = {k: getattr(args, k, None) for k in ("squares_x", "squares_y", "square_length_m", "marker_length_m", "dictionary")}
    if any(v is not None for v in kw.values()):
        spec = BoardSpec(**{**{k: getattr(spec, k) for k in ("squares_x", "squares_y", "square_length_m",
                                                               "marker_length_m", "dictionary", "legacy_pattern")},
                            **{k: v for k, v in kw.items() if v is not None}}, ball_marker=spec.ball_marker)
    return spec


def _board_given(args) -> bool:
    return bool(getattr(args, "board", None)) or any(
        getattr(args, k, None) is not None for k in ("squares_x", "squares_y", "square_length_m", "marker_length_m",
                                                     "dictionary"))


def cmd_calibrate(args) -> int:
    from rig.calibration.calibration_set import load_set
    from rig.calibration.records import write_outcome
    from rig.calibration.steps import Thresholds, run_calibration

    th = Thresholds(**({"reprojection_px": args.max_reprojection} if args.max_reprojection else {}))
    t0 = time.perf_counter()
    if args.non_interactive:
        cset = load_set(args.non_interactive, _board(args) if _board_given(args) else None)
        outcome = run_calibration(cset, th, print)
        write_outcome(outcome, args.out, overwrite=args.overwrite)
    else:
        outcome = _interactive(args, th)
    _summary(outcome, args.out, time.perf_counter() - t0)
    if not outcome.ok:
        bad = [s for s in outcome.steps if s.status not in ("pass", "skipped")]
        raise CalibrationError(f"{len(bad)} step(s) did not pass ({', '.join(s.name for s in bad)}): "
                               f"see the guidance above and {Path(args.out) / 'report.json'}")
    return 0


def _interactive(args, th):
    from rig.calibration.interactive import interactive
    from rig.capture.capture import open_role
    from rig.capture.config import load_rig_config

    cfg = load_rig_config(args.config)
    with ExitStack() as stack:
        try:
            cams = {role: open_role(stack, cfg, role) for role in ("scene", "probe")}
        except DeviceError as exc:
            raise DeviceError(f"{exc} (to calibrate from saved views: "
                              "lightrig calibrate --non-interactive DIR --out CAL)") from None
        probe_type = args.probe or "mirror_ball"
        return interactive(args.out, _board(args), cams, probe_type, th, overwrite=args.overwrite)


def _summary(outcome, out, seconds: float) -> None:
    print(f"wrote {out}/calibration.json and report.json in {seconds:.1f} s")
    for s in outcome.steps:
        print(f"  {s.name:17s} {s.status.upper():7s} {s.message}")
        for g in s.guidance:
            print(f"      -> {g}")
    gt = outcome.report.get("ground_truth")
    if gt:
        def fmt(v, spec):
            return "n/a" if v is None else format(v, spec)

        print(f"  vs ground truth: reprojection {fmt(outcome.report.get('reprojection_px'), '.3f')} px, focal "
              f"{fmt(gt.get('focal_error_rel'), '.3%')}, ball centre {fmt(gt.get('ball_center_error_px'), '.3f')} px, "
              f"rotation {fmt(gt.get('probe_to_scene_rotation_error_deg'), '.3f')} deg")


def cmd_board(args) -> int:
    from rig.calibration.board import write_board

    spec = _board(args)
    p = write_board(spec, args.board_out, dpi=args.dpi, paper=args.paper, margin_mm=args.margin_mm,
                    what="marker" if args.marker else "board", overwrite=args.overwrite)
    w, h = spec.size_m
    if args.marker:
        print(f"wrote {p}: marker id {spec.ball_marker.id} ({spec.dictionary}), {spec.ball_marker.length_m * 1e3:.1f} mm "
              f"at {args.dpi:g} dpi")
    else:
        print(f"wrote {p}: {spec.squares_x} x {spec.squares_y} squares of {spec.square_length_m * 1e3:.1f} mm "
              f"({w * 1e3:.0f} x {h * 1e3:.0f} mm), {spec.dictionary}, at {args.dpi:g} dpi; print at 100% "
              f"(no fit-to-page) and measure a square")
    return 0


def cmd_sim_calibration(args) -> int:
    from sim.calibration_views import write_calibration_set

    if not 0.1 <= args.scale <= 2.0:
        raise InputError(f"--scale must be in [0.1, 2], got {args.scale}")
    t0 = time.perf_counter()
    counts = {}
    if args.views is not None:
        if args.views < 3:
            raise InputError("--views must be at least 3")
        counts = {"n_scene": args.views, "n_probe": args.views, "n_shared": max(3, args.views // 2)}
    p = write_calibration_set(args.out, _board(args) if _board_given(args) else None, seed=args.seed,
                              probe=args.probe, scale=args.scale, counts=counts)
    print(f"wrote calibration set {p} in {time.perf_counter() - t0:.1f} s "
          f"(calibrate it with: lightrig calibrate --non-interactive {p} --out CAL)")
    return 0


def _board_flags(p) -> None:
    p.add_argument("--board", help="board TOML ([board], [ball_marker]); default: the packaged config/board.toml")
    p.add_argument("--squares-x", type=int, help="squares across (overrides the file)")
    p.add_argument("--squares-y", type=int, help="squares down")
    p.add_argument("--square-length-m", type=float, help="square side in metres")
    p.add_argument("--marker-length-m", type=float, help="marker side in metres")
    p.add_argument("--dictionary", help="ArUco dictionary name, e.g. DICT_5X5_100")


def add_parser(subparsers, sim_subparsers=None) -> None:
    p = subparsers.add_parser("calibrate", help="calibration wizard: intrinsics, ball, probe-to-scene, response",
                              description="Guided calibration with live feedback (interactive, from the cameras in "
                                          "rig.toml), or --non-interactive on a folder of saved views.")
    p.add_argument("--non-interactive", metavar="DIR", help="calibrate from a calibration set folder")
    p.add_argument("--out", dest="out", help="output directory for calibration.json and report.json")
    p.add_argument("--config", help="rig TOML naming the cameras (interactive mode)")
    p.add_argument("--probe", choices=["mirror_ball", "fisheye"], help="probe type (interactive mode; default mirror_ball)")
    p.add_argument("--max-reprojection", type=float, help="pass threshold for the reprojection error, px (default 0.5)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier calibration output")
    _board_flags(p)
    p.set_defaults(func=_require_out(cmd_calibrate))
    sub = p.add_subparsers(dest="calibrate_command", metavar="SUBCOMMAND")
    q = sub.add_parser("board", help="write the ChArUco board (or the ball marker) at true size as PDF or PNG")
    q.add_argument("--out", dest="board_out", required=True, help="board.pdf or board.png")
    q.add_argument("--dpi", type=float, default=300.0, help="print resolution (default 300)")
    q.add_argument("--paper", default="fit", choices=["fit", "a4", "a3", "letter"], help="PDF page (default fit)")
    q.add_argument("--margin-mm", type=float, default=10.0, help="white margin round the board (default 10 mm)")
    q.add_argument("--marker", action="store_true", help="write the ball marker instead of the board")
    q.add_argument("--overwrite", action="store_true")
    _board_flags(q)
    q.set_defaults(func=cmd_board)
    if sim_subparsers is not None:
        s = sim_subparsers.add_parser("calibration", help="render synthetic calibration views with ground truth")
        s.add_argument("--out", required=True)
        s.add_argument("--seed", type=int, default=1)
        s.add_argument("--probe", choices=["mirror_ball", "fisheye"], default="mirror_ball")
        s.add_argument("--scale", type=float, default=1.0, help="image size factor (default 1: 800x600 scene, 640x480 probe)")
        s.add_argument("--views", type=int, help="board views per camera (default 16; shared views half of that)")
        _board_flags(s)
        s.set_defaults(func=cmd_sim_calibration)


def _require_out(fn):
    def run(args) -> int:
        if not args.out:
            raise InputError("lightrig calibrate needs --out CAL (the directory to write)")
        return fn(args)

    return run
