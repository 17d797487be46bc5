"""What the page shows, read from disk: a daemon's OUT, or one finished products directory.

``OutSource`` reads OUT as the daemon leaves it (status.json, the journal, ``latest``, the products
and the quarantine: docs/daemon.md), so the same page serves a running daemon (which also hands its
in-memory status over and pokes the source at every change) and ``lightrig view OUT`` after the
fact. ``ProductsSource`` serves a single products directory. Both keep a version number that moves
whenever what they show may have changed; the server's event stream waits on it.
"""
from __future__ import annotations

import abc
import calendar
import json
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from processing.daemon.layout import JOURNAL, LATEST, QUARANTINE, RESERVED, STATE_DIR, STATUS
from processing.page.files import SafeDir, open_dir
from processing.sphere.colour import LUMA

log = logging.getLogger(__name__)

HISTORY = 50  # takes in the history table
QUARANTINE_SHOWN = 100
MAX_LIGHTS = 256  # lights in the table (a real take has a handful)
MAX_LEVELS = 8  # specular levels shown (lightrig writes five)
JOURNAL_TAIL_BYTES = 1 << 20  # the most of the journal's end read for the history (it grows for days)
JOURNAL_FIRST_BYTES = 64 << 10  # read first: about 150 takes' events
POLL_S = 0.2  # how often the files are looked at for changes


def name_id(name: str) -> str:
    """A take's name as the page refers to it: the hex of its bytes (names may hold any bytes)."""
    try:
        return os.fsencode(name).hex()
    except UnicodeError:  # a surrogate that no file name holds (a journal line can say anything)
        return name.encode("utf-8", "surrogatepass").hex()


def id_name(token: str) -> str | None:
    try:
        return os.fsdecode(bytes.fromhex(token)) if 0 < len(token) <= 1020 else None
    except ValueError:
        return None


def _iso_seconds(text: Any) -> float | None:
    try:
        return float(calendar.timegm(time.strptime(str(text), "%Y-%m-%dT%H:%M:%SZ")))
    except (TypeError, ValueError):
        return None


def _finite(x) -> float | None:
    if isinstance(x, str):
        return None  # numbers in the products are JSON numbers; "5" is not one
    try:
        x = float(x)
    except (TypeError, ValueError, OverflowError):  # OverflowError: an integer of 400 digits
        return None
    return x if math.isfinite(x) else None


def _dict(x) -> dict:
    return x if isinstance(x, dict) else {}


def _ms(timings) -> dict:
    """A ``timings_s`` object as milliseconds per stage (what is not a finite number is left out)."""
    out = {}
    for k, v in list(_dict(timings).items())[:64]:
        f = _finite(v)
        if f is not None:
            out[str(k)[:200]] = round(1e3 * f, 1)
    return out


def bounded(x, depth: int = 6, items: int = 64, chars: int = 2000):
    """A value read from a file, as the page may show it: strings cut to ``chars``, lists and
    objects to ``items`` entries, nesting to ``depth`` (what a hostile OUT writes cannot bloat the
    state every client is sent, nor nest past what the encoder can recurse through)."""
    if isinstance(x, str):
        return x[:chars]
    if isinstance(x, bool) or x is None:
        return x
    if isinstance(x, int):
        return x if abs(x) <= 2 ** 53 else None  # past that, JavaScript cannot hold it exactly
    if isinstance(x, float):
        return _finite(x)
    if depth <= 0:
        return None
    if isinstance(x, dict):
        return {str(k)[:200]: bounded(v, depth - 1, items, chars) for k, v in list(x.items())[:items]}
    if isinstance(x, (list, tuple)):
        return [bounded(v, depth - 1, items, chars) for v in list(x)[:items]]
    return str(x)[:chars]


def light_rows(lights_json: dict | None) -> list[dict]:
    """The lights as the page's table: direction as azimuth / elevation (degrees; azimuth 0 is
    forward, -Z, and 90 is +X; elevation 90 is up), angular radius, irradiance (its luminance and
    RGB, W m^-2 in the map's units) and colour (irradiance over its luminance, and as sRGB hex)."""
    rows = []
    lights = (lights_json or {}).get("lights")
    for i, L in enumerate(lights[:MAX_LIGHTS] if isinstance(lights, list) else []):
        if not isinstance(L, dict):
            continue
        try:
            x, y, z = (float(v) for v in L["direction"])
            e = [float(v) for v in L.get("irradiance", [0, 0, 0])]
            c = [float(v) for v in L.get("colour", [1, 1, 1])]
        except (KeyError, TypeError, ValueError, OverflowError):
            continue
        n = math.sqrt(x * x + y * y + z * z) if all(math.isfinite(v) for v in (x, y, z)) else math.inf
        if not (n > 0 and math.isfinite(n)) or len(e) != 3 or len(c) != 3 or not all(math.isfinite(v) for v in e + c):
            continue
        lum = float(LUMA @ e)
        top = max(max(c), 1e-12)
        hexc = "#" + "".join(f"{int(round(255 * min(max(v / top, 0.0), 1.0) ** (1 / 2.2))):02x}" for v in c)
        rows.append({
            "index": i + 1, "direction": [x / n, y / n, z / n],
            "azimuth_deg": math.degrees(math.atan2(x, -z)), "elevation_deg": math.degrees(math.asin(max(-1.0, min(1.0, y / n)))),
            "angular_radius_deg": _finite(L.get("angular_radius_deg")), "irradiance": e,
            "irradiance_luminance": lum, "colour": c, "colour_hex": hexc, "clipped": bool(L.get("clipped", False)),
        })
    return rows


def products_summary(pdir: SafeDir, pid: str, maps: dict, stamp: str) -> dict:
    """What the page says of one products directory (``maps``: its maps.json)."""
    lights_name = maps.get("lights", "lights.json")
    lights = pdir.read_json(lights_name) if isinstance(lights_name, str) else None
    spec = [e for e in maps["specular"][:MAX_LEVELS] if isinstance(e, dict)] if isinstance(maps.get("specular"), list) else []
    unobs = _finite(maps.get("unobserved_solid_angle_sr")) or 0.0
    warnings = [w[:2000] for w in maps["warnings"][:32] if isinstance(w, str)] if isinstance(maps.get("warnings"), list) else []
    daemon = _dict(maps.get("daemon"))
    take = daemon.get("take") if isinstance(daemon.get("take"), str) else None
    return {
        "id": pid, "stamp": stamp, "take": (take or pdir.label.rsplit("/", 1)[-1])[:1000],
        "processed_at": bounded(daemon.get("processed_at"), 0),
        "roughness": [_finite(e.get("roughness")) for e in spec],
        "lights": light_rows(lights), "lights_method": bounded(maps.get("lights_method"), 0),
        "clipped_pixels": int(min(_finite(maps.get("clipped_pixels")) or 0, 2.0 ** 53)),
        "unobserved_sr": unobs, "unobserved_fraction": unobs / (4 * math.pi),
        "has_masks": isinstance(maps.get("masks"), str), "warnings": warnings,
        "change": bounded(maps.get("unchanged") or maps.get("change")), "skipped": bounded(_dict(maps.get("skipped"))),
        "timings_ms": _ms(maps.get("timings_s")),
        "files": {"preview": f"/api/products/{pid}/{stamp}/file/preview.jpg",
                  "images": f"/api/products/{pid}/{stamp}/images.bin"},
    }


def stamp_of(pdir: SafeDir) -> str | None:
    """A products directory's identity as of now: its maps.json's inode, size and change time."""
    st = pdir.stat("maps.json")
    return None if st is None else f"{st.st_ino:x}-{st.st_size:x}-{st.st_mtime_ns:x}"


def _clean(x, depth: int = 32):
    """JSON-safe: non-finite floats become None (status and maps files are read as they are), and
    nothing nested deeper than ``depth`` (the encoder, and this, recurse)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, (dict, list, tuple)) and depth <= 0:
        return None
    if isinstance(x, dict):
        return {str(k): _clean(v, depth - 1) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v, depth - 1) for v in x]
    return x


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
        return True
    except PermissionError:
        return True
    except OSError:
        return False


def _outcomes(data: bytes, cut: bool) -> list[dict]:
    """The journal's published and quarantined events in ``data`` (its first line dropped when
    ``cut``: it may start mid-line)."""
    lines = data.split(b"\n")
    if cut:
        lines = lines[1:]
    events = []
    for line in lines:
        try:
            ev = json.loads(line)
        except (ValueError, RecursionError):
            continue
        if isinstance(ev, dict) and isinstance(ev.get("take"), str) and ev.get("event") in ("published", "quarantined"):
            events.append(ev)
    return events


class Source(abc.ABC):
    """The version counter and the poller both sources share."""

    mode = "?"

    def __init__(self):
        self._cv = threading.Condition()
        self.version = 1
        self._fingerprint = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._cache: tuple[int, dict] | None = None
        self._build_lock = threading.Lock()  # one build per version, however many streams ask at once
        self._error_logged = -math.inf

    def poke(self) -> None:
        """Something changed: bump the version and wake the event streams."""
        with self._cv:
            self.version += 1
            self._cv.notify_all()

    def changed_on_disk(self) -> None:
        """``poke``, from someone who knows the files changed (the daemon, through the page's pipe):
        the poller then has nothing new to report for the same change."""
        try:
            self._fingerprint = self.fingerprint()
        except OSError:
            self._fingerprint = None
        self.poke()

    def status_document(self) -> dict:
        """What ``/status`` answers: the state (a daemon's OUT answers its status.json)."""
        return self.state()

    def wait(self, version: int, timeout: float) -> int:
        """The version once it differs from ``version`` (or after ``timeout`` seconds, as it is)."""
        with self._cv:
            self._cv.wait_for(lambda: self.version != version or self._stop.is_set(), timeout)
            return self.version

    polls = True  # whether changes must be looked for on disk (a running daemon pokes instead)

    def start(self) -> None:
        if self._thread is None and self.polls:
            self._thread = threading.Thread(target=self._poll, name="lightrig-page-poll", daemon=True)
            self._thread.start()

    def close(self) -> None:
        self._stop.set()
        with self._cv:
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(2)
            self._thread = None

    def _poll(self) -> None:
        while not self._stop.wait(POLL_S):
            try:
                fp = self.fingerprint()
            except OSError:
                fp = None
            if fp != self._fingerprint:
                self._fingerprint = fp
                self.poke()

    def state(self) -> dict:
        """The page's state as of the current version (made once per version)."""
        with self._build_lock:
            v = self.version
            cached = self._cache
            if cached is not None and cached[0] == v:
                return cached[1]
            try:
                st = _clean(self.build_state())
            except Exception as exc:  # a bug, or a file of a kind not foreseen: the page says so and lives on
                now = time.monotonic()
                if now - self._error_logged > 60:  # once a minute: every client asks again
                    self._error_logged = now
                    log.exception("operator page: the state cannot be built")
                return {"mode": self.mode, "title": "", "daemon": None, "products": None, "history": [], "quarantine": [],
                        "error": f"the state cannot be built: {str(exc)[:300]}", "version": v, "server_time": time.time()}
            st["version"] = v
            st["server_time"] = time.time()
            self._cache = (v, st)
            return st

    # what each kind of source says for itself
    @abc.abstractmethod
    def fingerprint(self):
        """Something that changes whenever what the page shows may have changed (the poller compares it)."""

    @abc.abstractmethod
    def build_state(self) -> dict:
        """The page's state, read now (``state`` caches it per version)."""

    @abc.abstractmethod
    def products_dir(self, pid: str) -> SafeDir | None:
        """The products directory the page calls ``pid``, opened without following links; None if none."""


class ProductsSource(Source):
    """One finished products directory (``lightrig view PRODUCTS``)."""

    mode = "products"

    def __init__(self, path: str | os.PathLike):
        super().__init__()
        self.path = Path(path)

    def products_dir(self, pid: str) -> SafeDir | None:
        return open_dir(self.path) if pid == "-" else None

    def fingerprint(self):
        st = os.stat(self.path / "maps.json", follow_symlinks=False)
        return st.st_ino, st.st_size, st.st_mtime_ns

    def build_state(self) -> dict:
        products = None
        pdir = open_dir(self.path)
        if pdir is not None:
            with pdir:
                maps, stamp = pdir.read_json("maps.json"), stamp_of(pdir)
                if maps is not None and stamp is not None:
                    products = products_summary(pdir, "-", maps, stamp)
        return {"mode": self.mode, "title": str(self.path), "daemon": None, "products": products,
                "history": [], "quarantine": []}


class OutSource(Source):
    """A daemon's OUT (``lightrig daemon --http`` and ``lightrig view OUT``).

    ``snapshot``: the running daemon's status (its in-memory copy of status.json); None reads
    status.json and judges from its pid and heartbeat whether that daemon still runs.
    """

    mode = "out"

    def __init__(self, out: str | os.PathLike, snapshot: Callable[[], dict] | None = None, history: int = HISTORY):
        super().__init__()
        self.out = Path(out)
        self.snapshot = snapshot
        # A running daemon writes its status at every change and pokes the source then; nothing
        # else in OUT changes without a status write, so there is nothing to poll for.
        self.polls = snapshot is None
        self.history_n = history
        self._maps_cache: dict[str, tuple[str, dict]] = {}
        self._watched_pid: int | None = None  # the daemon that status.json names, while it should run

    def _open_out(self) -> SafeDir | None:
        return open_dir(self.out)

    def fingerprint(self):
        parts = []
        for rel in (STATUS, LATEST, os.path.join(STATE_DIR, JOURNAL), QUARANTINE):
            try:
                st = os.stat(self.out / rel, follow_symlinks=False)
                parts.append((st.st_ino, st.st_size, st.st_mtime_ns))
            except OSError:
                parts.append(None)
        # A daemon killed outright leaves status.json as it was: whether it still lives is part of
        # what the page shows, so its end is a change too.
        pid = self._watched_pid
        parts.append(None if pid is None else (pid, _alive(pid)))
        return tuple(parts)

    @staticmethod
    def _plain_name(name: str) -> bool:
        return bool(name) and "/" not in name and name not in (".", "..") and name not in RESERVED and not name.startswith(".")

    def _products_name(self, out: SafeDir, name: str) -> bool:
        if not self._plain_name(name):
            return False
        sub = out.subdir(name)
        if sub is None:
            return False
        with sub:
            return sub.stat("maps.json") is not None

    def products_dir(self, pid: str) -> SafeDir | None:
        name = id_name(pid)
        out = self._open_out()
        if name is None or out is None:
            if out is not None:
                out.close()
            return None
        with out:
            if not self._products_name(out, name):
                return None
            return out.subdir(name)

    def status_document(self) -> dict:
        out = self._open_out()
        if out is None:
            return {"error": f"{self.out} cannot be read"}
        with out:
            return _clean(self._status(out))

    def _latest(self, out: SafeDir, status: dict) -> str | None:
        # Only a name of a products directory straight inside OUT; an absolute link, or one out of
        # OUT, is never followed (as the daemon itself treats it).
        try:
            target = os.readlink(LATEST, dir_fd=out.fd)
        except OSError:
            target = status.get("latest") if isinstance(status.get("latest"), str) else None
        return target if target and self._products_name(out, target) else None

    def _maps(self, out: SafeDir, name: str) -> tuple[str, dict] | None:
        """A products directory's maps.json as the history shows it (its stamp, and the few fields
        the history uses, bounded: what is kept between versions is small whatever the file holds)."""
        sub = out.subdir(name)
        if sub is None:
            return None
        with sub:
            stamp = stamp_of(sub)
            if stamp is None:
                return None
            hit = self._maps_cache.get(name)
            if hit is not None and hit[0] == stamp:
                return hit
            maps = sub.read_json("maps.json")
            if maps is None:
                return None
            view = {"timings_ms": _ms(maps.get("timings_s")), "unchanged": bounded(_dict(maps.get("unchanged"))),
                    "change": bounded(maps.get("change")),
                    "skipped": bounded({k: v for k, v in _dict(maps.get("skipped")).items() if k != "reprocessing"})}
            if len(self._maps_cache) > 4 * self.history_n:
                self._maps_cache.clear()
            self._maps_cache[name] = (stamp, view)
            return stamp, view

    def _status(self, out: SafeDir) -> dict:
        if self.snapshot is not None:
            st = self.snapshot()
            st["running"] = True
            return st
        st = out.read_json(STATUS) or {}
        pid = st.get("pid")
        alive = False
        self._watched_pid = None
        if isinstance(pid, int) and 0 < pid < 1 << 31 and st.get("state") != "stopped":
            alive = _alive(pid)
            self._watched_pid = pid
        st["running"] = alive
        if not alive and st.get("state") not in (None, "stopped"):
            st["state_note"] = f"the daemon is not running (its last state was {st.get('state')})"
        return st

    def build_state(self) -> dict:
        out = self._open_out()
        if out is None:
            return {"mode": self.mode, "title": str(self.out), "daemon": None, "products": None, "history": [],
                    "quarantine": [], "error": f"{self.out} cannot be read"}
        with out:
            status = self._status(out)
            started = _iso_seconds(status.get("started"))
            daemon = {k: bounded(status.get(k)) for k in ("state", "state_note", "running", "pid", "started", "updated", "watch",
                                                 "in_hand", "queue_length", "queue", "counts", "errors", "last_update",
                                                 "last_error", "last_quarantined", "profile", "watch_mode", "live")}
            daemon["uptime_s"] = (time.time() - started) if started and status.get("running") else None
            latest = self._latest(out, status)
            products = None
            sub = out.subdir(latest) if latest else None
            if sub is not None:
                with sub:
                    maps, stamp = sub.read_json("maps.json"), stamp_of(sub)
                    if maps is not None and stamp is not None:
                        products = products_summary(sub, name_id(latest), maps, stamp)
            history = self._history(out)
            quarantine = self._quarantine(out)
        return {"mode": self.mode, "title": str(self.out), "daemon": daemon, "products": products,
                "history": history, "quarantine": quarantine}

    def _journal_tail(self, out: SafeDir) -> list[dict]:
        state = out.subdir(STATE_DIR)
        if state is None:
            return []
        with state:
            # A regular file only (a FIFO or a directory in its place cannot be read at an offset);
            # the journal grows for days: only its end is read.
            opened = state.open_file(JOURNAL, 1 << 62)
            if opened is None:
                return []
            fd, size = opened
            try:
                # From the end backwards, twice as far each time, until the history is full (a
                # day's journal is megabytes; the last 50 takes are tens of kilobytes of it).
                reach = min(JOURNAL_FIRST_BYTES, JOURNAL_TAIL_BYTES)
                while True:
                    start = max(0, size - reach)
                    events = _outcomes(os.pread(fd, size - start, start), cut=start > 0)
                    if len(events) >= self.history_n or start == 0 or reach >= JOURNAL_TAIL_BYTES:
                        return events
                    reach = min(2 * reach, JOURNAL_TAIL_BYTES)
            except OSError:
                return []
            finally:
                os.close(fd)

    def _history(self, out: SafeDir) -> list[dict]:
        rows = []
        for ev in reversed(self._journal_tail(out)):
            if len(rows) >= self.history_n:
                break
            name = ev["take"]
            outcome = ev.get("outcome", "quarantined") if ev["event"] == "published" else "quarantined"
            row = {"take": name[:1000], "id": name_id(name[:1000]), "time": _finite(ev.get("time")),
                   "outcome": outcome[:64] if isinstance(outcome, str) else "?"}
            if ev["event"] == "quarantined":
                row.update({"kind": bounded(ev.get("kind"), 0, chars=200), "reason": str(ev.get("reason", ""))[:2000]})
            else:
                got = self._maps(out, name) if self._plain_name(name) else None  # (opened without following links)
                maps = got[1] if got else {"timings_ms": {}, "unchanged": {}, "change": None, "skipped": {}}
                stages = {str(k)[:200]: _finite(v) for k, v in list(ev["stages_ms"].items())[:64]} \
                    if isinstance(ev.get("stages_ms"), dict) else maps["timings_ms"]
                row["stages_ms"] = stages
                row["latency_ms"] = _finite(ev.get("latency_ms")) or round(sum(v for v in stages.values() if v is not None), 1)
                if row["outcome"] == "unchanged":
                    u = maps["unchanged"]
                    row["change"] = {"changed": False, "reason": u.get("reason"), "products_of": u.get("products_of")}
                else:
                    row["change"] = maps["change"]
                row["skipped"] = maps["skipped"]
            rows.append(row)
        return rows

    def _quarantine(self, out: SafeDir) -> list[dict]:
        q = out.subdir(QUARANTINE)
        if q is None:
            return []
        with q:
            dated = []
            for e in q.entries():
                try:
                    if not e.name.startswith(".") and e.is_dir(follow_symlinks=False):
                        dated.append((e.stat(follow_symlinks=False).st_mtime, e))
                except OSError:  # gone since it was listed
                    continue
            dated.sort(key=lambda d: d[0], reverse=True)
            entries = [e for _, e in dated]
            rows = []
            for e in entries[:QUARANTINE_SHOWN]:
                sub = q.subdir(e.name)
                if sub is None:
                    continue
                with sub:
                    text = sub.read_text("reason.txt")
                if text is None:
                    continue
                lines = text.splitlines()
                fields = dict(line.split(": ", 1) for line in lines[1:] if ": " in line)
                rows.append({"take": e.name, "id": name_id(e.name), "reason": lines[0][:2000] if lines else "",
                             "kind": fields.get("kind", "")[:200] or None, "time": fields.get("time", "")[:64] or None})
            return rows
