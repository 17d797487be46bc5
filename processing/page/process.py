"""The daemon's operator page in a process of its own, at a lower CPU priority.

Serving fifty browser tabs costs real work (their event streams, the image bundles: about 0.2 s of
CPU per take, measured by ``benchmarks/http_load.py``). In the daemon's own process that work would
hold the daemon's interpreter lock and slow every take; here it runs beside the daemon, niced, and
reads OUT from disk as ``lightrig view OUT`` does. The daemon wakes it through a pipe at every
status write (a byte, written without blocking: a stuck page can never stall the daemon), and the
page ends when the pipe closes, so it never outlives its daemon.

Run as ``python -m processing.page.process OUT HOST PORT MAX_CONNECTIONS TIMEOUT_S FD`` (the token,
if any, in ``$LIGHTRIG_PAGE_TOKEN``); it prints ``port N`` once it listens.
"""
from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
from pathlib import Path

log = logging.getLogger(__name__)

PAGE_NICE = 10  # the page yields the CPU to the takes being processed
START_TIMEOUT_S = 60.0


class PageProcess:
    """A running page process for ``out`` (``port``, ``url``, ``poke()``, ``close()``)."""

    def __init__(self, out: str | os.PathLike, host: str, port: int, token: str | None, max_connections: int,
                 timeout_s: float):
        read_end, self._write_end = os.pipe()
        os.set_blocking(self._write_end, False)
        env = {k: v for k, v in os.environ.items() if k != "LIGHTRIG_PAGE_TOKEN"}
        if token is not None:
            env["LIGHTRIG_PAGE_TOKEN"] = token  # not on the command line, where `ps` would show it
        repo = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = repo + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        # -P: not the working directory first on sys.path (as -m would put it): a daemon started in
        # a folder others can write must not import their code; lightrig comes from PYTHONPATH.
        cmd = [sys.executable, "-P", "-m", "processing.page.process", os.fsdecode(out), host, str(port), str(max_connections),
               repr(float(timeout_s)), str(read_end)]
        try:
            self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, pass_fds=(read_end,),
                                         env=env, text=True, errors="replace")  # its log relayed whatever bytes it holds
        finally:
            os.close(read_end)
        self.host = host
        self.port = self._read_port()
        self._closed = False
        # What the page process logs goes to the daemon's log.
        threading.Thread(target=self._relay, name="lightrig-page-log", daemon=True).start()

    def _read_port(self) -> int:
        got: dict = {}

        def read():
            got["line"] = self.proc.stdout.readline()

        t = threading.Thread(target=read, daemon=True)
        t.start()
        t.join(START_TIMEOUT_S)
        line = got.get("line", "")
        if not line.startswith("port "):
            self.proc.kill()
            err = (self.proc.stderr.read() or "").strip().splitlines()
            os.close(self._write_end)
            raise OSError(err[-1] if err else "the operator page's process did not start")
        return int(line.split()[1])

    def _relay(self) -> None:
        for line in self.proc.stderr:
            log.warning("operator page: %s", line.rstrip())

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    @property
    def server_address(self) -> tuple[str, int]:
        return self.host, self.port

    def poke(self) -> None:
        """Tell the page that OUT changed (never blocks; a full pipe already holds a wake-up)."""
        if self._closed:
            return
        try:
            os.write(self._write_end, b"!")
        except (BlockingIOError, BrokenPipeError, OSError):
            pass

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        os.close(self._write_end)  # the page sees end-of-file and stops
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)


def _serve(argv: list[str]) -> int:
    from processing.page.server import PageServer
    from processing.page.source import OutSource

    out, host, port, max_conn, timeout_s, fd = argv
    try:
        os.nice(PAGE_NICE)
    except OSError:
        pass
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    source = OutSource(out)
    try:
        server = PageServer(source, host, int(port), os.environ.get("LIGHTRIG_PAGE_TOKEN") or None,
                            max_connections=int(max_conn), timeout_s=float(timeout_s)).start()
    except OSError as exc:
        print(f"cannot serve on {host}:{port}: {exc.strerror or exc}", file=sys.stderr, flush=True)
        return 1
    print(f"port {server.port}", flush=True)
    with os.fdopen(int(fd), "rb", buffering=0) as wake:
        while True:
            try:
                got = wake.read(4096)
            except InterruptedError:
                continue
            if not got:
                break  # the daemon closed its end (or died): so does the page
            source.changed_on_disk()
    server.close()
    return 0


if __name__ == "__main__":
    sys.exit(_serve(sys.argv[1:]))
