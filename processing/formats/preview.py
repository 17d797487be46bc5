"""The operator's contact sheet: brackets, merged HDR, environment with lights marked and the
filled (unobserved) region hatched, irradiance, specular levels. One image to glance at on set."""
from __future__ import annotations

import functools

import numpy as np

from processing.sphere import equirect
from processing.sphere.colour import linear_to_srgb, luminance

_SRGB_BINS = 4096
_SRGB_LUT = None

# The environment tile's filled (unobserved) region: hatched so a guess is not read as a measurement.
FILLED_HATCH_RGB = (255, 0, 255)
HATCH_PERIOD_PX = 8
HATCH_WIDTH_PX = 2  # with the period: a line crosses every 4 x 4 block (one pixel of a 4x enlarged map)
ENV_CAPTION = "environment (lights circled; red = clipped)"
ENV_CAPTION_FILLED = "environment (lights circled; red = clipped; hatched = filled (unobserved))"


def _srgb_lut() -> np.ndarray:
    """sRGB codes of 4096 evenly spaced values in [0, 1] (bin centres): within one code of the exact
    encoding, at a fraction of the cost of a power per sample."""
    global _SRGB_LUT
    if _SRGB_LUT is None:
        x = (np.arange(_SRGB_BINS) + 0.5) / _SRGB_BINS
        _SRGB_LUT = np.clip(linear_to_srgb(x) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return _SRGB_LUT


def _tonemap_codes(x, scale, lut, out):
    """out = lut[bin of Reinhard(max(x, 0) * scale)] in one pass (the numpy steps of ``tonemap``)."""
    flat = x.reshape(-1)
    res = out.reshape(-1)
    top = lut.shape[0] - 1
    for i in range(flat.shape[0]):
        v = flat[i] * scale
        if v > 0:  # False for NaN and for negatives: black
            v = v / (np.float32(1.0) + v) * np.float32(lut.shape[0])
            res[i] = lut[min(int(v), top)] if v == v else lut[0]  # Inf / Inf is NaN: black too
        else:
            res[i] = lut[0]


try:  # numba is a dependency; numpy does the same where it is missing
    from numba import njit

    _tonemap_kernel = njit(nogil=True, cache=True)(_tonemap_codes)
except ImportError:  # pragma: no cover
    _tonemap_kernel = None


def tonemap(img: np.ndarray, key: float | None = None) -> np.ndarray:
    """Scene-linear RGB -> sRGB uint8: exposure to a mid-grey key (the log-mean luminance unless
    given), Reinhard x / (1 + x), sRGB encoding. NaN, Inf and negative values show as black."""
    x = None  # max(img, 0) as float32: a new array, worked on in place by the numpy path
    if key is None:
        x = np.maximum(np.asarray(img, dtype=np.float32), np.float32(0.0))
        lum = luminance(x)
        pos = lum[(lum > 0) & (lum < np.inf)]
        key = float(np.exp(np.mean(np.log(pos), dtype=np.float64))) if pos.size else 1.0
    scale = np.float32(0.18 / max(key, 1e-30))
    if _tonemap_kernel is not None:
        src = np.ascontiguousarray(img, dtype=np.float32)
        out = np.empty(src.shape, np.uint8)
        _tonemap_kernel(src, scale, _srgb_lut(), out)
        return out
    if x is None:
        x = np.maximum(np.asarray(img, dtype=np.float32), np.float32(0.0))
    x *= scale
    with np.errstate(invalid="ignore"):  # Inf / Inf and NaN: sent to bin 0 (black) below
        x /= np.float32(1.0) + x  # Reinhard: [0, inf) -> [0, 1)
        x *= np.float32(_SRGB_BINS)
        idx = x.astype(np.int32)
    np.clip(idx, 0, _SRGB_BINS - 1, out=idx)  # NaN casts to INT_MIN (x86) or 0 (ARM): black either way
    return _srgb_lut()[idx]


def _shrink(img: np.ndarray, w: int, h: int) -> np.ndarray:
    """Area-downsample (float or int) so it fits in w x h: tonemapping a thumbnail is cheap."""
    import cv2

    ih, iw = img.shape[:2]
    s = min(w / iw, h / ih)
    if s >= 1:
        return img
    nw, nh = max(1, int(iw * s)), max(1, int(ih * s))
    a = img if img.dtype.kind != "f" else np.asarray(img, dtype=np.float32)
    if s < 0.25:  # a thumbnail: nearest samples at twice its size first, then their area average
        a = cv2.resize(a, (2 * nw, 2 * nh), interpolation=cv2.INTER_NEAREST)
    a = np.ascontiguousarray(a)
    return cv2.resize(a, (nw, nh), interpolation=cv2.INTER_AREA)


def _fit_box(iw: int, ih: int, w: int, h: int) -> tuple[int, int, int, int]:
    """Where ``_fit`` puts an iw x ih image in a w x h tile: (x0, y0, width, height)."""
    s = min(w / iw, h / ih)
    nw, nh = max(1, int(iw * s)), max(1, int(ih * s))
    return (w - nw) // 2, (h - nh) // 2, nw, nh


def _fit(img: np.ndarray, w: int, h: int) -> np.ndarray:
    import cv2

    ih, iw = img.shape[:2]
    x0, y0, nw, nh = _fit_box(iw, ih, w, h)
    interp = cv2.INTER_AREA if min(w / iw, h / ih) < 1 else cv2.INTER_NEAREST
    small = cv2.resize(img, (nw, nh), interpolation=interp)
    tile = np.full((h, w, 3), 24, np.uint8)
    tile[y0 : y0 + nh, x0 : x0 + nw] = small
    return tile


def _label(tile: np.ndarray, text: str) -> np.ndarray:
    import cv2

    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
    tile[2 : 2 + h + base + 4, 2 : 2 + w + 6] //= 3  # a darkened band keeps the text readable
    cv2.putText(tile, text, (5, 4 + h), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return tile


def bracket_row(preview_inputs: dict, tile_w: int = 256) -> list[np.ndarray]:
    """The contact sheet's first row: the brackets and the merged HDR, as labelled thumbnails.

    It needs only the frames and the merge, so the daemon builds it while the maps are baked.
    """
    th = tile_w // 2
    row = []
    for label, img in (preview_inputs.get("brackets") or [])[:6]:
        im = _shrink(np.asarray(img), th, th)
        if im.dtype != np.uint8:
            im = (im.astype(np.float64) / max(float(im.max()), 1.0) * 255).astype(np.uint8)
        row.append(_label(_fit(im, th, th), label))
    merged = preview_inputs.get("merged")
    if row and merged is not None:
        row.append(_label(_fit(tonemap(_shrink(merged, th, th)), th, th), "merged HDR"))
    return row


def env_tile(radiance: np.ndarray, tile_w: int = 256) -> tuple[np.ndarray, float, tuple[int, int]]:
    """The environment tile before its light marks: (tonemapped tile, exposure key, shrunk map's
    (h, w)). It needs only the radiance map, so the daemon builds it while the maps are baked."""
    env = _shrink(radiance, tile_w * 2, tile_w)
    lum = luminance(np.asarray(env, np.float32)[::2, ::2])  # the key from a subsample: a median
    key = float(np.median(lum[lum > 0])) if (lum > 0).any() else 1.0
    return _fit(tonemap(env, key), tile_w * 2, tile_w), key, env.shape[:2]


def filled_region(valid: np.ndarray, tile_hw: tuple[int, int], env_hw: tuple[int, int]) -> np.ndarray:
    """The map's filled (unobserved) pixels on its ``env_tile``.

    A tile pixel counts when most of what it shows was filled in: an area average where the tile
    is smaller than the map (of nearest samples at twice the tile's size past 4x, as ``_shrink``
    makes the radiance thumbnail), the nearest map pixel where it is larger (as ``_fit`` draws it).

    Parameters
    ----------
    valid : (H, W) bool array
        The map's observed mask at full size (``EnvMap.valid``): False where it was filled.
    tile_hw : (int, int)
        The tile's height and width.
    env_hw : (int, int)
        The shrunk map's (h, w), as ``env_tile`` returns it: where on the tile the map lies.

    Returns
    -------
    (tile h, tile w) bool array
        True on the tile pixels that show the filled region.
    """
    import cv2

    th, tw = tile_hw
    x0, y0, nw, nh = _fit_box(env_hw[1], env_hw[0], tw, th)
    seen = np.ascontiguousarray(valid, dtype=bool).view(np.uint8)  # 0 / 1, no copy of a bool mask
    if 4 * nw < seen.shape[1]:  # as ``_shrink`` does the radiance: nearest samples at twice the size first
        seen = cv2.resize(seen, (2 * nw, 2 * nh), interpolation=cv2.INTER_NEAREST)
    interp = cv2.INTER_AREA if nw < seen.shape[1] or nh < seen.shape[0] else cv2.INTER_NEAREST
    region = np.zeros((th, tw), bool)
    # The area average of the 0 / 1 marks rounds to 0 where less than half the pixel was observed.
    region[y0 : y0 + nh, x0 : x0 + nw] = cv2.resize(seen, (nw, nh), interpolation=interp) == 0
    return region


def mark_filled(tile: np.ndarray, valid: np.ndarray | None, env_hw: tuple[int, int]) -> bool:
    """Hatch the filled (unobserved) part of the map on its tile, in place.

    The region is dimmed to half and crossed by diagonal lines in ``FILLED_HATCH_RGB`` (every
    ``HATCH_PERIOD_PX`` pixels, ``HATCH_WIDTH_PX`` wide): the fill's radiance there is invented,
    and the operator must not read it as the room.

    Parameters
    ----------
    tile : (h, w, 3) uint8 array
        The environment tile of ``env_tile``; drawn on.
    valid : (H, W) bool array or None
        The map's observed mask at full size (``EnvMap.valid``); None: all observed.
    env_hw : (int, int)
        The shrunk map's (h, w), as ``env_tile`` returns it.

    Returns
    -------
    bool
        Whether any pixel was marked (the caption then names the hatch).
    """
    if valid is None or bool(np.all(valid)):
        return False
    region = filled_region(valid, tile.shape[:2], env_hw)
    if not region.any():
        return False
    import cv2

    # OpenCV's masked copies: a few times faster than numpy's boolean indexing of an RGB tile.
    cv2.copyTo(tile >> 1, region.view(np.uint8), tile)
    lines, ink = _hatch(region.shape)
    cv2.copyTo(ink, (region & lines).view(np.uint8), tile)
    return True


@functools.lru_cache(maxsize=4)
def _hatch(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The hatch over a tile, cached (the tile's size is fixed): its diagonal lines, (h, w) bool,
    and a tile of their colour, (h, w, 3) uint8."""
    y, x = np.ogrid[: shape[0], : shape[1]]
    lines = (y + x) % HATCH_PERIOD_PX < HATCH_WIDTH_PX
    ink = np.empty((*shape, 3), np.uint8)
    ink[:] = FILLED_HATCH_RGB
    for a in (lines, ink):
        a.flags.writeable = False
    return lines, ink


def contact_sheet(p, tile_w: int = 256, first_row: list[np.ndarray] | None = None,
                  env: tuple | None = None) -> np.ndarray:
    """Compose the preview (uint8 RGB) for a Products value (``first_row``: ``bracket_row``, and
    ``env``: ``env_tile`` of the same radiance map, where already built; the tile is drawn on)."""
    import cv2

    rows: list[list[np.ndarray]] = []
    row = bracket_row(p.preview_inputs, tile_w) if first_row is None else first_row
    if row:
        rows.append(row)
    big, key, (env_h, env_w) = env_tile(p.env.radiance, tile_w) if env is None else env
    filled = mark_filled(big, getattr(p.env, "valid", None), (env_h, env_w))  # under the light marks
    scale = big.shape[1] / env_w
    for i, L in enumerate(p.lights[:8]):
        u, v = equirect.dir_to_uv(np.asarray(L.direction))
        cx, cy = int(u * env_w * scale), int(v * env_h * scale) + (big.shape[0] - int(env_h * scale)) // 2
        r = max(4, int(np.radians(L.angular_radius_deg) / np.pi * env_h * scale) + 3)
        colour = (255, 64, 64) if L.clipped else (64, 255, 64)
        cv2.circle(big, (cx, cy), r, colour, 1, cv2.LINE_AA)
        cv2.putText(big, str(i), (cx + r + 2, cy), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)
    caption = ENV_CAPTION_FILLED if filled else ENV_CAPTION
    rows.append([_label(big, caption),
                 _label(_fit(tonemap(_shrink(p.irradiance, tile_w * 2, tile_w), key), tile_w * 2, tile_w), "irradiance E/pi")])
    th = tile_w // 2
    spec_row = [_label(_fit(tonemap(_shrink(img, tile_w, th), key), tile_w, th), f"specular r={r:.2f}") for r, img in p.specular]
    if spec_row:
        rows.append(spec_row)
    width = max(sum(t.shape[1] for t in r) for r in rows)
    out = []
    for r in rows:
        strip = np.concatenate(r, axis=1)
        if strip.shape[1] < width:
            strip = np.concatenate([strip, np.full((strip.shape[0], width - strip.shape[1], 3), 24, np.uint8)], axis=1)
        out.append(strip)
    return np.concatenate(out, axis=0)
