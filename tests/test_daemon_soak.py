"""Soak and fault test: 200 takes (25 broken in different ways; a third of the good ones with TIFF
frames, which the daemon maps) through the daemon as a subprocess,
SIGKILLed midway and restarted; every good take is published exactly once, every bad one
quarantined with its reason, no partial output is ever visible, and memory stays bounded."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from tests.test_daemon import FAST
from tests.test_daemon_takes import BREAKERS, base_take, broken_take, copy_take

REPO = Path(__file__).resolve().parents[1]
N_TAKES = 200


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _visible_problems(out: Path) -> list[str]:
    """Anything visible in OUT that is not complete (products without files, quarantine without reason)."""
    bad = []
    try:
        entries = list(out.iterdir())
    except OSError:
        return bad
    for d in entries:
        if d.name.startswith(".") or d.name in ("quarantine", "latest", "latest.json", "status.json"):
            continue
        try:
            maps = json.loads((d / "maps.json").read_text())
            files = [maps[k] for k in ("radiance", "irradiance", "dfg", "sh", "lights", "preview")]
            files += [lv["file"] for lv in maps["specular"]]
            missing = [f for f in files if not (d / f).is_file()]
            if missing:
                bad.append(f"{d.name}: missing {missing}")
        except (OSError, ValueError, KeyError) as exc:
            bad.append(f"{d.name}: {exc}")
    q = out / "quarantine"
    if q.is_dir():
        for d in q.iterdir():
            if not d.name.startswith(".") and not (d / "reason.txt").is_file():
                bad.append(f"quarantine/{d.name} without reason.txt")
    latest = out / "latest"
    if latest.is_symlink() and not (latest / "maps.json").is_file():
        bad.append("latest points at an incomplete directory")
    return bad


def _done(out: Path) -> int:
    n = sum(1 for d in out.iterdir() if d.is_dir() and not d.is_symlink() and not d.name.startswith(".")
            and d.name != "quarantine") if out.is_dir() else 0
    q = out / "quarantine"
    return n + (sum(1 for d in q.iterdir() if not d.name.startswith(".")) if q.is_dir() else 0)


def _start(watch: Path, out: Path, cfg: Path, log: Path) -> subprocess.Popen:
    # The log goes to a file: a pipe nobody reads would fill and stall the daemon.
    with open(log, "ab") as fh:
        return subprocess.Popen([sys.executable, "-m", "rig.cli", "daemon", "--watch", str(watch), "--out", str(out),
                                 "--config", str(cfg)], cwd=REPO, stdout=subprocess.DEVNULL, stderr=fh)


def _wait(cond, timeout: float, what: str, proc: subprocess.Popen | None = None, log: Path | None = None) -> None:
    t0 = time.monotonic()
    while not cond():
        if proc is not None and proc.poll() is not None:
            tail = log.read_text()[-2000:] if log else ""
            raise AssertionError(f"daemon exited ({proc.returncode}) while waiting for {what}: {tail}")
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def test_soak_with_kill_and_restart(tmp_path):
    base = base_take(tmp_path / "src")
    base_tif = base_take(tmp_path / "src", frame_format="tiff")  # the same pixels, frames mapped under leases
    staging, watch, out = tmp_path / "staging", tmp_path / "in", tmp_path / "out"
    staging.mkdir()
    watch.mkdir()
    cfg = tmp_path / "scene.toml"
    cfg.write_text(FAST)
    kinds = sorted(BREAKERS)
    bad_at = {int(i * N_TAKES / len(kinds)) + 3: k for i, k in enumerate(kinds)}
    good, bad = [], {}
    scales = (1.0, 1.0, 1.0, 2.0, 2.0, 0.5)  # lighting changes now and then: full runs and unchanged ones
    for i in range(N_TAKES):
        name = f"take-{i:04d}"
        if i in bad_at:
            broken_take(base, staging / name, bad_at[i])
            bad[name] = bad_at[i]
        else:
            copy_take(base_tif if i % 3 == 1 else base, staging / name, exposure_scale=scales[(i // 7) % len(scales)])
            good.append(name)
    assert len(good) + len(bad) == N_TAKES and len(bad) >= 20
    names = sorted(os.listdir(staging))
    names = [n for n in names if n.startswith("take-") and (staging / n).is_dir()]
    first = names[:120]
    for n in first:
        os.rename(staging / n, watch / n)  # arrivals are renames of whole directories

    problems: list[str] = []
    stop = threading.Event()

    def sampler():
        while not stop.is_set():
            problems.extend(_visible_problems(out))
            time.sleep(0.01)

    th = threading.Thread(target=sampler, daemon=True)
    th.start()
    log = tmp_path / "daemon.log"
    p1 = _start(watch, out, cfg, log)
    try:
        # More arrive while it runs.
        for n in names[120:160]:
            os.rename(staging / n, watch / n)
            time.sleep(0.002)
        _wait(lambda: _done(out) >= 70, 60, "70 takes before the kill", p1, log)
        p1.send_signal(signal.SIGKILL)
        p1.wait(10)
        problems.extend(_visible_problems(out))
        at_kill = _done(out)
        assert at_kill < N_TAKES
        for n in names[160:]:
            os.rename(staging / n, watch / n)
        p2 = _start(watch, out, cfg, log)
        rss = []
        _wait(lambda: _done(out) >= at_kill + 10, 60, "the restarted daemon", p2, log)
        deadline = time.monotonic() + 60
        while _done(out) < N_TAKES:
            r = _rss_mb(p2.pid)
            if r is not None:
                rss.append(r)
            if p2.poll() is not None:
                raise AssertionError(f"daemon exited: {log.read_text()[-2000:]}")
            assert time.monotonic() < deadline, "the restarted daemon did not finish"
            time.sleep(0.05)
        p2.send_signal(signal.SIGTERM)
        assert p2.wait(30) == 0, log.read_text()[-2000:]
    finally:
        stop.set()
        th.join(5)
        for p in (p1, locals().get("p2")):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(10)
    assert problems == [], problems[:10]
    assert _visible_problems(out) == []
    for name in good:
        assert (out / name / "maps.json").is_file(), name
        assert not (out / "quarantine" / name).exists(), (name, (out / "quarantine" / name / "reason.txt").read_text())
    for name, kind in bad.items():
        reason = (out / "quarantine" / name / "reason.txt").read_text()
        assert BREAKERS[kind][1] in reason.lower(), (kind, reason)
        assert not (out / name).exists()
    # Exactly once: one published (or quarantined) event per take across both runs, matching the output.
    events = [json.loads(line) for line in (out / ".lightrig-daemon" / "journal.jsonl").read_text().splitlines()
              if line.strip().endswith("}")]
    published: dict[str, list] = {}
    quarantined: dict[str, int] = {}
    for e in events:
        if e["event"] == "published":
            published.setdefault(e["take"], []).append(e["run_id"])
        elif e["event"] == "quarantined":
            quarantined[e["take"]] = quarantined.get(e["take"], 0) + 1
    assert sorted(published) == sorted(good) and all(len(v) == 1 for v in published.values())
    for name in good:
        assert json.loads((out / name / "maps.json").read_text())["daemon"]["run_id"] == published[name][0]
    assert quarantined == {n: 1 for n in bad}
    assert not [p for p in out.rglob("*") if ".tmp-" in p.name]
    outcomes = {json.loads((out / n / "maps.json").read_text()).get("unchanged") is None for n in good}
    assert outcomes == {True, False}  # both full runs and unchanged-lighting shortcuts happened
    st = json.loads((out / "status.json").read_text())
    assert st["state"] == "stopped" and "internal" not in st["errors"]["quarantined"]
    # Memory bounded: no growth from the first samples of the restarted process to the end.
    assert len(rss) >= 3
    assert max(rss[len(rss) // 2:]) < max(rss[: max(1, len(rss) // 2)]) + 40, rss
