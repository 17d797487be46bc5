"""One way to check a configuration table (TOML or JSON): known keys, types, finite numbers.

Every configuration reader (the rig, scene-profile, daemon, render-scene, world, simulated-rig and
board files) checks its tables here, so a misspelt key, a wrong type or a NaN is refused the same
way everywhere: by name, in one line, naming the file and the table.

A schema maps each allowed key to the type (or tuple of types) its value must have; ``NUMBER``
accepts int and float but never bool (TOML's ``true`` is not 1), and float values must be finite.
"""
from __future__ import annotations

import math
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from processing.errors import InputError

NUMBER = (int, float)
Schema = Mapping[str, "type | tuple[type, ...]"]


def read_toml(path: str | Path, what: str) -> dict:
    """Parse a TOML file; a missing file or bad TOML is one line naming ``what`` it should have been."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such {what}")
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{p}: not valid TOML ({exc})") from None


def _names(known: Iterable[str]) -> str:
    return ", ".join(known)


def check_keys(table: Any, known: Iterable[str], where: str, source: str) -> dict:
    """``table`` as a dict whose keys are all in ``known``; ``where`` names it (``[bracket]``)."""
    if not isinstance(table, dict):
        raise InputError(f"{source}: {where} must be a table")
    known = list(known)
    for key in table:
        if key not in known:
            raise InputError(f"{source}: unknown key '{key}' in {where} (known: {_names(known)})")
    return table


def check_value(value: Any, want: type | tuple[type, ...], what: str, source: str) -> Any:
    """``value`` if it has the type ``want`` (bool only where bool is wanted; floats finite)."""
    wants_bool = want is bool or (isinstance(want, tuple) and bool in want)
    if (isinstance(value, bool) and not wants_bool) or not isinstance(value, want):
        raise InputError(f"{source}: {what} = {value!r} has the wrong type")
    if isinstance(value, float) and not math.isfinite(value):
        raise InputError(f"{source}: {what} must be finite, got {value!r}")
    return value


def check_table(table: Any, schema: Schema, where: str, source: str) -> dict:
    """Keys and value types of one table against its schema; returns the table."""
    check_keys(table, schema, where, source)
    for key, value in table.items():
        check_value(value, schema[key], f"{where} {key}", source)
    return table


def check_sections(doc: Any, schemas: Mapping[str, Schema], source: str) -> dict:
    """A document of tables (``[section]`` -> table), each against its schema; returns the document."""
    if not isinstance(doc, dict):
        raise InputError(f"{source}: not a table of sections")
    for section in doc:
        if section not in schemas:
            raise InputError(f"{source}: unknown section [{section}] (known: {_names(schemas)})")
    for section, table in doc.items():
        check_table(table, schemas[section], f"[{section}]", source)
    return doc


def number_list(value: Any, n: int, what: str, source: str) -> list[float]:
    """A list of ``n`` finite numbers (not bools), as floats."""
    if not (isinstance(value, (list, tuple)) and len(value) == n
            and all(isinstance(x, NUMBER) and not isinstance(x, bool) and math.isfinite(x) for x in value)):
        raise InputError(f"{source}: {what} must be a list of {n} finite numbers, got {value!r}")
    return [float(x) for x in value]
