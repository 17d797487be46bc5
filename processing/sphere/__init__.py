"""Functions on the sphere of directions: the equirect grid and everything defined on it.

- ``equirect``: the world frame's equirect mapping (docs/conventions.md), solid angles, resampling;
- ``envmap``: ``EnvMap``, a radiance map with its observed and clipped masks;
- ``colour``: BT.709 luminance weights and the sRGB curves;
- ``cubemap``: cube faces to and from equirect; ``poses``: look-at rotations;
- ``sh``: real SH9 projection and the irradiance of Ramamoorthi & Hanrahan (2001);
- ``zonal``: convolution with zonal kernels (cosine, GGX split sum) by FFT along azimuth.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from processing._lazy import attach

__getattr__, __dir__, __all__ = attach(__name__, {
    "EnvMap": "processing.sphere.envmap", "from_array": "processing.sphere.envmap",
    "directions": "processing.sphere.equirect", "solid_angle": "processing.sphere.equirect",
    "sample": "processing.sphere.equirect", "look_at": "processing.sphere.poses",
    "LUMA": "processing.sphere.colour", "luminance": "processing.sphere.colour",
    "srgb_to_linear": "processing.sphere.colour", "linear_to_srgb": "processing.sphere.colour",
})

if TYPE_CHECKING:
    from processing.sphere.colour import LUMA, linear_to_srgb, luminance, srgb_to_linear
    from processing.sphere.envmap import EnvMap, from_array
    from processing.sphere.equirect import directions, sample, solid_angle
    from processing.sphere.poses import look_at
