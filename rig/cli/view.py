"""``lightrig view PRODUCTS|OUT --http [ADDR:]PORT``: the operator page without a daemon.

For a finished products directory (it holds maps.json), or a daemon's OUT (it holds
``.lightrig-daemon/``: the page shows its status, history and quarantine as the daemon left them,
and follows it live if a daemon still runs there). Runs until SIGINT or SIGTERM.
"""
from __future__ import annotations

import logging
import signal
import sys
import threading
from pathlib import Path

from processing.errors import InputError
from rig.cli.daemon import add_http_arguments, given_token

log = logging.getLogger(__name__)


def cmd_view(args) -> int:
    from processing.page.access import parse_bind, resolve_token
    from processing.page.server import PageServer
    from processing.page.source import OutSource, ProductsSource

    path = Path(args.path)
    if not path.is_dir() or path.is_symlink():
        raise InputError(f"{path}: not a directory (give a products directory or a daemon's OUT)")
    if (path / "maps.json").is_file():
        source = ProductsSource(path)
    elif (path / ".lightrig-daemon").is_dir() or (path / "status.json").is_file():
        source = OutSource(path)
    else:
        raise InputError(f"{path}: neither a products directory (no maps.json) nor a daemon's OUT "
                         "(no .lightrig-daemon/ or status.json)")
    host, port = parse_bind(args.http)
    token, generated = resolve_token(host, given_token(args))
    try:
        server = PageServer(source, host, port, token, max_connections=args.max_connections).start()
    except OSError as exc:
        raise InputError(f"cannot serve on {host}:{port}: {exc.strerror or exc}") from None
    url = server.url + (f"?token={token}" if generated else "")
    print(f"operator page for {path} on {url}" + ("  (access token generated: keep this address)" if generated else ""),
          file=sys.stderr, flush=True)
    done = threading.Event()

    def stop(signum, frame):
        if done.is_set():
            raise SystemExit(130)
        done.set()

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    try:
        while not done.wait(0.5):
            pass
    finally:
        server.close()
    return 0


def add_parser(subparsers, sim_subparsers=None) -> None:
    from rig.cli.options import int_in

    p = subparsers.add_parser("view", help="serve the operator page for a products directory or a daemon's OUT")
    p.add_argument("path", metavar="PRODUCTS|OUT", help="a products directory, or a daemon's --out folder")
    add_http_arguments(p, required=True)
    p.add_argument("--max-connections", type=int_in(1, 1024), default=256,
                   help="connections served at once, 1..1024 (default 256; event streams at most half)")
    p.set_defaults(func=cmd_view)
