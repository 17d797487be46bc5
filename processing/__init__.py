"""lightrig's processing library: from a probe bracket to image-based lighting products.

The sub-packages follow the data flow (docs/api.md has examples that run; docs/conventions.md
the frames, mappings and units):

- ``processing.hdr``: camera response (Debevec & Malik 1997), the bracket merge and its checks;
- ``processing.probe``: probe geometry (mirror ball, fisheye models) and the unwrap to equirect;
- ``processing.sphere``: the equirect grid, cube maps, SH9, zonal convolution, the EnvMap type;
- ``processing.bake``: light extraction, irradiance, GGX specular, median cut, the planner;
- ``processing.formats``: takes, image files, the products directory, the preview;
- ``processing.pipeline``: the one orchestrator every entry point calls;
- ``processing.daemon``: the watch-folder service; ``processing.render``: moderngl IBL compositing.

The most used names are exported here, imported on first use so ``import processing`` stays cheap.
"""
from __future__ import annotations

import os
from typing import TYPE_CHECKING

from processing._lazy import attach

# OpenCV reads its decoders' pixel limit once, when it loads: make it lightrig's frame limit
# (processing.formats.limits.MAX_FRAME_PIXELS), so no decode can be asked for more.
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", "100000000")

_EXPORTS = {
    # the pipeline
    "ProbeCapture": "processing.pipeline", "process": "processing.pipeline", "process_take": "processing.pipeline",
    "bake_env": "processing.pipeline", "unwrap_capture": "processing.pipeline", "Hooks": "processing.pipeline",
    # hdr
    "merge": "processing.hdr.merge", "Merged": "processing.hdr.merge",
    "calibrate_response": "processing.hdr.debevec1997:calibrate", "inverse_table": "processing.hdr.response",
    # probe
    "probe_from_json": "processing.probe.geometry", "MirrorBall": "processing.probe.geometry",
    "EquidistantFisheye": "processing.probe.geometry", "OpenCVFisheye": "processing.probe.geometry",
    "Omnidir": "processing.probe.geometry", "Intrinsics": "processing.probe.intrinsics",
    # sphere
    "EnvMap": "processing.sphere.envmap", "env_from_array": "processing.sphere.envmap:from_array",
    # bake
    "SceneProfile": "processing.bake.plan", "BakeOptions": "processing.bake.baker", "Products": "processing.bake.baker",
    "extract_lights": "processing.bake.lights:extract", "Light": "processing.bake.lights",
    # formats
    "read_take": "processing.formats.take", "write_take": "processing.formats.take", "Take": "processing.formats.take",
    "read_hdr_image": "processing.formats.image_files", "read_exr": "processing.formats.image_files",
    "write_exr": "processing.formats.image_files", "write_products": "processing.formats.products",
    "load_products": "processing.formats.products",
    # render
    "render_composite": "processing.render",
    # errors
    "LightrigError": "processing.errors", "InputError": "processing.errors", "TakeError": "processing.errors",
}

__getattr__, __dir__, __all__ = attach(__name__, _EXPORTS)

if TYPE_CHECKING:  # what type checkers and IDEs see; nothing is imported at run time
    from processing.bake.baker import BakeOptions, Products
    from processing.bake.lights import Light
    from processing.bake.lights import extract as extract_lights
    from processing.bake.plan import SceneProfile
    from processing.errors import InputError, LightrigError, TakeError
    from processing.formats.image_files import read_exr, read_hdr_image, write_exr
    from processing.formats.products import load_products, write_products
    from processing.formats.take import Take, read_take, write_take
    from processing.hdr.debevec1997 import calibrate as calibrate_response
    from processing.hdr.merge import Merged, merge
    from processing.hdr.response import inverse_table
    from processing.pipeline import Hooks, ProbeCapture, bake_env, process, process_take, unwrap_capture
    from processing.probe.geometry import EquidistantFisheye, MirrorBall, Omnidir, OpenCVFisheye, probe_from_json
    from processing.probe.intrinsics import Intrinsics
    from processing.render import render_composite
    from processing.sphere.envmap import EnvMap
    from processing.sphere.envmap import from_array as env_from_array
