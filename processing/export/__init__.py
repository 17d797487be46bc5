"""Exports of a products directory for the tools people light with (docs/interop.md).

Each format is a module with ``export(products, out_dir) -> list[Path]`` that writes its files into
``out_dir`` (an existing, empty temporary directory: the caller publishes it by rename). Formats
are registered by name and imported only when asked for, so a missing optional dependency (USD's
``usd-core``) is reported with the command that installs it, and only when that format is wanted.
"""
from __future__ import annotations

FORMATS: dict[str, str] = {
    # name: module, under processing.export
    "hdr": "radiance_hdr",
    "cube": "cube",
    "ktx2": "ktx2",
    "gltf": "gltf",
    "usd": "usd",
}
