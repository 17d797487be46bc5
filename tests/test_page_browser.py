"""The operator page in a real browser: Debian's Chromium, headless, driven by Playwright.

A daemon runs as its own process on a temporary IN/OUT; takes are dropped in while the page is
open. The page keeps its Content-Security-Policy (no eval): the tests poll it with plain
evaluations. A screenshot per test is kept under the test's temporary directory.

These tests never skip: without Chromium or Playwright they fail and say how to install them
(`make test` installs both).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.test_daemon import FAST
from tests.test_daemon_takes import base_take, broken_take, copy_take

REPO = Path(__file__).resolve().parents[1]
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage"]


def chromium_path() -> str:
    path = os.environ.get("LIGHTRIG_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    if not path:
        pytest.fail("Chromium is not installed: `apt-get install chromium` (make test does it), or set LIGHTRIG_CHROMIUM")
    return path


@pytest.fixture(scope="module")
def browser():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail("Playwright is not installed: pip install 'playwright>=1.50' (make test does it)")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=chromium_path(), args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    return base_take(tmp_path_factory.mktemp("takes"))


def wait_for(page, expr: str, timeout: float = 10.0):
    """Poll ``expr`` in the page until it is truthy (plain evaluation: the page's CSP forbids eval)."""
    t0 = time.monotonic()
    while True:
        value = page.evaluate(expr)
        if value:
            return value
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"not true within {timeout} s: {expr}")
        time.sleep(0.05)


class DaemonProcess:
    def __init__(self, root: Path, http: str, token: str | None = None):
        self.root, self.inbox, self.out = root, root / "in", root / "out"
        self.inbox.mkdir()
        cfg = root / "scene.toml"
        cfg.write_text(FAST)
        cmd = [sys.executable, "-m", "rig.cli", "daemon", "--watch", str(self.inbox), "--out", str(self.out),
               "--config", str(cfg), "--http", http] + (["--token", token] if token else [])
        self.log = open(root / "daemon.log", "w")
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=self.log, stderr=subprocess.STDOUT)
        t0 = time.monotonic()
        while True:
            try:
                self.port = json.loads((self.out / "status.json").read_text())["http"]["port"]
                break
            except (OSError, ValueError, KeyError, TypeError):
                if self.proc.poll() is not None or time.monotonic() - t0 > 60:
                    raise AssertionError("the daemon did not start: " + (root / "daemon.log").read_text()[-2000:]) from None
                time.sleep(0.05)
        self.url = f"http://127.0.0.1:{self.port}/"

    def drop(self, name: str, build) -> None:
        stage = self.root / f".stage-{name}"
        build(stage)
        os.rename(stage, self.inbox / name)  # arrives whole, as takes do

    def outcome(self, name: str) -> str | None:
        if (self.out / name / "maps.json").is_file():
            return "products"
        if (self.out / "quarantine" / name / "reason.txt").is_file():
            return "quarantined"
        return None

    def wait_outcome(self, name: str, timeout: float = 60.0) -> float:
        t0 = time.monotonic()
        while self.outcome(name) is None:
            assert time.monotonic() - t0 < timeout, f"take {name} not handled: " + (self.root / "daemon.log").read_text()[-2000:]
            time.sleep(0.02)
        return time.monotonic()

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(30)
        finally:
            self.log.close()


@pytest.fixture
def daemon(tmp_path):
    d = DaemonProcess(tmp_path, "127.0.0.1:0")
    yield d
    d.stop()


def open_page(browser, url: str):
    page = browser.new_page(viewport={"width": 1280, "height": 1400})
    problems: list[str] = []
    page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}") if m.type in ("error", "warning") else None)
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.on("requestfailed", lambda r: problems.append(f"request failed: {r.url} {r.failure}")
            if not r.url.endswith("/api/events") else None)
    page.goto(url)
    return page, problems


ENV_SUM = """(() => { const c = document.getElementById('env'); const d = c.getContext('2d')
  .getImageData(0, 0, c.width, c.height).data; let s = 0; for (let i = 0; i < d.length; i += 4) s += d[i] + d[i+1] + d[i+2];
  return s; })()"""


def test_the_page_follows_the_daemon_live(browser, daemon, base, tmp_path):
    daemon.drop("take-1", lambda d: copy_take(base, d))
    daemon.wait_outcome("take-1")
    page, problems = open_page(browser, daemon.url)
    wait_for(page, "window.lightrig.drawn > 0 && window.lightrig.state.products.take === 'take-1'")
    # the images decode: the contact sheet, and every canvas holds a drawn picture
    wait_for(page, "document.getElementById('preview').complete && document.getElementById('preview').naturalWidth > 0")
    for cid in ("env", "irradiance", "grey_ball", "chrome_ball", "specular:0", "specular:0.5"):
        assert page.evaluate(f"""(() => {{ const c = document.getElementById({cid!r}); const d = c.getContext('2d')
            .getImageData(0, 0, c.width, c.height).data; let n = 0; for (let i = 0; i < d.length; i += 4)
            if (d[i+3] && (d[i] || d[i+1] || d[i+2])) n++; return n; }})()""") > 0, cid
    lights = json.loads((daemon.out / "take-1" / "lights.json").read_text())["lights"]
    assert page.locator("#lights tbody tr").count() == len(lights)
    # the exposure slider changes the displayed pixels (and nothing is fetched for it)
    before = page.evaluate(ENV_SUM)
    page.locator("#ev").fill("2")
    after = page.evaluate(ENV_SUM)
    page.locator("#ev").fill("-3")
    darker = page.evaluate(ENV_SUM)
    assert after > 1.2 * before and darker < 0.6 * before
    assert page.locator("#ev-value").inner_text() == "-3.0 EV"
    # a new take appears within 2 s of being published, without a reload
    daemon.drop("take-2", lambda d: copy_take(base, d, exposure_scale=2.0))
    published = daemon.wait_outcome("take-2")
    wait_for(page, "[...document.querySelectorAll('#history tbody tr td:nth-child(2)')].some(td => td.textContent === 'take-2')",
             timeout=10)
    seen = time.monotonic()
    assert seen - published < 2.0, f"take-2 appeared {seen - published:.2f} s after it was published"
    wait_for(page, "window.lightrig.state.products.take === 'take-2' && "
                   "window.lightrig.stamp.endsWith(window.lightrig.state.products.stamp)")
    assert page.evaluate("window.lightrig.loads") == 1  # never reloaded
    # a quarantined take shows its reason
    daemon.drop("take-bad", lambda d: broken_take(base, d, "garbage_png"))
    daemon.wait_outcome("take-bad")
    reason = (daemon.out / "quarantine" / "take-bad" / "reason.txt").read_text().splitlines()[0]
    row = page.locator("#quarantine tbody tr[data-take='take-bad']")
    row.wait_for(timeout=5000)
    assert reason in row.inner_text() and "unreadable_image" in row.inner_text()
    assert "quarantined" in page.locator("#history tbody").inner_text()
    assert page.locator("#state").inner_text() in ("watching", "processing take-bad")
    page.screenshot(path=str(tmp_path / "page-live.png"), full_page=True)
    assert not problems, problems
    page.close()


def test_off_loopback_the_page_refuses_requests_without_the_token(browser, tmp_path, base):
    token = "operator-token-0123456789"
    d = DaemonProcess(tmp_path, "0.0.0.0:0", token=token)
    try:
        d.drop("t", lambda p: copy_take(base, p))
        d.wait_outcome("t")
        page = browser.new_page()
        r = page.goto(d.url)
        assert r.status == 401 and "access token" in page.inner_text("body")
        for path in ("api/state", "api/events", "status", "latest/maps.json", "static/app.js"):
            assert page.request.get(d.url + path).status == 401, path
        page.screenshot(path=str(tmp_path / "page-refused.png"))
        page.close()
        page, problems = open_page(browser, d.url + "?token=" + token)
        assert page.url == d.url  # the token went into a cookie, out of the address bar
        wait_for(page, "window.lightrig.drawn > 0 && window.lightrig.events > 0")
        assert page.locator("#products-take").inner_text().startswith("t")
        page.screenshot(path=str(tmp_path / "page-token.png"), full_page=True)
        assert not problems, problems
        page.close()
    finally:
        d.stop()


def test_view_shows_a_finished_products_directory(browser, tmp_path, base):
    d = DaemonProcess(tmp_path, "127.0.0.1:0")
    try:
        d.drop("shot-7", lambda p: copy_take(base, p))
        d.wait_outcome("shot-7")
    finally:
        d.stop()
    proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "view", str(d.out), "--http", "127.0.0.1:0"], cwd=REPO,
                            stderr=subprocess.PIPE, text=True)
    try:
        url = proc.stderr.readline().split(" on ", 1)[1].split()[0]
        page, problems = open_page(browser, url)
        wait_for(page, "window.lightrig.drawn > 0")
        assert page.locator("#state").inner_text() == "stopped"
        assert "shot-7" in page.locator("#history tbody").inner_text()
        page.screenshot(path=str(tmp_path / "page-view.png"), full_page=True)
        assert not problems, problems
        page.close()
    finally:
        proc.terminate()
        proc.wait(10)
