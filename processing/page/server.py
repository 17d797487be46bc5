"""The operator page's HTTP server: the standard library's threading server, bounded and read-only.

One thread per connection, at most ``max_connections`` at once (one more is answered 503 and closed
at once, without a thread); event streams have their own cap, so streams can never starve page
requests. A client silent for ``timeout_s`` is dropped, and so is a stream whose reader stops
reading. Only GET; only the page's own files, the state and the products' images, through names
this server listed itself (``processing.page.files``: nothing outside the directory it serves).

Routes: ``/`` the page, ``/static/*`` its script and style, ``/api/state`` the state (JSON),
``/api/events`` the state as server-sent events at every change, ``/api/products/<id>/<stamp>/
images.bin`` the products' images (``processing.page.images``), ``.../file/<name>`` a few product
files, and, as before, ``/status`` and ``/latest/<file>``.
"""
from __future__ import annotations

import gzip
import http.client
import http.server
import io
import json
import logging
import os
import re
import socket
import threading
import time
from importlib import resources

from processing.page import access
from processing.page.images import BundleCache, build_bundle
from processing.page.source import Source, stamp_of

log = logging.getLogger(__name__)

STATIC = {"app.js": "text/javascript; charset=utf-8", "style.css": "text/css; charset=utf-8"}
PRODUCT_FILES = {"preview.jpg": "image/jpeg", "maps.json": "application/json", "lights.json": "application/json",
                 "sh.json": "application/json"}
LATEST_TYPES = {".json": "application/json", ".png": "image/png", ".jpg": "image/jpeg", ".exr": "image/x-exr"}
HEARTBEAT_S = 10.0  # an event stream's keep-alive comment: proxies and browsers keep it open
EVENT_GAP_S = 0.1  # changes closer than this reach a stream as one event (a take's end is a burst of them)
MAX_HEAD_BYTES = 32 << 10  # a request line and its headers (a browser sends about 1 KB)
BUILD_SLOTS = 2  # image bundles built at once: each decodes a products directory's maps (hundreds of MB)
FILE_CHUNK = 256 << 10  # a file is sent in pieces of this size, never held whole
# Bodies are written in pieces: the socket's timeout bounds a whole sendall, so one write of a
# large body would cut off a reader that is slow but keeps reading; per piece, only a stalled one.
WRITE_CHUNK = 64 << 10
CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; connect-src 'self'; "
       "base-uri 'none'; form-action 'none'; frame-ancestors 'none'")


def _static(name: str) -> bytes:
    return (resources.files("processing.page") / "static" / name).read_bytes()


def _with_gzip(data: bytes) -> tuple[bytes, bytes]:
    # Compressed once for every client: half the bytes (float16 compresses to about 0.5 at level 1,
    # the balls' background and the masks to nearly nothing), for about 40 ms per products directory.
    return data, gzip.compress(data, compresslevel=1, mtime=0)


class _HeadReader(io.RawIOBase):
    """A connection's reads, bounded as a whole while a request head is read.

    The socket's timeout bounds each recv only: a client trickling a byte a second never reaches
    it, and would hold its thread (and a connection slot) forever. While ``deadline`` is set, every
    recv waits at most until it, and at most ``budget`` bytes are taken (past them: 431).
    """

    def __init__(self, sock: socket.socket, timeout_s: float):
        self.sock, self.timeout_s = sock, timeout_s
        self.deadline: float | None = None
        self.budget: int | None = None

    def readable(self) -> bool:
        return True

    def readinto(self, b) -> int:
        if self.deadline is not None:
            left = self.deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("the request head took too long")
            self.sock.settimeout(min(self.timeout_s, left))
        view = memoryview(b)
        if self.budget is not None:
            if self.budget <= 0:
                raise http.client.LineTooLong("request head")
            view = view[: self.budget]
        n = self.sock.recv_into(view)
        if self.budget is not None:
            self.budget -= n
        return n

    def start(self) -> None:
        self.deadline, self.budget = time.monotonic() + self.timeout_s, MAX_HEAD_BYTES

    def stop(self) -> None:
        self.deadline = self.budget = None
        self.sock.settimeout(self.timeout_s)  # writes get the whole timeout again


class _BoundedServer(http.server.ThreadingHTTPServer):
    """A thread per connection, up to a cap; past it the connection is refused at once."""

    daemon_threads = True
    request_queue_size = 128

    def __init__(self, address, handler, max_connections: int):
        self._slots = threading.BoundedSemaphore(max_connections)
        super().__init__(address, handler)

    def process_request(self, request, client_address):
        if not self._slots.acquire(blocking=False):
            try:
                request.sendall(b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")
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

    def handle_error(self, request, client_address):
        # The standard library prints a traceback to stderr (the daemon's log, for its page) for
        # anything a connection raises, a client's reset included: anyone could fill the log.
        import sys

        exc = sys.exc_info()[1]
        if isinstance(exc, (OSError, http.client.HTTPException)):
            log.debug("http: connection from %s ended: %s", client_address[0], exc)
        else:
            log.warning("http: connection from %s failed: %r", client_address[0], exc)


class _BoundedServer6(_BoundedServer):
    address_family = socket.AF_INET6


class PageServer:
    """Serve the operator page for ``source`` on ``host:port`` (port 0: a free one).

    Parameters
    ----------
    source : processing.page.source.Source
        What the page shows (started and closed with the server).
    host, port : the address to bind; a non-loopback host needs ``token``.
    token : the access token every request must carry, or None (loopback only).
    max_connections, max_streams, timeout_s : the bounds (module docstring; streams default to half).
    snapshot : the ``/status`` document (a running daemon's status), or None for the state's.
    """

    def __init__(self, source: Source, host: str = "127.0.0.1", port: int = 0, token: str | None = None,
                 max_connections: int = 256, max_streams: int | None = None, timeout_s: float = 5.0, snapshot=None):
        if token is None and not access.is_loopback(host):
            raise ValueError(f"binding {host} (not loopback) needs an access token")
        self.source, self.token, self.snapshot = source, token, snapshot
        self.host = host
        self._streams = threading.BoundedSemaphore(max_streams or max(1, max_connections // 2))
        self._bundles = BundleCache()
        self._build_slots = threading.BoundedSemaphore(BUILD_SLOTS)
        self._encoded: tuple[dict, bytes] | None = None
        self._status: tuple[int, bytes] | None = None
        self._encode_lock = threading.Lock()
        self._closing = threading.Event()
        self._static = {name: _static(name) for name in STATIC}
        self._index = _static("index.html")
        handler = self._handler_class(timeout_s)
        cls = _BoundedServer6 if ":" in host else _BoundedServer
        self.httpd = cls((host, port), handler, max_connections)
        self.port = self.httpd.server_address[1]
        self._thread: threading.Thread | None = None

    @property
    def server_address(self):
        return self.httpd.server_address

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def start(self) -> PageServer:
        self.source.start()
        self._thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="lightrig-http", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._closing.set()
        self.source.close()  # wakes the event streams, which then end
        self.httpd.shutdown()
        self.httpd.server_close()

    # ------------------------------------------------------------------ content
    def state_bytes(self) -> bytes:
        """The state as JSON, encoded once per version (every stream sends the same bytes)."""
        with self._encode_lock:
            st = self.source.state()
            cached = self._encoded
            # The same state object (made once per version); a state that could not be built is
            # made anew at each ask, and so encoded anew.
            if cached is not None and cached[0] is st:
                return cached[1]
            data = json.dumps(st, default=str, allow_nan=False).encode()
            self._encoded = (st, data)
            return data

    def status_bytes(self) -> bytes:
        """``/status``: a running daemon's own status, or read from OUT once per version (status.json
        is read and encoded once per change however many clients ask, as the state is)."""
        if self.snapshot is not None:
            return json.dumps(self.snapshot(), indent=1, default=str).encode()
        with self._encode_lock:
            version = self.source.version
            cached = self._status
            if cached is not None and cached[0] == version:
                return cached[1]
            data = json.dumps(self.source.status_document(), indent=1, default=str, allow_nan=False).encode()
            self._status = (version, data)
            return data

    def bundle(self, pid: str, stamp: str) -> tuple[bytes, bytes] | None:
        """The products' image bundle, and its gzip: made once, sent to every client."""
        pdir = self._stamped(pid, stamp)
        if pdir is None:
            return None
        with pdir:
            # maps.json read only to build (not at every request for a bundle already made)
            return self._bundles.get((pid, stamp), lambda: self._build(pdir))

    def _stamped(self, pid: str, stamp: str):
        """The products directory ``pid`` if it is still the version ``stamp`` names, else None (it
        was replaced since the page was told of it: the page asks the state again)."""
        pdir = self.source.products_dir(pid)
        if pdir is not None and stamp_of(pdir) != stamp:
            pdir.close()
            return None
        return pdir

    def _build(self, pdir) -> tuple[bytes, bytes] | None:
        # A few at a time: every products directory in OUT can be asked for at once, and each
        # build decodes its maps. A directory that cannot be shown is remembered as such (None)
        # for its stamp, so asking again costs nothing and logs nothing.
        with self._build_slots:
            maps = pdir.read_json("maps.json")
            if maps is None:
                return None
            try:
                return _with_gzip(build_bundle(pdir, maps)[0])
            except Exception as exc:  # what a products directory holds is not trusted
                log.warning("http: no images for %s: %s", pdir.label[-200:], str(exc)[:200])
                return None

    def product_file(self, pid: str, stamp: str, name: str) -> tuple[int, int] | None:
        """An open descriptor on one of the page's product files, and its size (or None)."""
        pdir = self._stamped(pid, stamp) if name in PRODUCT_FILES else None
        if pdir is None:
            return None
        with pdir:
            return pdir.open_file(name, 64 << 20)

    def latest_file(self, name: str) -> tuple[int, int] | None:
        st = self.source.state()
        p = st.get("products")
        if not p or not re.fullmatch(r"[A-Za-z0-9_.-]+", name) or name.startswith("."):
            return None
        pdir = self.source.products_dir(p["id"])
        if pdir is None:
            return None
        with pdir:
            return pdir.open_file(name, 1 << 30)

    # ------------------------------------------------------------------ the handler
    def _handler_class(self, timeout_s: float):
        page = self

        class Handler(http.server.BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"
            timeout = timeout_s  # a silent client is dropped
            server_version = "lightrig"
            sys_version = ""

            def setup(self):
                super().setup()
                self.rfile.close()  # the standard reader, replaced by one bounded per request head
                self._head = _HeadReader(self.connection, timeout_s)
                self.rfile = io.BufferedReader(self._head)

            def handle_one_request(self):
                self._head.start()
                try:
                    super().handle_one_request()
                except http.client.LineTooLong:  # the head's budget spent on its request line
                    self.close_connection = True
                    try:
                        self.send_error(431)
                    except OSError:
                        pass
                finally:
                    self._head.stop()

            def parse_request(self):
                ok = super().parse_request()  # the headers are read: what follows is not bounded so
                self._head.stop()
                return ok

            def log_message(self, fmt, *args):
                log.debug("http: %s", access.redact(fmt % args))

            def _send(self, code: int, body: bytes, ctype: str, extra: dict | None = None, cache: str = "no-store"):
                self.send_response(code)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", cache)
                self.send_header("X-Content-Type-Options", "nosniff")
                self.send_header("Referrer-Policy", "no-referrer")
                self.send_header("Content-Security-Policy", CSP)
                for k, v in (extra or {}).items():
                    self.send_header(k, v)
                if self.close_connection:  # said, so an HTTP/1.1 client does not reuse the closing connection
                    self.send_header("Connection", "close")
                self.end_headers()
                if self.command != "HEAD":
                    self._write(body)

            def _write(self, data: bytes):
                view = memoryview(data)
                for i in range(0, len(view), WRITE_CHUNK):
                    self.wfile.write(view[i:i + WRITE_CHUNK])

            def _error(self, code: int, message: str):
                self._send(code, json.dumps({"error": message}).encode(), "application/json")

            def _refuse(self, code: int, message: str):
                self.close_connection = True
                self._error(code, message)

            def do_POST(self):  # noqa: N802 (the standard library's names)
                self._refuse(405, "the page is read-only")

            do_PUT = do_DELETE = do_PATCH = do_OPTIONS = do_POST  # noqa: N815

            def do_HEAD(self):  # noqa: N802
                self.do_GET()

            def do_GET(self):  # noqa: N802
                try:
                    self._get()
                except (TimeoutError, BrokenPipeError, ConnectionResetError):
                    self.close_connection = True
                except Exception:  # one request's bug never stops the server (nor the daemon)
                    log.exception("http: error serving %s", access.redact(self.path[:200]))
                    self.close_connection = True
                    try:
                        self._error(500, "internal error")
                    except OSError:
                        pass

            def _get(self):
                if not access.host_ok(self.headers.get("Host"), page.host, page.token is not None):
                    return self._refuse(403, "this page answers only to a loopback host name (127.0.0.1 or localhost)")
                got, in_query = access.request_token(self.path, self.headers, access.cookie_name(page.port))
                if not access.token_ok(page.token, got):
                    body = (b"<!doctype html><meta charset=utf-8><title>lightrig: access token needed</title>"
                            b"<p>This lightrig page needs its access token: open the address lightrig printed when "
                            b"it started (it ends in <code>?token=...</code>).</p>")
                    self.close_connection = True
                    return self._send(401, body, "text/html; charset=utf-8", {"WWW-Authenticate": "Bearer"})
                path = self.path.split("?", 1)[0]
                if in_query and page.token is not None and path == "/":
                    cookie = f"{access.cookie_name(page.port)}={got}; Path=/; HttpOnly; SameSite=Strict"
                    return self._send(303, b"", "text/plain", {"Location": "/", "Set-Cookie": cookie})
                if path == "/" or path == "/index.html":
                    return self._send(200, page._index, "text/html; charset=utf-8", cache="no-cache")
                if path.startswith("/static/"):
                    name = path[len("/static/"):]
                    if name in STATIC:
                        return self._send(200, page._static[name], STATIC[name], cache="no-cache")
                    return self._error(404, "not found")
                if path == "/favicon.ico":
                    return self._send(204, b"", "image/x-icon")
                if path == "/api/state":
                    return self._send(200, page.state_bytes(), "application/json")
                if path == "/api/events":
                    return self._events()
                if path in ("/status", "/status.json"):
                    return self._send(200, page.status_bytes(), "application/json")
                m = re.fullmatch(r"/api/products/([0-9a-f]{1,1020}|-)/([0-9a-f-]{1,80})/(images\.bin|file/([A-Za-z0-9_.]{1,64}))",
                                 path)
                if m:
                    pid, stamp, what, fname = m.groups()
                    if what == "images.bin":
                        both = page.bundle(pid, stamp)
                        if both is not None:
                            if "gzip" in self.headers.get("Accept-Encoding", ""):
                                return self._send(200, both[1], "application/octet-stream", cache="private, max-age=3600",
                                                  extra={"Content-Encoding": "gzip", "Vary": "Accept-Encoding"})
                            return self._send(200, both[0], "application/octet-stream", cache="private, max-age=3600",
                                              extra={"Vary": "Accept-Encoding"})
                    else:
                        opened = page.product_file(pid, stamp, fname)
                        if opened is not None:
                            return self._send_file(opened, PRODUCT_FILES[fname], cache="private, max-age=3600")
                    return self._error(404, "no such products (they may have been replaced: reload the state)")
                if path.startswith("/latest/"):
                    opened = page.latest_file(path[len("/latest/"):])
                    if opened is not None:
                        suffix = path[path.rfind("."):] if "." in path else ""
                        return self._send_file(opened, LATEST_TYPES.get(suffix, "application/octet-stream"))
                return self._error(404, "not found")

            def _send_file(self, opened: tuple[int, int], ctype: str, cache: str = "no-store"):
                """A file from its open descriptor, in pieces: never more than one piece in memory."""
                fd, size = opened
                try:
                    self.send_response(200)
                    for k, v in (("Content-Type", ctype), ("Content-Length", str(size)), ("Cache-Control", cache),
                                 ("X-Content-Type-Options", "nosniff"), ("Referrer-Policy", "no-referrer"),
                                 ("Content-Security-Policy", CSP)):
                        self.send_header(k, v)
                    self.end_headers()
                    if self.command == "HEAD":
                        return
                    sent = 0
                    while sent < size:
                        chunk = os.pread(fd, min(FILE_CHUNK, size - sent), sent)
                        if not chunk:  # cut short since it was opened: the length said cannot be kept
                            self.close_connection = True
                            return
                        self._write(chunk)
                        sent += len(chunk)
                finally:
                    os.close(fd)

            def _events(self):
                if not page._streams.acquire(blocking=False):
                    return self._refuse(503, "too many event streams")
                try:
                    self.close_connection = True
                    self.send_response(200)
                    self.send_header("Connection", "close")  # the stream ends with the connection
                    self.send_header("Content-Type", "text/event-stream")
                    self.send_header("Cache-Control", "no-store")
                    self.send_header("X-Content-Type-Options", "nosniff")
                    self.end_headers()
                    if self.command == "HEAD":  # the headers a stream would have, and no stream
                        return
                    self.wfile.write(b"retry: 1000\n\n")
                    version = None
                    while not page._closing.is_set():
                        now = page.source.version
                        if now != version:
                            data = page.state_bytes()
                            version = now
                            self._write(b"event: state\ndata: " + data + b"\n\n")
                            self.wfile.flush()
                            page._closing.wait(EVENT_GAP_S)
                            continue
                        if page.source.wait(version, HEARTBEAT_S) == version and not page._closing.is_set():
                            self.wfile.write(b": keep-alive\n\n")
                            self.wfile.flush()
                finally:
                    page._streams.release()

        return Handler
