"""The daemon's read-only HTTP endpoint on 127.0.0.1: status, the latest products, a preview page."""
from __future__ import annotations

import http.server
import json
import logging
import re
import threading

log = logging.getLogger(__name__)


_PAGE = """<!doctype html><html><head><meta charset="utf-8"><title>lightrig daemon</title>
<meta http-equiv="refresh" content="3"><style>body{{font-family:sans-serif;background:#222;color:#ddd}}
img{{max-width:100%}} pre{{background:#111;padding:8px}}</style></head><body>
<h2>lightrig daemon: {state}</h2><p>latest: {latest}</p>
<img src="/latest/preview.jpg" alt="no products yet"><pre>{status}</pre></body></html>"""


_TYPES = {".json": "application/json", ".png": "image/png", ".jpg": "image/jpeg", ".exr": "image/x-exr", ".html": "text/html"}


def start_http(daemon, port: int):
    """Serve GET /status, /latest/maps.json (and every product file), and / (a preview page) on
    127.0.0.1 for ``daemon`` (a ``processing.daemon.service.Daemon``: its ``snapshot()``, ``status``
    and ``out``)."""
    import html

    class Handler(http.server.BaseHTTPRequestHandler):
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
                    if latest and re.fullmatch(r"[A-Za-z0-9_.-]+", fname) and not fname.startswith("."):
                        f = daemon.out / latest / fname
                        if f.is_file():
                            return self._send(200, f.read_bytes(), _TYPES.get(f.suffix, "application/octet-stream"))
                return self._send(404, b'{"error": "not found"}', "application/json")
            except OSError as exc:
                return self._send(503, json.dumps({"error": str(exc)}).encode(), "application/json")

    server = http.server.ThreadingHTTPServer(("127.0.0.1", port), Handler)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, name="lightrig-http", daemon=True).start()
    log.info("status endpoint on http://127.0.0.1:%d/", server.server_address[1])
    return server
