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

from processing.bake.specular import dfg_lut
from processing.errors import InputError
from processing.render import ambient, highlights
from processing.render.context import get_context
from processing.render.imageio import read_exr
from processing.render.products import Products, specular_bracket
from processing.render.scene import Scene

log = logging.getLogger(__name__)

_programs: dict = {}
GAO_EXTENT = 6.0     # ground sky-occlusion texture: half side in bounding radii of the objects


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
    sky_regions: int = 0     # sky regions casting occlusion (ambient.py)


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


def _indexed(pos: np.ndarray, nrm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangle soup to unique (position, normal) vertices and uint32 indices, so each vertex is
    shaded once (the per-vertex sky occlusion is the costly part of the object vertex shader)."""
    key = np.concatenate([pos, nrm], axis=1).astype(np.float32)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    return (np.ascontiguousarray(uniq[:, :3]), np.ascontiguousarray(uniq[:, 3:]),
            inv.reshape(-1).astype(np.uint32))


def _atlas_layout(n: int, tile: int) -> tuple[int, int, int]:
    """(columns, rows, n) of a near-square atlas of n tiles."""
    cols = max(1, math.ceil(math.sqrt(n)))
    return cols, max(1, math.ceil(n / cols)), n


def sky_sources(products: Products, casters: list, n: int) -> list:
    """The sky regions (ambient.py) of the products' radiance with the caster lights taken out;
    [] when n is 0 or the products have no radiance map."""
    if n <= 0:
        return []
    if products.radiance_path is None:
        log.info("no radiance map in the products: no sky occlusion")
        return []
    rad = read_exr(products.radiance_path)
    if rad.shape[0] < 2 or rad.shape[1] != 2 * rad.shape[0]:
        raise InputError(f"{products.radiance_path}: an equirect map must be H x 2H, got {rad.shape[0]} x {rad.shape[1]}")
    return ambient.median_cut(ambient.residual_sky(np.maximum(rad, 0.0), casters), n)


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
    sky = sky_sources(products, lights, scene.ambient_samples) if items else []
    k, m = len(lights), len(sky)
    R = radius * 1.05 + 1e-3
    tile, amb_tile = scene.shadow_map_size, scene.ambient_map_size
    lay, amb_lay = _atlas_layout(k, tile), _atlas_layout(m, amb_tile)
    # the specular levels each object interpolates (for the lights' highlight shares)
    brackets = [specular_bracket(products.specular, o.material.roughness) for o, *_ in items]
    used_levels = sorted({i for a, b, _ in brackets for i in (a, b)})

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
        table = np.zeros((max(1, k + m), 5, 4), np.float32)
        for i, lt in enumerate(lights + sky):
            ly, tl = (lay, tile) if i < k else (amb_lay, amb_tile)
            j = i if i < k else i - k
            e1, e2 = _light_basis(lt.direction)
            table[i, 0] = [*lt.direction, math.tan(math.radians(min(lt.angular_radius_deg, 45.0)))]
            table[i, 1] = [*e1, 2 * R / tl]
            table[i, 2, :3] = e2
            table[i, 3, :3] = lt.irradiance
            table[i, 4] = [(j % ly[0]) / ly[0], (j // ly[0]) / ly[1], 1.0 / ly[0], 1.0 / ly[1]]
        src_t = ctx.texture((5, table.shape[0]), 4, table.tobytes(), dtype="f4")
        src_t.filter = (moderngl.NEAREST, moderngl.NEAREST)
        res.append(src_t)
        nlev = len(products.specular)
        lobes = np.zeros((max(1, k * nlev), highlights.BINS), np.float32)
        for i, lt in enumerate(lights):
            for lv in used_levels:
                r, img = products.specular[lv]
                lobes[i * nlev + lv] = highlights.share_table(float(r), math.radians(lt.angular_radius_deg),
                                                              math.pi / img.shape[0])
        lobe_t = ctx.texture((lobes.shape[1], lobes.shape[0]), 1, lobes.tobytes(), dtype="f4")
        lobe_t.filter = (moderngl.LINEAR, moderngl.LINEAR)   # rows are sampled at their centres
        lobe_t.repeat_x = lobe_t.repeat_y = False
        res.append(lobe_t)
        shadow_fbos = []
        for ly, tl in ((lay, tile), (amb_lay, amb_tile)):
            size = (ly[0] * tl, ly[1] * tl) if ly[2] else (1, 1)
            atlas = ctx.texture(size, 1, dtype="f4")
            atlas.filter = (moderngl.NEAREST, moderngl.NEAREST)
            atlas.repeat_x = atlas.repeat_y = False
            atlas_depth = ctx.depth_renderbuffer(size)
            sfbo = ctx.framebuffer([atlas], atlas_depth)
            res += [atlas, atlas_depth, sfbo]
            shadow_fbos.append((atlas, sfbo))
        G = scene.ambient_ground_size if m and scene.ground else 1
        gao_t = ctx.texture((G, G), 4, dtype="f4")
        gao_t.filter = (moderngl.LINEAR, moderngl.LINEAR)
        gao_t.repeat_x = gao_t.repeat_y = False
        gao_fbo = ctx.framebuffer([gao_t])
        res += [gao_t, gao_fbo]
        targets = [ctx.texture((W, H), 4, dtype="f4") for _ in range(3)]
        depth = ctx.depth_renderbuffer((W, H))
        fbo = ctx.framebuffer(targets, depth)
        res += targets + [depth, fbo]

        sprog = _program(ctx, "shadow")
        oprog = _program(ctx, "object")
        gprog = _program(ctx, "ground")
        aprog = _program(ctx, "groundao")
        vaos = []
        for o, m_, model, _ in items:
            pos, nrm, idx = _indexed(m_.positions, m_.normals)
            vbo_p = ctx.buffer(pos.tobytes())
            vbo_n = ctx.buffer(nrm.tobytes())
            ibo = ctx.buffer(idx.tobytes())
            va = ctx.vertex_array(oprog, [(vbo_p, "3f", "in_pos"), (vbo_n, "3f", "in_nrm")], index_buffer=ibo,
                                  index_element_size=4)
            vs = ctx.vertex_array(sprog, [(vbo_p, "3f", "in_pos")], index_buffer=ibo, index_element_size=4)
            res += [vbo_p, vbo_n, ibo, va, vs]
            vaos.append((o, model, va, vs))
        gvao = ctx.vertex_array(gprog, [])
        avao = ctx.vertex_array(aprog, [])
        res += [gvao, avao]

        for prog in (oprog, gprog, aprog):
            _set(prog, "u_nlights", k)
            _set(prog, "u_nambient", m)
            _set(prog, "u_bcentre", tuple(centre))
            _set(prog, "u_bradius", R)
            _set(prog, "u_use_sh", int(bool(use_sh)))
            if use_sh and "u_sh" in prog:
                prog["u_sh"].write(products.sh_irradiance_over_pi.astype(np.float32).tobytes())
            _set(prog, "u_irr", 0)
            _set(prog, "u_atlas", 1)
            _set(prog, "u_atlas_amb", 5)
            _set(prog, "u_src", 6)
            _set(prog, "u_gao", 8)
            _set(prog, "u_gao_extent", GAO_EXTENT * R)
            _set(prog, "u_cam_pos", tuple(cam_pos))
            _set(prog, "u_viewproj", viewproj)
        _set(aprog, "u_gao_size", G)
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
        _set(oprog, "u_lobe", 7)
        _set(oprog, "u_nlevels", nlev)
        sources = [(lights, lay, tile, shadow_fbos[0][1]), (sky, amb_lay, amb_tile, shadow_fbos[1][1])]

        def draw() -> None:
            ctx.enable(moderngl.DEPTH_TEST)
            ctx.disable(moderngl.CULL_FACE)
            ctx.depth_func = "<"
            for group, ly, tl, sfbo in sources:
                if not group:
                    continue
                sfbo.use()
                sfbo.clear(1e30, 1e30, 1e30, 1e30, depth=1.0)
                for i, lt in enumerate(group):
                    sfbo.viewport = ((i % ly[0]) * tl, (i // ly[0]) * tl, tl, tl)
                    e1, e2 = _light_basis(lt.direction)
                    _set(sprog, "u_L", tuple(lt.direction))
                    _set(sprog, "u_e1", tuple(e1))
                    _set(sprog, "u_e2", tuple(e2))
                    _set(sprog, "u_c", tuple(centre))
                    _set(sprog, "u_R", R)
                    for _, model, _, vs in vaos:
                        _set(sprog, "u_model", model)
                        vs.render(moderngl.TRIANGLES)
            shadow_fbos[0][0].use(1)
            shadow_fbos[1][0].use(5)
            src_t.use(6)
            if m and scene.ground:
                # sky occlusion of the ground, once in ground space (smooth: a small texture suffices)
                ctx.disable(moderngl.DEPTH_TEST)
                gao_fbo.use()
                gao_fbo.viewport = (0, 0, G, G)
                avao.render(moderngl.TRIANGLES, vertices=3)
                ctx.enable(moderngl.DEPTH_TEST)
            fbo.use()
            fbo.viewport = (0, 0, W, H)
            fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            tex["irr"].use(0)
            shadow_fbos[0][0].use(1)
            dfg_t.use(4)
            shadow_fbos[1][0].use(5)
            lobe_t.use(7)
            gao_t.use(8)
            ctx.depth_func = "1"
            gvao.render(moderngl.TRIANGLES, vertices=3)
            ctx.depth_func = "<"
            for (o, model, va, _), (a, b, t) in zip(vaos, brackets):
                spec_tex[a].use(2)
                spec_tex[b].use(3)
                _set(oprog, "u_spec_t", t)
                _set(oprog, "u_level_a", a)
                _set(oprog, "u_level_b", b)
                if "u_spec_poles" in oprog:
                    oprog["u_spec_poles"].write(np.concatenate([spec_poles[a], spec_poles[b]]).astype(np.float32).tobytes())
                _set(oprog, "u_model", model)
                _set(oprog, "u_normal_mat", np.linalg.inv(model[:3, :3]).T)
                _set(oprog, "u_albedo", tuple(float(x) for x in o.material.albedo))
                _set(oprog, "u_roughness", float(o.material.roughness))
                _set(oprog, "u_metalness", float(o.material.metalness))
                # closed solids never show their inner side: skip the opposite normal's sky occlusion
                _set(oprog, "u_sky_back", int(o.kind in ("plane", "obj")))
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
                   ((gw[..., 3] > 0.5) & ~mask).astype(np.float32), times, timer, m)


def median_time(b: Buffers) -> float:
    return float(statistics.median(b.frame_times_s))
