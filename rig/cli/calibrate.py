"""Commands: ``lightrig calibrate`` (the wizard), ``lightrig calibrate board`` (print the target) and
``lightrig sim calibration`` (a synthetic calibration set with ground truth).

Every command checks its numbers and its output before any work (a refusal is one ``error:`` line);
``sim calibration`` shows its progress on standard error (a live display on a terminal, one line
per stage otherwise).
"""
from __future__ import annotations

import logging
import math
import sys
import time
from contextlib import ExitStack, contextmanager
from pathlib import Path

from processing.errors import DeviceError, InputError
from rig.calibration.board import DPI_RANGE, MARGIN_MM_RANGE, BoardSpec, CalibrationError

log = logging.getLogger(__name__)

# Each numeric option's range (low, high, low excluded): stated in its help, checked before any work.
RANGES: dict[str, tuple[float, float, bool]] = {
    "dpi": (*DPI_RANGE, False),
    "margin_mm": (*MARGIN_MM_RANGE, False),
    "scale": (0.1, 2.0, False),
    "views": (3, 100, False),
    "max_reprojection": (0.0, 10.0, True),
    "squares_x": (3, 64, False),
    "squares_y": (3, 64, False),
    "square_length_m": (0.001, 1.0, False),
    "marker_length_m": (0.001, 1.0, False),
    "seed": (0, 2 ** 32 - 1, False),
}


def _range_text(dest: str) -> str:
    lo, hi, lo_open = RANGES[dest]
    hi_text = "2^32-1" if hi == 2 ** 32 - 1 else f"{hi:g}"
    return f"{'(' if lo_open else '['}{lo:g}, {hi_text}]"


def _check_numbers(args) -> None:
    """A one-line error for the first numeric option outside its range."""
    for dest, (lo, hi, lo_open) in RANGES.items():
        v = getattr(args, dest, None)
        if v is None:
            continue
        if not (math.isfinite(v) and (v > lo if lo_open else v >= lo) and v <= hi):
            raise InputError(f"--{dest.replace('_', '-')} must be in {_range_text(dest)}, got {v:g}")


def _number(p, flag: str, kind: type, metavar: str, text: str, default=None) -> None:
    """Add a numeric option whose help states its range (and default)."""
    dest = flag.lstrip("-").replace("-", "_")
    tail = f"; default {default:g}" if default is not None else ""
    p.add_argument(flag, type=kind, metavar=metavar, default=default,
                   help=f"{text} ({metavar} in {_range_text(dest)}{tail})")


_FIELD_FLAGS = ("squares_x", "squares_y", "square_length_m", "marker_length_m", "dictionary")


def _overrides(args) -> dict:
    """The single board flags given (field -> value)."""
    return {k: v for k in _FIELD_FLAGS if (v := getattr(args, k, None)) is not None}


def _board(args) -> BoardSpec:
    """The --board file (or the packaged board) with the single flags over their own fields."""
    return BoardSpec.from_toml(getattr(args, "board", None)).with_overrides(**_overrides(args))


def _board_given(args) -> bool:
    return bool(getattr(args, "board", None)) or bool(_overrides(args))


def cmd_calibrate(args) -> int:
    from rig.calibration.calibration_set import load_set
    from rig.calibration.records import check_output, write_outcome
    from rig.calibration.steps import Thresholds, run_calibration

    _check_numbers(args)
    check_output(args.out, args.overwrite)  # before the steps run (or the cameras open), not after
    th = Thresholds(**({"reprojection_px": args.max_reprojection} if args.max_reprojection else {}),
                    allow_jpeg_ball=bool(getattr(args, "allow_jpeg", False)))
    t0 = time.perf_counter()
    if args.non_interactive:
        # a --board file replaces the set's board; a single flag replaces only its own field of it
        board = BoardSpec.from_toml(args.board) if getattr(args, "board", None) else None
        outcome = run_calibration(load_set(args.non_interactive, board, _overrides(args)), th, print)
        write_outcome(outcome, args.out, overwrite=args.overwrite)
    else:
        outcome = _interactive(args, th)
    _summary(outcome, args.out, time.perf_counter() - t0, args.verbose)
    if not outcome.ok:
        bad = [s for s in outcome.steps if s.status not in ("pass", "skipped")]
        raise CalibrationError(f"{len(bad)} step(s) did not pass ({', '.join(s.name for s in bad)}): "
                               f"see the guidance above and {Path(args.out) / 'report.json'}")
    return 0


def _stdin_is_terminal() -> bool:
    try:
        return sys.stdin is not None and sys.stdin.isatty()
    except (ValueError, OSError):  # standard input closed
        return False


def _interactive(args, th):
    from rig.calibration.interactive import interactive
    from rig.capture.capture import open_role
    from rig.capture.config import load_rig_config

    if not _stdin_is_terminal():  # the wizard prompts for every capture: without a terminal it cannot start
        raise InputError("the interactive wizard needs a terminal on standard input (it prompts for each capture); "
                         "to calibrate from saved views: lightrig calibrate --non-interactive DIR --out CAL")
    board = _board(args)
    cfg = load_rig_config(args.config)
    with ExitStack() as stack:
        try:
            cams = {role: open_role(stack, cfg, role) for role in ("scene", "probe")}
        except DeviceError as exc:
            raise DeviceError(f"{exc} (to calibrate from saved views: "
                              "lightrig calibrate --non-interactive DIR --out CAL)") from None
        probe_type = args.probe or "mirror_ball"
        return interactive(args.out, board, cams, probe_type, th, overwrite=args.overwrite)


def _summary(outcome, out, seconds: float, verbose: int = 0) -> None:
    print(f"wrote {out}/calibration.json and report.json in {seconds:.1f} s")
    for s in outcome.steps:
        took = f"{s.seconds:6.2f} s  " if verbose and s.seconds is not None else ""
        print(f"  {s.name:17s} {s.status.upper():7s} {took}{s.message}")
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

    _check_numbers(args)
    spec = _board(args)
    # write_board checks the output, the size and the page before it renders anything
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
    from sim.calibration_views import check_new_set, write_calibration_set

    _check_numbers(args)
    check_new_set(args.out)  # before any rendering: a set is never written over anything
    board = _board(args) if _board_given(args) else None
    counts = {}
    if args.views is not None:
        counts = {"n_scene": args.views, "n_probe": args.views, "n_shared": max(3, args.views // 2)}
    t0 = time.perf_counter()
    with _render_progress() as progress:
        p = write_calibration_set(args.out, board, seed=args.seed, probe=args.probe, scale=args.scale,
                                  counts=counts, progress=progress)
    print(f"wrote calibration set {p} in {time.perf_counter() - t0:.1f} s "
          f"(calibrate it with: lightrig calibrate --non-interactive {p} --out CAL)")
    return 0


@contextmanager
def _render_progress():
    """A ``progress(stage, done, total)`` callback on standard error: bars on a terminal, else one
    line per finished stage (a log keeps where the time went)."""
    from rich.console import Console

    console = Console(stderr=True)
    if not console.is_terminal:
        yield _stage_lines()
        return
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn
    from rich.progress import Progress as RichProgress

    with RichProgress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      console=console) as bar:
        tasks: dict[str, int] = {}

        def progress(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = bar.add_task(stage, total=total)
            bar.update(tasks[stage], completed=done, total=total)

        yield progress


def _stage_lines():
    started: dict[str, float] = {}

    def progress(stage: str, done: int, total: int) -> None:
        now = time.perf_counter()
        started.setdefault(stage, now)
        if done == total:
            print(f"  {stage}: {total} rendered in {now - started[stage]:.1f} s", file=sys.stderr, flush=True)

    return progress


def _board_flags(p) -> None:
    p.add_argument("--board", metavar="FILE",
                   help="board TOML ([board], [ball_marker]); default: the packaged config/board.toml")
    _number(p, "--squares-x", int, "N", "squares across, overriding the file; the dictionary must hold "
                                        "squares-x * squares-y / 2 markers")
    _number(p, "--squares-y", int, "N", "squares down, overriding the file")
    _number(p, "--square-length-m", float, "M", "chessboard square side in metres as printed, overriding the file")
    _number(p, "--marker-length-m", float, "M", "ArUco marker side in metres, smaller than the square, "
                                               "overriding the file")
    p.add_argument("--dictionary", metavar="NAME",
                   help="ArUco dictionary, any cv2.aruco DICT_* name, e.g. DICT_5X5_100 (overrides the file)")


def add_parser(subparsers, sim_subparsers=None) -> None:
    p = subparsers.add_parser("calibrate", help="calibration wizard: intrinsics, ball, probe-to-scene, response",
                              description="Guided calibration with live feedback (interactive, from the cameras in "
                                          "rig.toml), or --non-interactive on a folder of saved views.")
    p.add_argument("--non-interactive", metavar="DIR", help="calibrate from a calibration set folder")
    p.add_argument("--out", dest="out", metavar="CAL",
                   help="new output directory for calibration.json and report.json (checked before any work)")
    p.add_argument("--config", metavar="FILE",
                   help="rig TOML naming the cameras (interactive mode; default: the packaged simulated rig)")
    p.add_argument("--probe", choices=["mirror_ball", "fisheye"], help="probe type (interactive mode; default mirror_ball)")
    _number(p, "--max-reprojection", float, "PX", "pass threshold of the intrinsics' RMS reprojection error, "
                                                  "pixels (when not given: 0.5)")
    p.add_argument("--allow-jpeg", action="store_true",
                   help="let ball views whose pixels went through JPEG (a webcam's MJPG) pass the ball step's "
                        "check, with a warning: they can put the ball off by tenths of a pixel")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an earlier calibration output at --out (one holding calibration.json; a folder "
                        "with captured views/ or anything else is never replaced)")
    _board_flags(p)
    p.set_defaults(func=_require_out(cmd_calibrate))
    sub = p.add_subparsers(dest="calibrate_command", metavar="SUBCOMMAND")
    q = sub.add_parser("board", help="write the ChArUco board (or the ball marker) at true size as PDF or PNG")
    q.add_argument("--out", dest="board_out", required=True, metavar="FILE",
                   help="the file to write: NAME.pdf (one page, the image at true size on --paper) or NAME.png "
                        "(its pHYs chunk records --dpi, for printing at actual size)")
    _number(q, "--dpi", float, "DPI", "print resolution, dots per inch", default=300.0)
    q.add_argument("--paper", default="fit", choices=["fit", "a4", "a3", "letter"],
                   help="PDF page: fit (the board plus margins) or a paper it fits unscaled, either way up "
                        "(default fit; a PNG has no page)")
    _number(q, "--margin-mm", float, "MM", "white margin round the board, mm; the size label goes in it",
            default=10.0)
    q.add_argument("--marker", action="store_true", help="write the ball marker instead of the board")
    q.add_argument("--overwrite", action="store_true", help="replace an existing file at --out (never a directory)")
    _board_flags(q)
    q.set_defaults(func=cmd_board)
    if sim_subparsers is not None:
        s = sim_subparsers.add_parser("calibration", help="render synthetic calibration views with ground truth")
        s.add_argument("--out", required=True, metavar="DIR",
                       help="new directory for the set (refused if anything is there: sets are never overwritten)")
        _number(s, "--seed", int, "N", "random seed of the rig's variations, the poses and the noise", default=1)
        s.add_argument("--probe", choices=["mirror_ball", "fisheye"], default="mirror_ball",
                       help="probe to simulate (default mirror_ball)")
        _number(s, "--scale", float, "F", "image size factor; 1 gives an 800x600 scene and a 640x480 probe camera",
                default=1.0)
        _number(s, "--views", int, "N", "board views per camera, shared views half of that (when not given: 16)")
        _board_flags(s)
        s.set_defaults(func=cmd_sim_calibration)


def _require_out(fn):
    def run(args) -> int:
        if not args.out:
            raise InputError("lightrig calibrate needs --out CAL (the directory to write)")
        return fn(args)

    return run
