"""Rig configuration (config/rig.toml): camera roles, the bracket plan and the gain policy.

The packaged defaults are overlaid with the user's file one table at a time; every key is checked
against ``SCHEMA`` (by ``processing.schema``) so a misspelt key is refused by name rather than
silently ignored. Units: exposure in integer microseconds, gain a multiplier (1 = base
sensitivity). See docs/rig-config.md.
"""
from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from processing.errors import InputError
from processing.schema import NUMBER, check_sections, number_list, read_toml

_CAMERA = {"backend": str, "device": str, "options": dict}

SCHEMA: dict[str, dict[str, type | tuple[type, ...]]] = {
    "probe": dict(_CAMERA),
    "scene": dict(_CAMERA),
    "bracket": {"mode": str, "count": int, "base_exposure_us": int, "ev_step": NUMBER, "max_count": int,
                "highlight_headroom": NUMBER, "shadow_target": NUMBER, "shadow_percentile": NUMBER,
                "ignore_brightest_pixels": int, "meter_start_us": int, "on_verify_fail": str, "retries": int},
    "gain": {"policy": str, "value": NUMBER, "max": NUMBER},
    "scene_exposure": {"auto": bool, "exposure_us": int, "target": NUMBER},
    "one_camera": {"enabled": bool, "calibration": str, "center_px": list, "radius_px": NUMBER, "distance": NUMBER,
                   "crop_margin": NUMBER, "probe_to_world": list},
    # `lightrig calibrate`'s CAL/calibration.json (or CAL), applied to every take (rig.capture.capture)
    "calibration": {"file": str},
}

BRACKET_MODES = ("fixed", "auto")
GAIN_POLICIES = ("fixed", "auto")
VERIFY_FAIL = ("error", "warn")


def _read(path: str | Path | None) -> tuple[dict, str]:
    if path is None:
        res = resources.files("rig.defaults") / "rig.toml"
        return tomllib.loads(res.read_text(encoding="utf-8")), "rig.toml (packaged default)"
    return read_toml(path, "rig configuration file"), str(Path(path))


def _fail(name: str, msg: str) -> InputError:
    return InputError(f"{name}: {msg}")


def _check_values(name: str, cfg: dict) -> None:
    import drivers

    for role in ("probe", "scene"):
        b = cfg[role]["backend"]
        if b not in drivers.available_backends():
            raise _fail(name, f"[{role}] backend {b!r} is unknown (known: {', '.join(drivers.available_backends())})")
    b = cfg["bracket"]
    if b["mode"] not in BRACKET_MODES:
        raise _fail(name, f"[bracket] mode {b['mode']!r} is not one of {', '.join(BRACKET_MODES)}")
    if b["on_verify_fail"] not in VERIFY_FAIL:
        raise _fail(name, f"[bracket] on_verify_fail {b['on_verify_fail']!r} is not one of {', '.join(VERIFY_FAIL)}")
    if b["count"] < 1 or b["base_exposure_us"] < 1 or b["ev_step"] <= 0:
        raise _fail(name, "[bracket] needs count >= 1, base_exposure_us >= 1 and ev_step > 0")
    if b["max_count"] < 1 or b["retries"] < 0 or b["ignore_brightest_pixels"] < 0 or b["meter_start_us"] < 0:
        raise _fail(name, "[bracket] needs max_count >= 1, retries >= 0, ignore_brightest_pixels >= 0, meter_start_us >= 0")
    if not 0 < b["highlight_headroom"] <= 1 or not 0 < b["shadow_target"] < 1 or not 0 <= b["shadow_percentile"] <= 50:
        raise _fail(name, "[bracket] needs 0 < highlight_headroom <= 1, 0 < shadow_target < 1, 0 <= shadow_percentile <= 50")
    g = cfg["gain"]
    if g["policy"] not in GAIN_POLICIES:
        raise _fail(name, f"[gain] policy {g['policy']!r} is not one of {', '.join(GAIN_POLICIES)}")
    if not (g["value"] > 0 and g["max"] >= g["value"]):
        raise _fail(name, "[gain] needs value > 0 and max >= value (multipliers)")
    se = cfg["scene_exposure"]
    if se["exposure_us"] < 1 or not 0 < se["target"] < 1:
        raise _fail(name, "[scene_exposure] needs exposure_us >= 1 and 0 < target < 1")
    oc = cfg["one_camera"]
    if "center_px" in oc:
        number_list(oc["center_px"], 2, "[one_camera] center_px", name)
    if "radius_px" in oc and not oc["radius_px"] > 0:
        raise _fail(name, "[one_camera] radius_px must be positive (pixels)")
    if "distance" in oc and not oc["distance"] > 1:
        raise _fail(name, "[one_camera] distance (camera to ball centre, in ball radii) must exceed 1")
    if oc["crop_margin"] < 1:
        raise _fail(name, "[one_camera] crop_margin must be >= 1 (crop side / ball diameter)")
    if "probe_to_world" in oc:
        m = oc["probe_to_world"]
        if not (isinstance(m, list) and len(m) == 3 and all(isinstance(r, list) for r in m)):
            raise _fail(name, "[one_camera] probe_to_world must be a 3x3 matrix")
        for r in m:
            number_list(r, 3, "[one_camera] probe_to_world row", name)
    if oc["enabled"] and not oc["calibration"] and not ("center_px" in oc and "radius_px" in oc):
        raise _fail(name, "[one_camera] enabled needs the ball: calibration = FILE, or center_px and radius_px")
    if oc["enabled"] and cfg["calibration"]["file"]:
        raise _fail(name, "[calibration] file is for two cameras; with [one_camera] enabled the ball comes from "
                          "[one_camera] calibration")


def load_rig_config(path: str | Path | None = None) -> dict[str, Any]:
    """The packaged defaults overlaid with ``path`` (if given); unknown keys are rejected by name.

    Returns a plain dict of tables. ``one_camera.calibration``, when relative, is resolved against
    the directory of the file that names it; ``_source`` records where the configuration came from.
    """
    base, _ = _read(None)
    check_sections(base, SCHEMA, "rig.toml (packaged default)")
    base.setdefault("calibration", {}).setdefault("file", "")
    name = "rig config"
    if path is not None:
        user, name = _read(path)
        check_sections(user, SCHEMA, name)
        for section, values in user.items():
            base.setdefault(section, {}).update(values)
        cal = user.get("one_camera", {}).get("calibration")
        if cal and not Path(cal).is_absolute():
            base["one_camera"]["calibration"] = str(Path(path).resolve().parent / cal)
        cal = user.get("calibration", {}).get("file")
        if cal and not Path(cal).is_absolute():
            base["calibration"]["file"] = str(Path(path).resolve().parent / cal)
    _check_values(name, base)
    base["_source"] = name
    return base
