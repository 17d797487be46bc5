"""Rig configuration (config/rig.toml): camera roles and the bracket plan, validated strictly."""
from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from processing.errors import InputError

SCHEMA: dict[str, dict[str, type | tuple[type, ...]]] = {
    "probe": {"backend": str, "device": str},
    "scene": {"backend": str, "device": str},
    "bracket": {"count": int, "base_exposure_us": int, "ev_step": (int, float), "gain": (int, float)},
    "scene_exposure": {"auto": bool, "exposure_us": int, "target": (int, float)},
}


def _read(path: str | Path | None) -> tuple[dict, str]:
    if path is None:
        res = resources.files("rig.defaults") / "rig.toml"
        return tomllib.loads(res.read_text(encoding="utf-8")), "rig.toml (packaged default)"
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such rig configuration file")
    try:
        return tomllib.loads(p.read_text(encoding="utf-8")), str(p)
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{p}: not valid TOML ({exc})") from None


def load_rig_config(path: str | Path | None = None) -> dict[str, Any]:
    """The packaged defaults, overlaid with ``path`` (if given); unknown keys are rejected by name."""
    base, _ = _read(None)
    if path is not None:
        user, name = _read(path)
        for section, values in user.items():
            if section not in SCHEMA:
                raise InputError(f"{name}: unknown section [{section}] (known: {', '.join(SCHEMA)})")
            if not isinstance(values, dict):
                raise InputError(f"{name}: [{section}] must be a table")
            base.setdefault(section, {}).update(values)
    for section, values in base.items():
        if section not in SCHEMA:
            raise InputError(f"rig config: unknown section [{section}]")
        for key, v in values.items():
            if key not in SCHEMA[section]:
                raise InputError(f"rig config: unknown key '{key}' in [{section}] (known: {', '.join(SCHEMA[section])})")
            want = SCHEMA[section][key]
            if isinstance(v, bool) and want is not bool or not isinstance(v, want):
                raise InputError(f"rig config: [{section}] {key} = {v!r} has the wrong type")
    b = base["bracket"]
    if b["count"] < 1 or b["base_exposure_us"] < 1 or b["ev_step"] <= 0 or b["gain"] <= 0:
        raise InputError("rig config: [bracket] needs count >= 1, base_exposure_us >= 1, ev_step > 0, gain > 0")
    return base
