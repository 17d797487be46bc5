"""Unwrap a probe image into an equirect environment map through a remap table.

The table (``processing.probe.geometry``: one per probe model, cached) says which probe-image
pixel every output sample reads; ``apply`` resamples the image through it (an area average over
the supersamples), ``apply_mask`` carries a pixel mask along, and ``fill_unobserved`` gives the
directions the probe cannot see (the ball's blind cone, the back of a fisheye) a plausible value;
``unobserved_warnings`` says when that filled share is too large to trust the lighting.
"""
from __future__ import annotations

from collections import OrderedDict

import numpy as np

from processing.probe.remap import RemapTable
from processing.sphere import equirect


def apply(table: RemapTable, image: np.ndarray, out_h: int) -> tuple[np.ndarray, np.ndarray]:
    """Resample ``image`` (H, W, C) through ``table``; returns (map, valid) at out_h x 2 out_h."""
    import cv2

    h, w = image.shape[:2]
    m1, m2, inside, cov, scale = table.prepared(w, h)
    img = np.ascontiguousarray(image, dtype=np.float32)
    from processing.probe import _unwrap_kernel

    # With supersampling, one pass of the cached sparse operator (the same linear map as the remap
    # path below, about 3x faster at 3x3 samples); one sample per pixel is OpenCV's remap's best case.
    op = table.operator(w, h) if _unwrap_kernel.AVAILABLE and table.supersample > 1 else None
    if op is not None:
        from processing.threads import run_bands

        indptr, indices, weights, order = op
        if len(indptr) - 1 != out_h * 2 * out_h:  # the kernel writes one row per output pixel, unchecked
            raise ValueError(f"remap table is for {len(indptr) - 1} output pixels, not {out_h} x {2 * out_h}")
        src = img.reshape(h * w, -1)
        out = np.empty((out_h * 2 * out_h, src.shape[1]), np.float32)
        run_bands(_unwrap_kernel.sparse_rows, len(indptr) - 1, indptr, indices, weights, order, src, out=out,
                  min_rows=256)
        return out.reshape(out_h, 2 * out_h, -1), cov > 0.5
    out = cv2.remap(img, m1, m2, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if out.ndim == 2:
        out = out[..., None]
    if scale is not None and out.shape[2] <= 4:
        # The same area average as below in three passes over the supersamples (weights applied in
        # place, one area resize, one multiply by the cached scale) instead of five.
        hs = out.shape[0]
        np.multiply(out, equirect.row_solid_angle(hs).astype(np.float32)[:, None, None], out=out)
        acc = cv2.resize(out, (2 * out_h, out_h), interpolation=cv2.INTER_AREA).reshape(out_h, 2 * out_h, -1)
        np.multiply(acc, scale, out=acc)
        return acc, cov > 0.5
    if table.supersample > 1:
        # Area-average the supersamples, counting only those that saw the probe.
        acc = equirect.resample_area(out, out_h)
        out = np.divide(acc, cov[..., None], out=np.zeros_like(acc), where=cov[..., None] > 1e-6)
        valid = cov > 0.5
    else:
        valid = inside
    return out, valid


def apply_mask(table: RemapTable, mask: np.ndarray, out_h: int) -> np.ndarray:
    """Where a boolean image mask (H, W) reaches the map: (out_h, 2 out_h) bool, True at every output
    pixel whose bilinear samples (``apply``) touch a True pixel.

    A 2 x 2 dilation then a nearest lookup at each sample's integer position (the top-left of its
    bilinear footprint) and a block maximum: a few passes over bytes instead of a float unwrap.
    """
    import cv2

    h, w = mask.shape
    m1, _, _, _, _ = table.prepared(w, h)
    marks = np.ascontiguousarray(mask, dtype=np.uint8) * np.uint8(255)
    grown = cv2.dilate(marks, np.ones((2, 2), np.uint8), anchor=(0, 0), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    hit = cv2.remap(grown, m1, None, interpolation=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if hit.shape[0] != out_h:
        # block "any": the rounded block mean of 0/255 marks is non-zero iff a mark is in the block
        # (255 / 16 rounds to 16 at the largest supersampling)
        hit = cv2.resize(hit, (2 * out_h, out_h), interpolation=cv2.INTER_AREA)
    return hit > 0


def auto_supersample(pixels_per_sr: float, out_h: int, max_ss: int = 4) -> int:
    """Supersampling needed so each output pixel averages the input pixels it covers.

    ``pixels_per_sr``: the probe image's sampling density (a mirror ball of radius r px covers
    4 pi sr with pi r^2 pixels). Where the output is coarser than the input we take enough
    sub-samples per output pixel (area resampling, against aliasing); otherwise one.
    """
    out_px_sr = (np.pi / out_h) ** 2  # an equator pixel of the equirect map
    ratio = pixels_per_sr * out_px_sr
    return int(np.clip(np.round(np.sqrt(max(ratio, 1.0))), 1, max_ss))


# Above this share of the sphere (of 4 pi sr) filled in, the products warn (``unobserved_warnings``).
# A mirror ball's blind cone is well under 1 % and a 240-degree fisheye's back 25 %; a
# 180-degree fisheye leaves half the sphere to the fill, and its lighting from there is a guess.
UNOBSERVED_WARNING_FRACTION = 0.25


def unobserved_warnings(filled_sr: float, threshold: float = UNOBSERVED_WARNING_FRACTION) -> list[str]:
    """The products' warning when too much of the sphere was filled in rather than observed.

    Parameters
    ----------
    filled_sr : float
        The solid angle the fill invented (``fill_unobserved``'s second value), in sr.
    threshold : float
        The share of the sphere (0 to 1) above which it warns.

    Returns
    -------
    list of str
        One warning (the share in percent and steradians, what it means, what to do), or none.
    """
    if not 0.0 <= threshold <= 1.0:
        raise ValueError(f"the unobserved-share threshold is a fraction of the sphere in [0, 1], not {threshold}")
    share = float(filled_sr) / (4 * np.pi)
    if not share > threshold:
        return []
    return [f"the probe did not see {100 * share:.0f}% of the sphere ({filled_sr:.2f} sr, over the "
            f"{100 * threshold:.0f}% warning threshold): its radiance there is invented by the fill, so "
            "lighting from those directions is a guess (hatched in preview.jpg); point the probe at the "
            "light that matters, use a wider lens, or use a mirror ball"]


_FILL_PLANS: OrderedDict[bytes, list] = OrderedDict()


def _fill_plan(valid: np.ndarray, small_sr: float) -> list[tuple]:
    """The holes of a valid mask and how to fill each, cached: a rig's mask is the same every take."""
    import cv2

    key = valid.tobytes() + bytes(str((valid.shape, small_sr)), "ascii")
    hit = _FILL_PLANS.get(key)
    if hit is not None:
        _FILL_PLANS.move_to_end(key)
        return hit
    h, w = valid.shape
    sa = equirect.solid_angle(h, w)
    n, lab = cv2.connectedComponents((~valid).astype(np.uint8), connectivity=8)
    k = np.ones((3, 3), np.uint8)
    plan = []
    for i in range(1, n):
        comp = lab == i
        ys, xs = np.nonzero(comp)
        ring = cv2.dilate(comp.astype(np.uint8), k, iterations=2).astype(bool) & valid
        ry, rx = np.nonzero(ring)
        plan.append((ys, xs, ry, rx, sa[ry, rx], bool(sa[comp].sum() < small_sr), float(sa[comp].sum())))
    _FILL_PLANS[key] = plan
    if len(_FILL_PLANS) > 8:
        _FILL_PLANS.popitem(last=False)
    return plan


def fill_unobserved(rad: np.ndarray, valid: np.ndarray, small_sr: float = 0.1) -> tuple[np.ndarray, float]:
    """Fill unobserved regions so every stage gets a finite, plausible map.

    A small hole (the mirror ball's blind cone) takes the solid-angle-weighted mean of the ring
    around it; a large one (the back of a fisheye) takes, row by row, the median of the observed
    pixels at the same elevation, which keeps sky above and ground below. Returns the filled map and
    the solid angle (sr) that was filled in.
    """
    if valid.all():
        return rad, 0.0
    out = rad.copy()
    filled = 0.0
    glob = None
    for ys, xs, ry, rx, rw, small, omega in _fill_plan(valid, small_sr):
        filled += omega
        if len(ry):
            ring_mean = (rad[ry, rx] * rw[:, None]).sum(0) / rw.sum()
        else:
            if glob is None:
                sa = equirect.solid_angle(*valid.shape)
                glob = np.zeros(rad.shape[2])
                if valid.any():
                    glob = (rad[valid] * sa[valid][:, None]).sum(0) / max(sa[valid].sum(), 1e-30)
            ring_mean = glob
        if small:
            out[ys, xs] = ring_mean
            continue
        # The median, not the mean: a sun in the row must not be smeared into an invented light.
        for y in np.unique(ys):
            sel = ys == y
            row_valid = valid[y]
            out[y, xs[sel]] = np.median(rad[y, row_valid], axis=0) if row_valid.any() else ring_mean
    return out, filled


