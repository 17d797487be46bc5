"""The GL renderer: shadow atlases, ground catcher (with / without objects) and objects, into float buffers.

- ``geometry``: the camera projection, light frames and shadow-atlas layout (numpy only).
- ``sources``: the caster lights, sky regions and highlight shares as the shaders read them.
- ``resources``: shader programs, textures, framebuffers, vertex arrays (moderngl).
- ``passes``: one function per render pass, and ``draw`` running them in order.
- ``buffers``: ``render_buffers``, from the products and a scene to the raw ``Buffers``.
"""
from __future__ import annotations

from processing.render.gpu.buffers import Buffers, median_time, render_buffers
from processing.render.gpu.geometry import pole_values, projection
from processing.render.gpu.passes import GAO_EXTENT
from processing.render.gpu.sources import sky_sources

__all__ = ["GAO_EXTENT", "Buffers", "median_time", "pole_values", "projection", "render_buffers", "sky_sources"]
