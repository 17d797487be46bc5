"""Latency from a take's arrival to its products published, 1024^2 probe, 5-frame bracket.

A take is renamed into the watch folder of a daemon running in this process (polling every 5 ms);
the clock stops when ``OUT/<take>/maps.json`` is visible. Profiles: the full product set (5 GGX
levels, lights), diffuse + lights only, and an unchanged-lighting take (change detection stops
after lights and SH). Peer, measured in the same run on the same take: the one-shot library path
of ``lightrig process`` (read_take + process_take + write_products). Medians over --reps runs,
with the per-stage medians of the daemon's own status so the slow stages can be seen.

    .venv/bin/python benchmarks/daemon_latency.py [--reps 5] [--probe 1024]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from processing.bake import write_products  # noqa: E402
from processing.daemon import Daemon, DaemonConfig  # noqa: E402
from processing.pipeline import process_take  # noqa: E402
from processing.plan import ChangeTolerance, SceneProfile  # noqa: E402
from processing.take import read_take  # noqa: E402
from rig.record import record_sim_take  # noqa: E402

TARGETS_MS = {"full": 150.0, "diffuse+lights": 50.0}


def _daemon_run(base: Path, work: Path, profile: SceneProfile, reps: int, same_lighting: bool) -> tuple[list, list]:
    watch, out = work / "in", work / "out"
    watch.mkdir(parents=True)
    d = Daemon(watch, out, profile, DaemonConfig(poll_s=0.005, heartbeat_s=60))
    d.start()
    th = threading.Thread(target=d.run, daemon=True)
    th.start()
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
            t0 = time.perf_counter()
            os.rename(staged, watch / staged.name)
            while not (out / staged.name / "maps.json").is_file():
                time.sleep(0.0005)
            dt = time.perf_counter() - t0
            if i >= n - reps:
                lat.append(dt)
                stages.append(d.snapshot()["last_update"]["stages_ms"])
    finally:
        d.request_stop()
        th.join(30)
        d.close()
    return lat, stages


def _peer(base: Path, work: Path, reps: int) -> list:
    out = []
    for i in range(reps + 1):
        t0 = time.perf_counter()
        take = read_take(base)
        products = process_take(take)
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
    ap.add_argument("--frame-format", choices=["png", "tiff"], default="png",
                    help="how the take's frames are stored (tiff: uncompressed, fast to decode)")
    ap.add_argument("--exr-compression", choices=["zip", "none"], default="zip",
                    help="how the products' EXR maps are written (none: fastest)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="lightrig-bench-") as tmp:
        tmp = Path(tmp)
        base = record_sim_take(tmp / "base", seed=5, probe_size=args.probe, scene_size=(320, 240),
                               frame_format=args.frame_format)
        print(f"probe {args.probe}x{args.probe}, {len(read_take(base, load_images=False).role('probe'))} frames, "
              f"{os.cpu_count()} CPUs, medians of {args.reps}")
        no_change = ChangeTolerance(enabled=False)
        configs = {
            "full": (SceneProfile(change=no_change, exr_compression=args.exr_compression), False),
            "diffuse+lights": (SceneProfile(roughness=(), shadows=True, casters=1, change=no_change,
                                            exr_compression=args.exr_compression), False),
            "unchanged (full profile)": (SceneProfile(exr_compression=args.exr_compression), True),
        }
        peer = statistics.median(_peer(base, tmp / "peer", args.reps)) * 1e3
        print(f"peer `lightrig process` path (read + process_take + write_products): {peer:.1f} ms")
        for name, (profile, same) in configs.items():
            lat, stages = _daemon_run(base, tmp / name.split()[0], profile, args.reps, same)
            med = statistics.median(lat) * 1e3
            target = TARGETS_MS.get(name)
            verdict = f", target {target:.0f} ms: {'met' if med <= target else f'missed by {med / target:.2f}x'}" if target else ""
            print(f"daemon {name}: arrival -> published {med:.1f} ms (x{med / peer:.2f} of the peer){verdict}")
            print(f"    stages (ms): {_median_stages(stages)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
