"""``lightrig capture``: probe brackets and a scene frame from the configured rig, written as a take.

The library side is ``rig.capture.capture.capture_take``; this module parses the arguments, shows
progress (a live display on a terminal, a line per stage in a log or pipe) and prints what was written.
"""
from __future__ import annotations

from pathlib import Path

from processing.errors import InputError
from processing.formats.take import FRAME_FORMATS
from rig.cli.options import input_file
from rig.cli.progress import Progress


def cmd_capture(args) -> int:
    from rig.capture.capture import capture_take, load_take_calibration
    from rig.capture.config import load_rig_config

    out = Path(args.out)
    if out.exists() or out.is_symlink():  # before any progress output: a refusal is one line
        raise InputError(f"take {args.out} already exists; choose another --out (takes are never overwritten)")
    if not out.parent.is_dir():
        raise InputError(f"--out {args.out}: the directory {out.parent} does not exist")
    cfg = load_rig_config(args.config)
    if args.calibration:
        input_file(Path(args.calibration) / "calibration.json" if Path(args.calibration).is_dir() else args.calibration,
                   "--calibration")
    load_take_calibration(cfg, args.calibration)  # a wrong file is refused before any camera opens
    with Progress(f"capturing {args.out}", args.verbose) as progress:
        res = capture_take(args.out, args.config, progress.step, frame_format=args.frame_format,
                           calibration=args.calibration)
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
    p.add_argument("--calibration", metavar="CAL",
                   help="lightrig calibrate's CAL/calibration.json (or CAL): fills the take's intrinsics, probe, "
                        "probe-to-scene rotation and response (default: the rig config's [calibration] file)")
    p.set_defaults(func=cmd_capture)
