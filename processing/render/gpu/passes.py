"""The render passes of one frame, in the order ``draw`` runs them.

1. ``shadow_pass``: light-space depth of the objects into a shadow atlas, one tile per light
   (once for the caster lights, once for the sky regions).
2. ``ground_occlusion_pass``: the sky regions' occlusion of the ground, in ground space.
3. ``ground_pass``: the shadow catcher, a full-screen triangle ray-cast onto y = 0, into the
   "ground with objects" and "ground without" targets.
4. ``object_pass``: the objects' radiance and coverage.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from processing.render.gpu.geometry import Atlas, Frame, light_basis
from processing.render.gpu.resources import UNITS, set_uniform, write_array

GAO_EXTENT = 6.0     # ground sky-occlusion texture: half side in bounding radii of the objects


@dataclass
class Programs:
    shadow: object
    object: object
    ground: object
    groundao: object

    @property
    def shading(self) -> tuple:
        """The programs that shade with the maps and the sources (all but the shadow one)."""
        return self.object, self.ground, self.groundao


@dataclass
class ShadowGroup:
    """Lights sharing one shadow atlas."""

    lights: list
    atlas: Atlas
    texture: object
    fbo: object


@dataclass
class DrawItem:
    """One object as the passes draw it."""

    obj: object  # scene.SceneObject
    model: np.ndarray  # (4, 4) object to world
    va: object  # vertex array for the object program
    vs: object  # vertex array for the shadow program
    levels: tuple[int, int, float]  # the specular levels (a, b) it interpolates, and the weight of b


@dataclass
class FrameGL:
    """Everything the passes of one frame bind or draw."""

    progs: Programs
    irradiance: object  # E/pi equirect texture
    specular: list  # one equirect texture per specular level
    dfg: object  # split-sum (scale, bias) table
    sources: object  # sources.source_table: a row per caster light, then per sky region
    lobes: object  # sources.lobe_table: the lights' shares of each specular lobe
    casters: ShadowGroup
    sky: ShadowGroup
    gao: object  # ground-space sky occlusion, gao_size texels a side
    gao_fbo: object
    gao_size: int
    targets: list  # object, ground with objects, ground without (RGBA float)
    fbo: object
    items: list[DrawItem]
    ground_va: object
    groundao_va: object
    ground_occlusion: bool  # sky regions and a ground: run the ground occlusion pass


def configure(gl: FrameGL, f: Frame, *, sh_irradiance_over_pi: np.ndarray | None, irr_poles: np.ndarray,
              ground: bool) -> None:
    """The uniforms that stay fixed over the frame: counts, bounds, camera, samplers' units and
    the diffuse terms (SH9 when ``sh_irradiance_over_pi`` is given, else the irradiance map)."""
    k, m = len(gl.casters.lights), len(gl.sky.lights)
    for prog in gl.progs.shading:
        set_uniform(prog, "u_nlights", k)
        set_uniform(prog, "u_nambient", m)
        set_uniform(prog, "u_bcentre", tuple(f.centre))
        set_uniform(prog, "u_bradius", f.tile_half)
        set_uniform(prog, "u_use_sh", int(sh_irradiance_over_pi is not None))
        if sh_irradiance_over_pi is not None:
            write_array(prog, "u_sh", sh_irradiance_over_pi)
        for sampler, unit in UNITS.items():  # each program has only some of them
            set_uniform(prog, sampler, unit)
        set_uniform(prog, "u_gao_extent", GAO_EXTENT * f.tile_half)
        set_uniform(prog, "u_cam_pos", tuple(f.cam_pos))
        set_uniform(prog, "u_viewproj", f.viewproj)
    set_uniform(gl.progs.groundao, "u_gao_size", gl.gao_size)
    gprog, oprog = gl.progs.ground, gl.progs.object
    set_uniform(gprog, "u_cam_rot", f.camera_to_world[:3, :3])
    set_uniform(gprog, "u_intr", f.intrinsics)
    set_uniform(gprog, "u_ground", int(bool(ground)))
    for prog in (oprog, gprog):
        write_array(prog, "u_irr_poles", irr_poles)
    set_uniform(oprog, "u_nlevels", len(gl.specular))


def shadow_pass(p: Programs, group: ShadowGroup, items: list[DrawItem], f: Frame) -> None:
    """Depth along each light of the group, orthographic over the objects' bounds, into its tile."""
    import moderngl

    sprog = p.shadow
    group.fbo.use()
    group.fbo.clear(1e30, 1e30, 1e30, 1e30, depth=1.0)
    for i, lt in enumerate(group.lights):
        group.fbo.viewport = group.atlas.viewport(i)
        e1, e2 = light_basis(lt.direction)
        set_uniform(sprog, "u_L", tuple(lt.direction))
        set_uniform(sprog, "u_e1", tuple(e1))
        set_uniform(sprog, "u_e2", tuple(e2))
        set_uniform(sprog, "u_c", tuple(f.centre))
        set_uniform(sprog, "u_R", f.tile_half)
        for it in items:
            set_uniform(sprog, "u_model", it.model)
            it.vs.render(moderngl.TRIANGLES)


def ground_occlusion_pass(ctx, gl: FrameGL) -> None:
    """The sky regions' occlusion of the ground once, in ground space (it is smooth: a small
    texture suffices), for the ground pass to read."""
    import moderngl

    ctx.disable(moderngl.DEPTH_TEST)
    gl.gao_fbo.use()
    gl.gao_fbo.viewport = (0, 0, gl.gao_size, gl.gao_size)
    gl.groundao_va.render(moderngl.TRIANGLES, vertices=3)
    ctx.enable(moderngl.DEPTH_TEST)


def ground_pass(ctx, gl: FrameGL) -> None:
    """The catcher: a full-screen triangle that always passes the depth test (and writes the
    ground's depth, so the objects in front of it still win)."""
    import moderngl

    ctx.depth_func = "1"
    gl.ground_va.render(moderngl.TRIANGLES, vertices=3)
    ctx.depth_func = "<"


def object_pass(gl: FrameGL, spec_poles: list[np.ndarray]) -> None:
    """Each object with its material and its two bracketing specular levels."""
    import moderngl

    oprog = gl.progs.object
    for it in gl.items:
        a, b, t = it.levels
        gl.specular[a].use(UNITS["u_spec_a"])
        gl.specular[b].use(UNITS["u_spec_b"])
        set_uniform(oprog, "u_spec_t", t)
        set_uniform(oprog, "u_level_a", a)
        set_uniform(oprog, "u_level_b", b)
        write_array(oprog, "u_spec_poles", np.concatenate([spec_poles[a], spec_poles[b]]))
        set_uniform(oprog, "u_model", it.model)
        set_uniform(oprog, "u_normal_mat", np.linalg.inv(it.model[:3, :3]).T)
        m = it.obj.material
        set_uniform(oprog, "u_albedo", tuple(float(x) for x in m.albedo))
        set_uniform(oprog, "u_roughness", float(m.roughness))
        set_uniform(oprog, "u_metalness", float(m.metalness))
        # closed solids never show their inner side: skip the opposite normal's sky occlusion
        set_uniform(oprog, "u_sky_back", int(it.obj.kind in ("plane", "obj")))
        it.va.render(moderngl.TRIANGLES)


def draw(ctx, gl: FrameGL, f: Frame, spec_poles: list[np.ndarray]) -> None:
    """One frame: every pass, into ``gl.fbo``'s three targets."""
    import moderngl

    ctx.enable(moderngl.DEPTH_TEST)
    ctx.disable(moderngl.CULL_FACE)
    ctx.depth_func = "<"
    for group in (gl.casters, gl.sky):
        if group.lights:
            shadow_pass(gl.progs, group, gl.items, f)
    gl.casters.texture.use(UNITS["u_atlas"])
    gl.sky.texture.use(UNITS["u_atlas_amb"])
    gl.sources.use(UNITS["u_src"])
    if gl.ground_occlusion:
        ground_occlusion_pass(ctx, gl)
    gl.fbo.use()
    gl.fbo.viewport = (0, 0, f.width, f.height)
    gl.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
    gl.irradiance.use(UNITS["u_irr"])
    gl.casters.texture.use(UNITS["u_atlas"])
    gl.dfg.use(UNITS["u_dfg"])
    gl.sky.texture.use(UNITS["u_atlas_amb"])
    gl.lobes.use(UNITS["u_lobe"])
    gl.gao.use(UNITS["u_gao"])
    ground_pass(ctx, gl)
    object_pass(gl, spec_poles)
