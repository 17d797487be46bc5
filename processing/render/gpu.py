"""The GL passes: shadow atlas, ground catcher (with / without objects) and objects, into float buffers."""
from __future__ import annotations

import logging
import math
import re
import statistics
import time
from dataclasses import dataclass
from importlib import resources

import numpy as np

from processing.errors import InputError
from processing.render.context import get_context
from processing.specular import dfg_lut
from processing.render.products import Products, specular_bracket
from processing.render.scene import Scene

log = logging.getLogger(__name__)

MAX_CASTERS = 16
_programs: dict = {}


def _source(name: str) -> str:
    text = resources.files("processing.render").joinpath("shaders", name).read_text()
    return re.sub(r'^#include "([\w.]+)"$', lambda m: _source(m.group(1)), text, flags=re.M)


def _program(ctx, name: str):
    key = (id(ctx), name)
    if key not in _programs:
        _programs[key] = ctx.program(vertex_shader=_source(f"{name}.vert.glsl"), fragment_shader=_source(f"{name}.frag.glsl"))
    return _programs[key]


def _set(prog, name: str, value) -> None:
    """Set a uniform if the compiler kept it; numpy arrays are written as float32 (column-major)."""
    if name not in prog:
        return
    u = prog[name]
    if isinstance(value, np.ndarray):
        u.write(np.ascontiguousarray(value.T if value.ndim == 2 else value, dtype=np.float32).tobytes())
    else:
        u.value = value


@dataclass
class Buffers:
    obj: np.ndarray          # (h, w, 3) object radiance
    mask: np.ndarray         # (h, w) 1 where an object is visible
    ground_with: np.ndarray  # (h, w, 3) white catcher E/pi with the objects' shadows
    ground_without: np.ndarray
    ground_hit: np.ndarray   # (h, w) 1 where the ground is visible (and no object)
    frame_times_s: list
    timer: str


def projection(fx, fy, cx, cy, w, h, near, far) -> np.ndarray:
    """OpenCV intrinsics to GL clip space; image row 0 at NDC y = -1 (framebuffer row 0)."""
    return np.array([
        [2 * fx / w, 0, 2 * (cx + 0.5) / w - 1, 0],
        [0, 2 * fy / h, 2 * (cy + 0.5) / h - 1, 0],
        [0, 0, (far + near) / (far - near), -2 * far * near / (far - near)],
        [0, 0, 1, 0]])


def _light_basis(L: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([0.0, 1.0, 0.0]) if abs(L[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(a, L)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(L, e1)


def pole_values(img: np.ndarray) -> np.ndarray:
    """(2, 3) values at the +Y and -Y poles: ring means of the two edge rows extrapolated to
    polar angle 0 (m = f0 + c theta^2 with theta = 1/2 and 3/2 rows gives f0 = (9 m0 - m1) / 8)."""
    rows = img.astype(np.float64).mean(axis=1)
    if len(rows) < 4:
        return np.maximum(np.stack([rows[0], rows[-1]]), 0.0)
    top = (9 * rows[0] - rows[1]) / 8
    bottom = (9 * rows[-1] - rows[-2]) / 8
    return np.maximum(np.stack([top, bottom]), 0.0)


def _equirect_texture(ctx, img: np.ndarray):
    h, w = img.shape[:2]
    t = ctx.texture((w, h), 3, np.ascontiguousarray(img, dtype=np.float32).tobytes(), dtype="f4")
    t.repeat_x, t.repeat_y = True, False
    import moderngl

    t.filter = (moderngl.LINEAR, moderngl.LINEAR)
    return t


def render_buffers(products: Products, scene: Scene, width: int, height: int, *, supersample: int = 2,
                   use_sh: bool = False, timing_frames: int = 1) -> Buffers:
    """Render the scene at (width x height) x supersample; return the raw float buffers."""
    import moderngl

    if not isinstance(supersample, int) or not 1 <= supersample <= 8:
        raise InputError("supersample must be an integer in [1, 8]")
    if use_sh and products.sh_irradiance_over_pi is None:
        raise InputError("use_sh needs sh.json in the products (maps.json has no 'sh')")
    ctx = get_context()
    s = supersample
    W, H = width * s, height * s
    if max(W, H) > ctx.info.get("GL_MAX_TEXTURE_SIZE", 16384):
        raise InputError(f"render size {W} x {H} exceeds the GL texture limit")
    fx, fy, cx, cy = scene.camera.intrinsics(width, height)
    fx, fy, cx, cy = fx * s, fy * s, (cx + 0.5) * s - 0.5, (cy + 0.5) * s - 0.5
    c2w = np.asarray(scene.camera.camera_to_world, dtype=np.float64)
    cam_pos = c2w[:3, 3]

    # Objects: meshes in world space for the bounds.
    items = []
    for o in scene.objects:
        m = o.mesh()
        model = o.model_matrix()
        wp = m.positions @ model[:3, :3].T + model[:3, 3]
        items.append((o, m, model, wp))
    if items:
        allp = np.concatenate([it[3] for it in items])
        lo, hi = allp.min(axis=0), allp.max(axis=0)
        centre = (lo + hi) / 2
        radius = float(np.linalg.norm(allp - centre, axis=1).max()) + 1e-6
        dist = float(np.linalg.norm(centre - cam_pos))
        near = max(1e-3, min(0.05, (dist - radius) * 0.5))
        far = dist + radius * 2 + 1.0
    else:
        centre, radius, near, far = np.zeros(3), 1.0, 0.05, 100.0
    view = np.linalg.inv(c2w)
    viewproj = projection(fx, fy, cx, cy, W, H, near, far) @ view

    lights = products.lights[: scene.shadow_casters] if items else []
    k = len(lights)
    tile = scene.shadow_map_size
    cols = max(1, math.ceil(math.sqrt(k)))
    rows = max(1, math.ceil(k / cols))
    R = radius * 1.05 + 1e-3
    texel = 2 * R / tile

    res = []
    try:
        tex = dict(irr=_equirect_texture(ctx, products.irradiance))
        res.append(tex["irr"])
        spec_tex = [_equirect_texture(ctx, img) for _, img in products.specular]
        res.extend(spec_tex)
        dfg = products.dfg if products.dfg is not None else dfg_lut()
        dh, dw = dfg.shape[:2]
        dfg_t = ctx.texture((dw, dh), 2, np.ascontiguousarray(dfg[..., :2], dtype=np.float32).tobytes(), dtype="f4")
        dfg_t.repeat_x = dfg_t.repeat_y = False
        dfg_t.filter = (moderngl.LINEAR, moderngl.LINEAR)
        res.append(dfg_t)
        atlas = ctx.texture((cols * tile, rows * tile), 1, dtype="f4")
        atlas.filter = (moderngl.NEAREST, moderngl.NEAREST)
        atlas.repeat_x = atlas.repeat_y = False
        atlas_depth = ctx.depth_renderbuffer((cols * tile, rows * tile))
        shadow_fbo = ctx.framebuffer([atlas], atlas_depth)
        res += [atlas, atlas_depth, shadow_fbo]
        targets = [ctx.texture((W, H), 4, dtype="f4") for _ in range(3)]
        depth = ctx.depth_renderbuffer((W, H))
        fbo = ctx.framebuffer(targets, depth)
        res += targets + [depth, fbo]

        sprog = _program(ctx, "shadow")
        oprog = _program(ctx, "object")
        gprog = _program(ctx, "ground")
        vaos = []
        for o, m, model, _ in items:
            vbo_p = ctx.buffer(m.positions.tobytes())
            vbo_n = ctx.buffer(m.normals.tobytes())
            va = ctx.vertex_array(oprog, [(vbo_p, "3f", "in_pos"), (vbo_n, "3f", "in_nrm")])
            vs = ctx.vertex_array(sprog, [(vbo_p, "3f", "in_pos")])
            res += [vbo_p, vbo_n, va, vs]
            vaos.append((o, model, va, vs))
        gvao = ctx.vertex_array(gprog, [])
        res.append(gvao)

        # Per-light uniforms, padded to MAX_CASTERS.
        ldir = np.zeros((MAX_CASTERS, 3))
        le1, le2, lirr = ldir.copy(), ldir.copy(), ldir.copy()
        ltan, ltile = np.zeros(MAX_CASTERS), np.zeros((MAX_CASTERS, 4))
        for i, lt in enumerate(lights):
            ldir[i] = lt.direction
            le1[i], le2[i] = _light_basis(lt.direction)
            lirr[i] = lt.irradiance
            ltan[i] = math.tan(math.radians(min(lt.angular_radius_deg, 45.0)))
            ltile[i] = [(i % cols) / cols, (i // cols) / rows, 1.0 / cols, 1.0 / rows]
        for prog in (oprog, gprog):
            _set(prog, "u_ncasters", k)
            for name, arr in (("u_ldir", ldir), ("u_le1", le1), ("u_le2", le2), ("u_lirr", lirr)):
                if name in prog:
                    prog[name].write(arr.astype(np.float32).tobytes())
            if "u_ltan" in prog:
                prog["u_ltan"].write(ltan.astype(np.float32).tobytes())
            if "u_ltile" in prog:
                prog["u_ltile"].write(ltile.astype(np.float32).tobytes())
            _set(prog, "u_bcentre", tuple(centre))
            _set(prog, "u_bradius", R)
            _set(prog, "u_texel", texel)
            _set(prog, "u_use_sh", int(bool(use_sh)))
            if use_sh and "u_sh" in prog:
                prog["u_sh"].write(products.sh_irradiance_over_pi.astype(np.float32).tobytes())
            _set(prog, "u_irr", 0)
            _set(prog, "u_atlas", 1)
            _set(prog, "u_cam_pos", tuple(cam_pos))
            _set(prog, "u_viewproj", viewproj)
        _set(gprog, "u_cam_rot", c2w[:3, :3])
        _set(gprog, "u_intr", (fx, fy, cx, cy))
        _set(gprog, "u_ground", int(bool(scene.ground)))
        spec_poles = [pole_values(img) for _, img in products.specular]
        if "u_irr_poles" in oprog or "u_irr_poles" in gprog:
            ip = pole_values(products.irradiance).astype(np.float32).tobytes()
            for prog in (oprog, gprog):
                if "u_irr_poles" in prog:
                    prog["u_irr_poles"].write(ip)
        _set(oprog, "u_spec_a", 2)
        _set(oprog, "u_spec_b", 3)
        _set(oprog, "u_dfg", 4)

        def draw() -> None:
            ctx.enable(moderngl.DEPTH_TEST)
            ctx.disable(moderngl.CULL_FACE)
            if k:
                shadow_fbo.use()
                shadow_fbo.clear(1e30, 1e30, 1e30, 1e30, depth=1.0)
                ctx.depth_func = "<"
                for i, lt in enumerate(lights):
                    shadow_fbo.viewport = ((i % cols) * tile, (i // cols) * tile, tile, tile)
                    _set(sprog, "u_L", tuple(ldir[i]))
                    _set(sprog, "u_e1", tuple(le1[i]))
                    _set(sprog, "u_e2", tuple(le2[i]))
                    _set(sprog, "u_c", tuple(centre))
                    _set(sprog, "u_R", R)
                    for _, model, _, vs in vaos:
                        _set(sprog, "u_model", model)
                        vs.render(moderngl.TRIANGLES)
            fbo.use()
            fbo.viewport = (0, 0, W, H)
            fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            tex["irr"].use(0)
            atlas.use(1)
            dfg_t.use(4)
            ctx.depth_func = "1"
            gvao.render(moderngl.TRIANGLES, vertices=3)
            ctx.depth_func = "<"
            for o, model, va, _ in vaos:
                a, b, t = specular_bracket(products.specular, o.material.roughness)
                spec_tex[a].use(2)
                spec_tex[b].use(3)
                _set(oprog, "u_spec_t", t)
                if "u_spec_poles" in oprog:
                    oprog["u_spec_poles"].write(np.concatenate([spec_poles[a], spec_poles[b]]).astype(np.float32).tobytes())
                _set(oprog, "u_model", model)
                _set(oprog, "u_normal_mat", np.linalg.inv(model[:3, :3]).T)
                _set(oprog, "u_albedo", tuple(float(x) for x in o.material.albedo))
                _set(oprog, "u_roughness", float(o.material.roughness))
                _set(oprog, "u_metalness", float(o.material.metalness))
                va.render(moderngl.TRIANGLES)

        renderer = str(ctx.info.get("GL_RENDERER", "")).lower()
        software = any(w in renderer for w in ("llvmpipe", "softpipe", "swiftshader", "software"))
        times, timer = [], "wall_clock_after_finish" if software else "gl_time_elapsed"
        for _ in range(max(1, timing_frames)):
            ctx.finish()
            q = ctx.query(time=True)
            t0 = time.perf_counter()
            with q:
                draw()
                fbo.read(viewport=(0, 0, 1, 1), components=4, attachment=0, dtype="f4")  # forces completion
            ctx.finish()
            wall = time.perf_counter() - t0
            gpu = q.elapsed * 1e-9

            # llvmpipe's GL_TIME_ELAPSED is not a timer (2^32 - 1 ns or ~0): there the CPU does the
            # rendering, so the wall time from submit to glFinish is the frame time.
            if software or not 0 < gpu <= wall * 1.5 + 1e-3:
                gpu, timer = wall, "wall_clock_after_finish"
            times.append(gpu)
        bufs = [np.frombuffer(t.read(), dtype=np.float32).reshape(H, W, 4) for t in targets]
    finally:
        for r in reversed(res):
            r.release()
    o, gw, gwo = bufs
    mask = o[..., 3] > 0.5
    return Buffers(o[..., :3].copy(), mask.astype(np.float32), gw[..., :3].copy(), gwo[..., :3].copy(),
                   ((gw[..., 3] > 0.5) & ~mask).astype(np.float32), times, timer)


def median_time(b: Buffers) -> float:
    return float(statistics.median(b.frame_times_s))
