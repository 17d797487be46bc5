"""``lightrig bench``: run time against error for every stage, beside peers (``rig.bench.run_bench``)."""
from __future__ import annotations

from rig.bench import STAGE_MODULES


def cmd_bench(args) -> int:
    from rig.bench import run_bench

    return run_bench(args.quick, args.stage, args.json, args.plot)


def add_parser(subparsers, sim_subparsers=None) -> None:
    p = subparsers.add_parser("bench", help="run time against error for every stage, beside peers")
    p.add_argument("--quick", action="store_true", help="small sizes and few repeats (a smoke test)")
    p.add_argument("--stage", action="append", choices=list(STAGE_MODULES), help="only these stages (repeatable)")
    p.add_argument("--json", help="write the rows as JSON")
    p.add_argument("--plot", help="write a Pareto plot (time against error per stage) as PNG")
    p.set_defaults(func=cmd_bench)
