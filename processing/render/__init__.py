"""Renderer: image-based lighting of virtual objects from lightrig products, composited over a frame.

    from processing.render import render_composite, save_result
    res = render_composite("products/", "frame.png")     # default scene: a sphere on the ground
    save_result(res, "out.png")

See docs/rendering.md for the scene TOML format, the shading and the compositing maths.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from processing.bake.baker import Products
from processing.errors import InputError
from processing.formats.products import load_products
from processing.render.composite import differential, gray_world_exposure, load_background
from processing.render.gpu import median_time, render_buffers
from processing.render.imageio import Response, write_exr, write_png
from processing.render.scene import (
    Camera,
    Material,
    Scene,
    SceneObject,
    default_scene,
    load_scene,
    look_at,
    with_products_defaults,
)

log = logging.getLogger(__name__)

__all__ = ["render_composite", "save_result", "load_products", "load_scene", "default_scene", "look_at",
           "RenderResult", "Scene", "SceneObject", "Camera", "Material", "Products"]


@dataclass
class RenderResult:
    composite_srgb: np.ndarray       # uint8 (H, W, 3), encoded with the camera response (or sRGB)
    composite_linear: np.ndarray     # float32 (H, W, 3), display-linear
    object_mask: np.ndarray          # float32 (H, W) coverage in [0, 1] (antialiased)
    frame_time_s: float              # median GPU time of the render passes
    info: dict = field(default_factory=dict)
    object_radiance: np.ndarray | None = None   # float32 (H, W, 3) scene-linear shading (coverage-normalised)
    ground_ratio: np.ndarray | None = None      # float32 (H, W, 3) ground_with / ground_without


def render_composite(products_dir, background, scene: Scene | str | Path | None = None, *, supersample: int = 2,
                     use_sh: bool = False, timing_frames: int = 1) -> RenderResult:
    """Render ``scene`` (default: a 1 m sphere on the ground) lit by the products and composite it
    over ``background`` (path to PNG/EXR or an array) by differential rendering. What the scene
    leaves open (no ``camera``, no shadow casters) comes from the products: the take's scene
    camera and the scene profile's casters (``processing.render.scene.with_products_defaults``)."""
    products = products_dir if isinstance(products_dir, Products) else load_products(products_dir)
    if scene is None:
        scene = default_scene()
    elif isinstance(scene, (str, Path)):
        scene = load_scene(scene)
    elif not isinstance(scene, Scene):
        raise InputError(f"scene must be a Scene or a TOML path, got {type(scene).__name__}")
    scene.validate()
    scene = with_products_defaults(scene, products.meta)
    bg, resp = load_background(background, products.response)
    h, w = bg.shape[:2]
    cam = scene.camera
    if cam.width is not None and (cam.width, cam.height) != (w, h):
        raise InputError(f"scene camera is {cam.width} x {cam.height} but the background is {w} x {h}")
    s = supersample
    bufs = render_buffers(products, scene, w, h, supersample=s, use_sh=use_sh, timing_frames=timing_frames)
    if products.exposure_scale is not None:
        exposure, source = products.exposure_scale, "scene_exposure"
    else:
        exposure = gray_world_exposure(bg, bufs, s, scene.ground_albedo)
        source = "gray_world"
        if exposure is None:
            exposure, source = 1.0, "default (no lit ground visible for gray-world)"
            log.warning("no lit ground visible: exposure scale defaults to 1")
    out = differential(bg, bufs, s, exposure)
    enc = resp if resp is not None else Response()
    info = {
        "size": [w, h], "supersample": s, "exposure_scale": float(exposure), "exposure_source": source,
        "encoding": enc.model, "background_linear": "exr" if resp is None else enc.model,
        "shadow_casters": min(scene.shadow_casters, len(products.lights)) if scene.objects else 0,
        "sky_regions": bufs.sky_regions, "objects": len(scene.objects), "diffuse": "sh9" if use_sh else "irradiance_map",
        "frame_times_s": bufs.frame_times_s, "timer": bufs.timer, "compositing": "ratio",
    }
    return RenderResult(enc.encode(out["composite"]), out["composite"], out["mask"], median_time(bufs), info,
                        out["object_radiance"], out["ground_ratio"])


def save_result(result: RenderResult, out_path) -> Path:
    """Write the composite: linear EXR if the suffix is .exr, else the 8-bit PNG (atomic rename)."""
    p = Path(out_path)
    if p.suffix.lower() not in (".exr", ".png"):
        raise InputError(f"output must be .png or .exr, got {p.name}")
    p.parent.mkdir(parents=True, exist_ok=True)
    if p.suffix.lower() == ".exr":
        write_exr(p, result.composite_linear)
    elif p.suffix.lower() == ".png":
        write_png(p, result.composite_srgb)
    else:
        raise InputError(f"output must be .png or .exr, got {p.name}")
    return p
