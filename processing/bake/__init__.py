"""Baking an environment map into what a renderer needs (docs/products.md).

- ``lights``: light extraction by threshold and connected components, with an energy-conserving
  residual (``extract``, ``Light``, ``Extraction``); ``median_cut``: Debevec (2005) lights;
- ``irradiance``: the irradiance map (E/pi): the residual's exact integral plus the lights' sums;
- ``specular``: GGX split-sum levels per roughness (Karis 2013) and the DFG table;
- ``baker``: ``bake`` of a map into ``Products`` with ``BakeOptions``;
- ``plan``: the ``SceneProfile`` and the planner (what the scene needs, what can be skipped);
- ``reference``: brute-force integrals for tests and benchmarks.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from processing._lazy import attach

__getattr__, __dir__, __all__ = attach(__name__, {
    "bake": "processing.bake.baker", "BakeOptions": "processing.bake.baker", "Products": "processing.bake.baker",
    "Light": "processing.bake.lights", "Extraction": "processing.bake.lights", "extract": "processing.bake.lights",
    "irradiance_map": "processing.bake.irradiance", "prefilter_level": "processing.bake.specular",
    "dfg_lut": "processing.bake.specular", "SceneProfile": "processing.bake.plan", "plan_stages": "processing.bake.plan",
})

if TYPE_CHECKING:
    from processing.bake.baker import BakeOptions, Products, bake
    from processing.bake.irradiance import irradiance_map
    from processing.bake.lights import Extraction, Light, extract
    from processing.bake.plan import SceneProfile, plan_stages
    from processing.bake.specular import dfg_lut, prefilter_level
