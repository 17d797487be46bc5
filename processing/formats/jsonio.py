"""Strict JSON out: non-finite numbers as null, one line (the C encoder), written atomically."""
from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from processing.formats.atomic import atomic_file

# A JSON string, or a non-finite number as Python's encoder writes one (outside strings only).
_STRING_OR_NON_FINITE = re.compile(r'"(?:[^"\\]|\\.)*"|(-?Infinity|NaN)')


def dumps_json(obj: Any) -> str:
    """Strict JSON text (non-finite numbers as null), one line.

    One line because only then does the standard library use its C encoder: about 3x faster than
    an indented document, which matters to the daemon (``python -m json.tool`` indents one). The
    encoder writes NaN and Infinity as bare words; outside strings they become null.
    """
    text = json.dumps(obj, default=_json_default)
    if "NaN" in text or "Infinity" in text:
        text = _STRING_OR_NON_FINITE.sub(lambda m: "null" if m.group(1) else m.group(0), text)
    return text


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write strict JSON (non-finite numbers as null), atomically."""
    p = Path(path)
    text = dumps_json(obj) + "\n"
    with atomic_file(p) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return p


def _json_default(o: Any):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
