"""``render_buffers``: the products and a scene to the raw float buffers of one frame."""
from __future__ import annotations

import statistics
import time
from dataclasses import dataclass

import numpy as np

from processing.bake.baker import Products
from processing.bake.specular import dfg_lut
from processing.errors import InputError
from processing.render.context import get_context
from processing.render.gpu.geometry import Frame, atlas, frame, pole_values
from processing.render.gpu.passes import DrawItem, FrameGL, Programs, ShadowGroup, configure, draw
from processing.render.gpu.resources import (
    Resources,
    equirect_texture,
    frame_targets,
    ground_occlusion_target,
    mesh_arrays,
    program,
    shadow_atlas,
    table_texture,
)
from processing.render.gpu.sources import lobe_table, sky_sources, source_table, specular_bracket
from processing.render.scene import Scene


@dataclass
class Buffers:
    obj: np.ndarray          # (h, w, 3) object radiance
    mask: np.ndarray         # (h, w) 1 where an object is visible
    ground_with: np.ndarray  # (h, w, 3) white catcher E/pi with the objects' shadows
    ground_without: np.ndarray
    ground_hit: np.ndarray   # (h, w) 1 where the ground is visible (and no object)
    frame_times_s: list
    timer: str
    sky_regions: int = 0     # sky regions casting occlusion (ambient.py)


def median_time(b: Buffers) -> float:
    return float(statistics.median(b.frame_times_s))


def _placed(scene: Scene) -> list[tuple]:
    """(object, mesh, model matrix, world-space vertices) of every scene object."""
    items = []
    for o in scene.objects:
        m = o.mesh()
        model = o.model_matrix()
        items.append((o, m, model, m.positions @ model[:3, :3].T + model[:3, 3]))
    return items


def _upload(ctx, res: Resources, products: Products, scene: Scene, f: Frame, placed: list[tuple],
            lights: list, sky: list) -> FrameGL:
    """Every texture, target and vertex array of the frame (recorded in ``res``)."""
    casters_at, sky_at = atlas(len(lights), scene.shadow_map_size), atlas(len(sky), scene.ambient_map_size)
    # the specular levels each object interpolates (for the lights' highlight shares)
    brackets = [specular_bracket(products.specular, o.material.roughness) for o, *_ in placed]
    used_levels = sorted({i for a, b, _ in brackets for i in (a, b)})
    irr = equirect_texture(ctx, res, products.irradiance)
    spec = [equirect_texture(ctx, res, img) for _, img in products.specular]
    dfg = table_texture(ctx, res, (products.dfg if products.dfg is not None else dfg_lut())[..., :2], linear=True, clamp=True)
    src = table_texture(ctx, res, source_table([(lights, casters_at), (sky, sky_at)], f.tile_half), linear=False, clamp=False)
    # lobe rows are sampled at their centres
    lobes = table_texture(ctx, res, lobe_table(lights, products.specular, used_levels), linear=True, clamp=True)
    casters = ShadowGroup(lights, casters_at, *shadow_atlas(ctx, res, casters_at))
    sky_group = ShadowGroup(sky, sky_at, *shadow_atlas(ctx, res, sky_at))
    ground_ao = bool(sky) and bool(scene.ground)
    G = scene.ambient_ground_size if ground_ao else 1
    gao, gao_fbo = ground_occlusion_target(ctx, res, G)
    targets, fbo = frame_targets(ctx, res, f.width, f.height)
    progs = Programs(*(program(ctx, name) for name in ("shadow", "object", "ground", "groundao")))
    items = [DrawItem(o, model, *mesh_arrays(ctx, res, progs.object, progs.shadow, m.positions, m.normals), br)
             for (o, m, model, _), br in zip(placed, brackets)]
    gva = res.add(ctx.vertex_array(progs.ground, []))
    ava = res.add(ctx.vertex_array(progs.groundao, []))
    return FrameGL(progs, irr, spec, dfg, src, lobes, casters, sky_group, gao, gao_fbo, G, targets, fbo, items, gva, ava,
                   ground_ao)


def _timed_frames(ctx, gl: FrameGL, f: Frame, spec_poles: list, n: int) -> tuple[list[float], str]:
    """Draw ``n`` (at least 1) frames; (seconds per frame, the timer that measured them)."""
    renderer = str(ctx.info.get("GL_RENDERER", "")).lower()
    software = any(w in renderer for w in ("llvmpipe", "softpipe", "swiftshader", "software"))
    times, timer = [], "wall_clock_after_finish" if software else "gl_time_elapsed"
    for _ in range(max(1, n)):
        ctx.finish()
        q = ctx.query(time=True)
        t0 = time.perf_counter()
        with q:
            draw(ctx, gl, f, spec_poles)
            gl.fbo.read(viewport=(0, 0, 1, 1), components=4, attachment=0, dtype="f4")  # forces completion
        ctx.finish()
        wall = time.perf_counter() - t0
        gpu_s = q.elapsed * 1e-9

        # llvmpipe's GL_TIME_ELAPSED is not a timer (2^32 - 1 ns or ~0): there the CPU does the
        # rendering, so the wall time from submit to glFinish is the frame time.
        if software or not 0 < gpu_s <= wall * 1.5 + 1e-3:
            gpu_s, timer = wall, "wall_clock_after_finish"
        times.append(gpu_s)
    return times, timer


def render_buffers(products: Products, scene: Scene, width: int, height: int, *, supersample: int = 2,
                   use_sh: bool = False, timing_frames: int = 1) -> Buffers:
    """Render the scene at (width x height) x supersample; return the raw float buffers."""
    if not isinstance(supersample, int) or not 1 <= supersample <= 8:
        raise InputError("supersample must be an integer in [1, 8]")
    if use_sh and products.sh_irradiance_over_pi is None:
        raise InputError("use_sh needs sh.json in the products (maps.json has no 'sh')")
    ctx = get_context()
    W, H = width * supersample, height * supersample
    if max(W, H) > ctx.info.get("GL_MAX_TEXTURE_SIZE", 16384):
        raise InputError(f"render size {W} x {H} exceeds the GL texture limit")
    from processing.render.scene import with_products_defaults

    scene = with_products_defaults(scene, products.meta)  # a camera or casters left open: the take's
    placed = _placed(scene)
    f = frame(scene.camera, width, height, supersample, [wp for *_, wp in placed])
    lights = products.lights[: scene.shadow_casters] if placed else []
    sky = sky_sources(products, lights, scene.ambient_samples) if placed else []
    res = Resources()
    try:
        gl = _upload(ctx, res, products, scene, f, placed, lights, sky)
        configure(gl, f, sh_irradiance_over_pi=products.sh_irradiance_over_pi if use_sh else None,
                  irr_poles=pole_values(products.irradiance), ground=scene.ground)
        spec_poles = [pole_values(img) for _, img in products.specular]
        times, timer = _timed_frames(ctx, gl, f, spec_poles, timing_frames)
        bufs = [np.frombuffer(t.read(), dtype=np.float32).reshape(H, W, 4) for t in gl.targets]
    finally:
        res.release()
    o, gw, gwo = bufs
    mask = o[..., 3] > 0.5
    return Buffers(o[..., :3].copy(), mask.astype(np.float32), gw[..., :3].copy(), gwo[..., :3].copy(),
                   ((gw[..., 3] > 0.5) & ~mask).astype(np.float32), times, timer, len(sky))
