"""``lightrig bench``: run time against error for every stage, beside peers (``rig.bench``).

Results on stdout (a table on a terminal, one tab-separated line per row in a pipe or file),
progress on stderr (rig.cli.progress: a transient display on a terminal, a line per finished
stage in a log or pipe).
"""
from __future__ import annotations

from rig.bench import STAGE_MODULES, stage_detail


def _stage_callbacks(progress):
    """``run_stages``' ``on_start`` and ``on_done``, reporting each stage through ``progress``."""
    def start(stage: str, index: int, count: int) -> None:
        progress.step(stage, 0, 1)

    def done(stage: str, rows: int, seconds: float, skipped: str | None) -> None:
        progress.stage_done(stage, seconds, stage_detail(rows, skipped))
        progress.step(stage, 1, 1)  # completes its bar on a terminal; the stage is already reported

    return start, done


def cmd_bench(args) -> int:
    from rig.bench import report_bench, run_stages
    from rig.cli.options import output_file
    from rig.cli.progress import Progress

    # Checked before the run (about a minute with --quick), not after it.
    if args.json:
        output_file(args.json, True, what="--json")
    if args.plot:
        output_file(args.plot, True, suffixes=(".png",), what="--plot")
    stages = args.stage or list(STAGE_MODULES)
    with Progress(f"benchmarking {len(stages)} stage{'' if len(stages) == 1 else 's'}", args.verbose) as progress:
        rows, skipped = run_stages(stages, args.quick, *_stage_callbacks(progress))
    report_bench(rows, skipped, args.quick, args.json, args.plot)  # after the live display has gone
    return 0


def add_parser(subparsers, sim_subparsers=None) -> None:
    p = subparsers.add_parser(
        "bench", help="run time against error for every stage, beside peers",
        description="Rows go to stdout: a table on a terminal, one tab-separated line per row in a pipe or file "
                    "(--json keeps every field). Progress goes to stderr: a line per finished stage in a log or pipe.")
    p.add_argument("--quick", action="store_true", help="small sizes and few repeats (a smoke test)")
    p.add_argument("--stage", action="append", choices=list(STAGE_MODULES), help="only these stages (repeatable)")
    p.add_argument("--json", help="write the rows as JSON")
    p.add_argument("--plot", help="write a Pareto plot (time against error per stage, each front drawn) as PNG")
    p.set_defaults(func=cmd_bench)
