"""RAW brackets merged in the mosaic domain: one noise-optimal estimate per photosite, demosaiced once.

Developing each RAW frame first (``processing.hdr.raw.read_raw``) makes a clipped photosite spoil
every pixel the demosaic reaches from it, so whole neighbourhoods of good samples are dropped in
that frame. Here the Bayer mosaic of each frame is read as it is (LibRaw's ``raw_image_visible``),
and merged photosite by photosite:

    v_i = (raw_i - black_c) / (white - black_c)          full-scale units (1.0 = white - black)
    y_i = v_i / (t_i g_i),  w_i = (t_i g_i)^2 / var(v_i),  var(v_i) = shot g_i s_i + read

over the frames where that one photosite is below its channel's clipping point (``s_i`` the
expected value from a first pass weighted by t g; Hasinoff, Durand and Freeman 2010; Granados et
al. 2010; see ``processing.hdr.raw``). A photosite clipped in a frame costs only itself in that
frame. The merged mosaic (full-scale units per second at gain 1) is white balanced (multipliers
scaled so the smallest is 1, as LibRaw does), demosaiced once by a linear interpolation (linear, so
right for HDR data at any scale): bilinear by default, or the gradient-corrected interpolation of
Malvar, He and Cutler 2004 ("High-quality linear interpolation for demosaicing of Bayer-patterned
color images"), sharper but noisier (measured: log-luminance RMS 0.0063 against 0.0048 bilinear on
tests/test_raw_vs_ldr.py's scene, where noise dominates). Then the file's camera matrix (LibRaw's
``rgb_cam``) takes it to linear Rec.709.

A photosite clipped in every frame has no measurement: every output pixel whose demosaic window
holds one is flagged clipped and given the physical bound, the clipping level over the
shortest exposure x gain, neutral (white balanced, every channel equal, as LibRaw's clipping
highlight mode renders a saturated site): the radiance there is at least that. A pixel whose
demosaiced value is not positive in some channel (noise around black, or the interpolation's
overshoot at a hard edge) is set to 0 there and flagged black.

Only 2 x 2 Bayer patterns (RGGB and its shifts) are merged here; ``is_bayer`` tells, and other
sensors (X-Trans, Foveon) go through the developed path. Output float32, never NaN or Inf.
"""
from __future__ import annotations

import io
import math
import os
from dataclasses import dataclass, field, replace
from fractions import Fraction

import numpy as np

from processing.errors import InputError
from processing.formats import limits
from processing.hdr.merge import Merged
from processing.hdr.raw import NoiseModel, _rawpy

_BAND = 512  # mosaic rows merged at once (bounds the working set)


def _kernels(rows_g, rows_row, rows_diag, scale):
    g, row, diag = (np.array(r, np.float32) / scale for r in (rows_g, rows_row, rows_diag))
    return {"g": g, "row": row, "col": np.ascontiguousarray(row.T), "diag": diag}


# per demosaic: its reach (photosites) and kernels: G at R or B; R (B) at G in an R (B) row; its
# transpose; R at B and B at R
DEMOSAICS = {
    # Malvar, He and Cutler 2004 (x 1/8): bilinear plus a share of the site's own Laplacian
    "mhc": (2, _kernels([[0, 0, -1, 0, 0], [0, 0, 2, 0, 0], [-1, 2, 4, 2, -1], [0, 0, 2, 0, 0], [0, 0, -1, 0, 0]],
                        [[0, 0, .5, 0, 0], [0, -1, 0, -1, 0], [-1, 4, 5, 4, -1], [0, -1, 0, -1, 0], [0, 0, .5, 0, 0]],
                        [[0, 0, -1.5, 0, 0], [0, 2, 0, 2, 0], [-1.5, 0, 6, 0, -1.5], [0, 2, 0, 2, 0],
                         [0, 0, -1.5, 0, 0]], 8)),
    # the mean of the nearest sites of each colour (x 1/4)
    "bilinear": (1, _kernels([[0, 1, 0], [1, 0, 1], [0, 1, 0]], [[0, 0, 0], [2, 0, 2], [0, 0, 0]],
                             [[1, 0, 1], [0, 0, 0], [1, 0, 1]], 4)),
}


class NotBayer(InputError):
    """The file's sensor is not a 2 x 2 Bayer mosaic (X-Trans, Foveon): develop it with LibRaw instead."""


@dataclass
class Mosaic:
    """One RAW frame's Bayer mosaic as it left the sensor, with what it takes to read it."""

    raw: np.ndarray  # (H, W) uint16 photosite values as stored
    pattern: np.ndarray  # (2, 2) colour index (0 R, 1 G, 2 B, 3 second G) of the top-left 2 x 2 block
    black: np.ndarray  # (4,) black level per colour index, raw units
    white: float  # the file's white level, raw units
    saturation: np.ndarray  # (4,) clipping point per colour index, raw units
    exposure_s: float
    gain: float
    as_shot_wb: np.ndarray  # (4,) the camera's white balance multipliers as shot (0 where unknown)
    daylight_wb: np.ndarray  # (4,)
    rgb_cam: np.ndarray  # (3, 3) camera RGB (white balanced) -> linear Rec.709
    meta: dict = field(default_factory=dict)

    @property
    def colors(self) -> np.ndarray:
        """(H, W) colour index of every photosite."""
        return self.colors_of(slice(None))

    def colors_of(self, rows: slice) -> np.ndarray:
        """(rows, W) uint8 colour index of the photosites of these rows."""
        h, w = self.raw.shape
        r = np.arange(h)[rows] % 2
        # the pattern's row pairs repeated along the row: a copy, not a per-photosite gather
        return np.tile(self.pattern.astype(np.uint8)[r], (1, (w + 1) // 2))[:, :w]

    def exposed(self, exposure_s: float, gain: float, margin: float = 0.0) -> Mosaic:
        """This mosaic (its photosites shared, not copied) with another exposure and gain, its clipping
        point lowered by ``margin`` of full scale (as ``read_mosaic``'s)."""
        sat = self.saturation - margin * (self.white - self.black)
        return replace(self, exposure_s=float(exposure_s), gain=float(gain), saturation=sat)

    def values(self, rows: slice) -> tuple[np.ndarray, np.ndarray]:
        """Rows of the mosaic in full-scale units (float32), and where they clipped."""
        raw = self.raw[rows]
        col = self.colors_of(rows)
        black = self.black.astype(np.float32)[col]
        v = (raw.astype(np.float32) - black) / (np.float32(self.white) - black)
        return v, raw >= self.saturation[col]

    def site_values(self, sites: tuple[slice, slice], color: int) -> tuple[np.ndarray, np.ndarray]:
        """``values`` of photosites all of one colour index (a strided slice of one Bayer phase):
        the same numbers, with the channel's levels as scalars."""
        raw = self.raw[sites]
        black = np.float32(self.black[color])
        v = (raw.astype(np.float32) - black) / (np.float32(self.white) - black)
        return v, raw >= self.saturation[color]


def is_bayer(pattern: np.ndarray) -> bool:
    """True for a 2 x 2 colour filter of one red, one blue and two greens."""
    p = np.asarray(pattern)
    if p.shape != (2, 2):
        return False
    flat = sorted(int(c) for c in p.ravel())
    return flat in ([0, 1, 1, 2], [0, 1, 2, 3])


def _open(rawpy, src, max_pixels: int):
    """An opened, size-checked and unpacked ``rawpy.RawPy`` (the pixel count checked before unpacking)."""
    name = str(src) if isinstance(src, (str, os.PathLike)) else "RAW data"
    if not isinstance(src, (bytes, bytearray, memoryview)):
        try:
            size = os.stat(src).st_size
        except OSError as exc:
            raise InputError(f"{name}: {exc.strerror or exc}") from None
        if size > limits.MAX_FRAME_BYTES:
            raise InputError(f"{name}: {size / 2**20:.0f} MB, over the {limits.MAX_FRAME_BYTES >> 20} MB a frame file "
                             "may be", kind="too_large")
    raw = rawpy.RawPy()
    try:
        if isinstance(src, (bytes, bytearray, memoryview)):
            raw.open_buffer(io.BytesIO(bytes(src)))
        else:
            raw.open_file(str(src))
        s = raw.sizes
        if s.raw_width * s.raw_height > max_pixels or s.width * s.height > max_pixels:
            raise InputError(f"{name}: declares {s.raw_width} x {s.raw_height} photosites, over the "
                             f"{max_pixels / 1e6:.0f} MP a frame may have", kind="too_large")
        raw.unpack()
    except InputError:
        raw.close()
        raise
    except (rawpy.LibRawError, OSError, MemoryError) as exc:
        raw.close()
        raise InputError(f"{name}: not a RAW file LibRaw reads ({type(exc).__name__})", kind="unreadable_image") from None
    return raw, name


def _file_exposure(raw) -> float | None:
    """LibRaw's shutter speed (float32 in the file's metadata) as the nearest simple fraction of a
    second where one lies within float32's rounding (1/3 s, not 0.33333334), else as it is (1 us)."""
    return simple_seconds(float(raw.other.shutter_speed))


def simple_seconds(t: float) -> float | None:
    """A float32-rounded time in seconds as the simple fraction (denominator up to 100000) it rounds,
    if one is within 1e-6 of it relatively; None for a time that is not positive and finite."""
    if not (math.isfinite(t) and t > 0):
        return None
    f = float(Fraction(t).limit_denominator(100_000))
    return f if abs(f - t) <= 1e-6 * t else t


def read_mosaic(src, exposure_s: float | None = None, gain: float = 1.0, margin: float = 0.0,
                max_pixels: int = limits.MAX_FRAME_PIXELS) -> Mosaic:
    """Read one RAW file's Bayer mosaic and levels (LibRaw), without developing it.

    Parameters
    ----------
    src : a path or the file's bytes.
    exposure_s : exposure time in seconds; None = the file's own (LibRaw's, which ``meta["file_exposure_s"]``
        holds either way: None where the file gives none).
    gain : the frame's gain as a multiplier.
    margin : fraction of (white - black) below the clipping point still counted as clipped.
    max_pixels : the most photosites a frame may declare (checked before the data is unpacked).

    Raises
    ------
    InputError
        One line: unreadable, too large, no exposure, bad levels; ``NotBayer`` for other sensors.
    """
    rawpy = _rawpy()
    raw, name = _open(rawpy, src, max_pixels)
    with raw:
        pattern = np.asarray(raw.raw_pattern)
        if raw.num_colors != 3 or not is_bayer(pattern):
            raise NotBayer(f"{name}: not a 2 x 2 Bayer sensor ({raw.color_desc.decode('ascii', 'replace')}, pattern "
                           f"{pattern.shape[0]} x {pattern.shape[1]}); it is developed by LibRaw instead")
        black = np.asarray(raw.black_level_per_channel, np.float64)
        white = float(raw.white_level)
        cam_white = raw.camera_white_level_per_channel
        sat = np.asarray(cam_white if cam_white is not None and min(cam_white) > 0 else [white] * 4, np.float64)
        own = _file_exposure(raw)
        if exposure_s is None:
            exposure_s = own
        t, g = float(exposure_s) if exposure_s is not None else float("nan"), float(gain)
        if not (math.isfinite(t) and t > 0 and math.isfinite(g) and g > 0):
            raise InputError(f"{name}: exposure and gain must be positive (got {exposure_s} s, gain {gain}); "
                             "the file does not say its exposure: give it")
        if not (black.shape == (4,) and np.all(black >= 0) and np.all(black < white) and np.all(sat > black)):
            raise InputError(f"{name}: its levels make no sense (black {black.tolist()}, white {white:g})")
        sat = sat - margin * (white - black)
        rgb_cam = np.asarray(raw.color_matrix, np.float64)[:, :3]
        if not (np.isfinite(rgb_cam).all() and abs(np.linalg.det(rgb_cam)) > 1e-9):
            rgb_cam = np.eye(3)
        mosaic = np.array(raw.raw_image_visible, np.uint16)  # a copy: the buffer dies with the handle
        m = Mosaic(mosaic, pattern.astype(np.int64), black, white, sat, t, g,
                   np.asarray(raw.camera_whitebalance, np.float64), np.asarray(raw.daylight_whitebalance, np.float64),
                   rgb_cam, {"pattern": raw.color_desc.decode("ascii", "replace"),
                             "raw_type": str(raw.raw_type).split(".")[-1], "file_exposure_s": own})
    return m


def white_balance(m: Mosaic, how="camera") -> np.ndarray:
    """(4,) multipliers per colour index, the smallest 1: 'camera' (as shot), 'daylight', or 4 numbers."""
    if isinstance(how, str) and how in ("camera", "daylight"):
        wb = (m.as_shot_wb if how == "camera" else m.daylight_wb).copy()
        if not (np.isfinite(wb[:3]).all() and (wb[:3] > 0).all()):
            wb = m.daylight_wb.copy() if how == "camera" else np.ones(4)
        if not (np.isfinite(wb[:3]).all() and (wb[:3] > 0).all()):
            wb = np.ones(4)
    else:
        wb = np.asarray([float(v) for v in how], np.float64)
        if wb.shape != (4,) or not (np.isfinite(wb).all() and (wb > 0).all()):
            raise InputError(f"white balance: 'camera', 'daylight' or four positive multipliers, not {how!r}")
    if not (math.isfinite(wb[3]) and wb[3] > 0):  # three-colour files leave the second green at 0
        wb[3] = wb[1]
    return wb / wb[:3].min()


def merge_sites(mosaics: list[Mosaic], noise: NoiseModel) -> tuple[np.ndarray, np.ndarray]:
    """Per-photosite inverse-variance merge; (radiance mosaic float32, clipped-in-every-frame mask).

    Radiance in full-scale units per second at gain 1; a photosite clipped in every frame holds
    its largest ``v / (t g)`` (the clipping level over the shortest exposure x gain).
    """
    h, w = mosaics[0].raw.shape
    # float32 throughout: 16 frames' weighted sums keep 1e-6 relative, far below any photosite's noise
    t = np.asarray([m.exposure_s for m in mosaics], np.float32)[:, None, None]
    g = np.asarray([m.gain for m in mosaics], np.float32)[:, None, None]
    tg = t * g
    out = np.empty((h, w), np.float32)
    none = np.empty((h, w), bool)
    # one Bayer phase at a time: every photosite of it has one colour, so its levels are scalars
    bands = [(py, px, r0) for py in (0, 1) for px in (0, 1) for r0 in range(py, h, _BAND)]
    for dy, dx, r0 in bands:
        sl = (slice(r0, min(h, r0 + _BAND), 2), slice(dx, None, 2))
        c = int(mosaics[0].pattern[dy, dx])
        vs, clips = zip(*(m.site_values(sl, c) for m in mosaics))
        y = np.stack(vs) / tg
        ok = ~np.stack(clips)
        # pass 1: weights ~ t g (the shot-noise optimum) give each photosite's expected signal
        w1 = ok * tg
        est = np.maximum((w1 * y).sum(0) / np.maximum(w1.sum(0), 1e-30), 0.0)
        # pass 2: inverse variance with the variance at that expected value, never at the sample
        var = np.maximum(noise.shot * g * (est[None] * tg) + noise.read, 1e-30)  # no read noise, no light: not 0
        w2 = ok * tg**2 / var
        rad = (w2 * y).sum(0) / np.maximum(w2.sum(0), 1e-30)
        nn = ~ok.any(0)
        rad[nn] = y.max(0)[nn]
        out[sl], none[sl] = rad, nn
    return out, none


def exposure_factors(mosaics: list[Mosaic], max_sites: int = 20000) -> np.ndarray:
    """Each frame's apparent exposure over its stated one, judged on the photosites against the others.

    As ``processing.hdr.exposure_screen.exposure_factors`` for coded frames, on a regular subsample
    of the mosaic: a frame is judged where it is well exposed (a tenth of full scale up) and not
    clipped, against the shot-noise maximum-likelihood radiance ``sum v / g / sum t`` of the other
    frames' unclipped, positive photosites. NaN where fewer than 50 photosites qualify.
    """
    from processing.hdr.exposure_screen import median_factor

    h, w = mosaics[0].raw.shape
    step = max(1, int(math.ceil(math.sqrt(h * w / max_sites))))
    rows = slice(step // 2, None, step)
    t = np.asarray([m.exposure_s for m in mosaics])[:, None]
    g = np.asarray([m.gain for m in mosaics])[:, None]
    vs, clips = zip(*(m.values(rows) for m in mosaics))
    v = np.stack([a[:, step // 2::step].ravel() for a in vs])
    ok = ~np.stack([c[:, step // 2::step].ravel() for c in clips]) & (v > 0)
    num = np.where(ok, v / g, 0.0).sum(0)
    den = np.where(ok, t, 0.0).sum(0)
    out = np.full(len(mosaics), np.nan)
    for j in range(len(mosaics)):
        rest = den - np.where(ok[j], t[j], 0.0)
        others = (num - np.where(ok[j], v[j] / g[j], 0.0)) / np.where(rest > 0, rest, 1.0)
        sel = ok[j] & (v[j] >= 0.1) & (rest > 0) & (others > 0)
        out[j] = median_factor(np.log(v[j][sel] / (t[j] * g[j])) - np.log(others[sel]), 50)
    return out


def demosaic(mosaic: np.ndarray, pattern: np.ndarray, method: str = "bilinear") -> np.ndarray:
    """Linear demosaic (``DEMOSAICS``) of a float Bayer mosaic to (H, W, 3) float32 camera RGB."""
    import cv2

    mos = np.ascontiguousarray(mosaic, np.float32)
    h, w = mos.shape
    f = {k: cv2.filter2D(mos, cv2.CV_32F, kern, borderType=cv2.BORDER_REFLECT_101)
         for k, kern in DEMOSAICS[method][1].items()}
    out = np.empty((h, w, 3), np.float32)
    p = np.where(np.asarray(pattern) == 3, 1, np.asarray(pattern))
    for dy in (0, 1):
        for dx in (0, 1):
            sl = (slice(dy, None, 2), slice(dx, None, 2))
            c = int(p[dy, dx])
            if c == 1:  # green site: red and blue from the row or the column they lie in
                beside = int(p[dy, 1 - dx])  # the colour left and right of this site
                out[sl + (1,)] = mos[sl]
                out[sl + (beside,)] = f["row"][sl]
                out[sl + (2 - beside,)] = f["col"][sl]
            else:  # red or blue site: green from the cross, the other colour from the diagonals
                out[sl + (c,)] = mos[sl]
                out[sl + (1,)] = f["g"][sl]
                out[sl + (2 - c,)] = f["diag"][sl]
    return out


def grow_mask(mask: np.ndarray, reach: int) -> np.ndarray:
    """A (2 reach + 1)^2 dilation (the pixels a demosaic window of that reach sees from a site)."""
    import cv2

    if not mask.any():
        return mask.copy()
    k = np.ones((2 * reach + 1, 2 * reach + 1), np.uint8)
    return cv2.dilate(mask.astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)


def merge_mosaics(mosaics: list[Mosaic], noise: NoiseModel | None = None, white_balance_how="camera",
                  demosaic_method: str = "bilinear", footprint: np.ndarray | None = None) -> Merged:
    """Merge RAW mosaics (``read_mosaic``) in the mosaic domain, then develop once to linear Rec.709.

    Parameters
    ----------
    mosaics : one per frame, the same size and pattern.
    noise : the sensor's ``NoiseModel`` in full-scale units at gain 1 (default: typical values).
    white_balance_how : 'camera' (the first frame's as-shot multipliers, for the whole bracket),
        'daylight', or four multipliers (R, G, B, G2).
    demosaic_method : 'bilinear' (default: the least noise, which a light probe's smooth
        radiance and its later filtering want) or 'mhc' (Malvar-He-Cutler: sharper edges, about
        1.3x the noise on smooth radiance).
    footprint : optional (H, W) bool, the pixels wanted (a probe's): outside it the radiance is 0
        and no pixel is flagged, and the counts and warnings cover it only (all is merged, so the
        demosaic sees every neighbour).

    Returns
    -------
    Merged
        float32 radiance in white-balanced full-scale units per second at gain 1 (the developed
        path's units), the clipped (a photosite in the window clipped in every frame) and black masks.
    """
    noise = noise or NoiseModel()
    if demosaic_method not in DEMOSAICS:
        raise InputError(f"demosaic must be one of {', '.join(DEMOSAICS)}, got {demosaic_method!r}")
    if not mosaics:
        raise InputError("a RAW bracket needs at least one frame")
    m0 = mosaics[0]
    for m in mosaics[1:]:
        if m.raw.shape != m0.raw.shape or not np.array_equal(m.pattern, m0.pattern):
            raise InputError(f"RAW bracket frames differ in size or colour pattern ({m0.raw.shape} and {m.raw.shape}): "
                             "one camera, one crop")
    wb = white_balance(m0, white_balance_how)
    site, none = merge_sites(mosaics, noise)
    for dy in (0, 1):
        for dx in (0, 1):
            site[dy::2, dx::2] *= np.float32(wb[m0.pattern[dy, dx]])
    rgb = demosaic(site, m0.pattern, demosaic_method)
    rgb = rgb @ m0.rgb_cam.T.astype(np.float32)
    clipped = grow_mask(none, DEMOSAICS[demosaic_method][0])
    tg = np.asarray([m.exposure_s * m.gain for m in mosaics])
    # clipping level, white balanced, of the weakest channel: what every channel of a saturated site reaches
    lim = (m0.saturation - m0.black) / (m0.white - m0.black)
    bound = float(np.min(wb * lim) / tg.min())
    rgb[clipped] = np.float32(bound)
    black = (rgb <= 0).any(-1) & ~clipped
    np.maximum(rgb, 0, out=rgb)
    if footprint is not None:
        if footprint.shape != clipped.shape:
            raise InputError(f"the footprint is {footprint.shape}, the mosaics {clipped.shape}")
        rgb[~footprint] = 0.0
        clipped &= footprint
        black &= footprint
    if not np.isfinite(rgb).all() or rgb.max(initial=0) > np.finfo(np.float32).max:
        raise InputError("RAW merge produced non-finite radiance (check exposures and gains)", kind="implausible")
    meta = {"frames": len(mosaics), "exposures_s": [m.exposure_s for m in mosaics], "gains": [m.gain for m in mosaics],
            "noise": {"shot": noise.shot, "read": noise.read}, "clipped_pixels": int(clipped.sum()),
            "black_pixels": int(black.sum()), "weights": "inverse variance per photosite, Poisson + Gaussian",
            "domain": "mosaic (merged per photosite, then demosaiced once)", "demosaic": demosaic_method,
            "white_balance": wb.tolist(), "clipped_bound": bound}
    warn = [f"{int(clipped.sum())} pixels see a photosite clipped in every frame: their radiance is a lower bound"] \
        if clipped.any() else []
    return Merged(rgb.astype(np.float32, copy=False), clipped, black, warn, meta)
