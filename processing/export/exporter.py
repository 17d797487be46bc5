"""``export_products``: a products directory into the formats asked for, each published whole.

``OUT/<format>/`` holds one format's files; it is written under a temporary name and renamed, so a
reader never sees half an export, and an existing one is replaced only with ``overwrite`` (and only
if lightrig wrote it: it holds ``export.json``).
"""
from __future__ import annotations

import importlib
import os
import time
from pathlib import Path

from processing.errors import InputError
from processing.export import FORMATS
from processing.formats.atomic import atomic_dir, existing_ancestor
from processing.formats.jsonio import write_json

MARKER = "export.json"


def check_formats(formats) -> list[str]:
    """The formats asked for, in order, without repeats; ``all`` is every one. Unknown names are refused."""
    names: list[str] = []
    for f in formats:
        for name in (FORMATS if f == "all" else [f]):
            if name not in FORMATS:
                raise InputError(f"unknown export format {name!r} (choose from {', '.join(FORMATS)}, or all)")
            if name not in names:
                names.append(name)
    if not names:
        raise InputError("no export format given")
    return names


def check_out(out: Path, formats: list[str], overwrite: bool) -> None:
    """Refuse, before any work, an export that would replace what it must not, or could not write."""
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: not a directory")
    base = existing_ancestor(out)
    if not base.is_dir() or not os.access(base, os.W_OK | os.X_OK):
        raise InputError(f"--out {out}: {base} is not a writable directory")
    for name in formats:
        dest = out / name
        if dest.exists() or dest.is_symlink():
            if not overwrite:
                raise InputError(f"{dest} already exists (choose another --out, or pass --overwrite)")
            if dest.is_symlink() or not (dest / MARKER).is_file():
                raise InputError(f"{dest} exists and is not a lightrig export (no {MARKER}); it is never replaced")


def module(name: str):
    """The module of export format ``name`` (imported on first use)."""
    return importlib.import_module(f"processing.export.{FORMATS[name]}")


def export_products(products, out: str | os.PathLike, formats, overwrite: bool = False,
                    progress=None) -> dict[str, list[Path]]:
    """Export ``products`` (a directory or a loaded ``Products``) as each of ``formats`` into
    ``out/<format>/``; returns the files written per format.

    ``progress(format, seconds)`` is called as each format is published.
    """
    from processing.formats.products import load_products

    names = check_formats(formats)
    out = Path(out)
    check_out(out, names, overwrite)
    mods = {name: module(name) for name in names}  # a missing optional dependency is refused before any work
    p = products if not isinstance(products, (str, os.PathLike)) else load_products(products)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, list[Path]] = {}
    for name in names:
        mod = mods[name]
        t0 = time.perf_counter()
        dest = out / name
        with atomic_dir(dest, replace=overwrite) as tmp:
            files = mod.export(p, tmp)
            rel = sorted(str(f.relative_to(tmp)) for f in files)
            write_json(tmp / MARKER, {"format": name, "products": str(p.root) if p.root else None,
                                      "source_take": (p.meta.get("source") or {}).get("take"),
                                      "files": rel, "seconds": round(time.perf_counter() - t0, 4)})
        written[name] = [dest / f for f in rel]
        if progress is not None:
            progress(name, time.perf_counter() - t0)
    return written
