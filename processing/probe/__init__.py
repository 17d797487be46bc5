"""The probe: where each pixel of a probe image looks, and the unwrap into an equirect map.

- ``geometry``: one class per probe model (``MirrorBall``, ``EquidistantFisheye``,
  ``OpenCVFisheye``, ``Omnidir``), read from a take's ``probe`` record by ``probe_from_json``;
- ``intrinsics``: a camera's pinhole (or cv2.fisheye) intrinsics and projection;
- ``mirror_ball``: the reflection off a ball at a finite distance (Debevec 1998's light probes);
- ``remap``: the cached tables from output directions to image pixels;
- ``unwrap``: resampling an image through a table, and filling what the probe cannot see.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from processing._lazy import attach

__getattr__, __dir__, __all__ = attach(__name__, {
    "ProbeGeometry": "processing.probe.geometry", "MirrorBall": "processing.probe.geometry",
    "EquidistantFisheye": "processing.probe.geometry", "OpenCVFisheye": "processing.probe.geometry",
    "Omnidir": "processing.probe.geometry", "probe_from_json": "processing.probe.geometry",
    "Intrinsics": "processing.probe.intrinsics", "RemapTable": "processing.probe.remap",
    "apply": "processing.probe.unwrap", "apply_mask": "processing.probe.unwrap",
    "fill_unobserved": "processing.probe.unwrap", "auto_supersample": "processing.probe.unwrap",
})

if TYPE_CHECKING:
    from processing.probe.geometry import (
        EquidistantFisheye,
        MirrorBall,
        Omnidir,
        OpenCVFisheye,
        ProbeGeometry,
        probe_from_json,
    )
    from processing.probe.intrinsics import Intrinsics
    from processing.probe.remap import RemapTable
    from processing.probe.unwrap import apply, apply_mask, auto_supersample, fill_unobserved
