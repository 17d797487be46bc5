"""What the daemon publishes in OUT besides a fresh products directory: the ``latest`` pointer,
and the products of a take whose lighting did not change (the reference's files, hard-linked,
under a maps.json of its own)."""
from __future__ import annotations

import errno
import json
import logging
import os
import re
import shutil
from collections.abc import Iterable
from pathlib import Path

from processing.daemon.change import Comparison
from processing.daemon.inbox import snapshot
from processing.daemon.layout import EXPORTS, QUARANTINE, RESERVED, STATE_DIR  # noqa: F401 (OUT's names, re-exported)
from processing.daemon.status import now_iso
from processing.formats.atomic import atomic_dir
from processing.formats.jsonio import write_json
from processing.formats.take import Take
from processing.pipeline import scene_exposure, take_source

log = logging.getLogger(__name__)
# What processing.formats.atomic names its temporaries: ".<name>.tmp-" (or ".<hash>.tmp-") and
# mkstemp's 8 random characters, with the file's suffix.
_OWN_TEMPORARY = re.compile(r"\..+\.(tmp|old)-[A-Za-z0-9_]{8}(\.[A-Za-z0-9]{1,8})?", re.S)

DISK_FULL = {errno.ENOSPC, errno.EDQUOT}


def point_latest(out: Path, name: str) -> None:
    """Repoint ``OUT/latest`` (a symlink, replaced by rename) and ``OUT/latest.json`` (written atomically)."""
    link = out / "latest"
    tmp = out / f".latest.tmp-{os.getpid()}"
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    os.symlink(name, tmp)
    os.replace(tmp, link)
    write_json(out / "latest.json", {"take": name, "path": name, "maps": f"{name}/maps.json", "updated": now_iso()})


def unchanged_maps(ref_dir: Path, take: Take, cmp: Comparison, ref: str) -> dict:
    """The reference's maps.json as the unchanged take's: its own source and scene exposure, why
    nothing was recomputed, and whose files these are."""
    maps = json.loads((ref_dir / "maps.json").read_text(encoding="utf-8"))
    maps["source"] = take_source(take)
    se = scene_exposure(take)
    if se is not None:
        maps["scene_exposure"] = se
    maps["unchanged"] = {"products_of": ref, **cmp.to_json()}
    maps["skipped"] = {**maps.get("skipped", {}),
                       "reprocessing": f"lighting {cmp.reason} (SH irradiance {100 * cmp.sh_rel:.3g}%, main lights "
                                       f"{cmp.light_angle_deg:.3g} deg / {100 * cmp.light_rel:.3g}%); the product "
                                       f"files are those of {ref}"}
    return maps


def publish_unchanged(ref_dir: Path, dest: Path, maps: dict) -> None:
    """A complete products directory at ``dest``: the reference's files (hard links, copies where the
    filesystem has none) and ``maps``, appearing by one rename."""
    with atomic_dir(dest) as tmp:
        for entry in os.scandir(ref_dir):
            if entry.name == "maps.json" or not entry.is_file(follow_symlinks=False):
                continue
            try:
                os.link(entry.path, tmp / entry.name)
            except OSError as exc:
                if exc.errno in DISK_FULL:
                    raise
                shutil.copy2(entry.path, tmp / entry.name)  # filesystems without hard links
        write_json(tmp / "maps.json", maps)


def remove_stale_temporaries(dirs: Iterable[Path]) -> None:
    """Our own unpublished temporaries (``.<name>.tmp-*``) left in ``dirs`` by a run that was
    killed; never a user's file."""
    for parent in dirs:
        for entry in os.scandir(parent):
            if _OWN_TEMPORARY.fullmatch(entry.name):
                if entry.is_dir(follow_symlinks=False):
                    shutil.rmtree(entry.path, ignore_errors=True)
                else:
                    os.unlink(entry.path)
                log.info("removed the unpublished temporary %s left by an earlier run", entry.path)




def check_out_dir(out: Path, marker: str = STATE_DIR, owner: str = "daemon") -> None:
    """Refuse an OUT a lightrig ``owner`` (the daemon, a batch) must not write into (``InputError``):
    one that is not a folder, or a folder with other things in it and no ``marker`` directory (the
    owner's own state), such as a take, a products directory or someone's home. OUT may be absent,
    empty, or an earlier run's."""
    from processing.errors import InputError

    if out.is_symlink() and not out.exists():
        raise InputError(f"--out {out}: a broken symbolic link")
    if not out.exists():
        return
    if not out.is_dir():
        raise InputError(f"--out {out}: not a folder (give a new or empty folder, or an earlier {owner}'s)")
    if (out / marker).is_dir():
        return
    try:
        with os.scandir(out) as it:
            first = next(it, None)
    except OSError as exc:
        raise InputError(f"--out {out}: cannot be read ({exc.strerror or exc})") from None
    if first is not None:
        what = ("a take" if (out / "manifest.json").exists() else
                "a products directory" if (out / "maps.json").exists() else "not empty")
        raise InputError(f"--out {out} is {what} and not a lightrig {owner}'s output (it has no {marker}/): "
                         f"give a new or empty folder, or an earlier {owner}'s --out")


def is_products_name(out: Path, name: str) -> bool:
    """``name`` is one entry of OUT holding products (a real directory, not a link out)."""
    if not name or "/" in name or name in (".", "..") or name in RESERVED:
        return False
    d = out / name
    return d.is_dir() and not d.is_symlink() and (d / "maps.json").is_file()


def recorded_snapshot(path: Path, keys: tuple[str, ...]) -> str | None:
    """The snapshot digest an outcome file recorded under ``keys`` (None: none, or unreadable)."""
    try:
        if path.stat().st_size > 1 << 24:
            return None
        value = json.loads(path.read_text(encoding="utf-8"))
        for key in keys:
            value = value.get(key) if isinstance(value, dict) else None
        return value if isinstance(value, str) else None
    except (OSError, ValueError):
        return None


def outcome_on_disk(out: Path, name: str, path: Path) -> bool:
    """OUT holds an outcome for the take now at ``path``: products or a quarantine recorded from the
    same snapshot (or from a lightrig that recorded none)."""
    current = None
    found = False
    for record, keys in ((out / name / "maps.json", ("daemon", "snapshot")),
                         (out / QUARANTINE / name / "inventory.json", ("snapshot",))):
        if record.is_file():
            found = True
            recorded = recorded_snapshot(record, keys)
            if recorded is None:
                return True  # an outcome from a lightrig that recorded no snapshot
            current = current or snapshot(path).digest
            if recorded == current:
                return True  # either record may be the one made from the take as it is
    return not found and (out / QUARANTINE / name / "reason.txt").is_file()
