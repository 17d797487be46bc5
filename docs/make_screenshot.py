"""Make docs/operator-page.png: a daemon on a temporary IN/OUT with three simulated takes (one of them
broken, so the quarantine shows), its operator page in headless Chromium.

    .venv/bin/python docs/make_screenshot.py
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

PROFILE = """
[output]
env_height = 256
specular_max_height = 128
[daemon]
settle_s = 0.3
"""


def main() -> int:
    from playwright.sync_api import sync_playwright

    from rig.capture.record import record_sim_take
    from tests.test_daemon_takes import broken_take, copy_take
    from tests.test_page_browser import CHROMIUM_ARGS, chromium_path

    root = Path(tempfile.mkdtemp(prefix="lightrig-shot-"))
    try:
        base = record_sim_take(root / "base", seed=3, probe_size=256, scene_size=(64, 48))
        (root / "in").mkdir()
        (root / "scene.toml").write_text(PROFILE)
        proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "daemon", "--watch", str(root / "in"), "--out",
                                 str(root / "out"), "--config", str(root / "scene.toml"), "--http", "127.0.0.1:0"],
                                cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        while not (root / "out" / "status.json").is_file():
            time.sleep(0.1)
        port = json.loads((root / "out" / "status.json").read_text())["http"]["port"]
        for name, build in (("scene-041", lambda d: copy_take(base, d)),
                            ("scene-042-cut", lambda d: broken_take(base, d, "truncated_png")),
                            ("scene-043", lambda d: copy_take(base, d, exposure_scale=0.7))):
            build(root / f".{name}")
            os.rename(root / f".{name}", root / "in" / name)
            while not ((root / "out" / name / "maps.json").is_file() or (root / "out" / "quarantine" / name).is_dir()):
                time.sleep(0.1)
        time.sleep(1.0)
        with sync_playwright() as p:
            b = p.chromium.launch(executable_path=chromium_path(), args=CHROMIUM_ARGS)
            page = b.new_page(viewport={"width": 1280, "height": 1500})
            page.goto(f"http://127.0.0.1:{port}/")
            while not page.evaluate("window.lightrig.drawn > 0 && window.lightrig.state.products.take === 'scene-043'"):
                time.sleep(0.1)
            page.screenshot(path=str(REPO / "docs" / "operator-page.png"), full_page=True)
            b.close()
        proc.terminate()
        proc.wait(30)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print("wrote docs/operator-page.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
