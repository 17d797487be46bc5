"""The operator page's server and what it serves, over real sockets: the reference balls against
analytic cases, the image bundle against the products, access rules, traversal and link escapes,
bounds, the event stream, and `lightrig view`."""
from __future__ import annotations

import http.client
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from processing.daemon.service import Daemon, DaemonConfig, load_config
from processing.page import access, balls
from processing.page.images import MASK_CLIPPED, MASK_FILLED, parse_bundle, shrink_mask
from processing.page.server import PageServer
from processing.page.source import OutSource, ProductsSource, id_name, light_rows, name_id
from processing.sphere import equirect
from tests.test_daemon import FAST
from tests.test_daemon_takes import base_take, broken_take, copy_take

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    return base_take(tmp_path_factory.mktemp("takes"))


@pytest.fixture(scope="module")
def out_dir(tmp_path_factory, base) -> Path:
    """A daemon's OUT after two good takes and one bad one (the daemon stopped)."""
    root = tmp_path_factory.mktemp("page")
    cfg = root / "scene.toml"
    cfg.write_text(FAST)
    profile, config = load_config(cfg)
    (root / "in").mkdir()
    copy_take(base, root / "in" / "a")
    copy_take(base, root / "in" / "b", exposure_scale=2.0)  # the light halved: changed, reprocessed
    broken_take(base, root / "in" / "c-bad", "garbage_png")
    with Daemon(root / "in", root / "out", profile, config) as d:
        d.run(until_idle=True)
    return root / "out"


def get(port: int, path: str, headers: dict | None = None, method: str = "GET", host: str = "127.0.0.1"):
    c = http.client.HTTPConnection(host, port, timeout=10)
    try:
        c.request(method, path, headers=headers or {})
        r = c.getresponse()
        return r.status, dict(r.getheaders()), r.read()
    finally:
        c.close()


@pytest.fixture
def served(out_dir):
    srv = PageServer(OutSource(out_dir), "127.0.0.1", 0).start()
    yield srv
    srv.close()


# ------------------------------------------------------------------ reference balls
def test_balls_in_a_uniform_room_are_flat():
    env = np.full((32, 64, 3), 2.5, np.float32)
    g = balls.grey_ball(env, 40)
    c = balls.chrome_ball(env, 40)
    _, inside = balls.ball_normals(40)
    assert np.allclose(g[inside], 0.18 * 2.5, rtol=1e-5) and np.allclose(c[inside], 2.5, rtol=1e-5)
    assert np.all(g[~inside] == balls.BACKGROUND) and np.all(c[~inside] == balls.BACKGROUND)
    assert 0.75 < inside.mean() < 0.8  # pi / 4 of the square


def test_the_chrome_ball_centre_reflects_behind_the_camera_and_its_rim_what_is_in_front():
    h = 64
    d = equirect.directions(h)
    env = np.zeros((h, 2 * h, 3), np.float32)
    env[d[..., 2] > 0.95] = (1.0, 0.0, 0.0)  # behind the camera (+Z): red
    env[d[..., 2] < -0.95] = (0.0, 0.0, 1.0)  # in front of it (-Z): blue
    c = balls.chrome_ball(env, 101)
    assert c[50, 50, 0] > 0.9 and c[50, 50, 2] == 0.0
    # r = v - 2 (v.n) n reaches -Z near the silhouette: a normal at 80 degrees from the view turns the ray by 160
    n, inside = balls.ball_normals(101)
    rim = inside & (n[..., 2] < np.cos(np.radians(82))) & (n[..., 2] > 0.02)
    assert rim.any() and np.mean(c[rim][:, 2] > 0.5) > 0.9


def test_the_grey_ball_is_brightest_where_its_normal_faces_the_light():
    h = 64
    d = equirect.directions(h)
    sun = np.array([0.6, 0.8, 0.0])
    env = np.repeat(np.where((d @ sun > 0.99)[..., None], 50.0, 0.1), 3, axis=-1).astype(np.float32)
    from processing.bake.reference import irradiance  # brute-force cosine integral

    irr = np.asarray(irradiance(env, equirect.directions(16).reshape(-1, 3)), np.float32).reshape(16, 32, 3)
    g = balls.grey_ball(irr, 81)
    n, inside = balls.ball_normals(81)
    lum = np.where(inside, g[..., 1], -np.inf)
    i, j = np.unravel_index(np.argmax(lum), lum.shape)
    # The ball's brightest normal is the visible one closest to the sun (the sun has z = 0: on the rim).
    assert n[i, j] @ sun > 0.97


# ------------------------------------------------------------------ what is shown
def test_the_bundle_holds_the_products_maps_scaled_and_the_masks(served, out_dir):
    from processing.formats.products import read_equirect

    st = json.loads(get(served.port, "/api/state")[2])
    p = st["products"]
    assert p["take"] == "b" and p["id"] == name_id("b")
    status, headers, body = get(served.port, p["files"]["images"])
    assert status == 200 and "Content-Encoding" not in headers
    import gzip

    status, headers, packed = get(served.port, p["files"]["images"], {"Accept-Encoding": "gzip, deflate, br"})
    assert headers["Content-Encoding"] == "gzip" and gzip.decompress(packed) == body and len(packed) < len(body)
    header, images = parse_bundle(body)
    scale = header["exposure_scale"]
    rad = read_equirect(out_dir / "b" / "radiance.exr")
    env = images["env"].astype(np.float32) / scale
    want = equirect.resample_area(rad, env.shape[0]) if rad.shape[0] > env.shape[0] else rad
    assert env.shape == want.shape
    assert np.allclose(env, want, rtol=2e-3, atol=1e-6 / scale)  # float16's precision
    irr = read_equirect(out_dir / "b" / "irradiance.exr")
    assert np.allclose(images["irradiance"].astype(np.float32) / scale, irr, rtol=2e-3, atol=1e-6 / scale)
    names = {im["name"] for im in header["images"]}
    assert {"grey_ball", "chrome_ball", "specular:0", "specular:0.5"} <= names
    maps = json.loads((out_dir / "b" / "maps.json").read_text())
    assert maps.get("masks") == "masks.png"  # the mirror ball's blind cone is filled
    import cv2

    full = cv2.imread(str(out_dir / "b" / "masks.png"), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(images["masks"], shrink_mask(full, env.shape[0]))
    assert images["masks"].any() and p["has_masks"] and p["unobserved_sr"] > 0


def test_shrunk_masks_keep_every_marked_pixel():
    m = np.zeros((64, 128), np.uint8)
    m[3, 5] = MASK_CLIPPED
    m[40:44, 100:104] = MASK_FILLED
    s = shrink_mask(m, 16)
    assert s.shape == (16, 32) and s[0, 1] == MASK_CLIPPED and s[10, 25] == MASK_FILLED and np.count_nonzero(s) == 2


def test_lights_table_in_azimuth_and_elevation():
    rows = light_rows({"lights": [{"direction": [0.0, 0.0, -2.0], "irradiance": [1, 2, 3], "colour": [0.5, 1, 1.5],
                                   "angular_radius_deg": 2}, {"direction": [1, 1, 0], "irradiance": [1, 1, 1]},
                                  {"direction": [0, 0, 0]}, "junk"]})
    assert len(rows) == 2
    assert rows[0]["azimuth_deg"] == pytest.approx(0.0) and rows[0]["elevation_deg"] == pytest.approx(0.0)
    assert rows[0]["irradiance_luminance"] == pytest.approx(0.2126 + 2 * 0.7152 + 3 * 0.0722)
    assert rows[1]["azimuth_deg"] == pytest.approx(90.0) and rows[1]["elevation_deg"] == pytest.approx(45.0)
    assert re.fullmatch(r"#[0-9a-f]{6}", rows[0]["colour_hex"])


def test_state_has_history_with_change_verdicts_and_the_quarantine(served):
    st = json.loads(get(served.port, "/api/state")[2])
    d = st["daemon"]
    assert st["mode"] == "out" and d["running"] is False and d["state"] == "stopped"
    assert d["counts"] == {"products": 2, "unchanged": 0, "quarantined": 1}
    hist = {h["take"]: h for h in st["history"]}
    assert set(hist) == {"a", "b", "c-bad"}
    assert hist["a"]["outcome"] == "products" and hist["a"]["latency_ms"] > 0 and "merge" in hist["a"]["stages_ms"]
    assert hist["b"]["change"]["changed"] is True
    assert hist["c-bad"]["outcome"] == "quarantined" and hist["c-bad"]["kind"] == "unreadable_image"
    q = st["quarantine"]
    assert [r["take"] for r in q] == ["c-bad"] and q[0]["kind"] == "unreadable_image"
    reason = (served.source.out / "quarantine" / "c-bad" / "reason.txt").read_text().splitlines()[0]
    assert q[0]["reason"] == reason and reason


def test_names_of_any_bytes_travel_as_hex():
    for name in ("a", "take with spaces", os.fsdecode(b"t\xff\xfe"), "x" * 255):
        assert id_name(name_id(name)) == name
    assert id_name("zz") is None and id_name("") is None


# ------------------------------------------------------------------ access
def test_off_loopback_every_request_needs_the_token(out_dir):
    with pytest.raises(ValueError, match="token"):
        PageServer(OutSource(out_dir), "0.0.0.0", 0)
    token = "t" * 20 + "-secret"
    srv = PageServer(OutSource(out_dir), "0.0.0.0", 0, token=token).start()
    try:
        st = json.loads(get(srv.port, "/api/state", {"Authorization": f"Bearer {token}"})[2])
        paths = ["/", "/api/state", "/api/events", "/status", "/latest/maps.json", "/static/app.js",
                 st["products"]["files"]["images"], st["products"]["files"]["preview"]]
        for path in paths:
            assert get(srv.port, path)[0] == 401, path
            assert get(srv.port, path, {"Authorization": "Bearer wrong-token-wrong-token"})[0] == 401, path
            assert get(srv.port, path + "?token=nearly" + token)[0] == 401, path
        status, headers, _ = get(srv.port, f"/?token={token}")
        assert status == 303 and headers["Location"] == "/"
        cookie = headers["Set-Cookie"].split(";")[0]
        assert "HttpOnly" in headers["Set-Cookie"] and "SameSite=Strict" in headers["Set-Cookie"]
        for path in paths[:2] + paths[3:]:
            assert get(srv.port, path, {"Cookie": cookie})[0] == 200, path
    finally:
        srv.close()


def test_generated_tokens_and_bind_addresses():
    assert access.parse_bind("8765") == ("127.0.0.1", 8765)
    assert access.parse_bind("0.0.0.0:0") == ("0.0.0.0", 0)
    assert access.parse_bind("[::1]:80") == ("::1", 80)
    assert access.parse_bind("localhost:9") == ("127.0.0.1", 9)
    for bad in ("example.com:80", "1.2.3.4:99999", "port", "1.2.3.4:", ":80"):
        with pytest.raises(Exception, match="--http"):
            access.parse_bind(bad)
    assert access.resolve_token("127.0.0.1", None) == (None, False)
    tok, generated = access.resolve_token("0.0.0.0", None)
    assert generated and access.TOKEN_RE.fullmatch(tok) and tok != access.resolve_token("0.0.0.0", None)[0]
    with pytest.raises(Exception, match="--token"):
        access.resolve_token("0.0.0.0", "short")


def test_loopback_answers_only_to_loopback_host_names(served):
    assert get(served.port, "/api/state", {"Host": "evil.example:80"})[0] == 403
    for host in ("127.0.0.1", f"127.0.0.1:{served.port}", f"localhost:{served.port}", "[::1]:1"):
        assert get(served.port, "/api/state", {"Host": host})[0] == 200, host


def test_read_only_and_nothing_outside_the_products(served, out_dir, tmp_path):
    port = served.port
    for method in ("POST", "PUT", "DELETE"):
        assert get(port, "/api/state", method=method)[0] == 405
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "maps.json").write_text('{"secret": "outside-secret"}')
    (outside / "preview.jpg").write_bytes(b"outside-secret")
    os.symlink(outside, out_dir / "evil")  # a products-looking link in OUT
    shutil.copytree(out_dir / "a", out_dir / "linked")
    os.unlink(out_dir / "linked" / "preview.jpg")
    os.symlink(outside / "preview.jpg", out_dir / "linked" / "preview.jpg")  # a link inside products
    try:
        st = json.loads(get(port, "/api/state")[2])
        stamp_of = st["products"]["stamp"]
        probes = ["/latest/../status.json", "/latest/%2e%2e/status.json", "/latest/.lightrig-daemon",
                  "/etc/passwd", "/static/../server.py", "/static/index.html/../../x",
                  f"/api/products/{name_id('evil')}/{stamp_of}/file/preview.jpg",
                  f"/api/products/{name_id('evil')}/{stamp_of}/images.bin",
                  f"/api/products/{name_id('../a')}/{stamp_of}/file/preview.jpg",
                  f"/api/products/{name_id('quarantine')}/{stamp_of}/file/maps.json",
                  f"/api/products/{name_id('a')}/{stamp_of}/file/radiance.exr",  # not one of the page's files
                  f"/api/products/{name_id('a')}/{stamp_of}/file/..%2fstatus.json"]
        from processing.page.files import open_dir
        from processing.page.source import stamp_of as stamp_fn

        with open_dir(out_dir / "linked") as d:
            probes.append(f"/api/products/{name_id('linked')}/{stamp_fn(d)}/file/preview.jpg")
        for path in probes:
            status, _, body = get(port, path)
            assert status == 404 and b"outside-secret" not in body, path
        with open_dir(out_dir / "a") as d:  # the same route for a real file works
            assert get(port, f"/api/products/{name_id('a')}/{stamp_fn(d)}/file/preview.jpg")[0] == 200
        raw = socket.create_connection(("127.0.0.1", port), timeout=5)
        raw.sendall(b"GET /../../../../etc/passwd HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        reply = raw.recv(4096)
        raw.close()
        assert reply.startswith(b"HTTP/1.1 404") and b"root:" not in reply
    finally:
        os.unlink(out_dir / "evil")
        shutil.rmtree(out_dir / "linked")


def test_silent_clients_block_no_one_and_connections_are_bounded(out_dir):
    srv = PageServer(OutSource(out_dir), "127.0.0.1", 0, max_connections=6, timeout_s=1.0).start()
    socks = []
    try:
        for _ in range(3):
            socks.append(socket.create_connection(("127.0.0.1", srv.port), timeout=5))  # connect, send nothing
        assert get(srv.port, "/api/state")[0] == 200  # served beside them
        for _ in range(3):
            socks.append(socket.create_connection(("127.0.0.1", srv.port), timeout=5))
        time.sleep(0.2)
        extra = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
        assert extra.recv(64).startswith(b"HTTP/1.1 503")  # refused at once, not queued
        extra.close()
        time.sleep(1.5)  # the silent ones are dropped after timeout_s
        assert get(srv.port, "/api/state")[0] == 200
        assert all(s.recv(16) == b"" for s in socks)
    finally:
        for s in socks:
            s.close()
        srv.close()


# ------------------------------------------------------------------ live updates
def _read_event(f) -> dict | None:
    event, data = None, []
    while True:
        line = f.readline()
        if not line:
            return None
        line = line.rstrip(b"\r\n")
        if not line:
            if event == "state":
                return json.loads(b"".join(data))
            event, data = None, []
            continue
        if line.startswith(b"event: "):
            event = line[7:].decode()
        elif line.startswith(b"data: "):
            data.append(line[6:])


def test_a_running_daemon_streams_each_published_take(tmp_path, base):
    cfg = tmp_path / "scene.toml"
    cfg.write_text(FAST)
    profile, config = load_config(cfg)
    config = DaemonConfig(**{**config.__dict__, "http_enabled": True, "http_port": 0})
    (tmp_path / "in").mkdir()
    import threading

    with Daemon(tmp_path / "in", tmp_path / "out", profile, config) as d:
        runner = threading.Thread(target=d.run, daemon=True)
        runner.start()
        try:
            s = socket.create_connection(("127.0.0.1", d.http_server.port), timeout=10)
            s.sendall(b"GET /api/events HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            f = s.makefile("rb")
            assert f.readline().startswith(b"HTTP/1.1 200")
            first = _read_event(f)
            assert first["daemon"]["running"] and first["products"] is None
            copy_take(base, tmp_path / "stage")
            os.rename(tmp_path / "stage", tmp_path / "in" / "t1")
            t0 = time.monotonic()
            while True:
                ev = _read_event(f)
                if ev["products"] and ev["products"]["take"] == "t1":
                    break
            waited = time.monotonic() - t0
            assert ev["history"][0]["take"] == "t1" and waited < 30
            s.close()
        finally:
            d.request_stop()
            runner.join(30)


# ------------------------------------------------------------------ lightrig view
def test_view_serves_a_products_directory_and_refuses_other_folders(out_dir, tmp_path):
    src = ProductsSource(out_dir / "a")
    st = src.state()
    assert st["mode"] == "products" and st["products"]["take"] == "a" and st["history"] == []
    assert src.products_dir("-") is not None and src.products_dir(name_id("a")) is None
    (tmp_path / "plain").mkdir()
    r = subprocess.run([sys.executable, "-m", "rig.cli", "view", str(tmp_path / "plain"), "--http", "0"],
                       capture_output=True, text=True, timeout=60, cwd=REPO)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "neither a products directory" in r.stderr
    r = subprocess.run([sys.executable, "-m", "rig.cli", "view", str(out_dir), "--http", "example.com:80"],
                       capture_output=True, text=True, timeout=60, cwd=REPO)
    assert r.returncode == 2 and "not an IP address" in r.stderr and "Traceback" not in r.stderr
    proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "view", str(out_dir / "a"), "--http", "127.0.0.1:0"],
                            stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        line = proc.stderr.readline()
        port = int(re.search(r"127\.0\.0\.1:(\d+)/", line).group(1))
        st = json.loads(get(port, "/api/state")[2])
        assert st["products"]["take"] == "a" and get(port, st["products"]["files"]["images"])[0] == 200
    finally:
        proc.terminate()
        assert proc.wait(10) == 0


def test_http_options_over_the_profile(monkeypatch):
    import argparse

    from processing.errors import InputError
    from rig.cli.daemon import with_http_options

    cfg = DaemonConfig()
    ns = argparse.Namespace
    c = with_http_options(cfg, ns(http="0.0.0.0:0", token=None))
    assert c.http_enabled and c.http_address == "0.0.0.0" and c.http_port == 0 and c.http_token is None
    with pytest.raises(InputError, match="--token needs --http"):
        with_http_options(cfg, ns(http=None, token="x" * 20))
    monkeypatch.setenv("LIGHTRIG_TOKEN", "y" * 20)
    assert with_http_options(cfg, ns(http=None, token=None)) == cfg  # the environment alone enables nothing
    assert with_http_options(cfg, ns(http="9000", token=None)).http_token == "y" * 20
    on = DaemonConfig(http_enabled=True, http_address="0.0.0.0")
    assert with_http_options(on, ns(http=None, token=None)).http_token == "y" * 20
    with pytest.raises(InputError, match="--token must be"):
        with_http_options(cfg, ns(http="9000", token="no spaces allowed here"))


def test_view_follows_an_out_that_changes_on_disk(out_dir, tmp_path):
    """``lightrig view OUT`` (and the daemon's page process between its pokes) sees OUT change by
    looking at its files: a new status write bumps the version within a poll or two."""
    src = OutSource(out_dir)
    src.start()
    original = (out_dir / "status.json").read_text()
    try:
        v = src.version
        st = json.loads(original)
        st["queue_length"] = 7
        tmp = out_dir / ".status.tmp"
        tmp.write_text(json.dumps(st))
        os.replace(tmp, out_dir / "status.json")
        assert src.wait(v, 5.0) != v
        assert src.state()["daemon"]["queue_length"] == 7
    finally:
        src.close()
        (out_dir / "status.json").write_text(original)


def test_the_history_is_the_journal_s_last_outcomes_however_long_it_grew(out_dir, tmp_path):
    """Read from the journal's end backwards: the same last 50 outcomes as a parse of all of it."""
    out = tmp_path / "out"
    shutil.copytree(out_dir, out, symlinks=True)
    journal = out / ".lightrig-daemon" / "journal.jsonl"
    with open(journal, "a") as fh:
        for i in range(3000):  # about 400 KB: past the first read
            fh.write(json.dumps({"event": "start", "take": f"x{i}", "pad": "p" * 60}) + "\n")
            if i % 7 == 0:
                fh.write(json.dumps({"event": "quarantined", "take": f"x{i}", "kind": "manifest", "reason": "r"}) + "\n")
    every = [json.loads(line) for line in journal.read_text().splitlines()]
    want = [e["take"] for e in every if e["event"] in ("published", "quarantined")][::-1][:50]
    got = [h["take"] for h in OutSource(out).state()["history"]]
    assert got == want and len(got) == 50
