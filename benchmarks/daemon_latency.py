"""Latency from a take's arrival to its products published, 1024^2 probe, 5-frame bracket.

A take is renamed into the watch folder of ``lightrig daemon`` running in its own process, as
deployed (woken by inotify on Linux; ``--poll-s`` sets its safety-net scan, 0.25 s as shipped);
the clock, in this process, stops when ``OUT/<take>/maps.json`` is visible. Profiles: the full product set (5 GGX
levels, lights), diffuse + lights only, and an unchanged-lighting take (change detection stops
after lights and SH). Peer, measured in the same run on the same take: the one-shot library path
of ``lightrig process`` (read_take + process_take + write_products). Medians over --reps runs,
with the per-stage medians of the daemon's own status so the slow stages can be seen.

    .venv/bin/python benchmarks/daemon_latency.py [--reps 5] [--probe 1024] [--frame-format tiff|png]
        [--exr-compression none] [--idle-s 0.5] [--work-dir /dev/shm]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from processing.bake.plan import file_profile  # noqa: E402
from processing.formats.products import write_products  # noqa: E402
from processing.formats.take import read_take  # noqa: E402
from processing.pipeline import process_take  # noqa: E402
from rig.capture.record import record_sim_take  # noqa: E402

TARGETS_MS = {"full": 150.0, "diffuse+lights": 50.0}


_PROFILES = {  # scene-profile TOML per configuration (the [output] and [daemon] sections added below)
    "full": "[change]\nenabled = false\n",
    "diffuse+lights": "[materials]\ndiffuse_only = true\n[shadows]\nenabled = true\ncasters = 1\n"
                      "[change]\nenabled = false\n",
    "unchanged (full profile)": "",
}


def _daemon_run(base: Path, work: Path, profile_toml: str, reps: int, same_lighting: bool, poll_s: float,
                idle_s: float = 0.0) -> tuple[list, list]:
    """Latencies (s) and stage timings of ``reps`` takes through ``lightrig daemon`` in its own process,
    as deployed: the clock is this process's, the daemon shares nothing with it but the disk."""
    watch, out = work / "in", work / "out"
    watch.mkdir(parents=True)
    cfg = work / "profile.toml"
    cfg.write_text(profile_toml + f"[daemon]\npoll_s = {poll_s}\nheartbeat_s = 60.0\n", encoding="utf-8")
    cmd = [sys.executable, "-m", "rig.cli", "daemon", "--watch", str(watch), "--out", str(out), "--config", str(cfg)]
    proc = subprocess.Popen(cmd, cwd=str(Path(__file__).resolve().parents[1]), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    lat, stages = [], []
    try:
        n = reps + 1  # the first one warms the caches (remap tables, kernels) and is not counted
        if same_lighting:
            n += 1  # ... and the next one is the reference the unchanged ones are compared with
        for i in range(n):
            staged = work / f"t{i:03d}"
            shutil.copytree(base, staged, ignore=shutil.ignore_patterns("truth"))
            if not same_lighting:
                # Every take a new lighting (recorded exposures rescaled), so no take is skipped as unchanged.
                m = json.loads((staged / "manifest.json").read_text())
                for f in m["frames"]:
                    f["exposure_us"] = int(f["exposure_us"] * (1 + i % 2))
                (staged / "manifest.json").write_text(json.dumps(m))
            target = out / staged.name / "maps.json"
            time.sleep(idle_s)  # the daemon idle before the take arrives, as between takes on set
            deadline = time.monotonic() + 120
            t0 = time.perf_counter()
            os.rename(staged, watch / staged.name)
            while not target.is_file():
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"daemon stopped or stalled: {proc.stderr.read() if proc.poll() is not None else ''}")
                time.sleep(0.0002)
            dt = time.perf_counter() - t0
            st = _status_for(out, staged.name, deadline)
            if i >= n - reps:
                lat.append(dt)
                stages.append(st["stages_ms"])
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
    return lat, stages


def _status_for(out: Path, take: str, deadline: float) -> dict:
    """The daemon's record of ``take`` in status.json (written just after the take is published)."""
    while time.monotonic() < deadline:
        try:
            last = json.loads((out / "status.json").read_text(encoding="utf-8")).get("last_update") or {}
        except (OSError, ValueError):
            last = {}
        if last.get("take") == take:
            return last
        time.sleep(0.001)
    raise RuntimeError(f"status.json never reported {take}")


def _peer(base: Path, work: Path, reps: int) -> list:
    out = []
    for i in range(reps + 1):
        t0 = time.perf_counter()
        with read_take(base) as take:
            products = process_take(take, file_profile())
        write_products(products, work / f"peer{i}")
        if i:
            out.append(time.perf_counter() - t0)
    return out


def _median_stages(stages: list[dict]) -> str:
    keys = [k for k in stages[0] if k != "total"]
    return ", ".join(f"{k} {statistics.median(s.get(k, 0.0) for s in stages):.1f}" for k in keys)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--probe", type=int, default=1024)
    ap.add_argument("--frame-format", choices=["png", "tiff"], default="tiff",
                    help="how the take's frames are stored: tiff (default; uncompressed, mapped by the daemon, no "
                         "decoding: the latency configuration) or png (compact; decoding five 1024^2 frames alone "
                         "takes about 60 ms on 2 cores)")
    ap.add_argument("--exr-compression", choices=["zip", "none"], default="none",
                    help="how the products' EXR maps are written (none, the daemon's default: fastest)")
    ap.add_argument("--poll-s", type=float, default=0.25, help="the daemon's [daemon] poll_s (default 0.25, as shipped)")
    ap.add_argument("--idle-s", type=float, default=0.0,
                    help="seconds the daemon idles before each take arrives (on set takes come seconds apart, and "
                         "an idle core comes back with cold caches); default 0")
    ap.add_argument("--work-dir", help="where IN and OUT live (default: the system's temporary folder); /dev/shm "
                                       "takes the disk out of the measurement")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="lightrig-bench-", dir=args.work_dir) as tmp:
        tmp = Path(tmp)
        base = record_sim_take(tmp / "base", seed=5, probe_size=args.probe, scene_size=(320, 240),
                               frame_format=args.frame_format)
        print(f"probe {args.probe}x{args.probe}, {len(read_take(base, load_images=False).role('probe'))} frames, "
              f"{os.cpu_count()} CPUs, medians of {args.reps}")
        output = f"[output]\nexr_compression = \"{args.exr_compression}\"\n"
        peer = statistics.median(_peer(base, tmp / "peer", args.reps)) * 1e3
        print(f"peer `lightrig process` path (read + process_take + write_products): {peer:.1f} ms")
        print(f"daemon: `lightrig daemon` in its own process, polling IN every {1e3 * args.poll_s:g} ms")
        for name, toml in _PROFILES.items():
            lat, stages = _daemon_run(base, tmp / name.split()[0], toml + output, args.reps, name.startswith("unchanged"),
                                      args.poll_s, args.idle_s)
            med = statistics.median(lat) * 1e3
            target = TARGETS_MS.get(name)
            verdict = ""
            if target:
                verdict = f", target {target:.0f} ms: {'met' if med <= target else f'missed by {med / target:.2f}x'}"
            print(f"daemon {name}: arrival -> published {med:.1f} ms (x{med / peer:.2f} of the peer){verdict}")
            print(f"    stages (ms): {_median_stages(stages)}")
    return 0


if __name__ == "__main__":
    from .common import run_main

    sys.exit(run_main(main))
