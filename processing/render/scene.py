"""Scene description: camera (OpenCV axes), objects with transforms and materials, shadows; TOML loader."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from processing.errors import InputError
from processing.render import mesh as meshes
from processing.schema import NUMBER, Schema, check_table, read_toml
from processing.sphere.poses import look_at
from processing.sphere.rotate import euler_deg


@dataclass
class Material:
    albedo: tuple = (0.8, 0.8, 0.8)
    roughness: float = 0.3
    metalness: float = 0.0

    def validate(self, what: str = "material") -> None:
        a = np.asarray(self.albedo, dtype=np.float64)
        if a.shape != (3,) or not np.isfinite(a).all() or (a < 0).any() or (a > 1).any():
            raise InputError(f"{what}: albedo must be 3 numbers in [0, 1]")
        for k in ("roughness", "metalness"):
            v = getattr(self, k)
            if not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0:
                raise InputError(f"{what}: {k} must be a number in [0, 1]")


@dataclass
class Camera:
    camera_to_world: np.ndarray = field(default_factory=lambda: look_at((0, 1, 3), (0, 0, 0)))
    width: int | None = None
    height: int | None = None
    fov_y_deg: float | None = 50.0
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None

    def intrinsics(self, width: int, height: int) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in pixels, OpenCV convention (pixel centres at integer coordinates)."""
        if self.fx is not None:
            return float(self.fx), float(self.fy), float(self.cx), float(self.cy)
        fy = (height / 2.0) / math.tan(math.radians(self.fov_y_deg) / 2.0)
        return fy, fy, (width - 1) / 2.0, (height - 1) / 2.0

    def validate(self) -> None:
        m = np.asarray(self.camera_to_world, dtype=np.float64)
        if m.shape != (4, 4) or not np.isfinite(m).all():
            raise InputError("camera: camera_to_world must be a finite 4 x 4 matrix")
        r = m[:3, :3]
        if not np.allclose(r.T @ r, np.eye(3), atol=1e-4) or np.linalg.det(r) < 0:
            raise InputError("camera: camera_to_world rotation must be orthonormal and right-handed")
        if (self.width is None) != (self.height is None):
            raise InputError("camera: give both width and height, or neither")
        if self.width is not None and not (isinstance(self.width, int) and isinstance(self.height, int)
                                           and self.width > 0 and self.height > 0):
            raise InputError("camera: width and height must be positive integers")
        intr = [self.fx, self.fy, self.cx, self.cy]
        if any(v is not None for v in intr):
            if any(v is None for v in intr):
                raise InputError("camera: give all of fx, fy, cx, cy, or use fov_y_deg")
            if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in intr) or self.fx <= 0 or self.fy <= 0:
                raise InputError("camera: fx, fy must be positive and cx, cy finite")
        elif not (isinstance(self.fov_y_deg, (int, float)) and 0 < self.fov_y_deg < 180):
            raise InputError("camera: fov_y_deg must be in (0, 180)")


KINDS = ("sphere", "box", "plane", "obj")
MAX_AMBIENT = 64


@dataclass
class SceneObject:
    kind: str = "sphere"
    radius: float = 0.5                 # sphere
    size: tuple = (1.0, 1.0, 1.0)       # box (x, y, z) or plane (x, z)
    path: str | None = None             # obj
    position: tuple = (0.0, 0.5, 0.0)
    rotation_deg: tuple = (0.0, 0.0, 0.0)
    scale: float | tuple = 1.0
    material: Material = field(default_factory=Material)

    def mesh(self) -> meshes.Mesh:
        if self.kind == "sphere":
            return meshes.sphere(self.radius)
        if self.kind == "box":
            return meshes.box(self.size)
        if self.kind == "plane":
            return meshes.plane(self.size[:2])
        return meshes.load_obj(self.path)

    def model_matrix(self) -> np.ndarray:
        s = np.broadcast_to(np.asarray(self.scale, dtype=np.float64), (3,))
        m = np.eye(4)
        m[:3, :3] = euler_deg(*self.rotation_deg) @ np.diag(s)
        m[:3, 3] = self.position
        return m

    def validate(self, what: str) -> None:
        if self.kind not in KINDS:
            raise InputError(f"{what}: unknown object type {self.kind!r} (expected one of {', '.join(KINDS)})")
        for name, n in (("position", 3), ("rotation_deg", 3)):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (n,) or not np.isfinite(v).all():
                raise InputError(f"{what}: {name} must be {n} finite numbers")
        s = np.asarray(self.scale, dtype=np.float64)
        if s.shape not in ((), (3,)) or not np.isfinite(s).all() or (s <= 0).any():
            raise InputError(f"{what}: scale must be a positive number or 3 positive numbers")
        if self.kind == "sphere" and not (isinstance(self.radius, (int, float)) and self.radius > 0):
            raise InputError(f"{what}: radius must be positive")
        if self.kind in ("box", "plane"):
            n = 3 if self.kind == "box" else 2
            v = np.asarray(self.size, dtype=np.float64)
            if v.ndim != 1 or v.shape[0] < n or not np.isfinite(v[:n]).all() or not (v[:n] > 0).all():
                raise InputError(f"{what}: size must be {n} positive numbers")
        if self.kind == "obj" and not self.path:
            raise InputError(f"{what}: an obj object needs a path")
        self.material.validate(f"{what} material")


@dataclass
class Scene:
    # None: the take's scene camera as the products record it (else Camera(), the (0, 1, 3) view),
    # so an object placed in a take's world is seen from where its frame was filmed.
    camera: Camera | None = None
    objects: list = field(default_factory=lambda: [SceneObject()])
    shadow_casters: int | None = None   # K strongest lights casting shadows; None: the scene profile's (else 1)
    shadow_map_size: int = 1024         # per light
    ambient_samples: int = 16           # sky regions casting soft occlusion (0 = none); see ambient.py
    ambient_map_size: int = 128         # shadow-map tile per sky region (soft: small tiles suffice)
    ambient_ground_size: int = 256      # ground-space sky-occlusion texture (texels per side)
    ground: bool = True                 # shadow catcher on y = 0
    ground_albedo: float = 0.18         # assumed, only for the gray-world exposure estimate

    def validate(self) -> None:
        if self.camera is not None:
            self.camera.validate()
        for i, o in enumerate(self.objects):
            o.validate(f"object {i + 1}")  # counted from 1, as --object and [[objects]] are written
        if self.shadow_casters is not None and (not isinstance(self.shadow_casters, int)
                                                or not 0 <= self.shadow_casters <= 16):
            raise InputError("shadows: casters must be an integer in [0, 16]")
        if not isinstance(self.shadow_map_size, int) or not 64 <= self.shadow_map_size <= 4096:
            raise InputError("shadows: map_size must be an integer in [64, 4096]")
        if not isinstance(self.ambient_samples, int) or not 0 <= self.ambient_samples <= MAX_AMBIENT:
            raise InputError(f"ambient: samples must be an integer in [0, {MAX_AMBIENT}]")
        if not isinstance(self.ambient_map_size, int) or not 32 <= self.ambient_map_size <= 2048:
            raise InputError("ambient: map_size must be an integer in [32, 2048]")
        if not isinstance(self.ambient_ground_size, int) or not 16 <= self.ambient_ground_size <= 2048:
            raise InputError("ambient: ground_map_size must be an integer in [16, 2048]")
        if not (isinstance(self.ground_albedo, (int, float)) and 0 < self.ground_albedo <= 1):
            raise InputError("ground: albedo must be in (0, 1]")


def default_scene() -> Scene:
    """A 1 m sphere resting on the ground at the origin, seen by the take's scene camera (or, when
    the products record none, from (0, 1, 3) looking at the origin)."""
    return Scene()


def with_products_defaults(scene: Scene, meta: dict) -> Scene:
    """``scene`` with what it leaves open (``camera``, ``shadow_casters`` None) taken from the
    products' ``maps.json`` (``meta``): the take's scene camera (intrinsics and pose) and the scene
    profile's shadow casters; without them the (0, 1, 3) view and one caster. A copy; ``scene`` is
    unchanged."""
    from dataclasses import replace

    camera, casters = scene.camera, scene.shadow_casters
    if camera is None:
        camera = Camera()
        cam = meta.get("scene_camera") or {}
        intr, pose = cam.get("intrinsics"), cam.get("camera_to_world")
        if isinstance(intr, dict) and pose is not None and all(k in intr for k in ("fx", "fy", "cx", "cy")):
            camera = Camera(camera_to_world=np.asarray(pose, dtype=np.float64), width=intr.get("width"),
                            height=intr.get("height"), fov_y_deg=None, fx=float(intr["fx"]), fy=float(intr["fy"]),
                            cx=float(intr["cx"]), cy=float(intr["cy"]))
    if casters is None:
        planned = (meta.get("plan") or {}).get("shadow_casters")
        casters = planned if isinstance(planned, int) and not isinstance(planned, bool) and 0 <= planned <= 16 else 1
    return replace(scene, camera=camera, shadow_casters=casters)


# ---------------------------------------------------------------- TOML
NUMBER_OR_LIST = (*NUMBER, list)  # one value for all components, or one per component
SUBTABLE = object  # checked as a table of its own (``_table``), which names it in its messages
_TOP = {"camera": SUBTABLE, "objects": list, "shadows": SUBTABLE, "ambient": SUBTABLE, "ground": SUBTABLE}
_CAMERA = {"width": int, "height": int, "fov_y_deg": NUMBER, "fx": NUMBER, "fy": NUMBER, "cx": NUMBER, "cy": NUMBER,
           "eye": list, "target": list, "up": list, "camera_to_world": list}
_OBJECT = {"type": str, "radius": NUMBER, "size": list, "path": str, "position": list, "rotation_deg": list,
           "scale": NUMBER_OR_LIST, "material": SUBTABLE}
_MATERIAL = {"albedo": NUMBER_OR_LIST, "roughness": NUMBER, "metalness": NUMBER}
_SHADOWS = {"casters": int, "map_size": int}
_AMBIENT = {"samples": int, "map_size": int, "ground_map_size": int}
_GROUND = {"enabled": bool, "albedo": NUMBER}


def _table(value, schema: Schema, where: str, source) -> dict:
    """``value`` as the scene table ``where`` (``camera``, ``objects[0].material``; '' for the top
    level): a table whose keys are all in ``schema``, each value of its type (``check_table``).

    An unknown key is named by its dotted path in the scene (``unknown key ambient.rays``); the
    shape and range of each value is ``Scene.validate``'s to check.
    """
    if isinstance(value, dict):
        unknown = sorted(set(value) - set(schema))
        if unknown:
            raise InputError(f"{source}: unknown key {where + '.' if where else ''}{unknown[0]} "
                             f"(allowed: {', '.join(sorted(schema))})")
    return check_table(value, schema, f"[{where}]" if where else "the top level", source)


def object_from_table(ot: dict, what: str, source, base_dir: Path) -> SceneObject:
    """One object from a TOML-shaped table (``type``, ``radius``, ``position``, ..., ``material``)."""
    _table(ot, _OBJECT, what, source)
    o = SceneObject(kind=ot.get("type", "sphere"))
    for k in ("radius", "position", "rotation_deg", "scale"):
        if k in ot:
            setattr(o, k, ot[k])
    if "size" in ot:
        o.size = tuple(ot["size"])
    if "path" in ot:
        p = Path(ot["path"])
        o.path = str(p if p.is_absolute() else base_dir / p)
    m = dict(_table(ot.get("material", {}), _MATERIAL, f"{what}.material", source))
    if "albedo" in m:
        a = m["albedo"]
        m["albedo"] = (float(a),) * 3 if isinstance(a, (int, float)) else tuple(a)
    o.material = Material(**m)
    return o


def parse_object_spec(spec: str) -> dict:
    """``"sphere radius=0.3 position=0.5,0.3,0 roughness=0.2"`` or ``"mesh.obj scale=0.5"`` -> a table.

    The first word is the type (sphere, box, plane) or a Wavefront .obj path; the rest are
    key=value pairs with the scene TOML's object keys, numbers separated by commas; albedo,
    roughness and metalness go to the material.
    """
    words = spec.split()
    if not words:
        raise InputError("--object needs a type (sphere, box, plane) or an .obj path")
    head, rest = words[0], words[1:]
    table: dict = {"type": "obj", "path": head} if head.lower().endswith(".obj") else {"type": head}
    for w in rest:
        if "=" not in w:
            raise InputError(f"--object {spec!r}: expected key=value, got {w!r}")
        k, v = w.split("=", 1)
        try:
            nums = [float(x) for x in v.split(",")]
        except ValueError:
            raise InputError(f"--object {spec!r}: {k} must be numbers, got {v!r}") from None
        val = nums[0] if len(nums) == 1 and k not in ("position", "rotation_deg", "size") else nums
        if k in _MATERIAL:
            table.setdefault("material", {})[k] = val
        else:
            table[k] = val
    return table


def _camera(cam: dict, path: Path) -> Camera:
    c = Camera()
    if "camera_to_world" in cam:
        if any(k in cam for k in ("eye", "target", "up")):
            raise InputError(f"{path}: camera: give camera_to_world or eye/target/up, not both")
        c.camera_to_world = np.asarray(cam["camera_to_world"], dtype=np.float64)
    else:
        c.camera_to_world = look_at(cam.get("eye", (0, 1, 3)), cam.get("target", (0, 0, 0)), cam.get("up", (0, 1, 0)))
    for k in ("width", "height", "fov_y_deg", "fx", "fy", "cx", "cy"):
        if k in cam:
            setattr(c, k, cam[k])
    return c


def load_scene(path: str | Path) -> Scene:
    """Load a scene TOML file (format in docs/rendering.md); unknown keys are rejected by name."""
    path = Path(path)
    try:
        doc = read_toml(path, "scene file")
    except OSError as exc:
        raise InputError(f"cannot read scene {path}: {exc}") from None
    if not isinstance(doc.get("objects", []), list):
        raise InputError(f"{path}: objects must be an array of tables ([[objects]])")
    _table(doc, _TOP, "", path)
    scene = Scene(objects=[])
    try:
        if "camera" in doc:  # without [camera], the take's scene camera (``with_products_defaults``)
            scene.camera = _camera(_table(doc["camera"], _CAMERA, "camera", path), path)
        objs = doc.get("objects", [{}])
        for i, ot in enumerate(objs):
            scene.objects.append(object_from_table(ot, f"object {i + 1}", path, path.parent))
        sh = _table(doc.get("shadows", {}), _SHADOWS, "shadows", path)
        scene.shadow_casters = sh.get("casters", scene.shadow_casters)
        scene.shadow_map_size = sh.get("map_size", scene.shadow_map_size)
        am = _table(doc.get("ambient", {}), _AMBIENT, "ambient", path)
        scene.ambient_samples = am.get("samples", scene.ambient_samples)
        scene.ambient_map_size = am.get("map_size", scene.ambient_map_size)
        scene.ambient_ground_size = am.get("ground_map_size", scene.ambient_ground_size)
        gr = _table(doc.get("ground", {}), _GROUND, "ground", path)
        scene.ground = bool(gr.get("enabled", True))
        scene.ground_albedo = gr.get("albedo", scene.ground_albedo)
        scene.validate()
    except InputError as exc:
        msg = str(exc)
        raise InputError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None
    except (TypeError, ValueError) as exc:
        raise InputError(f"{path}: bad value ({exc})") from None
    return scene
