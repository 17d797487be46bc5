"""RAW brackets (DNG, CR2, CR3, NEF, ARW) through LibRaw (``rawpy``): linear data, merged noise-optimally.

A RAW frame needs no response curve: after the black level is subtracted its photosite values are
proportional to the light. ``merge_raw`` merges a bracket in the mosaic domain by default
(``processing.hdr.raw_mosaic``: per photosite, then one demosaic); what follows is the developed
path it falls back to for non-Bayer sensors (``domain="developed"``). Each frame is developed by
LibRaw with a linear transfer and no brightening
(``postprocess(gamma=(1, 1), no_auto_bright=True, output_bps=16)``), the black and white levels
and the white balance read from the file, the camera's colour matrix to linear Rec.709 primaries
(``ColorSpace.sRGB`` with gamma 1). LibRaw maps ``white - black`` of the file to 65535, so a
developed value ``v = out / 65535`` is in units of the sensor's full scale, and ``v / (t g)``
estimates the same radiance in every frame (t exposure in seconds, g gain).

Saturation is found in the mosaic, before demosaicing spreads it: a photosite at or above the
sensor's clipping point (LibRaw's per-channel camera white level when the file gives one, else its
white level) marks every output pixel within ``CLIP_REACH`` photosites as clipped in that frame,
as does any output channel at 65535.

Merge (``merge_linear``): for each pixel the estimates ``y_i = v_i / (t_i g_i)`` of the frames where
it is not clipped are combined with the inverse-variance weights of a Poisson + Gaussian sensor,

    var(v_i) = shot * g_i * s_i + read,   s_i = L t_i g_i   (the expected value),
    w_i = (t_i g_i)^2 / var(v_i),         L = sum w_i y_i / sum w_i,

(Hasinoff, Durand and Freeman 2010, "Noise-optimal capture for high dynamic range photography";
Granados et al. 2010, "Optimal HDR reconstruction with linear digital cameras"). The variance is
evaluated at the expected value, from a first pass with weights proportional to t g (the
shot-noise-limited optimum), never at the noisy sample itself, so a weight does not correlate with
its own noise. ``shot`` is 1 / (full well in electrons) and ``read`` the read noise variance, both
in full-scale units at gain 1 (``NoiseModel``; defaults are typical of a DSLR, calibrate them for a
body). A pixel clipped in every frame gets the largest ``v_i / (t_i g_i)``, i.e. the clipping level
over the shortest exposure (the physical lower bound) and is flagged; linear data has no black
floor, so a negative estimate (noise around zero) becomes 0 and is flagged black.

``merge_raw(..., space="acescg")`` converts the merged radiance to ACEScg (AP1 primaries, ACES
white) through XYZ with a Bradford adaptation from D65 (``rec709_to_acescg``).

Units: exposures in seconds (kept exactly as given), gains multipliers, radiance in full-scale
units per second at gain 1. Output float32, never NaN or Inf. Bad input raises ``InputError``.
"""
from __future__ import annotations

import io
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from processing.errors import InputError
from processing.formats.raw_frames import RAW_SUFFIXES
from processing.hdr.merge import Merged

INSTALL = "pip install rawpy"
CLIP_REACH = 2  # photosites a demosaic (AHD) spreads a clipped site over
_FULL = 65535.0
_BAND = 256  # rows merged at once
SPACES = ("rec709", "acescg")
DOMAINS = ("mosaic", "developed")
SATURATION_MARGIN = 0.01  # of full scale below the clipping point: counted as clipped
# chromaticities (x, y): ITU-R BT.709 with D65; ACES AP1 (ACEScg) with the ACES white (SMPTE ST 2065-1)
_REC709 = ((0.64, 0.33), (0.30, 0.60), (0.15, 0.06)), (0.3127, 0.3290)
_AP1 = ((0.713, 0.293), (0.165, 0.830), (0.128, 0.044)), (0.32168, 0.33767)
_BRADFORD = np.array([[0.8951, 0.2664, -0.1614], [-0.7502, 1.7135, 0.0367], [0.0389, -0.0685, 1.0296]])


def _xyz(xy) -> np.ndarray:
    x, y = xy
    return np.array([x / y, 1.0, (1 - x - y) / y])


def _rgb_to_xyz(space) -> np.ndarray:
    """The RGB -> XYZ matrix of primaries and white (each primary scaled so RGB white is XYZ white)."""
    prim, white = space
    p = np.stack([_xyz(c) for c in prim], axis=1)
    return p * np.linalg.solve(p, _xyz(white))[None, :]


def rec709_to_acescg() -> np.ndarray:
    """Linear Rec.709 -> ACEScg (AP1): through XYZ with a Bradford adaptation from D65 to the ACES white."""
    src, dst = _xyz(_REC709[1]), _xyz(_AP1[1])
    cat = np.linalg.inv(_BRADFORD) @ np.diag((_BRADFORD @ dst) / (_BRADFORD @ src)) @ _BRADFORD
    return np.linalg.inv(_rgb_to_xyz(_AP1)) @ cat @ _rgb_to_xyz(_REC709)


@dataclass(frozen=True)
class NoiseModel:
    """Sensor noise in full-scale units at gain 1: ``var(v) = shot * gain * v + read``.

    ``shot`` = 1 / full-well electrons; ``read`` = (read noise / (white - black))^2.
    """

    shot: float = 1.0 / 20000.0
    read: float = (3.0 / 15000.0) ** 2

    def __post_init__(self):
        if not (math.isfinite(self.shot) and self.shot >= 0 and math.isfinite(self.read) and self.read >= 0
                and self.shot + self.read > 0):
            raise InputError(f"noise model needs shot >= 0 and read >= 0, not both 0 (got {self.shot}, {self.read})")


@dataclass
class RawFrame:
    """One developed RAW frame: linear Rec.709 in full-scale units, where it clipped, and its levels."""

    linear: np.ndarray  # (H, W, 3) float32, 1.0 = the sensor's full scale (white - black)
    clipped: np.ndarray  # (H, W) bool: saturated photosites reach this pixel
    exposure_s: float
    gain: float
    black: list[float]  # per CFA channel, from the file
    white: float  # the file's white level
    saturation: float  # the sensor's clipping point in raw units (the saturation limit used)
    meta: dict = field(default_factory=dict)


def _rawpy():
    try:
        import rawpy
    except ImportError:
        raise InputError(f"RAW frames need LibRaw's Python binding: {INSTALL}") from None
    return rawpy


def is_raw(path) -> bool:
    """True for a file name with a RAW suffix this module reads."""
    return Path(str(path)).suffix.lower() in RAW_SUFFIXES


def _open(rawpy, src):
    name = src if isinstance(src, (str, os.PathLike)) else "RAW data"
    try:
        if isinstance(src, (bytes, bytearray, memoryview)):
            return rawpy.imread(io.BytesIO(bytes(src))), name
        return rawpy.imread(str(src)), name
    except (rawpy.LibRawError, OSError) as exc:
        raise InputError(f"{name}: not a RAW file LibRaw reads ({type(exc).__name__})") from None


def _clip_mask(raw_visible: np.ndarray, limit: np.ndarray, colors: np.ndarray, reach: int) -> np.ndarray:
    """Photosites at their channel's clipping point, dilated by ``reach`` (a separable max)."""
    site = raw_visible >= limit[colors]
    m = site.copy()
    for ax in (0, 1):
        grown = m.copy()
        for k in range(1, reach + 1):
            grown |= np.roll(m, k, axis=ax) | np.roll(m, -k, axis=ax)
        m = grown
    return m


def read_raw(src, exposure_s: float | None = None, gain: float = 1.0, white_balance="camera",
             margin: float = 0.0) -> RawFrame:
    """Develop one RAW file linearly to Rec.709 (LibRaw), with its clip mask.

    Parameters
    ----------
    src : a path or the file's bytes.
    exposure_s : exposure time in seconds; None = the file's own (LibRaw's ``other.shutter_speed``).
    gain : the frame's gain as a multiplier (ISO / base ISO).
    white_balance : "camera" (as shot, from the file), "daylight" (the camera's daylight
        multipliers), or four multipliers (R, G, B, G2) used for every frame of a bracket.
    margin : fraction of (white - black) below the clipping point still counted as clipped.
    """
    rawpy = _rawpy()
    raw, name = _open(rawpy, src)
    with raw:
        black = [float(b) for b in raw.black_level_per_channel]
        white = float(raw.white_level)
        cam_white = raw.camera_white_level_per_channel
        sat = np.asarray(cam_white if cam_white is not None and min(cam_white) > 0 else [white] * 4, float)
        from processing.hdr.raw_mosaic import simple_seconds

        own = simple_seconds(float(raw.other.shutter_speed))
        if exposure_s is None:
            exposure_s = own if own is not None else float("nan")
        t, g = float(exposure_s), float(gain)
        if not (math.isfinite(t) and t > 0 and math.isfinite(g) and g > 0):
            raise InputError(f"{name}: exposure and gain must be positive (got {exposure_s} s, gain {gain}); "
                             "the file does not say its exposure: give it")
        limit = sat - margin * (white - np.asarray(black))
        clipped = _clip_mask(raw.raw_image_visible, limit, raw.raw_colors_visible, CLIP_REACH)
        kw = {"gamma": (1, 1), "no_auto_bright": True, "output_bps": 16, "output_color": rawpy.ColorSpace.sRGB,
              "highlight_mode": rawpy.HighlightMode.Clip, "adjust_maximum_thr": 0.0}
        if white_balance == "camera":
            kw["use_camera_wb"] = True
        elif white_balance == "daylight":
            kw["user_wb"] = [float(v) for v in raw.daylight_whitebalance]
        else:
            wb = [float(v) for v in white_balance]
            if len(wb) != 4 or not all(math.isfinite(v) and v > 0 for v in wb):
                raise InputError(f"white balance: 'camera', 'daylight' or four positive multipliers, not {white_balance!r}")
            kw["user_wb"] = wb
        try:
            out = raw.postprocess(**kw)
        except rawpy.LibRawError as exc:
            if np.asarray(raw.raw_pattern).shape == (2, 2):
                raise InputError(f"{name}: LibRaw cannot develop it ({type(exc).__name__})") from None
            # LibRaw's X-Trans interpolation fails on some builds (an I/O error): its linear one does not,
            # on a fresh handle (a failed development leaves this one unusable)
            again, _ = _open(rawpy, src)
            with again:
                try:
                    out = again.postprocess(**kw, demosaic_algorithm=rawpy.DemosaicAlgorithm.LINEAR)
                except rawpy.LibRawError as exc2:
                    raise InputError(f"{name}: LibRaw cannot develop it ({type(exc2).__name__})") from None
        model = {"pattern": raw.color_desc.decode("ascii", "replace"), "raw_type": str(raw.raw_type).split(".")[-1],
                 "file_exposure_s": own}
    if out.shape[:2] != clipped.shape:  # a rotated or cropped development: judge clipping from the output only
        clipped = np.zeros(out.shape[:2], bool)
    clipped |= (out >= _FULL).any(axis=-1)
    # LibRaw scales (white - black) to 65535, then applies the white-balance multipliers
    linear = (out.astype(np.float32) / np.float32(_FULL))
    return RawFrame(linear, clipped, t, g, black, white, float(sat.min()), model)


def merge_linear(images: list[np.ndarray], exposures_s, gains=None, clipped: list[np.ndarray] | None = None,
                 noise: NoiseModel | None = None) -> Merged:
    """Noise-optimal merge of linear frames (full-scale units) into radiance (full-scale units / s).

    Parameters
    ----------
    images : (H, W, 3) float frames, linear, 1.0 = full scale; all the same size.
    exposures_s : exposure time of each frame (s). gains : gain multipliers (default 1).
    clipped : per frame, (H, W) bool masks of clipped pixels (default: none).
    noise : the sensor's ``NoiseModel`` (default: typical values).

    Returns
    -------
    Merged with float32 radiance, the clipped (no unclipped frame) and black (estimate <= 0) masks.
    """
    noise = noise or NoiseModel()
    ims = [np.asarray(im, np.float32) for im in images]
    if not ims:
        raise InputError("a RAW bracket needs at least one frame")
    if any(im.ndim != 3 or im.shape != ims[0].shape or im.shape[-1] != 3 for im in ims):
        raise InputError("RAW bracket frames must all be (H, W, 3) of one size, got " + ", ".join(str(im.shape) for im in ims))
    if any(not np.isfinite(im).all() for im in ims):
        raise InputError("RAW bracket frames hold NaN or Inf")
    t = np.asarray([float(x) for x in exposures_s], np.float64)
    g = np.ones_like(t) if gains is None else np.asarray([float(x) for x in gains], np.float64)
    if t.shape != (len(ims),) or g.shape != t.shape or not (np.isfinite(t).all() and (t > 0).all()
                                                             and np.isfinite(g).all() and (g > 0).all()):
        raise InputError(f"a RAW bracket needs one positive exposure (s) and gain per frame, got {list(t)}, {list(g)}")
    h, w = ims[0].shape[:2]
    masks = [np.zeros((h, w), bool) if clipped is None else np.asarray(clipped[i], bool) for i in range(len(ims))]
    if any(m.shape != (h, w) for m in masks):
        raise InputError("RAW bracket clip masks must match the frames' size")
    rad = np.empty((h, w, 3), np.float64)
    none = np.empty((h, w), bool)
    for r0 in range(0, h, _BAND):  # bands of rows bound the float64 working set on 24-Mpixel frames
        sl = slice(r0, min(h, r0 + _BAND))
        rad[sl], none[sl] = _merge_band([im[sl] for im in ims], [m[sl] for m in masks], t, g, noise)
    black = (rad <= 0).any(-1) & ~none
    rad = np.maximum(rad, 0.0)
    if not np.isfinite(rad).all() or rad.max(initial=0) > np.finfo(np.float32).max:
        raise InputError("RAW merge produced non-finite radiance (check exposures and gains)", kind="implausible")
    meta = {"frames": len(ims), "exposures_s": list(map(float, t)), "gains": list(map(float, g)),
            "noise": {"shot": noise.shot, "read": noise.read}, "clipped_pixels": int(none.sum()),
            "black_pixels": int(black.sum()), "weights": "inverse variance, Poisson + Gaussian"}
    warn = [f"{int(none.sum())} pixels are clipped in every frame: their radiance is a lower bound"] if none.any() else []
    return Merged(rad.astype(np.float32), none, black, warn, meta)


def _merge_band(ims, masks, t, g, noise: NoiseModel):
    """The two-pass inverse-variance merge of one band of rows; (radiance, clipped-everywhere)."""
    tg = (t * g)[:, None, None, None]
    ok = np.stack([~m for m in masks])[..., None]  # (N, h, W, 1)
    y = np.stack(ims).astype(np.float64) / tg
    # pass 1: the shot-noise optimum (weights ~ t g) gives the expected signal of every frame
    w1 = ok * tg
    est = np.maximum((w1 * y).sum(0) / np.maximum(w1.sum(0), 1e-300), 0.0)
    # pass 2: inverse-variance weights with the variance at the expected value, not at the sample
    var = np.maximum(noise.shot * g[:, None, None, None] * (est[None] * tg) + noise.read, 1e-300)  # never 0
    w2 = ok * tg**2 / var
    rad = (w2 * y).sum(0) / np.maximum(w2.sum(0), 1e-300)
    none = ~ok.any(0)[..., 0]  # clipped in every frame: the bound over the shortest exposure
    rad[none] = y.max(0)[none]
    return rad, none


def merge_raw(sources, exposures_s=None, gains=None, noise: NoiseModel | None = None, white_balance="camera",
              space: str = "rec709", domain: str = "mosaic", demosaic: str = "bilinear",
              on_mismatch: str = "exclude", exposure_tolerance: float = 1.5,
              saturation_margin: float = SATURATION_MARGIN) -> Merged:
    """Merge RAW files in linear Rec.709 or ACEScg.

    ``domain="mosaic"`` (default): every photosite merged across the frames, then demosaiced once
    (``processing.hdr.raw_mosaic``); a file that is not a 2 x 2 Bayer mosaic (X-Trans, Foveon) makes
    the whole bracket go the developed way; ``demosaic``: "bilinear" or "mhc" there
    (``raw_mosaic.merge_mosaics``). ``domain="developed"``: each file developed by LibRaw
    (``read_raw``) and the frames merged (``merge_linear``).

    ``on_mismatch`` / ``exposure_tolerance``: a frame whose photosites' brightness contradicts its
    exposure (``raw_mosaic.exposure_factors``) is left out, warned about or refused, as
    ``processing.hdr.merge.merge`` does (``processing.hdr.exposure_screen.screen``; mosaic domain);
    ``meta["exposure_factors"]`` holds each frame's factor.

    ``saturation_margin``: a photosite within this fraction of full scale (white - black) of its
    clipping point counts as clipped (default 1%, as the 8-bit path's 3 codes: sensors leave
    linearity just before they clip).

    ``exposures_s``: seconds per file (None: each file's own). ``white_balance`` other than
    "camera" is applied to every frame alike; with "camera" the first frame's as-shot multipliers
    are used for all, so one white balance spans the bracket.
    """
    from processing.hdr import raw_mosaic

    sources = list(sources)
    if not sources:
        raise InputError("a RAW bracket needs at least one file")
    if space not in SPACES:
        raise InputError(f"RAW output space must be one of {', '.join(SPACES)}, got {space!r}")
    if not (isinstance(saturation_margin, (int, float)) and 0 <= saturation_margin < 0.5):
        raise InputError(f"saturation_margin must be a fraction in [0, 0.5), got {saturation_margin!r}")
    if domain not in DOMAINS:
        raise InputError(f"RAW merge domain must be one of {', '.join(DOMAINS)}, got {domain!r}")
    ts = [None] * len(sources) if exposures_s is None else list(exposures_s)
    gs = [1.0] * len(sources) if gains is None else list(gains)
    if len(ts) != len(sources) or len(gs) != len(sources):
        raise InputError(f"{len(sources)} RAW files but {len(ts)} exposures and {len(gs)} gains")
    m = None
    if domain == "mosaic":
        try:
            mosaics = [raw_mosaic.read_mosaic(s, t, g, saturation_margin) for s, t, g in zip(sources, ts, gs)]
        except raw_mosaic.NotBayer:
            pass  # the developed path below
        else:
            m = merge_mosaic_bracket(mosaics, noise, white_balance, demosaic, on_mismatch, exposure_tolerance)
    if m is None:
        m = _merge_developed(sources, ts, gs, noise, white_balance, saturation_margin)
    if space == "acescg":  # a linear map: applied to the merged radiance it equals merging converted frames
        m.radiance = np.maximum(m.radiance @ rec709_to_acescg().T.astype(np.float32), 0).astype(np.float32)
    m.meta["space"] = "linear Rec.709" if space == "rec709" else "ACEScg"
    return m


def merge_mosaic_bracket(mosaics, noise: NoiseModel | None = None, white_balance="camera", demosaic: str = "bilinear",
                         on_mismatch: str = "exclude", exposure_tolerance: float = 1.5,
                         footprint: np.ndarray | None = None) -> Merged:
    """A bracket of ``raw_mosaic.Mosaic`` frames screened for exposures that contradict the
    photosites, then merged in the mosaic domain (``raw_mosaic.merge_mosaics``).

    ``merge_raw``'s mosaic path and the processing pipeline's merge of a RAW take both come here
    (``footprint``: the pixels wanted, as ``merge_mosaics`` takes it).
    ``meta`` adds ``frames_used``, each frame's ``exposure_factors`` (NaN with one frame), and the
    frames' black levels, white levels and clipping points (raw units).
    """
    from processing.hdr import raw_mosaic

    mosaics = list(mosaics)
    keep, factors, notes = _screen(mosaics, on_mismatch, exposure_tolerance)
    m = raw_mosaic.merge_mosaics([mosaics[i] for i in keep], noise, white_balance, demosaic, footprint)
    m.warnings[:0] = notes
    m.meta.update({"frames_used": keep, "exposure_factors": factors,
                   "black_levels": [f.black.tolist() for f in mosaics],
                   "white_levels": [f.white for f in mosaics],
                   "saturation": [float(f.saturation.min()) for f in mosaics]})
    return m


def _screen(mosaics, action: str, tolerance: float) -> tuple[list[int], list[float], list[str]]:
    """The frames kept, each frame's apparent exposure factor, and the warnings (from 2 frames up)."""
    from processing.hdr import exposure_screen, raw_mosaic

    exposure_screen.check_action(action)
    if len(mosaics) < 2:
        return list(range(len(mosaics))), [float("nan")] * len(mosaics), []
    t = np.asarray([m.exposure_s for m in mosaics])
    s = exposure_screen.screen(lambda keep: raw_mosaic.exposure_factors([mosaics[i] for i in keep]), t, tolerance,
                               action, stage="merge")
    return s.keep, s.factors, s.warnings


def _merge_developed(sources, ts, gs, noise, white_balance, margin: float) -> Merged:
    """Each file developed by LibRaw, then the frames merged (``merge_linear``)."""
    wb = white_balance
    if wb == "camera":
        rawpy = _rawpy()
        raw, _ = _open(rawpy, sources[0])
        with raw:
            wb = [float(v) for v in raw.camera_whitebalance]
        if not all(v > 0 for v in wb[:3]):
            wb = "daylight"
        elif wb[3] <= 0:  # three-colour files leave G2 at 0
            wb[3] = wb[1]
    frames = [read_raw(s, t, g, wb, margin) for s, t, g in zip(sources, ts, gs)]
    m = merge_linear([f.linear for f in frames], [f.exposure_s for f in frames], [f.gain for f in frames],
                     [f.clipped for f in frames], noise)
    m.meta.update({"black_levels": [f.black for f in frames], "white_levels": [f.white for f in frames],
                   "saturation": [f.saturation for f in frames], "white_balance": wb,
                   "domain": "developed (each frame by LibRaw, then merged)"})
    return m
