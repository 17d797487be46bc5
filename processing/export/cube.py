"""Cube-map exports (format ``cube``), and the cube faces the ``ktx2`` export shares.

Writes, for the radiance, the residual (the map without the extracted lights), the irradiance (E/pi)
and each specular level, six face EXRs ``<map>_cube_<face>.exr`` (face in ``px nx py ny pz nz``) and
one horizontal cross ``<map>_cross.exr``; ``<map>`` is ``radiance``, ``radiance_residual``,
``irradiance`` or ``specular_rNNNN`` (roughness x 1000, as the products name the level). float32
RGB, scene-linear, the units of the products' maps.

Conventions (docs/interop.md carries the same text for users):

* Cube frame. Faces are those of the KTX 2.0 specification (section "faceCount" and its appendix
  "Cubemap Orientation"), which are the Vulkan / OpenGL / Direct3D cube samplers' faces: in the order
  +X, -X, +Y, -Y, +Z, -Z of a *left-handed* frame with +Y up, +Z forward and +X on the right.
  lightrig's world is right-handed with +Y up, -Z forward and +X on the right, so the cube direction
  of world direction d = (x, y, z) is c = (x, y, -z): forward to forward, right to right, up to up.
  ``pz`` is the view forward (world -Z), ``nz`` the view back (world +Z), ``px``/``nx`` right/left,
  ``py``/``ny`` up/down. Looked at from inside, every face is the view in that direction, not a
  mirror image.
* Texels. Face f's texel (row i from the top, column j from the left, size N) has the face
  coordinates s = (2 j + 1) / N - 1, t = (2 i + 1) / N - 1 and looks along the cube direction of the
  OpenGL major-axis table (``processing.sphere.cubemap``): +X (1, -t, -s), -X (-1, -t, s),
  +Y (s, 1, t), -Y (s, -1, -t), +Z (s, -t, 1), -Z (-s, -t, -1). Row 0 is the first row in memory
  (t = 0 of the samplers), KTX's ``rd`` orientation. On the forward face (pz), +X world is to the
  right and +Y up.
* Horizontal cross, 4 N wide, 3 N tall, N x N cells, empty cells black::

        .    py   .    .
        nx   pz   px   nz
        .    ny   .    .

  i.e. in world axes the middle row is -X, -Z, +X, +Z (left, forward, right, back), with +Y above
  and -Y below the forward view; every face upright as stored, neighbouring cells sharing their
  edges: the common horizontal cross of HDR cube-map tools. Each face's (up, right) in world axes:
  px (+Y, +Z), nx (+Y, -Z), py (+Z, +X), ny (-Z, +X), pz (+Y, +X), nz (+Y, -X).
* Resampling. Face size N: the smallest power of two at least H / 2 for an H-row map (so a 512-row
  map gives 256-texel faces; at most ``MAX_FACE``, Vulkan's least maxImageDimensionCube). A map more
  than 8 N rows tall is first reduced to 8 N rows by area-weighted (flux-preserving) resampling
  (``equirect.resample_area``); each texel is then the solid-angle-weighted mean of ss x ss bilinear
  sub-samples (``cubemap.from_equirect``), ss = clamp(ceil(h / N), 2, 8) for the h rows sampled:
  about two sub-samples per source pixel across, so every texel averages the pixels it covers.
* Residual: ``radiance_residual.exr`` where the products have one; older products without it
  export the radiance under the residual's name (logged), which then still holds the lights.
"""
from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np

from processing.errors import InputError
from processing.formats.image_files import write_exr
from processing.formats.products import read_equirect
from processing.sphere import cubemap, equirect

log = logging.getLogger(__name__)

FACE_NAMES = ("px", "nx", "py", "ny", "pz", "nz")  # +X, -X, +Y, -Y, +Z, -Z of the cube frame
# Cube direction c of world direction d (module docstring): its own inverse.
CUBE_FROM_WORLD = np.diag([1.0, 1.0, -1.0])
# (row, column) of each face's cell in the 3 x 4 horizontal cross.
CROSS_CELLS = ((1, 2), (1, 0), (0, 1), (2, 1), (1, 1), (1, 3))
MAX_FACE = 4096  # Vulkan's required minimum of maxImageDimensionCube
MAX_SUPERSAMPLE = 8


def face_size(h: int) -> int:
    """Face size for an h-row equirect map: the smallest power of two >= h / 2, at most ``MAX_FACE``."""
    return min(1 << max(math.ceil(math.log2(max(h / 2.0, 1.0))), 0), MAX_FACE)


def supersample(h: int, n: int) -> int:
    """Sub-samples a side per texel for h source rows and N-texel faces: ceil(h / N), 2 to 8.

    A face-centre texel spans 2 / N radians, a source pixel pi / h: ceil(h / N) sub-samples a side
    put about two in every source pixel across.
    """
    return int(np.clip(math.ceil(h / n), 2, MAX_SUPERSAMPLE))


def mirror_z(img: np.ndarray) -> np.ndarray:
    """The equirect map of d -> img(d_x, d_y, -d_z): an exact permutation of columns.

    z -> -z takes u to 1.5 - u (mod 1), so column j takes column (W / 2 - 1 - j) mod W; bilinear
    lookups of the result equal lookups of ``img`` at the mirrored direction.
    """
    w = img.shape[1]
    return img[:, (w // 2 - 1 - np.arange(w)) % w]


def cube_faces(img: np.ndarray, n: int) -> np.ndarray:
    """Faces (6, n, n, 3) float32 of an equirect map in the cube frame (module docstring).

    ``cubemap.from_equirect`` samples its table at world directions; handing it the z-mirrored
    map makes texel direction c look up world direction (c_x, c_y, -c_z).
    """
    src = np.asarray(img, dtype=np.float32)
    if src.shape[0] > MAX_SUPERSAMPLE * n:
        src = equirect.resample_area(src, MAX_SUPERSAMPLE * n)
    return cubemap.from_equirect(mirror_z(src), n, supersample(src.shape[0], n))


def halve(faces: np.ndarray) -> np.ndarray:
    """The next mip level of cube faces (6, N, N, C): 2 x 2 texel means weighted by solid angle."""
    n = faces.shape[1]
    if n < 2 or n % 2:
        raise ValueError(f"cannot halve {n}-texel faces")
    w = cubemap.texel_solid_angle(n).reshape(n // 2, 2, n // 2, 2)[None, ..., None]
    x = faces.astype(np.float64).reshape(6, n // 2, 2, n // 2, 2, -1)
    return ((x * w).sum(axis=(2, 4)) / w.sum(axis=(2, 4))).astype(np.float32)


def mip_chain(faces: np.ndarray) -> list[np.ndarray]:
    """``faces`` and every halving down to 1 x 1 (power-of-two faces)."""
    chain = [faces]
    while chain[-1].shape[1] > 1:
        chain.append(halve(chain[-1]))
    return chain


def horizontal_cross(faces: np.ndarray) -> np.ndarray:
    """The 3 N x 4 N horizontal cross (module docstring) of faces (6, N, N, C); empty cells 0."""
    n = faces.shape[1]
    cross = np.zeros((3 * n, 4 * n, faces.shape[3]), dtype=np.float32)
    for f, (r, c) in enumerate(CROSS_CELLS):
        cross[r * n:(r + 1) * n, c * n:(c + 1) * n] = faces[f]
    return cross


# ------------------------------------------------------------------------------ the products' maps
def radiance_map(products) -> np.ndarray:
    """The products' radiance map (maps.json ``radiance``); InputError where there is none."""
    if products.radiance_path is None:
        raise InputError("the products have no radiance map (maps.json 'radiance'); nothing to make cube faces of")
    return read_equirect(products.radiance_path, "radiance")


def residual_map(products, radiance: np.ndarray) -> np.ndarray:
    """The residual map (maps.json ``radiance_residual``), or ``radiance`` for products without one."""
    path = getattr(products, "residual_path", None)
    if path is None:
        log.warning("the products have no radiance_residual map (older products): exporting the radiance, "
                    "lights included, in its place")
        return radiance
    return read_equirect(path, "residual")


def level_name(roughness: float) -> str:
    """``specular_rNNNN``: the products' name of a specular level, without its suffix."""
    return f"specular_r{int(round(roughness * 1000)):04d}"


def write_cube_exrs(out_dir: Path, name: str, faces: np.ndarray) -> list[Path]:
    """Six face EXRs and the horizontal cross of ``faces``; returns their paths."""
    paths = [write_exr(out_dir / f"{name}_cube_{face}.exr", faces[f]) for f, face in enumerate(FACE_NAMES)]
    paths.append(write_exr(out_dir / f"{name}_cross.exr", horizontal_cross(faces)))
    return paths


def export(products, out_dir: Path) -> list[Path]:
    """Write the cube faces and crosses of the radiance, residual, irradiance and specular levels
    into ``out_dir`` (module docstring); returns the paths written."""
    radiance = radiance_map(products)
    maps = [("radiance", radiance), ("radiance_residual", residual_map(products, radiance)),
            ("irradiance", products.irradiance)] + [(level_name(r), img) for r, img in products.specular]
    written: list[Path] = []
    for name, img in maps:
        written += write_cube_exrs(out_dir, name, cube_faces(img, face_size(img.shape[0])))
    return written
