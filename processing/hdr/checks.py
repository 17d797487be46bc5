"""Checks that refuse brackets no merge can use, before and after merging.

Both run for every entry point (``processing.pipeline``): a bracket that is black, white, or whose
frames contradict their stated exposures gives a ``TakeError`` (its ``kind`` the failure) naming what is wrong, never
products computed from it.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from processing.errors import TakeError

DARK_LEVEL = 0.02  # of full scale: a channel at or below it is dark
SATURATED_LEVEL = 0.98  # of full scale: a channel at or above it is saturated


def _channel_max(img: np.ndarray) -> np.ndarray:
    # Elementwise maxima of the channel planes: much faster than a reduction over the last axis.
    out = img[..., 0].copy()
    for c in range(1, img.shape[-1]):
        np.maximum(out, img[..., c], out=out)
    return out


def check_black_white(frames: Sequence[np.ndarray], exposures_s: Sequence[float], gains: Sequence[float],
                      footprint: np.ndarray, labels: Sequence[str], name: str, dark_fraction: float = 0.99,
                      saturated_fraction: float = 0.98) -> None:
    """Refuse an all-black or all-white bracket (raises ``TakeError``, kind ``all_black`` or ``all_white``).

    All-black: every frame is dark (at most 2% of full scale in every channel) over
    ``dark_fraction`` of the probe's ``footprint``. All-white: every frame is saturated (within 2%
    of full scale in some channel) over ``saturated_fraction`` of it. Judged on each frame's pixels,
    not on the exposures stated: with the exposures wrong (all the same, reversed), the consistency
    check (``check_consistency``) names that instead. Brackets of mixed sizes or depths, or of
    float frames, are left to the merge, which refuses them with its own message.
    """
    imgs = list(frames)
    if any(im.dtype not in (np.uint8, np.uint16) for im in imgs) or len({im.shape for im in imgs}) != 1 \
            or len({im.dtype for im in imgs}) != 1:
        return
    top = float(np.iinfo(imgs[0].dtype).max)
    # The fractions are judged on a regular subsample of about 65k pixels: +-0.5% at worst, a
    # sixteenth of the work on a 1024^2 probe (this check is on the daemon's latency path).
    step = max(1, int(math.sqrt(imgs[0].shape[0] * imgs[0].shape[1] / 65536.0)))
    fp = footprint[::step, ::step]
    n_fp = max(int(np.count_nonzero(fp)), 1)

    # Channel max <= dark level means every channel is dark; channel max >= the top means one is saturated.
    def dark(i):
        return np.count_nonzero((_channel_max(imgs[i][::step, ::step]) <= DARK_LEVEL * top) & fp) / n_fp

    def saturated(i):
        return np.count_nonzero((_channel_max(imgs[i][::step, ::step]) >= SATURATED_LEVEL * top) & fp) / n_fp

    # The frame that should be brightest (darkest) first: if it is not dark (saturated), the
    # bracket is not black (white), and no other frame need be looked at.
    ev = [float(t) * float(g) for t, g in zip(exposures_s, gains)]
    for test, frac, first, kind in ((dark, dark_fraction, int(np.argmax(ev)), "all_black"),
                                    (saturated, saturated_fraction, int(np.argmin(ev)), "all_white")):
        if test(first) < frac:
            continue
        shares = [test(i) for i in range(len(imgs))]
        if min(shares) < frac:
            continue
        i = int(np.argmin(shares))
        frame = f"{labels[i]} x {float(gains[i]):g}"
        if kind == "all_black":
            raise TakeError(kind=kind, message=f"{name}: the bracket is black ({100 * min(shares):.1f}% of the probe dark "
                                     f"even in its brightest frame, {frame}): lens cap, or lights off?")
        raise TakeError(kind=kind, message=f"{name}: the bracket is white ({100 * min(shares):.1f}% of the probe saturated "
                                 f"even in its darkest frame, {frame}): no radiance can be measured")


def check_consistency(exposure_factors: Sequence[float] | None, exposures_us: Sequence[float], name: str,
                      tolerance: float = 1.5, where: str = "the manifest's exposure_us values",
                      frames: str = "the probe frames") -> None:
    """Refuse a bracket whose frames disagree with their stated exposures in more than one frame.

    ``exposure_factors``: each frame's apparent exposure over its stated one, from the merge
    (``processing.hdr.exposure_screen.exposure_factors``). One outlier is a camera that ignored one
    request: the merge leaves it out and says so. Two or more mean the exposure times themselves are
    wrong (reversed, duplicated, in the wrong unit), and any radiance computed from them would be
    silently wrong. ``where``: what the message asks the user to check; ``frames``: what it calls them.
    """
    factors = np.asarray(exposure_factors or [], dtype=np.float64)
    ok = np.isfinite(factors)
    bad = ok & ((factors > tolerance) | (factors < 1.0 / tolerance))
    if bad.sum() >= 2:
        worst = [f"frame {i} ({exposures_us[i]:g} us looks like {exposures_us[i] * factors[i]:.0f} us)"
                 for i in np.nonzero(bad)[0][:3]]
        raise TakeError(kind="exposures", message=f"{name}: {frames}' brightness contradicts their exposure times in "
                                        f"{int(bad.sum())} frames ({'; '.join(worst)}): check {where}")
