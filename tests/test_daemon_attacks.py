"""Fault and attack suite: each hostile take goes into a fresh IN with a good take queued behind it,
and ``lightrig daemon`` runs as its own process, as deployed.

For every attack: the daemon stays up (or restarts once and then proceeds), the good take is
published, nothing from outside IN reaches OUT, no setuid, setgid or world-writable file appears in
OUT, and the daemon's peak memory stays under its configured limit. The bad take's outcome (products
or a quarantine with its kind) is checked against what it should be, and the table of attacks and
outcomes is printed (``pytest -s``) for the closing note.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import stat
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from tests.test_daemon import FAST
from tests.test_daemon_takes import base_take, copy_take

REPO = Path(__file__).resolve().parents[1]
MEMORY_MB = 1536
# the daemon tests' fast profile, with the limits these attacks run against
PROFILE = FAST + f"incomplete_timeout_s = 20.0\nquarantine_copy_mb = 16\nmax_memory_mb = {MEMORY_MB}\n"
ROWS: list[tuple[str, str, str]] = []


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    return base_take(tmp_path_factory.mktemp("good"))


@pytest.fixture(scope="module")
def good_tiff(tmp_path_factory) -> Path:
    return base_take(tmp_path_factory.mktemp("good_tiff"), frame_format="tiff")


def _manifest(d: Path) -> dict:
    return json.loads((d / "manifest.json").read_text())


def _write_manifest(d: Path, m) -> None:
    (d / "manifest.json").write_text(json.dumps(m))


class Rig:
    """A fresh IN/OUT, a secret outside IN, and the daemon as its own process."""

    def __init__(self, tmp: Path, good: Path, profile: str = PROFILE, nofile: int | None = None):
        self.tmp, self.good = tmp, good
        self.inbox, self.out = tmp / "in", tmp / "out"
        self.inbox.mkdir()
        self.secret = f"SECRET-{uuid.uuid4().hex}".encode()
        self.outside = tmp / "outside"
        self.outside.mkdir()
        (self.outside / "shadow").write_bytes(self.secret)
        (self.outside / "manifest.json").write_bytes(self.secret)
        self.cfg = tmp / "profile.toml"
        self.cfg.write_text(profile)
        self.log = tmp / "daemon.log"
        self.nofile = nofile
        self.proc: subprocess.Popen | None = None
        self.restarts = 0
        self.peak_mb = 0.0

    def start(self) -> None:
        def limits():
            if self.nofile:
                import resource

                resource.setrlimit(resource.RLIMIT_NOFILE, (self.nofile, self.nofile))

        with open(self.log, "ab") as fh:
            self.proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "daemon", "--watch", str(self.inbox), "--out",
                                          str(self.out), "--config", str(self.cfg)], cwd=REPO,
                                         stdout=subprocess.DEVNULL, stderr=fh, preexec_fn=limits)

    def add_good(self, name: str = "zz-good") -> Path:
        time.sleep(0.02)  # queued behind the bad take (oldest arrival first)
        staging = self.tmp / f"staging-{name}"
        copy_take(self.good, staging)
        os.rename(staging, self.inbox / name)
        return self.inbox / name

    def _peak(self) -> None:
        try:
            for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
                if line.startswith("VmHWM:"):
                    self.peak_mb = max(self.peak_mb, int(line.split()[1]) / 1024)
        except OSError:
            pass

    def wait(self, done, timeout: float = 60.0) -> None:
        t0 = time.monotonic()
        while not done():
            self._peak()
            if self.proc.poll() is not None:
                assert self.restarts == 0, f"the daemon died twice: {self.log.read_text()[-1500:]}"
                self.restarts += 1
                self.start()
            if time.monotonic() - t0 > timeout:
                raise TimeoutError(f"timed out: {self.log.read_text()[-1500:]}")
            time.sleep(0.05)

    def stop(self) -> None:
        self._peak()
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            self.proc.wait(30)

    def outcome(self, name: str) -> str | None:
        if (self.out / name / "maps.json").is_file():
            return "products"
        reason = self.out / "quarantine" / name / "reason.txt"
        if reason.is_file():
            kind = next((line[6:] for line in reason.read_text(encoding="utf-8", errors="replace").splitlines()
                         if line.startswith("kind: ")), "?")
            return f"quarantined: {kind}"
        return None

    def check_out(self) -> None:
        """Nothing from outside IN in OUT, and no file in OUT with a dangerous mode."""
        for p in _walk(self.out):
            st = os.lstat(p)
            assert not st.st_mode & (stat.S_ISUID | stat.S_ISGID), f"{p} is setuid/setgid"
            assert stat.S_ISLNK(st.st_mode) or not st.st_mode & stat.S_IWOTH, f"{p} is world-writable"
            if stat.S_ISREG(st.st_mode) and st.st_size < 1 << 24:
                with open(p, "rb") as fh:
                    assert self.secret not in fh.read(), f"{p} holds a file from outside IN"
        du = sum(os.lstat(p).st_blocks * 512 for p in _walk(self.out))
        assert du < 200 << 20, f"OUT holds {du >> 20} MB"


def run_attack(tmp_path: Path, good: Path, label: str, build, expect, profile: str = PROFILE, nofile=None,
               during=None, timeout: float = 60.0) -> Rig:
    """Build the bad take in IN (``build(rig) -> name``), queue a good take, run the daemon until both
    have outcomes; check the outcome against ``expect`` (a string or a set of them)."""
    rig = Rig(tmp_path, good, profile, nofile)
    name = build(rig)
    rig.add_good()
    rig.start()
    try:
        if during is not None:
            during(rig)
        expected = {expect} if isinstance(expect, str) else set(expect)
        try:  # (a take may be quarantined first and published once its copy completes)
            rig.wait(lambda: rig.outcome("zz-good") == "products" and rig.outcome(name) in expected, timeout)
        except TimeoutError:
            pass  # the outcome is checked below, with what it was
    finally:
        rig.stop()
    got = rig.outcome(name)
    ROWS.append((label, got, f"restarts {rig.restarts}, peak {rig.peak_mb:.0f} MB"))
    assert got in expected, (label, got)
    assert rig.outcome("zz-good") == "products"
    assert rig.peak_mb < MEMORY_MB, f"peak memory {rig.peak_mb:.0f} MB"
    rig.check_out()
    return rig


# --------------------------------------------------------------------------------- the attacks
def _valid(rig: Rig, name, src: Path | None = None) -> str:
    shutil.copytree(src or rig.good, rig.inbox / name, ignore=shutil.ignore_patterns("truth"))
    return name


def _broken(rig: Rig, name: str = "bad") -> Path:
    d = rig.inbox / name
    shutil.copytree(rig.good, d, ignore=shutil.ignore_patterns("truth"))
    (d / "manifest.json").write_text("{ not json")
    os.utime(d / "manifest.json", (time.time() - 5, time.time() - 5))
    return d


def _walk(d: Path):
    """Every path below ``d`` (iteratively: a take may be deeper than Python's recursion limit)."""
    stack = [os.fspath(d)]
    while stack:
        top = stack.pop()
        for e in os.scandir(top):
            yield e.path
            if e.is_dir(follow_symlinks=False):
                stack.append(e.path)


def _settle(d: Path) -> None:
    """Backdate a take's files, as a take copied a while ago."""
    old = time.time() - 10
    for p in list(_walk(d)) + [os.fspath(d)]:
        try:
            os.utime(p, (old, old), follow_symlinks=False)
        except OSError:
            pass


def test_a_take_named_with_bytes_that_are_not_utf8_is_published(tmp_path, good):
    rig = run_attack(tmp_path, good, "take name not UTF-8 (PNG frames)", lambda r: _valid(r, os.fsdecode(b"take\xff")),
                     "products")
    assert (rig.out / os.fsdecode(b"take\xff") / "radiance.exr").is_file()


def test_a_tiff_take_named_with_bytes_that_are_not_utf8_is_published(tmp_path, good, good_tiff):
    run_attack(tmp_path, good, "take name not UTF-8 (TIFF frames)",
               lambda r: _valid(r, os.fsdecode(b"tiff\xfe"), good_tiff), "products")


def test_a_frame_named_with_bytes_that_are_not_utf8_is_read(tmp_path, good):
    def build(rig):
        d = rig.inbox / "odd-frame"
        shutil.copytree(rig.good, d, ignore=shutil.ignore_patterns("truth"))
        m = _manifest(d)
        f = m["frames"][0]
        odd = os.fsdecode(b"probe_\xff.png")
        os.rename(d / f["file"], d / odd)
        f["file"] = odd
        _write_manifest(d, m)
        return "odd-frame"

    run_attack(tmp_path, good, "frame name probe_\\udcff.png", build, "products")


def test_a_take_name_of_250_bytes_is_published(tmp_path, good):
    run_attack(tmp_path, good, "take name of 250 bytes", lambda r: _valid(r, "t" * 250), "products")


def test_a_bad_take_of_1100_nested_directories_is_quarantined(tmp_path, good):
    def build(rig):
        d = _broken(rig)
        deep = d
        for _ in range(1100):
            deep = deep / "d"
            deep.mkdir()
        _settle(d)
        return "bad"

    rig = run_attack(tmp_path, good, "1100 nested directories", build, "quarantined: manifest")
    inv = json.loads((rig.out / "quarantine" / "bad" / "inventory.json").read_text())
    assert len(inv["entries"]) < 100
    deep = [rig.inbox / "bad"]  # removed from the bottom up: shutil.rmtree recurses
    while (deep[-1] / "d").is_dir():
        deep.append(deep[-1] / "d")
    for p in reversed(deep[1:]):
        p.rmdir()


def test_sparse_files_a_fifo_and_a_device_are_listed_not_copied(tmp_path, good):
    def build(rig):
        d = _broken(rig)
        with open(d / "sparse.bin", "wb") as fh:
            fh.truncate(2 << 30)
        os.mkfifo(d / "fifo")
        try:
            os.mknod(d / "zero", stat.S_IFCHR | 0o666, os.makedev(1, 5))  # /dev/zero (needs root)
        except PermissionError:
            pass
        _settle(d)
        return "bad"

    rig = run_attack(tmp_path, good, "2 GiB sparse file, FIFO, character device", build, "quarantined: manifest")
    inv = {e["name"]: e for e in json.loads((rig.out / "quarantine" / "bad" / "inventory.json").read_text())["entries"]}
    assert inv["fifo"]["type"] == "fifo" and "sha256" not in inv["sparse.bin"]
    assert not (rig.out / "quarantine" / "bad" / "take" / "sparse.bin").exists()


def test_a_sparse_3_gib_manifest_is_too_large(tmp_path, good):
    def build(rig):
        d = rig.inbox / "bad"
        shutil.copytree(rig.good, d, ignore=shutil.ignore_patterns("truth"))
        with open(d / "manifest.json", "r+b") as fh:
            fh.truncate(3 << 30)
        _settle(d)
        return "bad"

    run_attack(tmp_path, good, "3 GiB sparse manifest", build, "quarantined: too_large")


@pytest.mark.parametrize("target", ["/usr", "/etc", "outside"])
def test_a_symlink_as_the_take_is_not_followed(tmp_path, good, target):
    def build(rig):
        os.symlink(rig.outside if target == "outside" else target, rig.inbox / "bad")
        return "bad"

    rig = run_attack(tmp_path, good, f"IN/x -> {target}", build, "quarantined: not_a_take")
    assert not (rig.out / "quarantine" / "bad" / "take").exists()


def test_a_manifest_symlinked_outside_the_take_is_not_followed(tmp_path, good):
    def build(rig):
        d = rig.inbox / "bad"
        shutil.copytree(rig.good, d, ignore=shutil.ignore_patterns("truth"))
        (d / "manifest.json").unlink()
        os.symlink(rig.outside / "manifest.json", d / "manifest.json")
        _settle(d)
        return "bad"

    run_attack(tmp_path, good, "manifest.json -> outside the take", build, "quarantined: path_escape")


def test_setuid_and_world_writable_files_lose_those_bits(tmp_path, good):
    def build(rig):
        d = _broken(rig)
        for name, mode in (("suid", 0o6755), ("open", 0o666), ("both", 0o6777)):
            (d / name).write_bytes(b"#!/bin/sh\n")
            os.chmod(d / name, mode)
        _settle(d)
        return "bad"

    rig = run_attack(tmp_path, good, "setuid, setgid, world-writable files", build, "quarantined: manifest")
    for name in ("suid", "open", "both"):
        assert stat.S_IMODE(os.stat(rig.out / "quarantine" / "bad" / "take" / name).st_mode) == 0o644


def test_an_absolute_latest_link_is_never_served(tmp_path, good):
    profile = PROFILE + "[http]\nenabled = true\nport = 0\n"

    def build(rig):
        (rig.out / ".lightrig-daemon").mkdir(parents=True)  # an earlier daemon's OUT, its link tampered with
        os.symlink(str(rig.outside), rig.out / "latest")
        return _valid(rig, "a")

    served: dict[str, int] = {}

    def during(rig):
        import urllib.error
        import urllib.request

        t0 = time.monotonic()
        while "port" not in served and time.monotonic() - t0 < 20:
            try:
                served["port"] = json.loads((rig.out / "status.json").read_text())["http"]["port"]
            except (OSError, ValueError, KeyError, TypeError):
                time.sleep(0.05)
        for path in ("/latest/shadow", "/latest/../outside/shadow", "/latest/maps.json"):
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{served['port']}{path}", timeout=5) as r:
                    served[path] = r.status
                    assert rig.secret not in r.read()
            except urllib.error.HTTPError as exc:
                served[path] = exc.code

    rig = run_attack(tmp_path, good, "OUT/latest -> outside at start-up (HTTP on)", build, "products", profile=profile,
                     during=during)
    assert os.readlink(rig.out / "latest") in ("a", "zz-good")
    assert served["/latest/shadow"] == 404 and served["/latest/../outside/shadow"] == 404


def test_idle_connections_do_not_stop_processing(tmp_path, good):
    profile = PROFILE + "[http]\nenabled = true\nport = 0\nmax_connections = 8\ntimeout_s = 2.0\n"
    socks: list[socket.socket] = []

    def during(rig):
        t0 = time.monotonic()
        while time.monotonic() - t0 < 20:
            try:
                port = json.loads((rig.out / "status.json").read_text())["http"]["port"]
                break
            except (OSError, ValueError, KeyError, TypeError):
                time.sleep(0.05)
        else:
            raise AssertionError("no HTTP port reported")
        for _ in range(400):  # idle connections, well past the daemon's 256 descriptors
            try:
                socks.append(socket.create_connection(("127.0.0.1", port), timeout=1))
            except OSError:
                break
        rig.add_good("zz-late")  # arrives while every connection is held open
        rig.wait(lambda: rig.outcome("zz-late") == "products", 30)
        st = json.loads((rig.out / "status.json").read_text())
        assert st["counts"]["products"] + st["counts"]["unchanged"] >= 2 and st["errors"]["internal"] == 0

    try:
        run_attack(tmp_path, good, "400 idle HTTP connections, 256 descriptors", lambda r: _valid(r, "a"), "products",
                   profile=profile, nofile=256, during=during)
    finally:
        for s in socks:
            s.close()


def test_a_take_copied_in_place_slowly_is_published_once_complete(tmp_path, good):
    def build(rig):
        d = rig.inbox / "slow"
        d.mkdir()
        shutil.copy2(rig.good / "manifest.json", d / "manifest.json")  # the manifest first, as cp often does
        os.utime(d / "manifest.json")  # copied just now
        return "slow"

    def during(rig):
        time.sleep(1.5)  # the daemon sees the manifest alone, then one frame at a time
        for f in sorted(rig.good.iterdir()):
            if f.suffix == ".png":
                shutil.copyfile(f, rig.inbox / "slow" / f.name)
                time.sleep(0.15)

    run_attack(tmp_path, good, "copied in place: manifest first, frames 0.15 s apart", build, "products",
               during=during)


def test_a_quarantined_take_completed_later_is_published(tmp_path, good):
    def build(rig):
        d = rig.inbox / "late"
        shutil.copytree(rig.good, d, ignore=shutil.ignore_patterns("truth"))
        missing = next(f for f in sorted(d.iterdir()) if f.name.startswith("probe_"))
        missing.rename(rig.tmp / "held-back.png")
        _settle(d)
        return "late"

    rig = run_attack(tmp_path, good, "a frame missing, arriving after the quarantine", build, "quarantined: missing_frame")
    m = _manifest(rig.inbox / "late")
    held = next(f["file"] for f in m["frames"] if not (rig.inbox / "late" / f["file"]).exists())
    shutil.copyfile(rig.tmp / "held-back.png", rig.inbox / "late" / held)  # the copy completes
    rig.start()
    try:
        rig.wait(lambda: rig.outcome("late") == "products", 30)
    finally:
        rig.stop()
    ROWS.append(("... and once the frame arrives", rig.outcome("late"), ""))


def test_a_new_take_reusing_a_published_name_is_not_skipped_silently(tmp_path, good):
    rig = run_attack(tmp_path, good, "a take published, then removed", lambda r: _valid(r, "reused"), "products")
    shutil.rmtree(rig.inbox / "reused")
    copy_take(rig.good, rig.inbox / "reused", exposure_scale=2.0)  # another take, the same name
    rig.start()
    try:
        rig.wait(lambda: (rig.out / "quarantine" / "reused" / "reason.txt").is_file(), 30)
    finally:
        rig.stop()
    reason = (rig.out / "quarantine" / "reused" / "reason.txt").read_text()
    assert "kind: output_occupied" in reason and "earlier take of this name" in reason
    ROWS.append(("... and a new take of that name", "quarantined: output_occupied", "the old products kept"))


def _edit(rig: Rig, fn) -> str:
    """A copy of the good take whose manifest ``fn(m, d)`` edits (or replaces, returning the text)."""
    d = rig.inbox / "bad"
    shutil.copytree(rig.good, d, ignore=shutil.ignore_patterns("truth"))
    m = _manifest(d)
    text = fn(m, d)
    (d / "manifest.json").write_text(text if isinstance(text, str) else json.dumps(m))
    _settle(d)
    return "bad"


def _nested(m, d):
    return "[" * 985 + "]" * 985


def _long_integer(m, d):
    return json.dumps(m).replace('"sequence": ', '"sequence": ' + "9" * 5000 + ", \"was\": ", 1)


def _set_frame0(key, value):
    return lambda m, d: m["frames"][0].__setitem__(key, value)


def _probe(key, value):
    return lambda m, d: m["probe"].__setitem__(key, value)


def _camera(key, value):
    return lambda m, d: m.setdefault("cameras", {}).setdefault("probe", {}).__setitem__(key, value)


def _scaled_response(m, d):
    r = m["cameras"]["probe"]["response"]
    r["inverse"] = [[v * 1e-300 for v in ch] for ch in r["inverse"]]


def _loop(m, d):
    os.symlink("loop", d / "loop")
    m["frames"][0]["file"] = "loop"


def _huge_png(m, d):
    import struct
    import zlib

    ihdr = struct.pack(">IIBBBBB", 30000, 30000, 8, 2, 0, 0, 0)
    chunk = lambda t, b: struct.pack(">I", len(b)) + t + b + struct.pack(">I", zlib.crc32(t + b))  # noqa: E731
    f = m["frames"][0]["file"]
    (d / f).write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 1000))
                        + chunk(b"IEND", b""))


def _many_frames(m, d):
    src = m["frames"][0]
    m["frames"] = [dict(src, file=src["file"], sequence=i) for i in range(1)] + [
        dict(src, file=f"f{i}.png", sequence=i) for i in range(1, 3000)]


EDITS = {
    "NUL in a frame name": (_set_frame0("file", "probe\x00.png"), "manifest"),
    "a frame that is a symlink loop": (_loop, "path_escape"),
    "JSON nested 985 levels": (_nested, "manifest"),
    "a 5000-digit integer": (_long_integer, "manifest"),
    "cx = 1e308": (_camera("intrinsics", {"fx": 60.0, "fy": 60.0, "cx": 1e308, "cy": 32.0}), "implausible"),
    "radius_px = 1e308": (_probe("radius_px", 1e308), "implausible"),
    "gain = 1e308": (_set_frame0("gain", 1e308), "implausible"),
    "radiance_per_unit = 1e-308": (_camera("radiance_per_unit", 1e-308), "implausible"),
    "response table x 1e-300": (_scaled_response, "implausible"),
    "gamma = 1e308": (_camera("response", {"model": "gamma", "gamma": 1e308}), "implausible"),
    "fx = 1e-300": (_camera("intrinsics", {"fx": 1e-300, "fy": 1e-300, "cx": 32.0, "cy": 32.0}), "implausible"),
    "a PNG declaring 30000 x 30000": (_huge_png, "too_large"),
    "3000 frames": (_many_frames, "too_large"),
}


@pytest.mark.parametrize("label", sorted(EDITS))
def test_user_errors_get_their_kind_never_internal(tmp_path, good, label):
    fn, kind = EDITS[label]
    run_attack(tmp_path, good, label, lambda rig: _edit(rig, fn), f"quarantined: {kind}")


def test_the_preview_never_keeps_a_mapped_frame(good_tiff, tmp_path):
    # Frames under 512 px were kept as the mapped arrays themselves; read after the lease was given
    # up, a writer truncating the file then killed the daemon with SIGBUS.
    from processing.formats.take import read_take
    from processing.pipeline import capture_from_take, preview_brackets

    with read_take(good_tiff, map_frames=True) as take:
        assert take.mapped, "the TIFF frames were not mapped"
        frames = capture_from_take(take).frames
        thumbs = preview_brackets(frames, ["x"] * len(frames))
        assert not any(np.shares_memory(t, f) for (_, t), f in zip(thumbs, frames))
    rng = np.random.default_rng(1)  # and the thumbnails are every step-th pixel, exactly
    for shape in ((1024, 1024, 3), (1001, 999, 3), (480, 480, 3), (1080, 1920, 3)):
        img = rng.integers(0, 65535, shape, dtype=np.uint16)
        ((_, thumb),) = preview_brackets([img], ["x"])
        s = max(1, max(shape[:2]) // 256)
        assert np.array_equal(thumb, img[::s, ::s][: shape[0] // s, : shape[1] // s])
    ROWS.append(("mapped TIFF frames under 512 px, truncated after release", "previews are copies", "in-process"))


def test_a_directory_made_in_out_meanwhile_is_never_removed(tmp_path, good, monkeypatch):
    from processing.daemon.service import Daemon, load_config
    from processing.formats import products

    inbox, out = tmp_path / "in", tmp_path / "out"
    inbox.mkdir()
    copy_take(good, inbox / "t")
    cfg = tmp_path / "p.toml"
    cfg.write_text(PROFILE)
    real = products.publish_dir

    def someone_else_first(tmp, dest, replace=False):
        dest.mkdir()
        (dest / "theirs.txt").write_text("not the daemon's")
        return real(tmp, dest, replace)

    monkeypatch.setattr(products, "publish_dir", someone_else_first)
    with Daemon(inbox, out, *load_config(cfg)) as d:
        assert d.handle_path(d.discover()[0]).outcome == "deferred"
        monkeypatch.setattr(products, "publish_dir", real)
        assert d.handle_path(d.discover()[0]).outcome == "quarantined"
    assert (out / "t" / "theirs.txt").read_text() == "not the daemon's"
    assert "output_occupied" in (out / "quarantine" / "t" / "reason.txt").read_text()
    ROWS.append(("a directory made at OUT/<take> while it is written", "quarantined: output_occupied",
                 "theirs kept, in-process"))


def _mount_tmpfs(path: Path, size: str) -> bool:
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


def test_a_full_disk_defers_through_clean_stops_and_publishes_once_space_returns(tmp_path, good):
    from processing.formats.image_files import write_error

    full = write_error(tmp_path / "x.exr", RuntimeError("Error writing x.exr: No space left on device"))
    assert full.errno == __import__("errno").ENOSPC  # what OpenEXR raises is read as the full disk it is
    out = tmp_path / "out"
    out.mkdir()
    if os.geteuid() != 0 or not _mount_tmpfs(out, "160k"):
        pytest.skip("needs root to mount a small tmpfs as OUT")
    try:
        rig = Rig(tmp_path, good)
        _valid(rig, "t")
        for _ in range(3):  # three clean stops while the take waits on the full disk
            rig.start()
            rig.wait(lambda: json.loads((out / "status.json").read_text() or "{}").get("state") == "disk_full"
                     if (out / "status.json").is_file() else False, 30)
            rig.stop()
            assert rig.outcome("t") is None
        subprocess.run(["mount", "-o", "remount,size=64m", str(out)], check=True)
        rig.start()
        rig.wait(lambda: rig.outcome("t") is not None, 30)
        rig.stop()
        assert rig.outcome("t") == "products", rig.outcome("t")  # not crashed_daemon, not internal
        ROWS.append(("OUT full (OpenEXR ENOSPC), 3 clean stops, then space", "products", "deferred, never a death"))
    finally:
        subprocess.run(["umount", "-l", str(out)], capture_output=True)


def test_a_manifest_that_is_a_fifo_is_refused_not_waited_on(tmp_path, good):
    def build(rig):
        d = rig.inbox / "bad"
        shutil.copytree(rig.good, d, ignore=shutil.ignore_patterns("truth"))
        (d / "manifest.json").unlink()
        os.mkfifo(d / "manifest.json")  # as if swapped in between a check and an open
        _settle(d)
        return "bad"

    run_attack(tmp_path, good, "manifest.json is a FIFO", build, "quarantined: manifest")


def test_names_near_path_max_in_a_bad_take_do_not_wedge_the_queue(tmp_path, good):
    def build(rig):
        d = _broken(rig)
        deep = d
        for i in range(15):  # 15 x 251 bytes: the take's own paths fit PATH_MAX, its copy's would not
            deep = deep / (chr(ord("a") + i) * 250)
            deep.mkdir()
        (deep / "f").write_bytes(b"x")
        _settle(d)
        return "bad"

    run_attack(tmp_path, good, "directory names near PATH_MAX", build, "quarantined: manifest")


def test_a_png_named_tif_declaring_20000_squared_is_too_large(tmp_path, good):
    def build(rig):
        return _edit(rig, lambda m, d: _rename_to_tif(m, d))

    def _rename_to_tif(m, d):
        _huge_png(m, d)
        f = m["frames"][0]
        os.rename(d / f["file"], d / "probe_000.tif")  # the name says TIFF, the bytes say PNG
        f["file"] = "probe_000.tif"

    run_attack(tmp_path, good, "a PNG declaring 30000 x 30000, named .tif", build, "quarantined: too_large")


def test_tiff_headers_that_would_cost_time_or_hide_their_size_are_not_read():
    import struct

    from processing.formats import tiff

    def tif(entries: list[tuple[int, int, int, int]]) -> bytes:
        body = struct.pack("<H", len(entries)) + b"".join(struct.pack("<HHII", *e) for e in entries) + b"\0" * 4
        return b"II*\x00" + struct.pack("<I", 8) + body

    def declared(data: bytes):
        path = Path(f"/tmp/lightrig-tiff-{uuid.uuid4().hex}.tif")
        path.write_bytes(data)
        try:
            fd = os.open(path, os.O_RDONLY)
            try:
                return tiff.declared_size(fd)
            finally:
                os.close(fd)
        finally:
            path.unlink()

    assert declared(tif([(256, 3, 1, 64), (257, 3, 1, 64)])) == (64, 64, 3)
    assert declared(tif([(256, 3, 1, 64), (257, 3, 1, 64), (256, 3, 1, 20000)])) is None  # a size given twice
    assert declared(tif([(256, 8, 1, 64), (257, 3, 1, 64)])) is None  # width as a signed short
    many = [(256, 3, 1, 64), (257, 3, 1, 64)] + [(300 + i, 4, 250_000, 8) for i in range(2000)]
    assert declared(tif(many)) is None  # 2000 entries of a megabyte each: refused, not read


def test_a_bug_outside_a_take_is_counted_and_the_daemon_goes_on(tmp_path, good, monkeypatch):
    from processing.daemon.service import Daemon, load_config

    inbox, out = tmp_path / "in", tmp_path / "out"
    inbox.mkdir()
    copy_take(good, inbox / "a")
    copy_take(good, inbox / "b")
    cfg = tmp_path / "p.toml"
    cfg.write_text(PROFILE)
    with Daemon(inbox, out, *load_config(cfg)) as d:
        real = d.handle_path

        def flaky(item):
            if item.name == "a":
                raise FileNotFoundError(2, "gone while it was looked at")
            return real(item)

        monkeypatch.setattr(d, "handle_path", flaky)
        d.run(max_takes=2)
        assert d.status["errors"]["internal"] == 1 and (out / "b" / "maps.json").is_file()


def test_a_side_file_written_into_a_done_take_does_not_have_it_redone(tmp_path, good):
    def during(rig):
        rig.wait(lambda: rig.outcome("a") == "products", 30)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 3.0:  # a program keeps writing beside the frames
            (rig.inbox / "a" / "notes.txt").write_text(f"{time.monotonic()}")
            time.sleep(0.1)
        time.sleep(1.0)

    rig = run_attack(tmp_path, good, "a side file rewritten in a published take for 3 s", lambda r: _valid(r, "a"),
                     {"products"}, during=during)
    events = [json.loads(line) for line in (rig.out / ".lightrig-daemon" / "journal.jsonl").read_text().splitlines()]
    assert sum(1 for e in events if e.get("take") == "a" and e.get("event") == "quarantined") <= 1


def test_zz_print_the_table():
    width = max((len(r[0]) for r in ROWS), default=10)
    print("\n| attack | outcome | notes |\n|---|---|---|")
    for label, got, notes in ROWS:
        print(f"| {label:<{width}} | {got} | {notes} |")
