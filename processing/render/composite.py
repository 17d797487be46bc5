"""Differential rendering (Debevec 1998) in ratio form, exposure, background decoding."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from processing.errors import InputError
from processing.render.gpu import Buffers
from processing.render.imageio import Response, read_exr, read_ldr
from processing.sphere.colour import luminance

log = logging.getLogger(__name__)


def load_background(background, response: Response | None) -> tuple[np.ndarray, Response | None]:
    """Background as display-linear float32 (H, W, 3) and the response to re-encode with.

    A path to .exr is taken as linear (returned response None: the 8-bit output is sRGB encoded);
    PNG/JPEG/TIFF codes are linearised with the products' camera response or else sRGB.
    An array: float = linear, uint8/uint16 = codes."""
    resp = response if response is not None else Response()
    if isinstance(background, np.ndarray):
        img = background
        if img.ndim != 3 or img.shape[2] < 3:
            raise InputError(f"background array must be H x W x 3, got shape {img.shape}")
        img = img[..., :3]
        if img.dtype.kind == "f":
            if not np.isfinite(img).all():
                raise InputError("background array contains NaN or Inf")
            return np.maximum(img.astype(np.float32), 0.0), None
        if img.dtype not in (np.uint8, np.uint16):
            raise InputError(f"background array dtype {img.dtype} not supported")
        return resp.decode(img), resp
    p = Path(background)
    if p.suffix.lower() == ".exr":
        return np.maximum(read_exr(p), 0.0), None
    return resp.decode(read_ldr(p)), resp


def box_mean(a: np.ndarray, s: int) -> np.ndarray:
    if s == 1:
        return a
    h, w = a.shape[0] // s, a.shape[1] // s
    return a.reshape(h, s, w, s, *a.shape[2:]).mean(axis=(1, 3), dtype=np.float64).astype(np.float32)


def ground_ratio(b: Buffers) -> np.ndarray:
    """ground_with / ground_without where the ground is seen and lit; 1 elsewhere (guarded)."""
    ok = (b.ground_hit[..., None] > 0) & (b.ground_without > 1e-12)
    safe = np.where(ok, b.ground_without, 1.0)
    return np.where(ok, np.clip(b.ground_with / safe, 0.0, 1e3), 1.0).astype(np.float32)


def gray_world_exposure(bg: np.ndarray, b: Buffers, s: int, ground_albedo: float) -> float | None:
    """Exposure scale assuming the visible ground has the grey albedo ``ground_albedo``:
    mean background luminance over the ground / (albedo x mean rendered ground_without luminance)."""
    w = box_mean(b.ground_hit, s).astype(np.float64)
    if w.sum() < 1.0:
        return None
    num = float((luminance(bg.astype(np.float64)) * w).sum())
    den = float(luminance(box_mean(b.ground_without * b.ground_hit[..., None], s).astype(np.float64)).sum())
    den *= ground_albedo
    if den <= 0 or num <= 0:
        return None
    return num / den


def differential(bg: np.ndarray, b: Buffers, s: int, exposure: float) -> dict:
    """composite = exposure x object where objects are, background x ground ratio elsewhere,
    resolved from the supersampled buffers (antialiased edges)."""
    m = b.mask[..., None]
    obj = box_mean(b.obj * m, s)
    rat = box_mean((1.0 - m) * ground_ratio(b), s)
    comp = exposure * obj + bg * rat
    comp = np.nan_to_num(comp, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)
    cov = box_mean(b.mask, s)
    obj_rad = np.where(cov[..., None] > 0, obj / np.maximum(cov[..., None], 1e-12), 0.0).astype(np.float32)
    return {"composite": comp, "mask": cov, "object_radiance": obj_rad, "ground_ratio": rat}
