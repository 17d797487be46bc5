"""KTX 2.0 cube maps (format ``ktx2``) and the container writer, from the KTX 2.0 specification
(Khronos, KTX File Format Specification version 2.0, https://registry.khronos.org/KTX/specs/2.0/).

Writes, each a cube map (faceCount 6) of uncompressed ``VK_FORMAT_R16G16B16A16_SFLOAT`` texels
(alpha 1), scene-linear, in the products' units:

* ``radiance.ktx2`` and ``radiance_residual.ktx2``: the radiance and the residual (the map without
  the extracted lights; the radiance for older products without one), faces N = the smallest power
  of two >= H / 2 of the H-row map, with a full mip chain down to 1 x 1: each level the 2 x 2
  solid-angle-weighted mean of the one above (an ordinary minification chain, not prefiltered).
* ``specular.ktx2``: the products' specular levels as one mip chain: mip k is the k-th roughness
  level (sorted) resampled to faces N0 >> k, N0 = the smallest power of two >= h0 / 2 of level 0's
  h0 rows, raised if needed so the last level keeps a texel. The roughness of every mip is in the
  key/value data, ``lightrig.roughness`` (a JSON list, mip 0 first): with the default levels
  (0, 0.25, 0.5, 0.75, 1) mip k is roughness k / (levels - 1), the mapping most IBL shaders assume.
* ``irradiance.ktx2``: E / pi (the radiance of a white Lambertian surface), one level.

Faces, their order and the cube frame are ``processing.export.cube``'s: KTX's left-handed cube frame
(+Y up, +Z forward, +X right) is lightrig's world with z mirrored, c = (x, y, -z), so a shader looks
up world direction d at ``vec3(d.x, d.y, -d.z)``; rows top first (orientation ``rd``, as the
specification requires of cube maps). Values beyond float16's 65504 are clamped there (never Inf);
how many were is in ``lightrig.map``'s ``clamped_values`` and the log.

File layout (all little-endian): the identifier; the header (vkFormat 97, typeSize 2, pixelWidth =
pixelHeight = N, pixelDepth 0, layerCount 0, faceCount 6, levelCount, supercompressionScheme 0); the
index (no supercompression global data: sgdByteOffset = sgdByteLength = 0); the level index, mip 0
first; the data format descriptor (one basic block: RGBSDA, BT.709 primaries, linear transfer,
straight alpha, one 8-byte plane, four 16-bit samples R, G, B, A at bit offsets 0, 16, 32, 48, each
FLOAT | SIGNED with sampleLower / sampleUpper the float32 bits of -1.0 / 1.0, as the Khronos Data
Format Specification gives SFLOAT samples); the key/value data sorted by key, each entry padded to 4
bytes (``KTXorientation`` "rd", ``KTXwriter``, ``lightrig.map``, ``lightrig.roughness``); then the
levels from the smallest to mip 0, each starting on a multiple of lcm(texel block size 8, 4) = 8
(mipPadding), every level's faces +X, -X, +Y, -Y, +Z, -Z, rows top first, RGBA texels.
"""
from __future__ import annotations

import json
import logging
import struct
from pathlib import Path

import numpy as np

from processing.errors import InputError
from processing.export import cube
from processing.formats.image_files import HALF_MAX

log = logging.getLogger(__name__)

IDENTIFIER = bytes([0xAB, 0x4B, 0x54, 0x58, 0x20, 0x32, 0x30, 0xBB, 0x0D, 0x0A, 0x1A, 0x0A])  # «KTX 20»\r\n\x1A\n
VK_FORMAT_R16G16B16A16_SFLOAT = 97
TYPE_SIZE = 2  # bytes of one component (float16)
TEXEL_BYTES = 8
LEVEL_ALIGNMENT = 8  # lcm(texel block size 8, 4)
HEADER_BYTES = 12 + 9 * 4 + 4 * 4 + 2 * 8  # identifier, header, index = 80
LEVEL_INDEX_ENTRY = 3 * 8

# Khronos Data Format Specification 1.3+ constants of the basic descriptor block.
KHR_DF_VERSIONNUMBER_1_3 = 2
KHR_DF_MODEL_RGBSDA = 1
KHR_DF_PRIMARIES_BT709 = 1
KHR_DF_TRANSFER_LINEAR = 1
KHR_DF_FLAG_ALPHA_STRAIGHT = 0
KHR_DF_CHANNEL_RGBSDA = (0, 1, 2, 15)  # red, green, blue, alpha
KHR_DF_SAMPLE_DATATYPE_SIGNED = 0x40
KHR_DF_SAMPLE_DATATYPE_FLOAT = 0x80
FLOAT_MINUS_ONE = 0xBF800000
FLOAT_ONE = 0x3F800000


def _writer() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return f"lightrig {version('lightrig')}"
    except PackageNotFoundError:
        return "lightrig"


def _align(offset: int, to: int) -> int:
    return -(-offset // to) * to


def data_format_descriptor() -> bytes:
    """The DFD (dfdTotalSize and one basic descriptor block) of R16G16B16A16_SFLOAT."""
    samples = b"".join(
        struct.pack("<HBBI II", 16 * i, 16 - 1, ch | KHR_DF_SAMPLE_DATATYPE_FLOAT | KHR_DF_SAMPLE_DATATYPE_SIGNED,
                    0, FLOAT_MINUS_ONE, FLOAT_ONE)
        for i, ch in enumerate(KHR_DF_CHANNEL_RGBSDA))
    block_size = 24 + len(samples)
    block = struct.pack("<IHH4B4B8B",
                        0,  # vendorId KHRONOS (17 bits), descriptorType BASICFORMAT (15 bits)
                        KHR_DF_VERSIONNUMBER_1_3, block_size,
                        KHR_DF_MODEL_RGBSDA, KHR_DF_PRIMARIES_BT709, KHR_DF_TRANSFER_LINEAR, KHR_DF_FLAG_ALPHA_STRAIGHT,
                        0, 0, 0, 0,  # texelBlockDimension0..3: 1 x 1 x 1 x 1, stored minus one
                        TEXEL_BYTES, 0, 0, 0, 0, 0, 0, 0)  # bytesPlane0..7
    return struct.pack("<I", 4 + block_size) + block + samples


def key_value_data(items: dict[str, str | bytes]) -> bytes:
    """Key/value data: entries sorted by the code points of their keys, each keyAndValueByteLength,
    the NUL-terminated key, the value (a str as NUL-terminated UTF-8) and 0-3 bytes of padding."""
    out = bytearray()
    for key in sorted(items):
        value = items[key]
        if isinstance(value, str):
            value = value.encode("utf-8") + b"\0"
        if not key or "\0" in key or key[:3].lower() == "ktx" and key not in ("KTXorientation", "KTXwriter"):
            raise ValueError(f"key {key!r} is not one this writer may use")
        kv = key.encode("utf-8") + b"\0" + bytes(value)
        out += struct.pack("<I", len(kv)) + kv + b"\0" * (-len(kv) % 4)
    return bytes(out)


def half_rgba(faces: np.ndarray) -> tuple[bytes, int]:
    """Little-endian RGBA float16 bytes of faces (6, n, n, 3), alpha 1, values clamped to
    +-65504; and how many values were clamped."""
    a = np.asarray(faces, dtype=np.float32)
    if not np.isfinite(a).all():
        raise InputError("a cube map to write has NaN or Inf values")
    over = int(np.count_nonzero(np.abs(a) > HALF_MAX))
    rgba = np.empty(a.shape[:3] + (4,), dtype="<f2")
    rgba[..., :3] = np.clip(a, -HALF_MAX, HALF_MAX)
    rgba[..., 3] = 1.0
    return rgba.tobytes(), over


def encode_cube(levels: list[np.ndarray], items: dict[str, str | bytes]) -> tuple[bytes, int]:
    """A KTX 2.0 file (bytes) of a cube map with mip levels ``levels`` (each (6, n_k, n_k, 3),
    n_k = max(1, n_0 >> k)) and key/value data ``items`` (``KTXorientation`` "rd" and
    ``KTXwriter`` are added); and the number of values clamped to float16's range."""
    n0 = levels[0].shape[1]
    for k, faces in enumerate(levels):
        nk = max(1, n0 >> k)
        if faces.shape != (6, nk, nk, 3):
            raise ValueError(f"mip {k} must be 6 x {nk} x {nk} x 3, got {faces.shape}")
    if len(levels) > n0.bit_length():  # floor(log2(n0)) + 1
        raise ValueError(f"{len(levels)} mip levels are more than {n0}-texel faces have")
    data = [half_rgba(faces) for faces in levels]
    dfd = data_format_descriptor()
    kvd = key_value_data({"KTXorientation": "rd", "KTXwriter": _writer(), **items})
    dfd_offset = HEADER_BYTES + LEVEL_INDEX_ENTRY * len(levels)
    kvd_offset = dfd_offset + len(dfd)
    offsets = [0] * len(levels)
    end = kvd_offset + len(kvd)
    for k in reversed(range(len(levels))):  # smallest first
        offsets[k] = _align(end, LEVEL_ALIGNMENT)
        end = offsets[k] + len(data[k][0])
    header = IDENTIFIER + struct.pack("<9I", VK_FORMAT_R16G16B16A16_SFLOAT, TYPE_SIZE, n0, n0, 0, 0, 6, len(levels), 0)
    index = struct.pack("<4I2Q", dfd_offset, len(dfd), kvd_offset if kvd else 0, len(kvd), 0, 0)
    level_index = b"".join(struct.pack("<3Q", offsets[k], len(d), len(d)) for k, (d, _) in enumerate(data))
    out = bytearray(header + index + level_index + dfd + kvd)
    for k in reversed(range(len(levels))):
        out += b"\0" * (offsets[k] - len(out)) + data[k][0]
    return bytes(out), sum(over for _, over in data)


def write_cube(path: Path, levels: list[np.ndarray], items: dict[str, str | bytes]) -> Path:
    """Write ``encode_cube(levels, items)`` to ``path`` (plain: the caller's directory is private)."""
    blob, over = encode_cube(levels, items)
    if over:
        log.warning("%s: %d values above float16's 65504 clamped", path.name, over)
    path.write_bytes(blob)
    return path


def _map_items(kind: str, units: str, levels: list[np.ndarray], **extra) -> dict[str, str]:
    clamped = sum(int(np.count_nonzero(np.abs(f) > HALF_MAX)) for f in levels)
    doc = {"map": kind, "units": units, "cube_frame": "left-handed KTX frame: c = (x, y, -z) of lightrig world d",
           "clamped_values": clamped, **extra}
    return {"lightrig.map": json.dumps(doc)}


def specular_levels(products) -> tuple[list[float], list[np.ndarray]]:
    """The specular levels as a mip chain: roughness per mip and faces (6, N0 >> k, N0 >> k, 3)."""
    levels = products.specular
    if not levels:
        raise InputError("the products have no specular levels to make a mip chain of")
    n0 = max(cube.face_size(levels[0][1].shape[0]), 1 << (len(levels) - 1))
    if n0 > cube.MAX_FACE:
        raise InputError(f"{len(levels)} specular levels need faces over {cube.MAX_FACE} texels; bake fewer levels")
    return [float(r) for r, _ in levels], [cube.cube_faces(img, n0 >> k) for k, (_, img) in enumerate(levels)]


def export(products, out_dir: Path) -> list[Path]:
    """Write ``radiance.ktx2``, ``radiance_residual.ktx2``, ``specular.ktx2`` and ``irradiance.ktx2``
    into ``out_dir`` (module docstring); returns their paths."""
    radiance = cube.radiance_map(products)
    written = []
    for name, img in (("radiance", radiance), ("radiance_residual", cube.residual_map(products, radiance))):
        chain = cube.mip_chain(cube.cube_faces(img, cube.face_size(img.shape[0])))
        written.append(write_cube(out_dir / f"{name}.ktx2", chain, _map_items(name, "scene-linear radiance", chain)))
    roughness, spec = specular_levels(products)
    written.append(write_cube(out_dir / "specular.ktx2", spec,
                              {**_map_items("specular", "GGX split-sum prefiltered radiance, alpha = roughness^2", spec),
                               "lightrig.roughness": json.dumps(roughness)}))
    irr = [cube.cube_faces(products.irradiance, cube.face_size(products.irradiance.shape[0]))]
    written.append(write_cube(out_dir / "irradiance.ktx2", irr,
                              _map_items("irradiance", "E / pi (radiance of a white Lambertian surface)", irr)))
    return written
