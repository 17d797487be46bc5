"""The operator's contact sheet: brackets, merged HDR, environment with lights marked, irradiance,
specular levels. One PNG to glance at on set."""
from __future__ import annotations

import numpy as np

from processing.sphere import equirect
from processing.sphere.colour import linear_to_srgb, luminance

_SRGB_BINS = 4096
_SRGB_LUT = None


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


def _fit(img: np.ndarray, w: int, h: int) -> np.ndarray:
    import cv2

    ih, iw = img.shape[:2]
    s = min(w / iw, h / ih)
    nw, nh = max(1, int(iw * s)), max(1, int(ih * s))
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_NEAREST
    small = cv2.resize(img, (nw, nh), interpolation=interp)
    tile = np.full((h, w, 3), 24, np.uint8)
    y0, x0 = (h - nh) // 2, (w - nw) // 2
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
    scale = big.shape[1] / env_w
    for i, L in enumerate(p.lights[:8]):
        u, v = equirect.dir_to_uv(np.asarray(L.direction))
        cx, cy = int(u * env_w * scale), int(v * env_h * scale) + (big.shape[0] - int(env_h * scale)) // 2
        r = max(4, int(np.radians(L.angular_radius_deg) / np.pi * env_h * scale) + 3)
        colour = (255, 64, 64) if L.clipped else (64, 255, 64)
        cv2.circle(big, (cx, cy), r, colour, 1, cv2.LINE_AA)
        cv2.putText(big, str(i), (cx + r + 2, cy), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)
    rows.append([_label(big, "environment (lights circled; red = clipped)"),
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
