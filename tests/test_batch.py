"""``lightrig batch`` on a real Dask LocalCluster (2 worker processes) and simulated takes.

The truth each test holds the batch to: ``lightrig process`` on the same take (the products must
be the same), the breakers of test_daemon_takes (each refused with its documented kind), the
publish log every publish appends to (no take published twice), and the kernel's own lock table
(/proc/locks), which names the worker that holds a take when it is killed.
"""
from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

distributed = pytest.importorskip("distributed")

from processing.batch.keys import KEY_FILE, take_digest  # noqa: E402
from processing.batch.runner import run_batch  # noqa: E402
from processing.batch.takes import resolve_takes  # noqa: E402
from processing.batch.task import PUBLISHED_LOG, STATE  # noqa: E402
from processing.errors import InputError  # noqa: E402
from tests.test_daemon_takes import EXPECTED_KINDS, base_take, broken_take, copy_take  # noqa: E402

GOOD = 37  # takes with distinct content (exposure-scaled copies of one recorded take): 40 with the BAD ones
BAD = ("garbage_png", "manifest_truncated", "all_black")


@pytest.fixture(scope="module")
def shoot(tmp_path_factory) -> Path:
    """GOOD good takes and one of each BAD breaker, in one shoot folder."""
    src = base_take(tmp_path_factory.mktemp("shoot-src"))
    d = tmp_path_factory.mktemp("shoot")
    for i in range(GOOD):
        copy_take(src, d / f"take_{i:02d}", exposure_scale=1.0 + 0.05 * i)
    for kind in BAD:
        broken_take(src, d / f"bad_{kind}", kind)
    return d


@pytest.fixture(scope="module")
def client():
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
    c = distributed.Client(cluster)
    yield c
    c.close()
    cluster.close()


def _defaults():
    from processing.bake.baker import BakeOptions
    from processing.bake.plan import file_profile

    return file_profile(), BakeOptions()


def _log(out: Path) -> list[list[str]]:
    path = out / STATE / PUBLISHED_LOG
    return [ln.split("\t") for ln in path.read_text().splitlines()] if path.exists() else []


def _published_once(out: Path, names) -> None:
    published = [row[1] for row in _log(out) if row[0] == "published"]
    assert sorted(published) == sorted(names), "each good take published exactly once"


def _same_products(ours: Path, theirs: Path) -> None:
    from processing.formats.image_files import read_exr

    a, b = (json.loads((d / "maps.json").read_text()) for d in (ours, theirs))
    for m in (a, b):
        m.pop("timings_s")
    assert a == b
    exrs = sorted(p.name for p in theirs.glob("*.exr"))
    assert exrs and exrs == sorted(p.name for p in ours.glob("*.exr"))
    for name in exrs:
        np.testing.assert_array_equal(read_exr(ours / name), read_exr(theirs / name))


@pytest.fixture(scope="module")
def first_run(shoot, client, tmp_path_factory):
    out = tmp_path_factory.mktemp("batch") / "out"
    profile, options = _defaults()
    report = run_batch(resolve_takes([str(shoot)]), out, profile, options, client=client, stream=None)
    return out, report


def test_every_good_take_is_published_once_as_process_writes_it_and_every_bad_one_quarantined(shoot, first_run, tmp_path):
    from rig.cli.main import main

    out, report = first_run
    good = [f"take_{i:02d}" for i in range(GOOD)]
    outcomes = {r["take"]: r for r in report.records}
    assert len(report.records) == GOOD + len(BAD)
    assert {outcomes[n]["outcome"] for n in good} == {"published"}
    for kind in BAD:
        rec = outcomes[f"bad_{kind}"]
        assert rec["outcome"] == "quarantined" and rec["kind"] == EXPECTED_KINDS[kind], rec
        q = out / "quarantine" / f"bad_{kind}"
        assert f"kind: {EXPECTED_KINDS[kind]}" in (q / "reason.txt").read_text()
        assert not (out / f"bad_{kind}").exists()
    _published_once(out, good)
    doc = json.loads((out / "batch.json").read_text())
    assert doc["counts"] == {"published": GOOD, "quarantined": len(BAD), "done": 0, "done_quarantined": 0}
    assert sorted(r["take"] for r in doc["takes"]) == sorted(outcomes)
    for name in good[:2]:  # lightrig process on the same takes: the same products
        assert main(["process", str(shoot / name), "--out", str(tmp_path / name)]) == 0
        _same_products(out / name, tmp_path / name)


def test_a_second_run_skips_everything(shoot, first_run, client):
    out, _ = first_run
    before = {p: p.stat().st_ino for p in out.glob("take_*/maps.json")}
    log_before = _log(out)
    report = run_batch(resolve_takes([str(shoot)]), out, *_defaults(), client=client, stream=None)
    c = report.counts()
    assert c == {"published": 0, "quarantined": 0, "done": GOOD, "done_quarantined": len(BAD)}
    assert _log(out) == log_before
    assert {p: p.stat().st_ino for p in out.glob("take_*/maps.json")} == before  # nothing rewritten
    assert not report.ok  # the bad takes still have no products


def test_changing_an_option_redoes_everything(shoot, first_run, client, tmp_path):
    from dataclasses import replace

    out, _ = first_run
    profile, options = _defaults()
    report = run_batch(resolve_takes([str(shoot)]), out, replace(profile, roughness=(0.0, 0.5)), options,
                       client=client, stream=None)
    c = report.counts()
    assert c["published"] == GOOD and c["quarantined"] == len(BAD) and c["done"] == c["done_quarantined"] == 0
    for i in range(GOOD):
        maps = json.loads((out / f"take_{i:02d}" / "maps.json").read_text())
        assert [lv["roughness"] for lv in maps["specular"]] == [0.0, 0.5]
    assert len([r for r in _log(out) if r[0] == "published"]) == 2 * GOOD  # once per option set
    assert not list(out.glob(".*.tmp-*")) and not list(out.glob(".*.old-*"))


def _lock_holders(out: Path) -> dict[int, str]:
    """pid -> take for every take lock held now, from the kernel's lock table."""
    inodes = {p.stat().st_ino: p.stem for p in (out / STATE / "locks").glob("*.lock")}
    held = {}
    for line in Path("/proc/locks").read_text().splitlines():
        f = line.split()
        if len(f) >= 6 and f[1] == "FLOCK":
            pid, ino = int(f[4]), int(f[5].split(":")[2])
            if ino in inodes:
                held[pid] = inodes[ino]
    return held


@pytest.mark.skipif(not Path("/proc/locks").exists(), reason="needs Linux's /proc/locks")
def test_a_worker_killed_mid_take_loses_and_duplicates_nothing(shoot, client, tmp_path):
    out = tmp_path / "out"
    pids = set(client.run(os.getpid).values())
    takes = resolve_takes([str(shoot / f"take_{i:02d}") for i in range(6)])
    result = {}
    runner = threading.Thread(target=lambda: result.update(r=run_batch(takes, out, *_defaults(), client=client,
                                                                       stream=None)))
    runner.start()
    victim = None
    deadline = time.monotonic() + 60
    while victim is None and time.monotonic() < deadline and runner.is_alive():
        if len([r for r in _log(out) if r[0] == "published"]) >= 2:  # mid-batch: some done, most to do
            victim = next(((pid, take) for pid, take in _lock_holders(out).items() if pid in pids), None)
        time.sleep(0.01)
    assert victim is not None, "no worker was found holding a take"
    os.kill(victim[0], signal.SIGKILL)
    runner.join(120)
    report = result["r"]
    c = report.counts()
    # the victim may have died just after its publish (then the retry finds it done) or before it
    assert c["published"] + c["done"] == len(takes) and c["done"] <= 1, report.records
    _published_once(out, [n for n, _ in takes])
    assert sorted(r["take"] for r in report.records) == sorted(n for n, _ in takes)
    assert (out / victim[1] / KEY_FILE).is_file()  # the take in hand when its worker died: published
    assert victim[0] not in {r["pid"] for r in report.records if r["take"] == victim[1]}  # by the retry


def test_a_take_key_follows_content_not_names_or_times(shoot, tmp_path):
    a = copy_take(shoot / "take_00", tmp_path / "a")
    b = copy_take(shoot / "take_00", tmp_path / "renamed")
    os.utime(b / "manifest.json", (1, 1))
    assert take_digest(a) == take_digest(b)
    frame = next(a.glob("probe_*.png"))
    data = bytearray(frame.read_bytes())
    data[-20] ^= 1
    frame.write_bytes(bytes(data))
    assert take_digest(a) != take_digest(b)


def test_takes_are_named_by_directories_globs_and_list_files(shoot, tmp_path):
    names = [n for n, _ in resolve_takes([str(shoot / "take_0[2-5]")])]
    assert names == [f"take_{i:02d}" for i in range(2, 6)]
    lst = tmp_path / "list.txt"
    lst.write_text(f"# a shoot\n{shoot / 'take_03'}\n\n{shoot / 'bad_all_black'}\n")
    assert [n for n, _ in resolve_takes([f"@{lst}"])] == ["take_03", "bad_all_black"]
    assert [n for n, _ in resolve_takes([], [str(lst)])] == ["take_03", "bad_all_black"]
    assert len(resolve_takes([str(shoot)])) == GOOD + len(BAD)


@pytest.mark.parametrize("args, words", [
    (["missing-take"], "no such take"), (["nothing-*"], "matches nothing"), (["@missing.txt"], "no such file"),
    ([], "no takes"),
])
def test_bad_take_arguments_are_one_line_errors(args, words, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(InputError, match=words):
        resolve_takes(args)


def test_two_takes_of_one_name_are_refused(shoot, tmp_path):
    other = copy_take(shoot / "take_01", tmp_path / "take_01")
    with pytest.raises(InputError, match="two takes are called take_01"):
        resolve_takes([str(shoot / "take_01"), str(other)])


def test_the_cli_refuses_a_foreign_out_and_bad_takes_in_one_line(shoot, tmp_path, capsys):
    from rig.cli.main import main

    foreign = tmp_path / "home"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    assert main(["batch", str(shoot / "take_00"), "--out", str(foreign)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --out") and "\n" not in err
    assert main(["batch", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err.strip() == f"error: {tmp_path / 'nope'}: no such take directory"
    assert not (tmp_path / "o").exists()


def test_the_cli_runs_its_own_cluster_exports_reports_progress_and_exits_1_for_a_quarantined_take(shoot, tmp_path):
    import subprocess
    import sys

    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "rig.cli", "batch", str(shoot / "take_00"), str(shoot / "bad_all_black"),
                        "--out", str(out), "--workers", "1", "--roughness", "0,1", "--export", "hdr"],
                       capture_output=True, text=True, timeout=180, cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 1, r.stderr
    assert "dask: 1 worker processes, 1 thread each; dashboard:" in r.stderr
    assert "batch: 1 done (0 earlier), 1 failed, 0 remaining of 2" in r.stderr
    assert "Traceback" not in r.stderr and "INFO" not in r.stderr
    assert "bad_all_black" in r.stdout and "all_black" in r.stdout and "1 published" in r.stdout
    doc = json.loads((out / "batch.json").read_text())
    assert doc["workers"] == 1 and doc["options"]["profile"]["roughness"] == [0.0, 1.0]
    assert (out / "take_00" / "maps.json").is_file() and (out / "quarantine" / "bad_all_black" / "reason.txt").is_file()
    assert doc["options"]["exports"] == ["hdr"] and list((out / "take_00" / "exports" / "hdr").glob("*.hdr"))


def test_the_cli_runs_on_a_running_scheduler(shoot, client, tmp_path):
    """`--scheduler ADDRESS`: the takes go to a cluster started elsewhere (here the tests' own)."""
    import subprocess
    import sys

    address = client.scheduler.address
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "rig.cli", "batch", str(shoot / "take_03"), str(shoot / "take_04"),
                        "--out", str(out), "--scheduler", address, "--roughness", "0,1"],
                       capture_output=True, text=True, timeout=180, cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr
    assert f"dask: scheduler {address}, 2 workers" in r.stderr
    _published_once(out, ["take_03", "take_04"])
    assert json.loads((out / "batch.json").read_text())["scheduler"] == address
