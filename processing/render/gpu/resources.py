"""GL resources of a frame: shader programs, textures, framebuffers and vertex arrays (moderngl).

Everything made for a frame is recorded in a ``Resources`` list and released together, in reverse
order, when the frame is read back (or fails). Texture units are fixed per sampler (``UNITS``).
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from importlib import resources

import numpy as np

from processing.render.gpu.geometry import Atlas, indexed

UNITS = {"u_irr": 0, "u_atlas": 1, "u_spec_a": 2, "u_spec_b": 3, "u_dfg": 4, "u_atlas_amb": 5, "u_src": 6,
         "u_lobe": 7, "u_gao": 8}
"""The texture unit each sampler uniform reads (the same in every program)."""

_programs: dict = {}


def _source(name: str) -> str:
    """A shader's GLSL with its ``#include "file"`` lines expanded (files in processing/render/shaders)."""
    text = resources.files("processing.render").joinpath("shaders", name).read_text()
    return re.sub(r'^#include "([\w.]+)"$', lambda m: _source(m.group(1)), text, flags=re.M)


def program(ctx, name: str):
    """The program of ``name.vert.glsl`` and ``name.frag.glsl``, compiled once per context."""
    key = (id(ctx), name)
    if key not in _programs:
        _programs[key] = ctx.program(vertex_shader=_source(f"{name}.vert.glsl"), fragment_shader=_source(f"{name}.frag.glsl"))
    return _programs[key]


def set_uniform(prog, name: str, value) -> None:
    """Set a uniform if the compiler kept it; numpy arrays are written as float32 (column-major)."""
    if name not in prog:
        return
    u = prog[name]
    if isinstance(value, np.ndarray):
        u.write(np.ascontiguousarray(value.T if value.ndim == 2 else value, dtype=np.float32).tobytes())
    else:
        u.value = value


def write_array(prog, name: str, values: np.ndarray) -> None:
    """Write a uniform array (vec3[n] and the like) as float32, if the compiler kept it."""
    if name in prog:
        prog[name].write(np.asarray(values).astype(np.float32).tobytes())


@dataclass
class Resources:
    """GL objects to release together (in reverse order of creation)."""

    objects: list = field(default_factory=list)

    def add(self, obj):
        """Record ``obj``; returns it."""
        self.objects.append(obj)
        return obj

    def extend(self, *objs) -> None:
        self.objects.extend(objs)

    def release(self) -> None:
        for r in reversed(self.objects):
            r.release()
        self.objects.clear()


def _sampling(tex, linear: bool, repeat_x: bool | None = None, repeat_y: bool | None = None):
    import moderngl

    f = moderngl.LINEAR if linear else moderngl.NEAREST
    tex.filter = (f, f)
    if repeat_x is not None:
        tex.repeat_x, tex.repeat_y = repeat_x, repeat_y
    return tex


def equirect_texture(ctx, res: Resources, img: np.ndarray):
    """An RGB float equirect map, bilinear, wrapping in azimuth only."""
    h, w = img.shape[:2]
    t = ctx.texture((w, h), 3, np.ascontiguousarray(img, dtype=np.float32).tobytes(), dtype="f4")
    return res.add(_sampling(t, True, True, False))


def table_texture(ctx, res: Resources, table: np.ndarray, *, linear: bool, clamp: bool):
    """A float table (rows, columns[, components]) as a texture: one texel per entry, filtered
    ``linear`` (else nearest), clamped at the edges if ``clamp`` (else repeating)."""
    rows, cols = table.shape[:2]
    comps = table.shape[2] if table.ndim == 3 else 1
    t = ctx.texture((cols, rows), comps, np.ascontiguousarray(table, dtype=np.float32).tobytes(), dtype="f4")
    return res.add(_sampling(t, linear, *((False, False) if clamp else (None, None))))


def shadow_atlas(ctx, res: Resources, at: Atlas):
    """(depth texture, framebuffer) of a shadow atlas: light-space depth in a float texture, with
    a depth buffer for the nearest-surface test."""
    tex = _sampling(ctx.texture(at.size, 1, dtype="f4"), False, False, False)
    depth = ctx.depth_renderbuffer(at.size)
    fbo = ctx.framebuffer([tex], depth)
    res.extend(tex, depth, fbo)
    return tex, fbo


def ground_occlusion_target(ctx, res: Resources, size: int):
    """(texture, framebuffer) of the ground-space sky occlusion, size x size RGBA float, bilinear."""
    tex = _sampling(ctx.texture((size, size), 4, dtype="f4"), True, False, False)
    fbo = ctx.framebuffer([tex])
    res.extend(tex, fbo)
    return tex, fbo


def frame_targets(ctx, res: Resources, width: int, height: int):
    """(three RGBA float targets, framebuffer with depth): object, ground with and without objects."""
    targets = [ctx.texture((width, height), 4, dtype="f4") for _ in range(3)]
    depth = ctx.depth_renderbuffer((width, height))
    fbo = ctx.framebuffer(targets, depth)
    res.extend(*targets, depth, fbo)
    return targets, fbo


def mesh_arrays(ctx, res: Resources, object_prog, shadow_prog, positions: np.ndarray, normals: np.ndarray):
    """(object vertex array, shadow vertex array) of a mesh, sharing its indexed vertex buffers."""
    pos, nrm, idx = indexed(positions, normals)
    vbo_p = ctx.buffer(pos.tobytes())
    vbo_n = ctx.buffer(nrm.tobytes())
    ibo = ctx.buffer(idx.tobytes())
    va = ctx.vertex_array(object_prog, [(vbo_p, "3f", "in_pos"), (vbo_n, "3f", "in_nrm")], index_buffer=ibo,
                          index_element_size=4)
    vs = ctx.vertex_array(shadow_prog, [(vbo_p, "3f", "in_pos")], index_buffer=ibo, index_element_size=4)
    res.extend(vbo_p, vbo_n, ibo, va, vs)
    return va, vs
