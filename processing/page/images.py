"""The products as the page shows them: small float images, their masks and the lights' marks.

The page tonemaps in the browser (so its exposure slider is instant and costs the server nothing):
it gets one binary bundle per products directory, made once and shared by every client.

Bundle format (little-endian)::

    b"LRIMG1\\n"  uint32 header length  header (JSON, UTF-8)  payload

The header lists ``images``: ``{"name", "width", "height", "channels", "dtype" ("f16" or "u8"),
"offset", "bytes"}`` (offset into the payload, rows top first, channels interleaved). Float images
hold scene-linear radiance times ``exposure_scale`` (the products' median environment luminance
brought to 0.18, so a slider at 0 EV shows a mid-grey room), clamped to float16's range; a value
below zero is background (outside a ball). ``masks`` is the environment's marks: bit 0 filled
(unobserved), bit 1 clipped (saturated in every exposure).
"""
from __future__ import annotations

import json
import math
import struct
import threading
from collections import OrderedDict

import numpy as np

from processing.page import balls
from processing.page.files import SafeDir
from processing.sphere import equirect
from processing.sphere.colour import luminance

MAGIC = b"LRIMG1\n"
ENV_HEIGHT = 256  # the environment as shown: 512 x 256
LEVEL_HEIGHT = 64  # each specular level's thumbnail
BALL_SIZE = 160
HALF_MAX = 65504.0
MASK_FILLED, MASK_CLIPPED = 1, 2
MAX_LEVELS = 8  # specular levels in a bundle (lightrig writes five)


def _shrink(img: np.ndarray, height: int) -> np.ndarray:
    """An equirect map at ``height`` rows at most: area-weighted going down, untouched otherwise."""
    return equirect.resample_area(img, height) if img.shape[0] > height else np.asarray(img, np.float32)


def shrink_mask(mask: np.ndarray, height: int) -> np.ndarray:
    """Marks (bit flags) at ``height`` rows: a shown pixel carries a flag if any pixel it covers does."""
    h, w = mask.shape
    if h <= height:
        return mask.astype(np.uint8)
    rows = (np.arange(h) * height) // h
    cols = (np.arange(w) * (2 * height)) // w
    out = np.zeros((height, 2 * height), np.uint8)
    for bit in (MASK_FILLED, MASK_CLIPPED):
        hit = (mask & bit) != 0
        if hit.any():
            # Any hit within each shown pixel's block of rows and columns.
            by_row = np.zeros((height, w), bool)
            np.logical_or.at(by_row, rows, hit)
            block = np.zeros((height, 2 * height), bool)
            np.logical_or.at(block.T, cols, by_row.T)
            out |= np.where(block, bit, 0).astype(np.uint8)
    return out


def exposure_scale(radiance: np.ndarray) -> float:
    """The factor that brings the map's median luminance (over lit pixels) to 0.18; 1 for a black map."""
    lum = luminance(np.asarray(radiance[::2, ::2], np.float32))
    lit = lum[np.isfinite(lum) & (lum > 0)]
    med = float(np.median(lit)) if lit.size else 0.0
    return 0.18 / med if med > 0 and math.isfinite(med) else 1.0


def light_marks(lights: list, height: int) -> list[dict]:
    """Where each light sits on the shown environment: (u, v) in [0, 1] and its angular radius."""
    out = []
    for i, L in enumerate(lights):
        d = np.asarray(L.get("direction", [0, 1, 0]), np.float64)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or not np.any(d):
            continue
        u, v = equirect.dir_to_uv(d)
        out.append({"index": i + 1, "u": float(u), "v": float(v),
                    "radius_deg": float(L.get("angular_radius_deg", 1.0) or 1.0)})
    return out


def build_bundle(pdir: SafeDir, maps: dict) -> tuple[bytes, dict]:
    """The bundle of one products directory (``maps``: its maps.json) and its header."""
    rad_name = maps.get("radiance", "radiance.exr")
    radiance = pdir.read_map(rad_name) if isinstance(rad_name, str) else None
    if radiance is None:
        raise OSError("the radiance map cannot be read")
    scale = exposure_scale(radiance)
    images: list[tuple[str, np.ndarray]] = [("env", _shrink(radiance, ENV_HEIGHT))]
    # At most MAX_LEVELS levels, each shrunk as soon as it is read (only the mirror level is kept
    # whole, for the chrome ball): a maps.json listing a file a thousand times costs nothing more.
    levels, mirror = [], None
    rad_st = pdir.stat(rad_name)
    for entry in maps["specular"][:MAX_LEVELS] if isinstance(maps.get("specular"), list) else []:
        if not isinstance(entry, dict) or not isinstance(entry.get("file"), str):
            continue
        r = entry.get("roughness", 0.0)
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not 0.0 <= r <= 1.0:
            continue
        st = pdir.stat(entry["file"])
        same = st is not None and rad_st is not None and (st.st_ino, st.st_dev) == (rad_st.st_ino, rad_st.st_dev)
        img = radiance if same else pdir.read_map(entry["file"])  # the mirror level is the radiance's own file
        if img is not None:
            if r == 0.0 and mirror is None:
                mirror = img
            levels.append((float(r), _shrink(img, LEVEL_HEIGHT)))
        del img
    irr_name = maps.get("irradiance", "irradiance.exr")
    irr = pdir.read_map(irr_name) if isinstance(irr_name, str) else None
    if irr is not None:
        images.append(("irradiance", irr if irr.shape[0] <= ENV_HEIGHT else _shrink(irr, ENV_HEIGHT)))
        images.append(("grey_ball", balls.grey_ball(irr, BALL_SIZE)))
    images.append(("chrome_ball", balls.chrome_ball(radiance if mirror is None else mirror, BALL_SIZE)))
    for r, img in levels:
        images.append((f"specular:{r:g}", img))
    del radiance, mirror, levels
    masks = pdir.read_png_mask("masks.png") if isinstance(maps.get("masks"), str) else None
    shown_h = images[0][1].shape[0]
    header = {"format": "lightrig-page-images", "version": 1, "exposure_scale": scale, "images": []}
    parts, offset = [], 0
    for name, img in images:
        x = np.asarray(img, np.float32) * np.float32(scale)
        x = np.where(np.asarray(img) < 0, -1.0, np.clip(np.nan_to_num(x, nan=0.0, posinf=HALF_MAX), 0.0, HALF_MAX))
        data = np.ascontiguousarray(x, dtype="<f2").tobytes()
        header["images"].append({"name": name, "width": int(img.shape[1]), "height": int(img.shape[0]), "channels": 3,
                                 "dtype": "f16", "offset": offset, "bytes": len(data)})
        parts.append(data)
        offset += len(data)
    if masks is not None:
        m = shrink_mask(masks, shown_h)
        data = np.ascontiguousarray(m).tobytes()
        header["images"].append({"name": "masks", "width": int(m.shape[1]), "height": int(m.shape[0]), "channels": 1,
                                 "dtype": "u8", "offset": offset, "bytes": len(data)})
        parts.append(data)
    head = json.dumps(header).encode()
    return MAGIC + struct.pack("<I", len(head)) + head + b"".join(parts), header


def parse_bundle(data: bytes) -> tuple[dict, dict[str, np.ndarray]]:
    """The header and images of a bundle (the page's reader, in Python: for tests and tools)."""
    if not data.startswith(MAGIC):
        raise ValueError("not a lightrig page image bundle")
    (n,) = struct.unpack_from("<I", data, len(MAGIC))
    start = len(MAGIC) + 4
    header = json.loads(data[start : start + n])
    payload = memoryview(data)[start + n :]
    out = {}
    for im in header["images"]:
        dt = np.dtype("<f2") if im["dtype"] == "f16" else np.uint8
        a = np.frombuffer(payload[im["offset"] : im["offset"] + im["bytes"]], dt)
        shape = (im["height"], im["width"]) + ((im["channels"],) if im["channels"] > 1 else ())
        out[im["name"]] = a.reshape(shape)
    return header, out


class BundleCache:
    """Bundles by key (a products directory's identity), the newest few kept; each made once even
    when many clients ask for it at the same moment."""

    def __init__(self, keep: int = 4):
        self.keep = keep
        self._lock = threading.Lock()
        self._items: OrderedDict[tuple, bytes] = OrderedDict()
        self._making: dict[tuple, threading.Lock] = {}

    def get(self, key: tuple, make) -> bytes:
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
            gate = self._making.setdefault(key, threading.Lock())
        with gate:
            with self._lock:
                if key in self._items:
                    return self._items[key]
            try:
                data = make()
            finally:  # a build that fails leaves no gate behind (one per products version, for days)
                with self._lock:
                    self._making.pop(key, None)
            with self._lock:
                self._items[key] = data
                while len(self._items) > self.keep:
                    self._items.popitem(last=False)
            return data
