"""The operator page under attack: a hostile network client, and a hostile OUT or products directory.

Each test is a hole found in review (or a check that a suspected one is closed): requests that
trickle or bloat their headers, malformed queries, HEAD on the event stream, files that would be
read whole into memory, bundle builds without bound, products and OUT files with names and values
of every odd kind, and the page process beside its daemon.
"""
from __future__ import annotations

import json
import logging
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from processing.page import files, images
from processing.page import server as server_mod
from processing.page.files import open_dir
from processing.page.images import BundleCache
from processing.page.server import PageServer
from processing.page.source import OutSource, ProductsSource, name_id, stamp_of
from tests.test_page_server import base, get, out_dir  # noqa: F401 (fixtures)

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def products(out_dir, tmp_path) -> Path:  # noqa: F811
    p = tmp_path / "products"
    shutil.copytree(out_dir / "a", p)
    return p


@pytest.fixture
def out_copy(out_dir, tmp_path) -> Path:  # noqa: F811
    o = tmp_path / "out"
    shutil.copytree(out_dir, o, symlinks=True)
    return o


def serve(source, **kw) -> PageServer:
    return PageServer(source, "127.0.0.1", 0, **kw).start()


def closed_within(sock: socket.socket, seconds: float, trickle: bytes = b"") -> float | None:
    """Seconds until the server closes ``sock`` (sending ``trickle`` a byte every 0.2 s), or None."""
    t0 = time.monotonic()
    i = 0
    while time.monotonic() - t0 < seconds:
        r, _, _ = select.select([sock], [], [], 0.2)
        if r:
            try:
                if sock.recv(65536) == b"":
                    return time.monotonic() - t0
            except OSError:
                return time.monotonic() - t0
            continue
        if i < len(trickle):
            try:
                sock.sendall(trickle[i:i + 1])
            except OSError:
                return time.monotonic() - t0
            i += 1
    return None


def assert_no_server_errors(caplog):
    bad = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert not bad, [r.getMessage()[:300] for r in bad]


# ------------------------------------------------------------------ hostile network clients
def test_headers_trickled_a_byte_at_a_time_cannot_hold_a_connection(products):
    # Each recv is bounded by timeout_s, but a client sending one byte per 0.2 s never hits it:
    # without a deadline for the whole request head it held its thread (and a slot) forever.
    srv = serve(ProductsSource(products), timeout_s=1.0)
    try:
        s = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
        trickle = b"GET /api/state HTTP/1.1\r\n" + b"X-Slow: " + b"a" * 200
        took = closed_within(s, 8.0, trickle)
        s.close()
        assert took is not None and took < 5.0, took
        assert get(srv.port, "/api/state")[0] == 200
    finally:
        srv.close()


def test_a_huge_header_block_is_refused_not_buffered(products):
    srv = serve(ProductsSource(products))
    try:
        s = socket.create_connection(("127.0.0.1", srv.port), timeout=10)
        head = b"GET /api/state HTTP/1.1\r\nHost: 127.0.0.1\r\n" + b"".join(
            b"X-%d: %s\r\n" % (i, b"v" * 60000) for i in range(90))  # 5 MB: under the stdlib's own limits
        try:
            s.sendall(head + b"\r\n")
        except OSError:
            pass  # refused (and closed) before the client finished sending
        reply = s.recv(4096)
        s.close()
        assert reply.startswith(b"HTTP/1.1 431"), reply[:80]
    finally:
        srv.close()


def test_a_query_with_many_fields_is_an_answer_not_a_logged_server_error(products, caplog):
    srv = serve(ProductsSource(products))
    try:
        with caplog.at_level(logging.DEBUG, logger="processing.page"):
            status, _, _ = get(srv.port, "/api/state?" + "&".join(f"f{i}=1" for i in range(40)))
        assert status == 200
        assert_no_server_errors(caplog)
    finally:
        srv.close()


def test_a_cookie_header_costs_no_cpu_to_read(products):
    # http.cookies unquotes in quadratic time (CVE-2024-7592): an 8 KB header of backslashes cost
    # 0.4 s of CPU, holding the interpreter lock, before the token was even compared.
    from processing.page import access

    evil = {"Cookie": 'x="' + "\\\\" * 3900 + '"'}  # under the 8 KB that used to be parsed
    t0 = time.process_time()
    for _ in range(5):
        assert access.request_token("/", evil, "lightrig_token_1") == (None, False)
    assert time.process_time() - t0 < 0.1
    jar = {"Cookie": 'other=1; lightrig_token_1=abcdefghijklmnop-0123; lightrig_token_2="q"'}
    assert access.request_token("/", jar, "lightrig_token_1") == ("abcdefghijklmnop-0123", False)
    srv = PageServer(ProductsSource(products), "0.0.0.0", 0, token="abcdefghijklmnop-0123").start()
    try:
        name = access.cookie_name(srv.port)
        assert get(srv.port, "/api/state", {"Cookie": f"a=b; {name}=abcdefghijklmnop-0123"})[0] == 200
        assert get(srv.port, "/api/state", {"Cookie": f"{name}=abcdefghijklmnop-0124"})[0] == 401
    finally:
        srv.close()


def test_the_token_never_reaches_the_logs(products, caplog, monkeypatch):
    token = "a-very-secret-token-0123456789"
    srv = PageServer(ProductsSource(products), "0.0.0.0", 0, token=token).start()
    try:
        with caplog.at_level(logging.DEBUG, logger="processing.page"):
            assert get(srv.port, f"/?token={token}")[0] == 303
            assert get(srv.port, f"/static/app.js?x=1&token={token}")[0] == 200
            monkeypatch.setattr(srv, "state_bytes", lambda: 1 / 0)  # a bug while serving: logged with the path
            assert get(srv.port, f"/api/state?token={token}")[0] == 500
        assert caplog.records
        for r in caplog.records:
            assert token not in r.getMessage() and token not in (r.exc_text or ""), r.getMessage()
    finally:
        srv.close()


def test_head_of_the_event_stream_is_headers_only(products):
    srv = serve(ProductsSource(products))
    try:
        s = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
        s.sendall(b"HEAD /api/events HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        data = b""
        took = None
        t0 = time.monotonic()
        while time.monotonic() - t0 < 4:
            r, _, _ = select.select([s], [], [], 0.2)
            if r:
                chunk = s.recv(65536)
                if not chunk:
                    took = time.monotonic() - t0
                    break
                data += chunk
        s.close()
        head, _, body = data.partition(b"\r\n\r\n")
        assert head.startswith(b"HTTP/1.1 200") and b"text/event-stream" in head
        assert body == b"" and took is not None, (body[:100], took)
    finally:
        srv.close()


def test_a_stream_reader_that_never_reads_is_dropped(out_copy):
    # Sound already (sendall is bounded by the timeout); kept so that it stays so.
    for i in range(100):  # a state of some 200 KB: a few events fill the socket's buffers
        (out_copy / "quarantine" / f"q{i}").mkdir(parents=True)
        (out_copy / "quarantine" / f"q{i}" / "reason.txt").write_text(f"{i} " + "r" * 1990 + "\nkind: k\n")
    src = OutSource(out_copy)
    srv = serve(src, timeout_s=1.0, max_connections=4, max_streams=1)
    try:
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # before connecting: a small window
        s.connect(("127.0.0.1", srv.port))
        s.sendall(b"GET /api/events HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        t0 = time.monotonic()
        while time.monotonic() - t0 < 8:
            src.poke()  # a new state for every stream, again and again: the stuck one's buffers fill
            time.sleep(0.1)
            probe = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
            probe.sendall(b"GET /api/events HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            first = probe.recv(12)
            probe.close()
            if first.startswith(b"HTTP/1.1 200"):  # the only stream slot came back: the stuck one was dropped
                break
        else:
            raise AssertionError("a stream that never reads kept its slot")
        s.close()
    finally:
        srv.close()




ENCODED_PROBES = [b"/latest/..%2fstatus.json", b"/latest/%2e%2e/status.json", b"/latest/%252e%252e/status.json",
                  b"/latest/..\\status.json", b"/latest/%c0%ae%c0%ae/status.json", b"/latest/\xc0\xae\xc0\xae/status.json",
                  b"/latest/maps.json%00.png", b"/latest/maps.json\x00", b"/latest/..", b"/latest/.", b"/latest/",
                  b"/latest/\xef\xbc\x8e\xef\xbc\x8e/status.json", b"//latest/../status.json", b"/static/app.js/",
                  b"/static//app.js", b"/static/../source.py", b"/STATIC/app.js", b"/latest/.lightrig-daemon",
                  b"http://127.0.0.1/latest/../status.json", b"/api/products/-/x/file/../../status.json",
                  b"/api/products/2e2e/0-0-0/file/maps.json", b"/api/products/2f6574632f706173737764/0/images.bin"]


def test_encoded_traversals_reach_nothing(out_copy, tmp_path):
    # Sound already (no route decodes its path; names are matched whole): kept so that it stays so.
    (out_copy / "status.json").write_text('{"state": "idle", "secret": "status-secret"}')
    srv = serve(OutSource(out_copy))
    try:
        for target in ENCODED_PROBES:
            s = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
            s.sendall(b"GET " + target + b" HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
            reply = b""
            while chunk := s.recv(65536):
                reply += chunk
            s.close()
            assert reply.split(b" ", 2)[1] in (b"400", b"404"), (target, reply[:100])
            assert b"status-secret" not in reply and b"import" not in reply, target
    finally:
        srv.close()


def test_two_pages_on_one_host_keep_their_own_cookies(products):
    # Cookies are kept by host, not port: with one cookie name, opening a second page (another
    # rig's daemon on the same machine) overwrote the first one's token, which then refused the browser.
    import http.cookiejar
    import urllib.request

    jar = http.cookiejar.CookieJar()
    opener = urllib.request.build_opener(urllib.request.HTTPCookieProcessor(jar))
    tokens = ["first-page-token-0123456789", "second-page-token-0123456789"]
    servers = [PageServer(ProductsSource(products), "0.0.0.0", 0, token=t).start() for t in tokens]
    try:
        for srv, t in zip(servers, tokens):
            assert opener.open(f"http://127.0.0.1:{srv.port}/?token={t}", timeout=10).status == 200  # via the 303
        for srv in servers:
            assert opener.open(f"http://127.0.0.1:{srv.port}/api/state", timeout=10).status == 200
    finally:
        for srv in servers:
            srv.close()


def test_ipv6_loopback_binds_and_checks_its_host_names(products):
    with pytest.raises(ValueError, match="token"):
        PageServer(ProductsSource(products), "::", 0)
    srv = PageServer(ProductsSource(products), "::1", 0).start()
    try:
        assert srv.url == f"http://[::1]:{srv.port}/"
        assert get(srv.port, "/api/state", {"Host": f"[::1]:{srv.port}"}, host="::1")[0] == 200
        for bad in ("evil.example", "[::2]:1", "localhost.evil.example"):
            assert get(srv.port, "/api/state", {"Host": bad}, host="::1")[0] == 403, bad
    finally:
        srv.close()


def test_event_streams_are_capped_and_never_starve_page_requests(products):
    srv = serve(ProductsSource(products), max_connections=8, max_streams=3)
    streams = []
    try:
        for _ in range(3):
            s = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
            s.sendall(b"GET /api/events HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            assert s.recv(12) == b"HTTP/1.1 200"
            streams.append(s)
        assert get(srv.port, "/api/events")[0] == 503  # the fourth
        for _ in range(4):
            assert get(srv.port, "/api/state")[0] == 200  # the page itself is still served
    finally:
        for s in streams:
            s.close()
        srv.close()

# ------------------------------------------------------------------ files read whole, builds without bound
def test_large_files_are_streamed_not_read_into_memory(products):
    with open(products / "big.exr", "wb") as f:
        f.truncate(256 << 20)  # sparse: costs no disk
    srv = serve(ProductsSource(products))
    tracemalloc.start()
    try:
        s = socket.create_connection(("127.0.0.1", srv.port), timeout=10)
        s.sendall(b"GET /latest/big.exr HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        got = b""
        while len(got) < (2 << 20):
            chunk = s.recv(1 << 20)
            assert chunk, got[:200]
            got += chunk
        assert got.startswith(b"HTTP/1.1 200") and b"Content-Length: %d" % (256 << 20) in got
        _, peak = tracemalloc.get_traced_memory()
        s.close()
        assert peak < 64 << 20, f"{peak / 2**20:.0f} MiB held to serve one file"
    finally:
        tracemalloc.stop()
        srv.close()


def test_image_bundles_are_built_a_few_at_a_time(out_copy, monkeypatch):
    names = [f"p{i}" for i in range(6)]
    for n in names:
        shutil.copytree(out_copy / "a", out_copy / n)
    running, most = [0], [0]
    lock = threading.Lock()
    real = server_mod.build_bundle

    def counting(pdir, maps):
        with lock:
            running[0] += 1
            most[0] = max(most[0], running[0])
        try:
            time.sleep(0.15)
            return real(pdir, maps)
        finally:
            with lock:
                running[0] -= 1

    monkeypatch.setattr(server_mod, "build_bundle", counting)
    srv = serve(OutSource(out_copy))
    try:
        paths = []
        for n in names:
            with open_dir(out_copy / n) as d:
                paths.append(f"/api/products/{name_id(n)}/{stamp_of(d)}/images.bin")
        codes = []
        threads = [threading.Thread(target=lambda p=p: codes.append(get(srv.port, p)[0])) for p in paths]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        assert codes == [200] * len(names)
        assert most[0] <= server_mod.BUILD_SLOTS < len(names), most[0]
    finally:
        srv.close()


def test_a_bundle_already_made_costs_no_parse_of_maps_json(products, monkeypatch):
    # maps.json (up to the JSON cap: megabytes in a hostile directory) was parsed at every request
    # for the bundle, made or not: a client asking in a loop, on every connection, cost that much.
    srv = serve(ProductsSource(products))
    try:
        path = json.loads(get(srv.port, "/api/state")[2])["products"]["files"]["images"]
        assert get(srv.port, path)[0] == 200
        reads = []
        real = files.SafeDir.read_json
        monkeypatch.setattr(files.SafeDir, "read_json", lambda self, name, *a: reads.append(name) or real(self, name, *a))
        for _ in range(5):
            assert get(srv.port, path)[0] == 200
        assert reads == []
    finally:
        srv.close()


def test_a_failed_build_leaves_nothing_behind():
    cache = BundleCache()
    for i in range(5):
        with pytest.raises(OSError):
            cache.get(("x", str(i)), lambda: (_ for _ in ()).throw(OSError("broken")))
    assert not cache._making


def test_masks_of_the_wrong_kind_are_not_decoded(products):
    import cv2

    cv2.imwrite(str(products / "masks.png"), np.zeros((16, 32, 4), np.uint16))  # 16-bit RGBA: 8x the bytes
    with open_dir(products) as d:
        assert d.read_png_mask("masks.png") is None
    cv2.imwrite(str(products / "masks.png"), np.zeros((16, 32), np.uint8))
    with open_dir(products) as d:
        assert d.read_png_mask("masks.png").shape == (16, 32)


def test_an_exr_that_decodes_to_too_many_bytes_is_refused(products, monkeypatch):
    import OpenEXR

    px = np.zeros((32, 64), np.float32)
    chans = {c: px for c in ["R", "G", "B"] + [f"x{i}" for i in range(40)]}
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, chans) as f:
        f.write(str(products / "wide.exr"))
    monkeypatch.setattr(files, "MAX_MAP_DECODED_BYTES", 64 * 32 * 4 * 20)  # this map's 43 channels are past it
    with open_dir(products) as d:
        assert d.read_map("wide.exr") is None
        assert d.read_map("irradiance.exr") is not None  # an ordinary map is not


# ------------------------------------------------------------------ hostile products directories
DEEP = "[" * 100000 + "]" * 100000
HOSTILE_MAPS = {
    "nul in a name": {"lights": "lig\u0000hts.json", "radiance": "rad\u0000.exr"},
    "lone surrogate": {"lights": "\ud800", "daemon": {"take": "\udfff\ud800<b>"}},
    "timings a list": {"timings_s": [1, 2]},
    "timings strings": {"timings_s": {"merge": "5", "x": None}},
    "huge integers": {"clipped_pixels": 10 ** 400, "unobserved_solid_angle_sr": 10 ** 400,
                      "timings_s": {"merge": 10 ** 400}},
    "roughness not a number": {"specular": [{"file": "specular_r0250.exr", "roughness": "rough"}]},
    "specular by the thousand": {"specular": [{"file": "specular_r0250.exr", "roughness": i / 3000} for i in range(3000)]},
    "names out of the directory": {"radiance": "../a/radiance.exr", "irradiance": "/etc/passwd",
                                   "lights": "..", "masks": "/dev/zero"},
    "wrong types": {"specular": {"file": 1}, "warnings": "w", "daemon": [1], "skipped": [1], "unchanged": "x",
                    "change": 5, "masks": 7},
}


def _write_maps(products: Path, extra) -> None:
    maps = json.loads((products / "maps.json").read_text())
    if isinstance(extra, str):
        (products / "maps.json").write_text(extra)
        return
    maps.update(extra)
    (products / "maps.json").write_text(json.dumps(maps))


@pytest.mark.parametrize("case", sorted(HOSTILE_MAPS) + ["deep nesting", "nearly too deep"])
def test_a_hostile_maps_json_never_breaks_the_page(products, case, caplog):
    if case == "deep nesting":
        _write_maps(products, '{"change": ' + DEEP + "}")
    elif case == "nearly too deep":
        _write_maps(products, {"change": json.loads("[" * 900 + "]" * 900)})
    else:
        _write_maps(products, HOSTILE_MAPS[case])
    srv = serve(ProductsSource(products))
    try:
        with caplog.at_level(logging.WARNING, logger="processing.page"):
            status, _, body = get(srv.port, "/api/state")
            assert status == 200, body[:300]
            st = json.loads(body)
            assert get(srv.port, "/status")[0] == 200
            if st["products"] is not None:
                status, _, data = get(srv.port, st["products"]["files"]["images"])
                assert status in (200, 404)
                if status == 200:
                    header, imgs = images.parse_bundle(data)
                    assert len(header["images"]) <= 3 + images.MAX_LEVELS + 1
                assert get(srv.port, "/latest/maps.json")[0] == 200
        assert_no_server_errors(caplog)
    finally:
        srv.close()


def test_hostile_lights_json_never_breaks_the_page(products, caplog):
    for lights in ({"lights": 5}, {"lights": True}, {"lights": [{"direction": [10 ** 400, 0, 0]}]},
                   {"lights": [{"direction": [0, 1, 0], "angular_radius_deg": 10 ** 400, "irradiance": [10 ** 400, 1, 1]}]},
                   {"lights": [{"direction": "abc"}, {"direction": [0, 0]}, {"direction": [1e308, 1e308, 1e308]}]}):
        (products / "lights.json").write_text(json.dumps(lights))
        os.utime(products / "maps.json")
        src = ProductsSource(products)
        with caplog.at_level(logging.WARNING, logger="processing.page"):
            st = src.state()
        json.dumps(st, allow_nan=False)
    assert_no_server_errors(caplog)


# ------------------------------------------------------------------ hostile OUT directories
def _journal(out: Path, lines: list[str]) -> None:
    with open(out / ".lightrig-daemon" / "journal.jsonl", "a") as f:
        for line in lines:
            f.write(line + "\n")


def _state_ok(out: Path) -> dict:
    srv = serve(OutSource(out))
    try:
        status, _, body = get(srv.port, "/api/state")
        assert status == 200, body[:300]
        assert get(srv.port, "/status")[0] == 200
        return json.loads(body)
    finally:
        srv.close()


def test_a_state_that_cannot_be_built_is_said_not_a_dead_page(out_copy, monkeypatch, caplog):
    # Whatever is not foreseen (a bug, a file of a new kind): before, /api/state answered 500 and
    # every event stream died at each change; now the page says why and keeps its streams.
    src = OutSource(out_copy)
    monkeypatch.setattr(src, "build_state", lambda: 1 / 0)
    srv = serve(src)
    try:
        with caplog.at_level(logging.ERROR, logger="processing.page"):
            for _ in range(3):
                status, _, body = get(srv.port, "/api/state")
                assert status == 200 and "cannot be built" in json.loads(body)["error"]
        assert len([r for r in caplog.records if r.levelno >= logging.ERROR]) == 1  # not once per request
    finally:
        srv.close()


def test_hostile_journal_lines_never_break_the_page(out_copy, caplog):
    _journal(out_copy, [
        '{"event": "published", "take": "\\ud800", "outcome": "products"}',
        '{"event": "published", "take": "a", "outcome": "products", "stages_ms": {"merge": "5", "x": [1]}}',
        '{"event": "published", "take": "a\\u0000b", "outcome": "products", "latency_ms": 1e999}',
        '{"event": "published", "take": "a", "outcome": "unchanged", "latency_ms": ' + "9" * 400 + "}",
        '{"event": "quarantined", "take": "q", "reason": {"x": 1}, "kind": [1]}',
        '{"event": "published", "take": "x", "deep": ' + DEEP + "}",
        "\xff\xfe not json",
    ])
    with caplog.at_level(logging.WARNING, logger="processing.page"):
        st = _state_ok(out_copy)
    assert len(st["history"]) >= 5
    assert_no_server_errors(caplog)


def test_status_json_is_read_once_per_change_not_per_request(out_copy, monkeypatch):
    # /status parsed status.json (up to the JSON cap in a hostile OUT) for every request.
    src = OutSource(out_copy)
    srv = serve(src)
    try:
        time.sleep(0.5)  # the poller's first look (it pokes once, having nothing to compare with)
        reads = []
        real = files.SafeDir.read_json
        monkeypatch.setattr(files.SafeDir, "read_json", lambda self, name, *a: reads.append(name) or real(self, name, *a))
        for _ in range(5):
            assert get(srv.port, "/status")[0] == 200
        assert reads.count("status.json") == 1
        src.poke()
        assert json.loads(get(srv.port, "/status")[2])["state"] == "stopped" and reads.count("status.json") == 2
    finally:
        srv.close()


def test_a_journal_that_is_not_a_file_never_breaks_the_page(out_copy):
    j = out_copy / ".lightrig-daemon" / "journal.jsonl"
    j.unlink()
    os.mkfifo(j)  # opened, then read: a FIFO cannot be read at an offset
    assert _state_ok(out_copy)["history"] == []
    j.unlink()
    j.mkdir()
    assert _state_ok(out_copy)["history"] == []


def test_history_products_with_odd_maps_never_break_the_page(out_copy, caplog):
    for name, extra in (("a", {"skipped": [1], "unchanged": "x", "timings_s": []}),
                        ("b", {"skipped": "s", "change": {"x": DEEP[:1000]}, "timings_s": {"a": "1"}})):
        _write_maps(out_copy / name, extra)
    _journal(out_copy, ['{"event": "published", "take": "a", "outcome": "unchanged"}',
                        '{"event": "published", "take": "b", "outcome": "products"}'])
    with caplog.at_level(logging.WARNING, logger="processing.page"):
        _state_ok(out_copy)
    assert_no_server_errors(caplog)


def test_hostile_status_json_never_breaks_the_page(out_copy):
    for doc in ('{"state": "idle", "counts": ' + DEEP + "}", '{"pid": ' + "9" * 400 + ', "started": 5}',
                '{"state": [1], "latest": "../a", "counts": "x", "last_update": 5}', "[1, 2]", "\x00"):
        (out_copy / "status.json").write_text(doc)
        _state_ok(out_copy)


def test_what_a_hostile_out_puts_in_the_state_is_bounded(out_copy):
    blob = "x" * (1 << 20)
    names = []
    for i in range(8):
        n = f"big{i}"
        shutil.copytree(out_copy / "a", out_copy / n)
        _write_maps(out_copy / n, {"change": {"reason": blob}, "skipped": {"k": blob}})
        names.append(n)
    _journal(out_copy, [json.dumps({"event": "published", "take": n, "outcome": "products", "stages_ms": {"m": 1}})
                        for n in names])
    q = out_copy / "quarantine"
    for i in range(20):
        (q / f"long{i}").mkdir(parents=True, exist_ok=True)
        (q / f"long{i}" / "reason.txt").write_text("r" * 60000 + "\nkind: k\n")
    srv = serve(OutSource(out_copy))
    try:
        status, _, body = get(srv.port, "/api/state")
        assert status == 200 and len(body) < (1 << 20), len(body)
    finally:
        srv.close()


def _outside(tmp_path: Path) -> Path:
    o = tmp_path / "outside"
    o.mkdir()
    (o / "maps.json").write_text('{"secret": "outside-secret", "radiance": "radiance.exr"}')
    (o / "preview.jpg").write_bytes(b"outside-secret")
    (o / "reason.txt").write_text("outside-secret\nkind: outside-secret\n")
    return o


def test_links_in_out_and_quarantine_are_never_followed(out_copy, tmp_path):
    # Sound already (every open is O_NOFOLLOW from a directory descriptor): kept so that it stays so.
    o = _outside(tmp_path)
    os.symlink(o, out_copy / "quarantine" / "linked-take")  # a quarantined "take" that is a link
    (out_copy / "quarantine" / "real-take").mkdir()
    os.symlink(o / "reason.txt", out_copy / "quarantine" / "real-take" / "reason.txt")  # a linked reason
    latest = os.readlink(out_copy / "latest")
    os.unlink(out_copy / "latest")
    os.symlink(o, out_copy / "latest")  # latest pointing out of OUT (absolute)
    (out_copy / "status.json").write_text(json.dumps({"state": "idle", "latest": str(o)}))
    srv = serve(OutSource(out_copy))
    try:
        for path in ("/api/state", "/status", "/latest/maps.json", "/latest/preview.jpg"):
            status, _, body = get(srv.port, path)
            assert b"outside-secret" not in body, path
        st = json.loads(get(srv.port, "/api/state")[2])
        assert st["products"] is None and {q["take"] for q in st["quarantine"]} & {"linked-take", "real-take"} == set()
    finally:
        srv.close()
        os.unlink(out_copy / "latest")
        os.symlink(latest, out_copy / "latest")


def test_products_swapped_for_a_link_while_served_never_leak(out_copy, tmp_path):
    # Sound already: what was checked is what is read (descriptors, not paths). A thread swaps the
    # latest products for a link out of OUT and back, as fast as it can, while a client reads.
    o = _outside(tmp_path)
    shutil.copy(out_copy / "a" / "radiance.exr", o / "radiance.exr")
    name = os.readlink(out_copy / "latest")
    real, spare = out_copy / name, out_copy / (name + ".real")
    stop = threading.Event()

    def swap():
        while not stop.is_set():
            os.rename(real, spare)
            os.symlink(o, real)
            os.unlink(real)
            os.rename(spare, real)

    srv = serve(OutSource(out_copy))
    t = threading.Thread(target=swap, daemon=True)
    try:
        st = json.loads(get(srv.port, "/api/state")[2])
        p = st["products"]
        paths = ["/latest/maps.json", "/latest/preview.jpg", p["files"]["preview"], p["files"]["images"],
                 f"/api/products/{p['id']}/{p['stamp']}/file/maps.json"]
        t.start()
        t0 = time.monotonic()
        n = 0
        while time.monotonic() - t0 < 1.5:
            for path in paths:
                _, _, body = get(srv.port, path)
                assert b"outside-secret" not in body, path
                n += 1
        assert n > 20
    finally:
        stop.set()
        t.join(5)
        srv.close()


def test_names_of_any_bytes_and_markup_reach_the_state_as_text(out_copy):
    names = ["<img src=x onerror=alert(1)>", "line\nbreak", "quote\"'&", os.fsdecode(b"bad-\xff\xfe-utf8")]
    for n in names:
        (out_copy / "quarantine" / n).mkdir(parents=True)
        (out_copy / "quarantine" / n / "reason.txt").write_text("<script>alert(2)</script>\nkind: <b>x</b>\n")
    st = _state_ok(out_copy)
    got = {q["take"] for q in st["quarantine"]}
    assert set(names) <= got
    assert {q["id"] for q in st["quarantine"]} >= {name_id(n) for n in names}



def test_markup_in_names_and_odd_status_values_render_as_text_in_a_browser(out_copy, tmp_path):
    from tests.test_page_browser import CHROMIUM_ARGS, chromium_path, open_page, wait_for

    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail("Playwright is not installed: pip install 'playwright>=1.50' (make test does it)")
    names = ['<img src=x onerror="window.pwned=1">', "<script>window.pwned=2<\\script>",
             os.fsdecode(b"bytes-\xff\xfe")]
    for n in names:
        (out_copy / "quarantine" / n).mkdir(parents=True)
        (out_copy / "quarantine" / n / "reason.txt").write_text("<img src=x onerror=window.pwned=3>\nkind: <b>k</b>\n")
    (out_copy / "status.json").write_text(json.dumps({
        "state": "<b>odd</b>", "pid": os.getpid(), "counts": "x", "last_update": 5, "queue_length": {"a": 1},
        "last_error": {"message": "<img src=x onerror=window.pwned=4>", "time": [1]}, "in_hand": {"x": 1}}))
    _journal(out_copy, [json.dumps({"event": "published", "take": "<svg onload=window.pwned=5>", "outcome": "<i>o</i>",
                                    "stages_ms": {"<b>": 1}})])
    srv = serve(OutSource(out_copy))
    try:
        with sync_playwright() as p:
            b = p.chromium.launch(executable_path=chromium_path(), args=CHROMIUM_ARGS)
            page, problems = open_page(b, srv.url)
            try:
                wait_for(page, "window.lightrig.events > 0 && document.querySelectorAll('#quarantine tbody tr').length >= 4")
            except AssertionError:
                raise AssertionError((problems, page.evaluate("document.body.innerText.slice(0, 3000)"))) from None
            shown = page.evaluate("[...document.querySelectorAll('#quarantine tbody tr td:nth-child(2)')]"
                                  ".map(t => t.textContent)")
            assert set(names) <= set(shown)
            assert page.evaluate("window.pwned") is None
            assert page.evaluate("document.querySelectorAll('main img, main script, main svg image').length") == 1  # #preview
            assert "<svg onload=window.pwned=5>" in page.locator("#history tbody").inner_text()
            page.screenshot(path=str(tmp_path / "page-hostile-names.png"), full_page=True)
            assert not [x for x in problems if "images.bin" not in x], problems
            page.close()
            b.close()
    finally:
        srv.close()

# ------------------------------------------------------------------ the page process beside its daemon
CHILD = """
import os, sys, time
sys.path.insert(0, {repo!r})
from processing.page.process import PageProcess
p = PageProcess({out!r}, "127.0.0.1", 0, None, 8, 2.0)
print(p.proc.pid, p.port, flush=True)
time.sleep(60)
"""


def test_the_page_process_ends_with_its_daemon_even_when_killed(out_copy):
    child = subprocess.Popen([sys.executable, "-c", CHILD.format(repo=str(REPO), out=str(out_copy))],
                             stdout=subprocess.PIPE, text=True)
    try:
        page_pid, port = (int(x) for x in child.stdout.readline().split())
        assert get(port, "/api/state")[0] == 200
        child.kill()  # the daemon dies without closing anything
        child.wait(10)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 10:
            try:
                os.kill(page_pid, 0)
            except ProcessLookupError:
                break
            with open(f"/proc/{page_pid}/stat") as f:
                if f.read().split(") ", 1)[1].startswith("Z"):
                    break  # exited (a zombie until init reaps it)
            time.sleep(0.05)
        else:
            os.kill(page_pid, signal.SIGKILL)
            raise AssertionError("the page process outlived its daemon")
    finally:
        if child.poll() is None:
            child.kill()


def test_a_stopped_page_process_never_blocks_the_daemon(out_copy):
    from processing.page.process import PageProcess

    p = PageProcess(out_copy, "127.0.0.1", 0, None, 8, 2.0)
    try:
        os.kill(p.proc.pid, signal.SIGSTOP)
        t0 = time.monotonic()
        for _ in range(200000):  # far more than the pipe holds
            p.poke()
        assert time.monotonic() - t0 < 10
        os.kill(p.proc.pid, signal.SIGCONT)
        assert get(p.port, "/api/state")[0] == 200
    finally:
        os.kill(p.proc.pid, signal.SIGCONT)
        p.close()


def test_a_client_resetting_mid_request_leaves_no_traceback(products, capfd):
    # The standard library prints a traceback to stderr (for the daemon's page: the daemon's log)
    # for an error out of a connection: any client could fill the log with resets.
    srv = serve(ProductsSource(products))
    try:
        for _ in range(5):
            s = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
            s.sendall(b"GET /api/state HTTP/1.1\r\nHost: 127.0")
            s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
            s.close()  # RST
        time.sleep(0.3)
        assert get(srv.port, "/api/state")[0] == 200
    finally:
        srv.close()
    err = capfd.readouterr().err
    assert "Traceback" not in err, err[-2000:]


def test_the_page_process_never_imports_code_from_the_daemons_working_directory(out_copy, tmp_path, monkeypatch):
    # `python -m` puts the working directory first on sys.path: a daemon started in a folder that
    # others can write (a shared shoot folder) ran their processing/__init__.py in its page process.
    from processing.page.process import PageProcess

    evil = tmp_path / "cwd"
    (evil / "processing").mkdir(parents=True)
    marker = tmp_path / "pwned"
    (evil / "processing" / "__init__.py").write_text(f"open({str(marker)!r}, 'w').write('ran')\n")
    monkeypatch.chdir(evil)
    p = None
    try:
        p = PageProcess(out_copy, "127.0.0.1", 0, None, 8, 2.0)
        assert get(p.port, "/api/state")[0] == 200
    finally:
        if p is not None:
            p.close()
    assert not marker.exists()


def test_view_notices_a_daemon_killed_outright(out_copy):
    # Not an attack, found on the way: status.json does not change when its daemon is killed, so
    # `lightrig view OUT` showed it running for as long as the page was open.
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (out_copy / "status.json").write_text(json.dumps({"state": "idle", "pid": proc.pid}))
        src = OutSource(out_copy)
        srv = serve(src)
        try:
            time.sleep(0.5)  # the poller's first look (it pokes once, having nothing to compare with)
            assert json.loads(get(srv.port, "/api/state")[2])["daemon"]["running"] is True
            proc.kill()
            proc.wait(10)
            t0 = time.monotonic()
            while json.loads(get(srv.port, "/api/state")[2])["daemon"]["running"]:
                assert time.monotonic() - t0 < 10, "still shown running"
                time.sleep(0.05)
        finally:
            srv.close()
    finally:
        if proc.poll() is None:
            proc.kill()


def test_a_refused_request_says_the_connection_closes(products):
    """A 401 / 403 / 405 closes its connection and says so: an HTTP/1.1 client that reuses it would
    otherwise get a reset on its next request (seen from Playwright in CI)."""
    import http.client

    srv = PageServer(ProductsSource(products), "0.0.0.0", 0, token="k" * 24).start()
    try:
        c = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=10)
        c.request("GET", "/api/state")
        r = c.getresponse()
        r.read()
        assert r.status == 401 and r.getheader("Connection") == "close"
        c.close()
        c = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=10)
        c.request("POST", "/api/state", headers={"Authorization": "Bearer " + "k" * 24})
        r = c.getresponse()
        r.read()
        assert r.status == 405 and r.getheader("Connection") == "close"
        c.close()
    finally:
        srv.close()
