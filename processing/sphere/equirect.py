"""Equirect (lat-long) conventions, written once.

World frame: right-handed, +Y up, -Z forward. An equirect map is H x 2H pixels with

    u = 0.5 + atan2(x, -z) / (2 pi),   v = acos(y) / pi,

v = 0 the top row (+Y), u = 0.5 the image centre (-Z), pixel centres at (i + 0.5) / N.
See ``docs/conventions.md`` for a worked example.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from processing.errors import InputError
from processing.sphere.colour import luminance  # noqa: F401 (equirect.luminance: used by many callers)


def check_shape(h: int, w: int) -> None:
    if h < 2 or w != 2 * h:
        raise InputError(f"an equirect map must be H x 2H with H >= 2, got {h} x {w}")


@lru_cache(maxsize=16)
def _dirs_cached(h: int, w: int) -> np.ndarray:
    v = (np.arange(h, dtype=np.float64) + 0.5) / h
    u = (np.arange(w, dtype=np.float64) + 0.5) / w
    theta = v * np.pi
    phi = (u - 0.5) * 2.0 * np.pi
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    d = np.empty((h, w, 3), dtype=np.float64)
    d[..., 0] = st * np.sin(phi)[None, :]
    d[..., 1] = ct
    d[..., 2] = -st * np.cos(phi)[None, :]
    d.setflags(write=False)
    return d


def directions(h: int, w: int | None = None) -> np.ndarray:
    """Unit direction (H, W, 3) float64 of every pixel centre (read-only, cached)."""
    w = 2 * h if w is None else w
    return _dirs_cached(int(h), int(w))


@lru_cache(maxsize=16)
def _row_solid_angle(h: int, w: int) -> np.ndarray:
    edges = np.arange(h + 1, dtype=np.float64) / h * np.pi
    band = (np.cos(edges[:-1]) - np.cos(edges[1:])) * (2.0 * np.pi / w)
    band.setflags(write=False)
    return band


def row_solid_angle(h: int, w: int | None = None) -> np.ndarray:
    """Exact solid angle (sr) of one pixel in each row, shape (H,); rows x W sum to 4 pi."""
    w = 2 * h if w is None else w
    return _row_solid_angle(int(h), int(w))


def solid_angle(h: int, w: int | None = None) -> np.ndarray:
    """Exact per-pixel solid angle (H, W) in steradians."""
    w = 2 * h if w is None else w
    return np.broadcast_to(row_solid_angle(h, w)[:, None], (h, w))


def dir_to_uv(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised (u, v) in [0, 1] of directions (..., 3); zero vectors map to the top pole."""
    d = np.asarray(d, dtype=np.float64)
    n = np.linalg.norm(d, axis=-1)
    safe = np.where(n > 0, n, 1.0)
    x, y, z = d[..., 0] / safe, np.where(n > 0, d[..., 1] / safe, 1.0), d[..., 2] / safe
    u = 0.5 + np.arctan2(x, -z) / (2.0 * np.pi)
    v = np.arccos(np.clip(y, -1.0, 1.0)) / np.pi
    return u, v


def uv_to_dir(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Unit directions for normalised (u, v)."""
    theta = np.asarray(v, dtype=np.float64) * np.pi
    phi = (np.asarray(u, dtype=np.float64) - 0.5) * 2.0 * np.pi
    st = np.sin(theta)
    return np.stack([st * np.sin(phi), np.cos(theta), -st * np.cos(phi)], axis=-1)


def sample(img: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Bilinear lookup of an equirect map at directions (..., 3): wraps in u, clamps in v."""
    h, w = img.shape[:2]
    u, v = dir_to_uv(d)
    x = u * w - 0.5
    y = np.clip(v * h - 0.5, 0.0, h - 1.0)
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    fx = x - x0
    fy = y - y0
    y1 = np.minimum(y0 + 1, h - 1)
    x0w, x1w = x0 % w, (x0 + 1) % w
    if img.ndim == 3:
        fx, fy = fx[..., None], fy[..., None]
    a = img[y0, x0w] * (1 - fx) + img[y0, x1w] * fx
    b = img[y1, x0w] * (1 - fx) + img[y1, x1w] * fx
    return a * (1 - fy) + b * fy


def rotate(img: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Resample an equirect map so that out(d) = in(R^T d), i.e. the content is rotated by R."""
    h, w = img.shape[:2]
    d = directions(h, w) @ np.asarray(rotation, dtype=np.float64)  # rows: R^T d
    return sample(img, d).astype(img.dtype)


def _overlap_matrix(edges_out: np.ndarray, edges_in: np.ndarray) -> np.ndarray:
    """Overlap length of every output interval with every input interval (monotonic edges)."""
    lo = np.maximum(edges_out[:-1, None], edges_in[None, :-1])
    hi = np.minimum(edges_out[1:, None], edges_in[None, 1:])
    return np.maximum(hi - lo, 0.0)


@lru_cache(maxsize=32)
def _area_weights(h_in: int, h_out: int) -> tuple[np.ndarray, np.ndarray]:
    # Rows: overlap measured in cos(theta), i.e. in solid angle; columns: in azimuth.
    ci = -np.cos(np.arange(h_in + 1) / h_in * np.pi)
    co = -np.cos(np.arange(h_out + 1) / h_out * np.pi)
    r = _overlap_matrix(co, ci)
    r /= r.sum(axis=1, keepdims=True)
    c = _overlap_matrix(np.arange(2 * h_out + 1) / (2 * h_out), np.arange(2 * h_in + 1) / (2 * h_in))
    c /= c.sum(axis=1, keepdims=True)
    return r.astype(np.float32), c.astype(np.float32)


def resample_area(img: np.ndarray, h_out: int) -> np.ndarray:
    """Flux-preserving (area-weighted) resampling of an equirect map to h_out x 2 h_out.

    Each output cell is the solid-angle-weighted mean of the input over its footprint, so the
    integral of the map over any output cell, and over the sphere, is unchanged. Use it to go
    coarser; for going finer, use bilinear ``sample``.
    """
    h = img.shape[0]
    if h_out == h:
        return img
    x = np.asarray(img, dtype=np.float32)  # no copy of a float32 map: nothing below writes to x
    if h % h_out == 0 and x.ndim == 3 and x.shape[2] <= 4:
        # Integer factor: block means of rows weighted by their solid angle (cv2's area resize is an
        # exact block mean for integer factors), divided by each block's mean weight.
        import cv2

        f = h // h_out
        sa = row_solid_angle(h).astype(np.float32)
        wx = np.ascontiguousarray(x * sa[:, None, None])
        num = cv2.resize(wx, (2 * h_out, h_out), interpolation=cv2.INTER_AREA)
        if num.ndim == 2:
            num = num[..., None]
        den = sa.reshape(h_out, f).mean(axis=1)
        return num / den[:, None, None]
    if h % h_out == 0:
        f = h // h_out
        sa = row_solid_angle(h).reshape(h_out, f)
        wr = (sa / sa.sum(axis=1, keepdims=True)).astype(np.float32)
        x3 = x.reshape(h, 2 * h, -1)
        blocks = x3.reshape(h_out, f, 2 * h_out, f, x3.shape[2]).mean(axis=3)
        out = np.einsum("ifjc,if->ijc", blocks, wr, optimize=True)
        return out if x.ndim == 3 else out[..., 0]
    r, c = _area_weights(h, int(h_out))
    if x.ndim == 2:
        return r @ x @ c.T
    out = np.tensordot(r, x, axes=(1, 0))  # (h_out, W, C)
    return np.tensordot(out, c, axes=(1, 1)).transpose(0, 2, 1)


def upsample(img: np.ndarray, h_out: int) -> np.ndarray:
    """Bilinear resampling (wrap in u, clamp in v) to h_out x 2 h_out, for smooth maps.

    An integer factor goes through OpenCV's resize on a copy padded by one column across the seam
    (the same interpolation as ``sample`` at the new pixel centres, many times faster).
    """
    h = img.shape[0]
    if h == h_out:
        return img
    if h_out % h == 0 and (img.ndim == 2 or img.shape[2] <= 4):
        return upsample_wrapped(img, h_out).astype(np.float32)
    return sample(img, directions(h_out)).astype(np.float32)


def upsample_wrapped(a: np.ndarray, h_out: int) -> np.ndarray:
    """Bilinear resampling of an equirect-gridded array (H, 2H[, C]) to h_out rows by an integer
    factor, wrapping in u; keeps the input's float type."""
    import cv2

    h, w = a.shape[:2]
    f = h_out // h
    pad = np.concatenate([a[:, -1:], a, a[:, :1]], axis=1)  # one column across the seam on each side
    dt = np.float64 if a.dtype == np.float64 else np.float32
    out = cv2.resize(np.ascontiguousarray(pad, dtype=dt), ((w + 2) * f, h_out), interpolation=cv2.INTER_LINEAR)
    return out[:, f : f + 2 * h_out]


def splat(d: np.ndarray, flux: np.ndarray, h: int) -> np.ndarray:
    """Deposit point fluxes (N, C) at directions (N, 3) onto an h x 2h grid as radiance.

    Bilinear weights in pixel coordinates (wrapping in u, clamping in v) keep the total flux exactly
    and the centroid of each point to first order; the result is flux / pixel solid angle.
    """
    w = 2 * h
    u, v = dir_to_uv(d)
    x = u * w - 0.5
    y = np.clip(v * h - 0.5, 0.0, h - 1.0)
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    y1 = np.minimum(y0 + 1, h - 1)
    acc = np.zeros((h, w, flux.shape[1]), dtype=np.float64)
    for yy, xx, wt in (
        (y0, x0 % w, (1 - fx) * (1 - fy)),
        (y0, (x0 + 1) % w, fx * (1 - fy)),
        (y1, x0 % w, (1 - fx) * fy),
        (y1, (x0 + 1) % w, fx * fy),
    ):
        np.add.at(acc, (yy, xx), flux * wt)
    return acc / row_solid_angle(h)[:, None, None]
