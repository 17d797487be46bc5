"""``lightrig daemon``: watch a folder of takes (or the rig's cameras, ``--live``) and keep products current.

The first SIGTERM or SIGINT lets the take in hand finish, then the daemon exits 0; a second one
exits at once (status 130). Outputs are published by rename, so either way nothing half-written
is ever visible, and a restart resumes where the last run stopped.
"""
from __future__ import annotations

import logging
import os
import signal
import sys
from importlib import resources
from pathlib import Path

from processing.errors import InputError
from rig.cli.options import float_in, int_in

log = logging.getLogger(__name__)


def packaged_profile() -> Path:
    """The packaged scene profile (config/scene.toml, shipped as rig.defaults)."""
    return Path(str(resources.files("rig.defaults") / "scene.toml"))


def load_daemon_config(path: str | os.PathLike | None):
    """(SceneProfile, DaemonConfig) from ``path``, or from the packaged profile when None."""
    from processing.daemon.service import load_config

    return load_config(path if path is not None else packaged_profile())


def with_http_options(config, args):
    """``--http [ADDR:]PORT`` and ``--token`` over the profile's [http] section (checked before any
    work: a non-loopback address without --token gets a generated token when the page starts)."""
    import dataclasses

    from processing.page.access import parse_bind, resolve_token

    token = given_token(args)
    if getattr(args, "http", None) is None:
        if token is None or not config.http_enabled:
            if getattr(args, "token", None) is not None:
                raise InputError("--token needs --http [ADDR:]PORT (or [http] enabled = true in the profile)")
            return config
        resolve_token(config.http_address, token)
        return dataclasses.replace(config, http_token=token)
    host, port = parse_bind(args.http)
    resolve_token(host, token)  # a malformed token is refused here, in one line
    return dataclasses.replace(config, http_enabled=True, http_address=host, http_port=port, http_token=token)


def given_token(args) -> str | None:
    """--token, else $LIGHTRIG_TOKEN, else None."""
    if getattr(args, "token", None) is not None:
        return args.token
    return os.environ.get("LIGHTRIG_TOKEN") or None


def install_signal_handlers(stop) -> None:
    """First SIGTERM/SIGINT calls ``stop()``; a second exits the process at once."""
    count = {"n": 0}

    def handler(signum, frame):
        count["n"] += 1
        if count["n"] == 1:
            log.warning("signal %d: finishing the take in hand, then exiting (send again to exit now)", signum)
            stop()
        else:
            os._exit(130)  # outputs are atomic: leaving now loses only the take in hand, redone on restart

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def cmd_daemon(args) -> int:
    from processing.daemon.service import Daemon

    # A daemon's log is read later: timestamps, and progress (INFO) unless -v asked for more.
    level = min(logging.getLogger().level or logging.INFO, logging.INFO)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", force=True)
    profile, config = load_daemon_config(args.config)
    config = with_http_options(config, args)
    # The products writer's threads (maps, preview) run beside the take's computation; with the
    # interpreter's default 5 ms switch interval the computing thread can wait that long for the
    # GIL at each hand-over, several times per take. 0.5 ms bounds that wait (see docs/daemon.md).
    sys.setswitchinterval(0.0005)
    from processing.threads import one_thread_per_library

    one_thread_per_library()
    if args.live:
        if args.watch is not None:
            raise InputError("give either --watch IN or --live, not both")
        from rig.capture.live import LiveSource

        daemon = Daemon(None, args.out, profile, config)
        source = LiveSource(daemon, rig_config=args.rig_config, interval_s=args.interval, max_updates=args.max_updates,
                            keep_captures=args.keep_captures)
        install_signal_handlers(daemon.request_stop)
        with daemon:
            return source.run()
    if args.watch is None:
        raise InputError("give --watch IN (a folder where takes arrive) or --live")
    daemon = Daemon(args.watch, args.out, profile, config)
    install_signal_handlers(daemon.request_stop)
    with daemon:
        log.info("watching %s, publishing to %s", args.watch, args.out)
        return daemon.run(until_idle=args.once)


def add_parser(subparsers, sim_subparsers=None) -> None:
    p = subparsers.add_parser("daemon", help="watch for takes and keep products current (see docs/daemon.md)")
    p.add_argument("--watch", help="folder where takes arrive, each renamed into it in whole")
    p.add_argument("--out", required=True, help="products folder: OUT/<take>/, OUT/latest, OUT/status.json; new, "
                                                "empty, or an earlier daemon's (never a take or another folder)")
    p.add_argument("--config", help="scene profile TOML (default: the packaged config/scene.toml)")
    p.add_argument("--once", action="store_true", help="process what is waiting, then exit")
    p.add_argument("--live", action="store_true", help="capture brackets from the rig's cameras instead of a folder")
    p.add_argument("--rig-config", help="rig TOML for --live (default: the packaged rig.toml)")
    p.add_argument("--interval", type=float_in(0.0, 86400.0), default=2.0,
                   help="--live: seconds between brackets, 0..86400 (default 2)")
    p.add_argument("--max-updates", type=int_in(1), help="--live: stop after this many brackets (1 or more)")
    p.add_argument("--keep-captures", help="--live: also write every bracket as a take into this folder")
    add_http_arguments(p)
    p.set_defaults(func=cmd_daemon)


def add_http_arguments(p, required: bool = False) -> None:
    """--http [ADDR:]PORT and --token, as `daemon` and `view` take them."""
    p.add_argument("--http", metavar="[ADDR:]PORT", required=required,
                   help="serve the operator page (docs/operator-page.md) on ADDR:PORT (ADDR defaults to 127.0.0.1; "
                        "0.0.0.0 serves every interface and needs an access token; PORT 0 picks a free one)")
    p.add_argument("--token", help="the access token off loopback (16-256 of A-Z a-z 0-9 _ . ~ -; default: one "
                                   "generated at start and printed once); also read from $LIGHTRIG_TOKEN")


if __name__ == "__main__":  # pragma: no cover - `python -m rig.cli.daemon` for debugging
    from rig.cli.main import main

    sys.exit(main(["daemon", *sys.argv[1:]]))
