"""The daemon's HTTP endpoint: the operator page (``processing.page``) over the daemon's OUT,
served from a process of its own.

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
    ``processing.daemon.service.Daemon``: its ``out`` and status board) from a process of its own
    (``processing.page.process``: the page's work never holds the daemon's interpreter lock, and
    runs niced), woken at every status write. Returns the running ``PageProcess``."""
    from processing.page.process import PageProcess

    page = PageProcess(daemon.out, host, port, token, max_connections, timeout_s)
    daemon.board.on_write = page.poke
    log.info("operator page on %s", page.url)
    return page
