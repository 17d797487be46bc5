"""What the daemon does between the pipeline's stages (``processing.pipeline.Hooks``): release the
take's mapped frames once unwrapped; after the lights, compare the lighting with the last products
and stop there if it has not changed; else start the products directory (the radiance map and the
preview's first row) while the rest is baked."""
from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

from processing.bake import plan
from processing.daemon import change
from processing.errors import LightrigError
from processing.formats.products import RESIDUAL, ProductsWriter
from processing.formats.take import Take
from processing.pipeline import Hooks, Unwrapped

if TYPE_CHECKING:
    from processing.daemon.service import Daemon


class DaemonHooks(Hooks):
    """What the daemon does between the pipeline's stages (``processing.pipeline.Hooks``)."""

    def __init__(self, daemon: Daemon, name: str, take: Take, stages: dict):
        self.daemon, self.name, self.take, self.stages = daemon, name, take, stages
        self.unwrapped_result: Unwrapped | None = None
        self.comparison: change.Comparison | None = None
        self.writer: ProductsWriter | None = None

    def unwrapped(self, u: Unwrapped) -> None:
        self.unwrapped_result = u
        self.take.release()  # mapped frames: their files may be rewritten again (the preview has copies)

    def lights(self, env, extraction) -> bool:
        d = self.daemon
        if d.profile.change.enabled and d.reference is not None:
            # Lights and SH first: if the lighting has not changed, nothing else is computed.
            t0 = time.perf_counter()
            sig = change.Signature.from_lights(plan.sh_irradiance(env), extraction.lights, self.name)
            self.comparison = change.compare(d.reference, sig, d.profile.change)
            self.stages["change"] = time.perf_counter() - t0
            if not self.comparison.changed:
                return False
        self.writer = start_products(d.out / self.name, self.unwrapped_result, d.plan.options, extraction)
        return True


def start_products(dest: Path, u: Unwrapped, options, extraction=None) -> ProductsWriter | None:
    """Start the products directory now: the radiance map is final, the residual too once the
    lights are known, and the preview's first row needs only the brackets' thumbnails, so all are
    written while the other maps are baked. None when OUT cannot take it yet (the publish step
    then reports why, and defers)."""
    if dest.exists() or dest.is_symlink():
        return None
    try:
        writer = ProductsWriter(dest)
    except (OSError, LightrigError):
        return None
    writer.write_map("radiance.exr", u.env.radiance, half=options.half_float, compression=options.exr_compression)
    if extraction is not None and extraction.lights and options.lights_method != "median_cut":
        writer.write_map(RESIDUAL, extraction.residual, half=options.half_float, compression=options.exr_compression)
    writer.start_preview(u.preview, u.env.radiance)
    return writer
