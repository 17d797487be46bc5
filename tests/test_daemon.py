"""The processing daemon in-process: publishing, quarantine, change detection, disk full, recovery, HTTP."""
from __future__ import annotations

import errno
import hashlib
import json
import os
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from processing.bake.plan import SceneProfile
from processing.daemon import service as dm
from processing.daemon.service import Daemon, DaemonConfig, load_config
from processing.errors import InputError, LightrigError
from tests.test_daemon_takes import BREAKERS, base_take, broken_take, copy_take

REPO = Path(__file__).resolve().parents[1]
FAST = """
[materials]
roughness = [0.0, 0.5]
[output]
env_height = 32
specular_max_height = 32
irradiance_height = 16
[daemon]
poll_s = 0.02
settle_s = 0.2
retry_initial_s = 0.05
retry_max_s = 0.2
"""


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    return base_take(tmp_path_factory.mktemp("takes"))


@pytest.fixture
def cfg_file(tmp_path) -> Path:
    p = tmp_path / "scene.toml"
    p.write_text(FAST)
    return p


def make_daemon(tmp_path, cfg_file, **kw) -> Daemon:
    profile, config = load_config(cfg_file)
    if kw:
        config = DaemonConfig(**{**config.__dict__, **kw})
    (tmp_path / "in").mkdir(exist_ok=True)
    return Daemon(tmp_path / "in", tmp_path / "out", profile, config)


def tree_digest(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() and not p.is_symlink()
            else "link" for p in sorted(root.rglob("*"))}


def assert_complete(out: Path) -> None:
    """Every visible products directory is complete; every quarantine entry has its reason."""
    for d in out.iterdir():
        if d.name.startswith(".") or not d.is_dir() or d.name == "quarantine":
            continue
        maps = json.loads((d / "maps.json").read_text())
        for key in ("radiance", "irradiance", "dfg", "sh", "lights", "preview"):
            assert (d / maps[key]).is_file(), (d, key)
        for lvl in maps["specular"]:
            assert (d / lvl["file"]).is_file()
    for q in (out / "quarantine").iterdir():
        if not q.name.startswith("."):
            assert (q / "reason.txt").read_text().strip()


def test_good_takes_published_once_with_latest_and_status(tmp_path, cfg_file, base):
    d = make_daemon(tmp_path, cfg_file)
    copy_take(base, tmp_path / "in" / "take-0001")
    copy_take(base, tmp_path / "in" / "take-0002", exposure_scale=4.0)  # 4x less light: changed
    (tmp_path / "in" / ".take-0003.tmp").mkdir()  # still being written: ignored
    (tmp_path / "in" / "notes.txt").write_text("not a take")
    before = tree_digest(tmp_path / "in")
    with d:
        d.run(until_idle=True)
    out = tmp_path / "out"
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == [
        "latest", "latest.json", "quarantine", "status.json", "take-0001", "take-0002"]
    assert_complete(out)
    assert os.readlink(out / "latest") == "take-0002"
    assert json.loads((out / "latest.json").read_text())["maps"] == "take-0002/maps.json"
    st = json.loads((out / "status.json").read_text())
    assert st["state"] == "stopped" and st["counts"] == {"products": 2, "unchanged": 0, "quarantined": 0}
    assert st["queue_length"] == 0
    stages = st["last_update"]["stages_ms"]
    for k in ("read", "merge", "unwrap", "lights", "sh", "irradiance", "specular", "write", "total"):
        assert stages[k] >= 0
    # 4x shorter recorded exposures mean 4x the radiance: the merge is linear, so SH scales exactly.
    sh1 = np.array(json.loads((out / "take-0001" / "sh.json").read_text())["radiance"])
    sh2 = np.array(json.loads((out / "take-0002" / "sh.json").read_text())["radiance"])
    assert np.allclose(sh1, 4 * sh2, rtol=0.02, atol=1e-6 * np.abs(sh1).max())
    maps = json.loads((out / "take-0002" / "maps.json").read_text())
    assert maps["change"]["changed"] and maps["daemon"]["take"] == "take-0002"
    assert tree_digest(tmp_path / "in") == before  # inputs are only read
    # A second run finds nothing to do: nothing is processed twice.
    d2 = make_daemon(tmp_path, cfg_file)
    with d2:
        d2.run(until_idle=True)
    ev = [e for e in dm.read_journal(out / dm.STATE_DIR / "journal.jsonl") if e["event"] == "published"]
    assert sorted(e["take"] for e in ev) == ["take-0001", "take-0002"]


def test_unchanged_lighting_is_not_reprocessed(tmp_path, cfg_file, base):
    d = make_daemon(tmp_path, cfg_file)
    copy_take(base, tmp_path / "in" / "a")
    with d:
        d.run(until_idle=True)
        copy_take(base, tmp_path / "in" / "b")  # the same lighting again
        out = d.handle_path(d.discover()[0])
    assert out.outcome == "unchanged"
    o = tmp_path / "out"
    assert os.readlink(o / "latest") == "a"  # nothing new to load
    maps = json.loads((o / "b" / "maps.json").read_text())
    assert maps["unchanged"]["products_of"] == "a" and maps["unchanged"]["sh_rel"] == 0.0
    assert "reprocessing" in maps["skipped"]
    assert_complete(o)
    assert (o / "b" / "irradiance.exr").read_bytes() == (o / "a" / "irradiance.exr").read_bytes()
    assert "specular" not in maps["timings_s"] and "change" in maps["timings_s"]


@pytest.mark.parametrize("kind", ["truncated_png", "manifest_truncated", "unknown_version", "path_parent", "missing_frame",
                                  "nan_exr", "all_black", "all_white", "path_symlink"])
def test_bad_take_quarantined_with_reason_input_kept(tmp_path, cfg_file, base, kind):
    d = make_daemon(tmp_path, cfg_file)
    src = broken_take(base, tmp_path / "in" / f"bad-{kind}", kind)
    before = tree_digest(src)
    with d:
        d.run(until_idle=True)
    q = tmp_path / "out" / "quarantine" / src.name
    reason = (q / "reason.txt").read_text()
    assert BREAKERS[kind][1] in reason.lower()
    assert tree_digest(src) == before
    assert (q / "take").is_dir()
    inventory = {e["name"]: e for e in json.loads((q / "inventory.json").read_text())["entries"]}
    if kind == "path_symlink":  # listed with its target, never followed nor recreated
        assert inventory["probe_000.png"]["type"] == "symlink" and "target" in inventory["probe_000.png"]
        assert not (q / "take" / "probe_000.png").exists() and not (q / "take" / "probe_000.png").is_symlink()
    assert all(e.get("sha256") for e in inventory.values() if e["type"] == "file")
    st = json.loads((tmp_path / "out" / "status.json").read_text())
    assert st["counts"]["quarantined"] == 1 and sum(st["errors"]["quarantined"].values()) == 1
    assert "internal" not in st["errors"]["quarantined"]
    assert not (tmp_path / "out" / src.name).exists()


def test_manifestless_dir_waits_for_settle_then_quarantined(tmp_path, cfg_file):
    d = make_daemon(tmp_path, cfg_file, settle_s=30.0)
    (tmp_path / "in" / "empty").mkdir()
    with d:
        assert d.discover() == []  # might still be being written in place
        d.config = DaemonConfig(**{**d.config.__dict__, "settle_s": 0.0})
        d.run(until_idle=True)
    assert "manifest" in (tmp_path / "out" / "quarantine" / "empty" / "reason.txt").read_text()


def test_disk_full_defers_keeps_inputs_and_recovers(tmp_path, cfg_file, base, monkeypatch):
    import processing.formats.products as bake

    d = make_daemon(tmp_path, cfg_file)
    copy_take(base, tmp_path / "in" / "t1")
    real = bake.write_exr
    calls = {"n": 0}

    def full(path, img, **kw):
        calls["n"] += 1
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(bake, "write_exr", full)
    with d:
        o = d.handle_path(d.discover()[0])
        assert o.outcome == "deferred"
        st = json.loads((tmp_path / "out" / "status.json").read_text())
        assert st["state"] == "disk_full" and st["errors"]["disk_full"] == 1
        assert "No space left" in st["last_error"]["message"]
        assert not (tmp_path / "out" / "t1").exists()
        assert [p.name for p in (tmp_path / "out").iterdir() if ".tmp-" in p.name] == []
        assert (tmp_path / "in" / "t1" / "manifest.json").is_file()
        o = d.handle_path(d.discover()[0])  # still full: backoff doubles
        assert o.outcome == "deferred" and d._backoff == pytest.approx(0.1)
        monkeypatch.setattr(bake, "write_exr", real)  # space returns
        d.run(max_takes=1)
    assert (tmp_path / "out" / "t1" / "maps.json").is_file()
    st = json.loads((tmp_path / "out" / "status.json").read_text())
    assert st["counts"]["products"] == 1 and st["errors"]["disk_full"] == 2
    # Deferrals are not deaths: the take was not quarantined as a poison take.
    assert not (tmp_path / "out" / "quarantine" / "t1").exists()


def test_restart_cleans_temporaries_and_poison_takes_are_quarantined(tmp_path, cfg_file, base):
    out = tmp_path / "out"
    copy_take(base, tmp_path / "in" / "poison")
    (out / dm.STATE_DIR).mkdir(parents=True)
    (out / ".poison.tmp-k3j9x0qa").mkdir()  # what a SIGKILL during a write leaves
    (out / ".poison.tmp-k3j9x0qa" / "radiance.exr").write_bytes(b"half")
    # Three earlier processes started this take and died without an outcome.
    with open(out / dm.STATE_DIR / "journal.jsonl", "w") as fh:
        for pid in (101, 102, 103):
            fh.write(json.dumps({"event": "start", "take": "poison", "pid": pid, "boot": str(pid)}) + "\n")
        fh.write('{"event": "sta')  # a line cut by the kill
    d = make_daemon(tmp_path, cfg_file)
    with d:
        d.run(until_idle=True)
    assert not (out / ".poison.tmp-k3j9x0qa").exists()
    assert "stopped 3 times" in (out / "quarantine" / "poison" / "reason.txt").read_text()


def test_publish_killed_before_latest_is_repaired(tmp_path, cfg_file, base):
    d = make_daemon(tmp_path, cfg_file)
    copy_take(base, tmp_path / "in" / "a")
    with d:
        d.run(until_idle=True)
    out = tmp_path / "out"
    os.unlink(out / "latest")  # as if killed between the rename and the pointer update
    d2 = make_daemon(tmp_path, cfg_file)
    with d2:
        pass
    assert os.readlink(out / "latest") == "a"


def test_an_outcome_renamed_into_place_but_not_journaled_is_recorded_once_on_restart(tmp_path, cfg_file, base):
    kind = sorted(BREAKERS)[0]
    copy_take(base, tmp_path / "in" / "a")
    broken_take(base, tmp_path / "in" / "q", kind)
    with make_daemon(tmp_path, cfg_file) as d:
        d.run(until_idle=True)
    out = tmp_path / "out"
    journal = out / dm.STATE_DIR / "journal.jsonl"
    # as if killed twice, each time between an outcome's rename into OUT and its journal line
    lines = [ln for ln in journal.read_text().splitlines()
             if json.loads(ln).get("event") not in ("published", "quarantined", "exit")]
    journal.write_text("\n".join(lines) + "\n")
    os.unlink(out / "latest")
    maps_before = (out / "a" / "maps.json").read_bytes()
    with make_daemon(tmp_path, cfg_file) as d2:
        d2.run(until_idle=True)
    events = [json.loads(ln) for ln in journal.read_text().splitlines()]
    outcomes = [e for e in events if e["event"] in ("published", "quarantined")]
    assert sorted(e["take"] for e in outcomes) == ["a", "q"]  # once each, and neither redone
    pub = next(e for e in outcomes if e["take"] == "a")
    assert pub["event"] == "published" and pub["outcome"] == "products" and pub["recovered"] is True
    assert pub["run_id"] == json.loads(maps_before)["daemon"]["run_id"]
    assert (out / "a" / "maps.json").read_bytes() == maps_before
    quar = next(e for e in outcomes if e["take"] == "q")
    assert quar["event"] == "quarantined" and quar["kind"] == kind and quar["recovered"] is True
    assert os.readlink(out / "latest") == "a"


def test_second_daemon_on_same_out_refused(tmp_path, cfg_file):
    d = make_daemon(tmp_path, cfg_file)
    with d:
        with pytest.raises(LightrigError, match="already running"):
            make_daemon(tmp_path, cfg_file).start()


def test_reserved_and_occupied_names_quarantined(tmp_path, cfg_file, base):
    copy_take(base, tmp_path / "in" / "latest")
    copy_take(base, tmp_path / "in" / "mine")
    (tmp_path / "out" / ".lightrig-daemon").mkdir(parents=True)  # an earlier daemon's OUT ...
    (tmp_path / "out" / "mine").mkdir(parents=True)  # ... where someone else made a folder
    (tmp_path / "out" / "mine" / "keep.txt").write_text("x")
    d = make_daemon(tmp_path, cfg_file)
    with d:
        d.run(until_idle=True)
    q = tmp_path / "out" / "quarantine"
    assert "reserved" in (q / "latest" / "reason.txt").read_text()
    assert "not a products directory" in (q / "mine" / "reason.txt").read_text()
    assert (tmp_path / "out" / "mine" / "keep.txt").read_text() == "x"


def test_http_endpoint_on_loopback(tmp_path, cfg_file, base):
    d = make_daemon(tmp_path, cfg_file, http_enabled=True, http_port=0)
    copy_take(base, tmp_path / "in" / "a")
    with d:
        d.run(until_idle=True)
        host, port = d.http_server.server_address[:2]
        assert host == "127.0.0.1"
        url = f"http://127.0.0.1:{port}"
        st = json.loads(urllib.request.urlopen(url + "/status", timeout=5).read())
        assert st["latest"] == "a" and st["http"]["port"] == port
        maps = json.loads(urllib.request.urlopen(url + "/latest/maps.json", timeout=5).read())
        assert maps["format"] == "lightrig-products"
        with urllib.request.urlopen(url + "/latest/preview.jpg", timeout=5) as r:
            jpg = r.read()
            assert r.headers["Content-Type"] == "image/jpeg"
        assert jpg[:3] == b"\xff\xd8\xff"  # a JPEG's start-of-image marker
        assert b"/static/app.js" in urllib.request.urlopen(url + "/", timeout=5).read()  # the operator page
        for bad in ("/latest/../status.json", "/latest/%2e%2e/x", "/etc/passwd", "/latest/.lightrig-daemon"):
            with pytest.raises(urllib.error.HTTPError) as e:
                urllib.request.urlopen(url + bad, timeout=5)
            assert e.value.code == 404


def test_config_defaults_equal_packaged_profile_and_unknown_keys_rejected(tmp_path):
    from rig.cli.daemon import load_daemon_config, packaged_profile

    assert load_daemon_config(None) == (SceneProfile(), DaemonConfig())
    assert packaged_profile().is_file()
    for text, word in (("[materials]\nroughnes = [0.5]\n", "roughnes"), ("[shadow]\nenabled = true\n", "shadow"),
                       ("[daemon]\npoll = 1\n", "poll"), ("[http]\nhost = '0.0.0.0'\n", "host"),
                       ("[materials]\nroughness = [2.0]\n", "roughness"), ("[shadows]\ncasters = true\n", "casters"),
                       ("not toml [", "TOML")):
        p = tmp_path / "bad.toml"
        p.write_text(text)
        with pytest.raises(InputError, match=word):
            load_config(p)
    p = tmp_path / "diffuse.toml"
    p.write_text("[materials]\ndiffuse_only = true\n[shadows]\nenabled = false\n")
    prof, _ = load_config(p)
    assert prof.roughness == () and not prof.shadows and prof.casters == 0


def _cli(*args, cwd=REPO):
    return subprocess.run([sys.executable, "-m", "rig.cli", *args], cwd=cwd, capture_output=True, text=True, timeout=60)


def test_cli_user_mistakes_are_one_line(tmp_path, cfg_file):
    r = _cli("daemon", "--watch", str(tmp_path / "nope"), "--out", str(tmp_path / "o"))
    assert r.returncode != 0 and r.stderr.strip().count("\n") == 0 and "no such directory" in r.stderr
    (tmp_path / "in").mkdir()
    r = _cli("daemon", "--watch", str(tmp_path / "in"), "--out", str(tmp_path / "in" / "out"))
    assert r.returncode != 0 and "must not contain" in r.stderr and "Traceback" not in r.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("[output]\nsize = 3\n")
    r = _cli("daemon", "--watch", str(tmp_path / "in"), "--out", str(tmp_path / "o"), "--config", str(bad))
    assert r.returncode != 0 and "unknown key 'size'" in r.stderr and "Traceback" not in r.stderr


def test_cli_once_processes_and_exits_zero(tmp_path, cfg_file, base):
    (tmp_path / "in").mkdir()
    copy_take(base, tmp_path / "in" / "a")
    r = _cli("daemon", "--watch", str(tmp_path / "in"), "--out", str(tmp_path / "o"), "--config", str(cfg_file), "--once")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "o" / "a" / "maps.json").is_file()


def test_a_quarantine_keeps_the_last_updates_latencies(tmp_path):
    import shutil as _sh

    from processing.bake.plan import SceneProfile
    from processing.daemon.service import Daemon, DaemonConfig
    from rig.capture.record import record_sim_take

    watch, out = tmp_path / "in", tmp_path / "out"
    watch.mkdir()
    good = record_sim_take(tmp_path / "src", seed=3, probe_size=64, scene_size=(32, 18))
    _sh.copytree(good, watch / "a-good")
    bad = watch / "b-bad"
    _sh.copytree(good, bad)
    (bad / "manifest.json").write_text("{broken")
    with Daemon(watch, out, SceneProfile(roughness=()), DaemonConfig(poll_s=0.01, settle_s=0.0)) as d:
        d.run(until_idle=True)
        st = d.snapshot()
    assert st["last_update"]["take"] == "a-good" and "stages_ms" in st["last_update"]
    assert st["last_quarantined"]["take"] == "b-bad"


def test_an_arrival_wakes_the_daemon_before_its_poll_interval(tmp_path, base, cfg_file):
    # poll every 30 s: only the folder watch (inotify on Linux) can pick the take up in time
    if not sys.platform.startswith("linux"):
        pytest.skip("inotify is Linux-only; elsewhere the daemon polls")
    (tmp_path / "in").mkdir()
    profile, _ = load_config(cfg_file)
    d = Daemon(tmp_path / "in", tmp_path / "out", profile, DaemonConfig(poll_s=30.0, heartbeat_s=60.0))
    d.start()
    assert d.snapshot()["watch_mode"] == "inotify"
    th = threading.Thread(target=d.run, daemon=True)
    th.start()
    try:
        time.sleep(0.3)  # the daemon is idle, in its 30 s wait
        copy_take(base, tmp_path / "staging")
        os.rename(tmp_path / "staging", tmp_path / "in" / "a")
        deadline = time.monotonic() + 20
        while not (tmp_path / "out" / "a" / "maps.json").is_file():
            assert time.monotonic() < deadline, "the arrival did not wake the daemon"
            time.sleep(0.01)
    finally:
        t0 = time.monotonic()
        d.request_stop()
        th.join(10)
        d.close()
    assert not th.is_alive() and time.monotonic() - t0 < 5  # the stop request ends the 30 s wait too


def test_the_journal_keeps_only_unfinished_takes_in_memory(tmp_path):
    path = tmp_path / "journal.jsonl"
    j = dm.Journal(path)
    for i in range(500):
        j.append({"event": "start", "take": f"t{i}", "attempt": 1})
        j.append({"event": "published", "take": f"t{i}", "outcome": "products", "run_id": "x"})
    j.append({"event": "start", "take": "poison", "attempt": 1})
    j._fh.close()  # killed: a process that dies records no clean exit
    # another process (a restart) reads it back: one take open, started by a process that is gone
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:-1] + [lines[-1].replace(f'"pid": {os.getpid()}', '"pid": 1')]) + "\n")
    k = dm.Journal(path)
    assert list(k._open) == ["poison"] and k.last_published() == "t499"
    assert k.starts("poison") == 1 and k.deaths("poison", os.getpid()) == 1
    assert k.starts("t3") == 0 and k.deaths("t3", os.getpid()) == 0
    assert sum(1 for e in dm.read_journal(path) if e["event"] == "published") == 500
    # a process that stopped cleanly, or an attempt that ended deferred, is not a death
    k.append({"event": "start", "take": "full", "attempt": 1})
    k.append({"event": "deferred", "take": "full", "why": "No space left on device"})
    k.close()
    k2 = dm.Journal(path)
    assert k2.deaths("full", os.getpid() + 1) == 0 and k2.deaths("poison", os.getpid()) == 1


def test_a_take_still_in_hand_after_the_delay_is_named_in_the_status(tmp_path, cfg_file, base, monkeypatch):
    # A quick take does not pay for a status write before it starts; a long one is reported as in
    # hand once the delay has passed, while it is still being read.
    monkeypatch.setattr(dm, "STATUS_IN_HAND_S", 0.05)
    d = make_daemon(tmp_path, cfg_file)
    seen = {}

    def slow_load():
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                st = json.loads((tmp_path / "out" / "status.json").read_text())
            except (OSError, ValueError):
                st = {}
            if st.get("in_hand") == "take-slow":
                seen.update(st)
                break
            time.sleep(0.01)
        return dm.read_take(base, map_frames=True)

    with d:
        assert d.handle_take("take-slow", slow_load).outcome == "products"
        after = json.loads((tmp_path / "out" / "status.json").read_text())
    assert seen.get("state") == "processing" and seen.get("in_hand") == "take-slow"
    assert after["in_hand"] is None and after["last_update"]["take"] == "take-slow"


def test_a_tiff_take_is_processed_from_mapped_frames_freed_once_merged(tmp_path, cfg_file, tmp_path_factory, monkeypatch):
    from tests.test_daemon_takes import base_take as recorded

    base_tif = recorded(tmp_path_factory.mktemp("tiff"), frame_format="tiff")
    d = make_daemon(tmp_path, cfg_file)
    src = copy_take(base_tif, tmp_path / "in" / "take-tif")
    before = tree_digest(src)
    frames = sorted(src.glob("*.tif"))
    code = "import os, sys; [os.close(os.open(p, os.O_WRONLY)) for p in sys.argv[1:]]"
    opened = []
    bake = dm.plan.bake_planned

    def bake_and_check(*a, **k):
        # The leases are given up once the frames are merged: while the maps bake, a program may
        # already rewrite the frames (with a lease still held, this would wait 45 s and time out).
        opened.append(subprocess.run([sys.executable, "-c", code, *map(str, frames)], timeout=20).returncode)
        return bake(*a, **k)

    monkeypatch.setattr(dm.plan, "bake_planned", bake_and_check)
    with d:
        d.run(until_idle=True)
        assert d.status["counts"]["products"] == 1
    assert opened == [0] and frames
    assert_complete(tmp_path / "out")
    assert tree_digest(src) == before
