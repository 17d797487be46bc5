"""The batch key: what a take's products were made from, so a re-run knows what is already done.

A take's key is the SHA-256 of its content (every regular file's relative name and bytes, every
symlink's target text, walked without following a link) together with the options' digest (the
scene profile, the bake options, the export formats, lightrig's version and the products format).
Renaming or touching a take does not change its key; changing one byte of a frame, the manifest or
an option does.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import stat
from pathlib import Path

KEY_FILE = "batch-key.json"  # beside the products in DIR/<take>/, published with them by one rename
_CHUNK = 1 << 20


def _canonical(obj) -> object:
    """``obj`` as plain JSON values: dataclasses as sorted dicts, tuples as lists."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _canonical(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): _canonical(v) for k, v in sorted(obj.items())}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    return obj


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("lightrig")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown"


def options_record(profile, options, exports: tuple[str, ...] = ()) -> dict:
    """What the options of a batch are, as recorded in ``batch.json`` and hashed into every key."""
    from processing.formats.products import PRODUCTS_VERSION

    return {"profile": _canonical(profile), "bake": _canonical(options), "exports": sorted(exports),
            "lightrig": _version(), "products_version": PRODUCTS_VERSION}


def options_digest(record: dict) -> str:
    """SHA-256 of an ``options_record`` (its canonical JSON)."""
    return hashlib.sha256(json.dumps(record, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def take_digest(path: Path) -> str:
    """SHA-256 of a take's content: each entry's relative name and type, a file's bytes, a link's
    target; never follows a link. An unreadable entry is hashed by its error, so it still counts."""
    h = hashlib.sha256()
    root = os.fsencode(path)
    stack = [b""]
    while stack:
        rel = stack.pop()
        try:
            with os.scandir(os.path.join(root, rel) if rel else root) as it:
                names = sorted(e.name for e in it)
        except OSError as exc:
            h.update(b"D%s\0error %d\n" % (rel, exc.errno or 0))
            continue
        for name in names:
            sub = os.path.join(rel, name) if rel else name
            full = os.path.join(root, sub)
            try:
                st = os.lstat(full)
                if stat.S_ISDIR(st.st_mode):
                    h.update(b"d%s\n" % sub)
                    stack.append(sub)
                elif stat.S_ISLNK(st.st_mode):
                    h.update(b"l%s\0%s\n" % (sub, os.readlink(full)))
                elif stat.S_ISREG(st.st_mode):
                    h.update(b"f%s\0%d\0" % (sub, st.st_size))
                    h.update(_file_digest(full))
                else:
                    h.update(b"o%s\0%o\n" % (sub, stat.S_IFMT(st.st_mode)))
            except OSError as exc:
                h.update(b"e%s\0%d\n" % (sub, exc.errno or 0))
    return h.hexdigest()


def _file_digest(path: bytes) -> bytes:
    # O_NOFOLLOW: a file swapped for a link since it was listed is not followed out of the take
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    try:
        d = hashlib.sha256()
        while chunk := os.read(fd, _CHUNK):
            d.update(chunk)
        return d.digest()
    finally:
        os.close(fd)


def batch_key(take: Path, digest_of_options: str) -> str:
    """The key of ``take`` processed with the options whose digest is ``digest_of_options``."""
    return hashlib.sha256(f"{take_digest(take)}:{digest_of_options}".encode()).hexdigest()


def recorded_key(products_dir: Path) -> str | None:
    """The key recorded beside products in ``DIR/<take>/`` (None: none, or not readable)."""
    try:
        doc = json.loads((products_dir / KEY_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    key = doc.get("key") if isinstance(doc, dict) else None
    return key if isinstance(key, str) else None


def recorded_quarantine_key(quarantine_dir: Path) -> str | None:
    """The key a batch recorded with a quarantined take (its inventory's snapshot), or None."""
    from processing.daemon.publish import recorded_snapshot

    return recorded_snapshot(quarantine_dir / "inventory.json", ("snapshot",))
