"""The operator page under load: daemon latency with and without page clients, errors, memory.

A daemon runs as its own process (``lightrig daemon --http 127.0.0.1:0``) on a temporary IN/OUT, and
takes are dropped in one after another. Three phases, in this order: no clients, ``--clients``
page clients for ``--seconds``, no clients again. Each client is what a browser tab does: it loads
the page, its script and style, keeps an event stream open, and at every new products directory
fetches the image bundle and the contact sheet. The clients run in this process (asyncio), apart
from the daemon's; ``--silent`` more connections open and send nothing.

Reported: the daemon's own arrival-to-publish latency per take (status.json), median per phase;
the with-clients median against the median of both client-free phases; requests, bytes and
errors; CPU per take of the daemon and of its page process (processing.page.process); their peak
resident memory (VmHWM) and the page's threads.

    python -m benchmarks.http_load --clients 50 --seconds 60
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

PROFILE = """
[materials]
roughness = [0.0, 0.25, 0.5, 1.0]
[output]
env_height = 256
specular_max_height = 128
irradiance_height = 32
[change]
enabled = false
[daemon]
poll_s = 0.05
settle_s = 0.3
"""


def make_take(root: Path, probe_size: int) -> Path:
    from rig.capture.record import record_sim_take

    return record_sim_take(root / "base", seed=5, probe_size=probe_size, scene_size=(64, 48))


def cpu_s(pid: int) -> float:
    """A process's user + system CPU seconds so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def find_page_process(daemon_pid: int) -> int | None:
    """The daemon's operator-page process (processing.page.process), if it has one."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            if ppid == daemon_pid and b"processing.page.process" in (entry / "cmdline").read_bytes():
                return int(entry.name)
        except (OSError, ValueError, IndexError):
            continue
    return None


def proc_status(pid: int) -> dict:
    out = {}
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            key, _, value = line.partition(":")
            if key in ("VmHWM", "VmRSS", "Threads"):
                out[key] = int(value.split()[0])
    except OSError:
        pass
    return out


class Stats:
    def __init__(self):
        self.requests = self.bytes = self.events = 0
        self.errors: list[str] = []

    def error(self, what: str) -> None:
        if len(self.errors) < 50:
            self.errors.append(what)
        else:
            self.errors[-1] = f"... and more ({what})"


async def fetch(reader, writer, path: str, stats: Stats) -> bytes:
    writer.write(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nAccept-Encoding: gzip, deflate\r\n\r\n".encode())
    await writer.drain()
    status = await reader.readline()
    length = 0
    while True:
        line = await reader.readline()
        if line in (b"\r\n", b""):
            break
        if line.lower().startswith(b"content-length:"):
            length = int(line.split(b":")[1])
    body = await reader.readexactly(length)
    stats.requests += 1
    stats.bytes += len(body)
    if not status.startswith(b"HTTP/1.1 200"):
        stats.error(f"{path}: {status.strip().decode(errors='replace')}")
    return body


async def client(port: int, stop: asyncio.Event, stats: Stats) -> None:
    try:
        r, w = await asyncio.open_connection("127.0.0.1", port)
        for path in ("/", "/static/app.js", "/static/style.css"):
            await fetch(r, w, path, stats)
        er, ew = await asyncio.open_connection("127.0.0.1", port)
        ew.write(b"GET /api/events HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        await ew.drain()
        if not (await er.readline()).startswith(b"HTTP/1.1 200"):
            stats.error("event stream refused")
            return
        while (await er.readline()) not in (b"\r\n", b""):
            pass
        shown = None
        while not stop.is_set():
            try:
                line = await asyncio.wait_for(er.readline(), 1.0)
            except TimeoutError:
                continue
            if not line:
                stats.error("event stream closed")
                return
            if not line.startswith(b"data: "):
                continue
            stats.events += 1
            st = json.loads(line[6:])
            p = st.get("products")
            if p and p["stamp"] != shown:
                shown = p["stamp"]
                await fetch(r, w, p["files"]["images"], stats)
                await fetch(r, w, p["files"]["preview"], stats)
        ew.close()
        w.close()
    except (OSError, asyncio.IncompleteReadError, ValueError) as exc:
        stats.error(f"client: {type(exc).__name__}: {exc}")


async def silent(port: int, stop: asyncio.Event) -> None:
    try:
        _, w = await asyncio.open_connection("127.0.0.1", port)
        await stop.wait()
        w.close()
    except OSError:
        pass


def run_clients(port: int, n: int, n_silent: int, stop: threading.Event, stats: Stats) -> None:
    async def main():
        ev = asyncio.Event()
        tasks = [asyncio.create_task(client(port, ev, stats)) for _ in range(n)]
        tasks += [asyncio.create_task(silent(port, ev)) for _ in range(n_silent)]
        while not stop.is_set():
            await asyncio.sleep(0.1)
        ev.set()
        await asyncio.gather(*tasks, return_exceptions=True)

    asyncio.run(main())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--silent", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=60.0, help="length of the phase with clients")
    ap.add_argument("--quiet-takes", type=int, default=12, help="takes in each phase without clients")
    ap.add_argument("--interval", type=float, default=2.0,
                    help="seconds from one take's arrival to the next (the live mode's default 2; 0: back to back)")
    ap.add_argument("--probe-size", type=int, default=256, help="the simulated probe frames' size in pixels")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args(argv)
    root = Path(tempfile.mkdtemp(prefix="lightrig-http-load-"))
    try:
        base = make_take(root, args.probe_size)
        (root / "in").mkdir()
        (root / "scene.toml").write_text(PROFILE)
        log = open(root / "daemon.log", "w")
        proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "daemon", "--watch", str(root / "in"), "--out",
                                 str(root / "out"), "--config", str(root / "scene.toml"), "--http", "127.0.0.1:0"],
                                stdout=log, stderr=subprocess.STDOUT)
        t0 = time.monotonic()
        while True:
            try:
                port = json.loads((root / "out" / "status.json").read_text())["http"]["port"]
                break
            except (OSError, ValueError, KeyError, TypeError):
                if proc.poll() is not None or time.monotonic() - t0 > 60:
                    raise SystemExit("the daemon did not start:\n" + (root / "daemon.log").read_text()[-2000:]) from None
                time.sleep(0.05)
        page_pid = find_page_process(proc.pid)
        counter = iter(range(1_000_000))
        peak = {"VmHWM": 0, "Threads": 0}

        def one_take() -> float:
            due = time.monotonic() + args.interval
            latency = publish_one()
            time.sleep(max(0.0, due - time.monotonic()))  # the next take arrives on the rig's clock
            return latency

        def publish_one() -> float:
            name = f"t{next(counter):05d}"
            stage = root / f".stage-{name}"
            shutil.copytree(base, stage, ignore=shutil.ignore_patterns("truth"))
            os.rename(stage, root / "in" / name)
            while not (root / "out" / name / "maps.json").is_file():
                if (root / "out" / "quarantine" / name).exists() or proc.poll() is not None:
                    raise SystemExit(f"take {name} was not published")
                time.sleep(0.005)
            time.sleep(0.05)  # status.json is written just after the rename
            st = json.loads((root / "out" / "status.json").read_text())
            s = proc_status(proc.pid)
            for k in peak:
                peak[k] = max(peak[k], s.get(k, 0))
            return float(st["last_update"]["arrival_to_publish_ms"])

        one_take()  # warm-up: imports, kernels compiled
        c0 = cpu_s(proc.pid)
        quiet1 = [one_take() for _ in range(args.quiet_takes)]
        c1 = cpu_s(proc.pid)
        rss_before = proc_status(proc.pid).get("VmHWM", 0)
        stats, stop = Stats(), threading.Event()
        th = threading.Thread(target=run_clients, args=(port, args.clients, args.silent, stop, stats))
        th.start()
        time.sleep(2.0)  # the clients connect and load the page
        loaded = []
        t_end = time.monotonic() + args.seconds
        c2, own2 = cpu_s(proc.pid), time.process_time()
        p2 = cpu_s(page_pid) if page_pid else 0.0
        while time.monotonic() < t_end:
            loaded.append(one_take())
        c3, own3 = cpu_s(proc.pid), time.process_time()
        p3 = cpu_s(page_pid) if page_pid else 0.0
        page_rss = proc_status(page_pid).get("VmHWM", 0) if page_pid else 0
        threads_loaded = proc_status(page_pid or proc.pid).get("Threads", 0)
        stop.set()
        th.join(30)
        c4 = cpu_s(proc.pid)
        quiet2 = [one_take() for _ in range(args.quiet_takes)]
        c5 = cpu_s(proc.pid)
        proc.terminate()
        proc.wait(30)
        quiet = quiet1 + quiet2
        figures = {
            "interval_s": args.interval, "probe_size": args.probe_size,
            "clients": args.clients, "silent_connections": args.silent, "seconds": args.seconds,
            "takes_without_clients": len(quiet), "takes_with_clients": len(loaded),
            "latency_ms_median_without_clients": statistics.median(quiet),
            "latency_ms_median_without_clients_before": statistics.median(quiet1),
            "latency_ms_median_without_clients_after": statistics.median(quiet2),
            "latency_ms_median_with_clients": statistics.median(loaded),
            "ratio_with_to_without": statistics.median(loaded) / statistics.median(quiet),
            "requests": stats.requests, "bytes": stats.bytes, "events": stats.events, "errors": stats.errors,
            "daemon_cpu_ms_per_take_without_clients": 1e3 * ((c1 - c0) + (c5 - c4)) / len(quiet),
            "daemon_cpu_ms_per_take_with_clients": 1e3 * (c3 - c2) / max(len(loaded), 1),
            "page_process_cpu_ms_per_take_with_clients": 1e3 * (p3 - p2) / max(len(loaded), 1),
            "page_process_peak_rss_mb": page_rss / 1024,
            "client_process_cpu_ms_per_take": 1e3 * (own3 - own2) / max(len(loaded), 1),
            "load_average_at_end": os.getloadavg()[0],
            "daemon_peak_rss_mb_before_clients": rss_before / 1024,
            "daemon_peak_rss_mb": peak["VmHWM"] / 1024,
            "page_threads_under_load": threads_loaded,
        }
        for k, v in figures.items():
            print(f"{k:40s} {v if not isinstance(v, float) else round(v, 3)}")
        if args.json:
            Path(args.json).write_text(json.dumps(figures, indent=1))
        return 0 if not stats.errors else 1
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    from .common import run_main

    sys.exit(run_main(main))
