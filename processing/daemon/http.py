"""The daemon's read-only HTTP endpoint on 127.0.0.1: status, the latest products, a preview page.

Bounded so that no client can starve the daemon: at most ``max_connections`` are served at once
(one more is answered 503 and closed, without a thread), and a client silent for ``timeout_s`` is
dropped. Only regular files straight inside the latest products directory are served, opened
without following links.
"""
from __future__ import annotations

import http.server
import json
import logging
import os
import re
import stat
import threading

log = logging.getLogger(__name__)


_PAGE = """<!doctype html><html><head><meta charset="utf-8"><title>lightrig daemon</title>
<meta http-equiv="refresh" content="3"><style>body{{font-family:sans-serif;background:#222;color:#ddd}}
img{{max-width:100%}} pre{{background:#111;padding:8px}}</style></head><body>
<h2>lightrig daemon: {state}</h2><p>latest: {latest}</p>
<img src="/latest/preview.jpg" alt="no products yet"><pre>{status}</pre></body></html>"""


_TYPES = {".json": "application/json", ".png": "image/png", ".jpg": "image/jpeg", ".exr": "image/x-exr", ".html": "text/html"}


class _BoundedServer(http.server.ThreadingHTTPServer):
    """A thread per connection, up to a cap; past it the connection is refused at once."""

    daemon_threads = True

    def __init__(self, address, handler, max_connections: int):
        super().__init__(address, handler)
        self._slots = threading.BoundedSemaphore(max_connections)

    def process_request(self, request, client_address):
        if not self._slots.acquire(blocking=False):
            try:
                request.sendall(b"HTTP/1.0 503 Service Unavailable\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")
            except OSError:
                pass
            self.shutdown_request(request)
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self._slots.release()
            raise

    def process_request_thread(self, request, client_address):
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._slots.release()


def _product_file(directory, fname: str) -> bytes | None:
    """A regular file straight inside ``directory``, read without following a link; None if not."""
    try:
        fd = os.open(os.path.join(directory, fname), os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError:
        return None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_size > 1 << 30:
            return None
        with os.fdopen(fd, "rb", closefd=False) as fh:
            return fh.read()
    finally:
        os.close(fd)


def start_http(daemon, port: int, max_connections: int = 16, timeout_s: float = 5.0):
    """Serve GET /status, /latest/maps.json (and every product file), and / (a preview page) on
    127.0.0.1 for ``daemon`` (a ``processing.daemon.service.Daemon``: its ``snapshot()``, ``status``
    and ``out``)."""
    import html

    class Handler(http.server.BaseHTTPRequestHandler):
        timeout = timeout_s  # applied to the connection's socket: a silent client is dropped

        def log_message(self, fmt, *args):  # route the server's access log through logging
            log.debug("http: " + fmt, *args)

        def _send(self, code: int, body: bytes, ctype: str) -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self):  # noqa: N802 (the stdlib's name)
            path = self.path.split("?", 1)[0]
            try:
                if path in ("/status", "/status.json"):
                    return self._send(200, json.dumps(daemon.snapshot(), indent=1).encode(), "application/json")
                if path == "/":
                    s = daemon.snapshot()
                    page = _PAGE.format(state=html.escape(str(s["state"])), latest=html.escape(str(s["latest"])),
                                        status=html.escape(json.dumps(s, indent=1)))
                    return self._send(200, page.encode(), "text/html; charset=utf-8")
                if path.startswith("/latest/"):
                    fname = path[len("/latest/"):]
                    latest = daemon.status.get("latest")
                    # One file name straight inside the products directory: no traversal possible.
                    if latest and "/" not in latest and re.fullmatch(r"[A-Za-z0-9_.-]+", fname) \
                            and not fname.startswith("."):
                        body = _product_file(daemon.out / latest, fname)
                        if body is not None:
                            suffix = os.path.splitext(fname)[1]
                            return self._send(200, body, _TYPES.get(suffix, "application/octet-stream"))
                return self._send(404, b'{"error": "not found"}', "application/json")
            except OSError as exc:
                return self._send(503, json.dumps({"error": str(exc)}).encode(), "application/json")

    server = _BoundedServer(("127.0.0.1", port), Handler, max_connections)
    threading.Thread(target=server.serve_forever, name="lightrig-http", daemon=True).start()
    log.info("status endpoint on http://127.0.0.1:%d/", server.server_address[1])
    return server
