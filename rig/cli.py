"""lightrig command line (thin layer over library calls)."""
from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    print("lightrig: under construction", file=sys.stderr)
    return 1
