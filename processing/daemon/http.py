"""The daemon's HTTP endpoint: the operator page (``processing.page``) over the daemon's OUT.

127.0.0.1 by default; any other address needs an access token (``processing.page.access``).
Bounded so that no client can starve the daemon: at most ``max_connections`` at once (one more is
answered 503 and closed, without a thread), a client silent for ``timeout_s`` is dropped, and only
files straight inside the products directories are served, opened without following links.
"""
from __future__ import annotations

import logging

log = logging.getLogger(__name__)


def start_http(daemon, port: int, max_connections: int = 256, timeout_s: float = 5.0, host: str = "127.0.0.1",
               token: str | None = None):
    """Serve the operator page, ``/status`` and ``/latest/<file>`` for ``daemon`` (a
    ``processing.daemon.service.Daemon``: its ``snapshot()`` and ``out``); the page's event
    streams are woken at every status write. Returns the started ``PageServer``."""
    from processing.page.server import PageServer
    from processing.page.source import OutSource

    source = OutSource(daemon.out, snapshot=daemon.snapshot)
    server = PageServer(source, host, port, token, max_connections=max_connections,
                        max_streams=max(1, max_connections // 2), timeout_s=timeout_s, snapshot=daemon.snapshot)
    daemon.board.on_write = source.poke
    server.start()
    log.info("operator page on %s", server.url)
    return server
