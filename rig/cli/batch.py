"""``lightrig batch TAKES... --out DIR``: re-bake many takes on this machine or a Dask cluster.

A thin layer over ``processing.batch.runner.run_batch`` (docs/batch.md): the takes and options
are checked before any work, with the same scene profile and bake options ``lightrig process``
builds, so every take's products equal that command's.
"""
from __future__ import annotations

import sys
from pathlib import Path

from rig.cli.options import float_list, int_in

MAX_WORKERS = 1024


def cmd_batch(args) -> int:
    from processing.batch.runner import check_batch_out, run_batch, summary_table
    from processing.batch.takes import resolve_takes
    from rig.cli.main import _bake_options, _check_map_memory, _scene_profile

    takes = resolve_takes(args.takes, args.from_file or [])
    check_batch_out(Path(args.out))
    exports = ()
    if args.export:
        from processing.export.exporter import check_formats, module

        exports = tuple(check_formats(args.export))
        for name in exports:
            module(name)  # a missing optional dependency is refused before any work
    profile, options = _scene_profile(args), _bake_options(args)
    _check_map_memory(profile.env_height, "--env-height")
    report = run_batch(takes, args.out, profile, options, exports=exports, workers=args.workers,
                       scheduler=args.scheduler, redo_quarantined=args.redo_quarantined, stream=sys.stderr)
    print(summary_table(report))
    print(f"wrote {Path(args.out) / 'batch.json'}")
    return 0 if report.ok else 1


def add_parser(subparsers, sim_subparsers=None) -> None:
    from processing.bake.plan import MAX_LEVELS
    from processing.export import FORMATS
    from rig.cli.main import MAX_ENV_HEIGHT, MAX_MEDIAN_CUT, MIN_ENV_HEIGHT

    p = subparsers.add_parser("batch", help="process many takes, resumably, on this machine or a Dask cluster "
                                            "(docs/batch.md)")
    p.add_argument("takes", nargs="*", metavar="TAKE",
                   help="take directories, shoot directories (their takes), globs, or @list.txt (paths one a line)")
    p.add_argument("--from-file", action="append", metavar="LIST", help="a text file of takes, one a line (repeatable)")
    p.add_argument("--out", required=True,
                   help="directory of products: DIR/<take>/, DIR/quarantine/<take>/, DIR/batch.json (new, empty, "
                        "or an earlier batch's: what is done there is skipped)")
    p.add_argument("--config", help="scene profile TOML, as the daemon's (materials, shadows, output sizes)")
    p.add_argument("--roughness", type=float_list(0.0, 1.0, MAX_LEVELS), metavar="LIST",
                   help=f"specular roughness levels, comma-separated, each in [0, 1], at most {MAX_LEVELS} "
                        "(default: the profile's)")
    p.add_argument("--env-height", type=int_in(MIN_ENV_HEIGHT, MAX_ENV_HEIGHT), metavar="ROWS",
                   help=f"rows of the unwrapped equirect map ({MIN_ENV_HEIGHT}..{MAX_ENV_HEIGHT}; default from the probe)")
    p.add_argument("--sh-window", choices=["none", "hanning", "auto"], help="SH9 band window for sh.json (as process)")
    p.add_argument("--specular-method", choices=["ggx", "phong"], help="prefilter lobe (default ggx split sum)")
    p.add_argument("--median-cut", type=int_in(1, MAX_MEDIAN_CUT), metavar="N",
                   help=f"list N median-cut lights in lights.json (a power of two, 1..{MAX_MEDIAN_CUT})")
    p.add_argument("--half", action="store_true", help="write EXR maps as half floats")
    p.add_argument("--export", action="append", choices=[*FORMATS, "all"], metavar="FORMAT",
                   help=f"also export each take into DIR/<take>/exports/<format>/ ({', '.join(FORMATS)} or all; "
                        "repeatable)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int_in(1, MAX_WORKERS), metavar="N",
                       help=f"worker processes of the local Dask cluster (1..{MAX_WORKERS}; default: one per core)")
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="a running Dask scheduler (tcp://host:8786) whose workers see the takes and DIR at the "
                            "same paths")
    p.add_argument("--redo-quarantined", action="store_true",
                   help="process again takes quarantined by an earlier run with the same inputs and options")
    p.set_defaults(func=cmd_batch)
