"""The one orchestrator: from a probe bracket to products, the same way through every door.

``process`` takes arrays (a ``ProbeCapture``: frames, exposures, gains, response, geometry and
rotation); ``process_take`` is the thin adapter for a take directory. ``lightrig process``, the
daemon (watch and live) and every later entry point call them with the same planner
(``processing.bake.plan``) and the same checks (``processing.hdr.checks``). The stages:

1. check: refuse a black or white bracket (and, for a take, NaN/Inf pixels);
2. unwrap: the probe's remap table first, then the merge of just the pixels it reads (a RAW
   bracket's per photosite, in the mosaic domain), the consistency of the frames with their
   exposures, the resampling and the fill of what the probe cannot see;
3. plan: which stages the scene profile needs, and whether light extraction can be skipped;
4. lights: the extraction (or its planned absence);
5. bake: SH9, irradiance, specular levels.

``Hooks`` lets a caller act between the stages without a second path: the daemon releases the
take's mapped frames once unwrapped, compares the lighting with its last products after the
lights (and stops there when nothing changed), and starts writing while the rest is baked.
"""
from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from processing.bake import plan as planner
from processing.bake.baker import BakeOptions, Products
from processing.bake.lights import Extraction
from processing.errors import InputError, TakeError, take_error
from processing.formats import limits
from processing.formats.raw_frames import quicklook16
from processing.formats.take import Take
from processing.hdr import checks
from processing.hdr.merge import Merged, merge
from processing.hdr.response import inverse_table
from processing.probe import unwrap
from processing.probe.geometry import ProbeGeometry
from processing.probe.intrinsics import Intrinsics, is_number
from processing.sphere.envmap import EnvMap, from_array

if TYPE_CHECKING:
    from processing.formats.raw_frames import RawDecoded
    from processing.hdr.raw import NoiseModel
    from processing.hdr.raw_mosaic import Mosaic

PREVIEW_FRAME_PX = 256  # the brackets are kept for the preview at about this size (its tiles are 128 px)
# a RAW frame's own exposure and the manifest's may differ by a camera's nominal rounding (1/60 s
# is 1/64 s: 7%), not by a bracket step (a third of a stop, 26%)
RAW_EXPOSURE_TOLERANCE = 2.0 ** (1.0 / 6.0)


@dataclass(frozen=True)
class FrameChecks:
    """Thresholds of the bracket checks (``processing.hdr.checks.check_black_white``): the share of
    the probe's footprint that, dark in the longest exposure (saturated in the shortest), makes
    the bracket all-black (all-white); and the memory budget the map's size is checked against."""

    dark_fraction: float = 0.99
    saturated_fraction: float = 0.98
    max_memory_mb: int = 0  # what a take may need (processing.formats.limits; 0: half the machine's)


@dataclass
class ProbeCapture:
    """A probe bracket as arrays: everything the pipeline needs, no files.

    frames: (H, W, 3) uint8 or uint16 RGB codes, one per exposure. exposures_s: exposure times in
    seconds, exact as the camera reported them. gains: analogue gain multipliers. geometry: the
    probe (``processing.probe.geometry``). probe_to_world: 3x3 rotation from the probe camera's
    OpenCV frame to the world (+Y up, -Z forward). response: the camera response record
    (``processing.hdr.response.inverse_table``); None calibrates it from the bracket itself
    (Debevec 1997), or assumes sRGB when that fails. intrinsics: the probe camera's (the mirror
    ball's unwrap uses them; None infers a focal length from the ball). radiance_per_unit: the
    absolute scale, radiance of a normalised code of 1 at 1 s and gain 1. labels: one per frame,
    for messages and the preview. name: what messages call the capture.

    raw: for a RAW bracket, each frame's Bayer mosaic (``processing.hdr.raw_mosaic.Mosaic``, its
    exposure and gain taken from ``exposures_s`` and ``gains``): the merge is then made per
    photosite (``processing.hdr.raw.merge_mosaic_bracket``), ``response`` is not used, the frame
    size is the mosaics', and ``frames`` are their quick looks
    (``processing.formats.raw_frames.quicklook16``: linear 16-bit, one pixel per 2 x 2 block of
    photosites), which the bracket checks (on the footprint at that scale) and the preview use.
    raw_noise: that sensor's noise (``processing.hdr.raw.NoiseModel``; None: typical values).
    """

    frames: Sequence[np.ndarray]
    exposures_s: Sequence[float]
    gains: Sequence[float]
    geometry: ProbeGeometry
    probe_to_world: np.ndarray
    response: dict | None = None
    intrinsics: Intrinsics | None = None
    radiance_per_unit: float = 1.0
    labels: Sequence[str] | None = None
    name: str = "capture"
    raw: Sequence[Mosaic] | None = None
    raw_noise: NoiseModel | None = None

    def frame_labels(self) -> list[str]:
        return list(self.labels) if self.labels is not None else [f"{1e6 * t:g} us" for t in self.exposures_s]


@dataclass
class Unwrapped:
    """The unwrap stage's result: the world-frame map, the merge it came from, and what the
    preview shows of the bracket (small copies, so the frames are not needed afterwards)."""

    env: EnvMap
    merged: Merged
    filled_sr: float
    preview: dict
    timings_s: dict = field(default_factory=dict)


class Hooks:
    """Called by ``process`` between its stages; the defaults do nothing."""

    def unwrapped(self, u: Unwrapped) -> None:
        """The map is final (the frames are no longer needed)."""

    def lights(self, env: EnvMap, extraction: Extraction) -> bool:
        """The lights are known; return False to stop here (``process`` then returns None)."""
        return True


def preview_brackets(frames: Sequence[np.ndarray], labels: Sequence[str]) -> list[tuple[str, np.ndarray]]:
    """Labelled small copies of the brackets for the preview: every s-th pixel, about PREVIEW_FRAME_PX wide."""
    import cv2

    out = []
    for label, img in zip(labels, frames):
        step = max(1, max(img.shape[:2]) // PREVIEW_FRAME_PX)
        # Always a copy: a mapped frame's file may be rewritten once its lease is released. Every
        # step-th pixel, by OpenCV's nearest-pixel resize of the whole steps (exactly img[::step,
        # ::step] there, several times faster than numpy's strided copy of 8-bit RGB).
        h, w = img.shape[0] // step, img.shape[1] // step
        core = img[: h * step, : w * step]
        thumb = np.array(core, order="C", copy=True) if step == 1 else \
            cv2.resize(core, (w, h), interpolation=cv2.INTER_NEAREST)
        out.append((label, thumb))
    return out


def _inverse_response(capture: ProbeCapture, bits: int) -> tuple[np.ndarray, dict, list[str]]:
    """The inverse response table, where it came from, and the calibration's warnings."""
    spec, source = capture.response, {"source": "manifest"}
    if spec is None:
        from processing.hdr import debevec1997

        try:
            spec = debevec1997.calibrate(list(capture.frames), list(capture.exposures_s), list(capture.gains))
            source = {"source": "calibrated from the bracket", "method": spec["method"],
                      "frames_used": spec["frames_used"], "residual_rms": spec["residual_rms"],
                      "warnings": spec["warnings"]}
        except InputError as exc:
            spec = None
            source = {"source": "srgb assumed", "reason": f"the bracket could not be calibrated: {exc}"}
    try:
        inv = inverse_table(spec, bits)
    except InputError as exc:
        raise take_error(f"{capture.name}: the probe camera's response", exc) from None
    except (TypeError, ValueError) as exc:
        raise TakeError(f"{capture.name}: the probe camera's response: {exc}") from None
    return inv, source, [f"response calibration: {w}" for w in source.get("warnings", [])]


def check_capture(capture: ProbeCapture, frame_checks: FrameChecks | None = None) -> None:
    """Refuse a bracket that is black or white over the probe's footprint (``TakeError``, kind
    ``all_black`` or ``all_white``)."""
    fc = frame_checks or FrameChecks()
    frames = list(capture.frames)
    if frames:
        footprint = capture.geometry.footprint(*frame_size(capture))
        if capture.raw is not None:  # quick looks: a pixel per 2 x 2 block of photosites
            h, w = frames[0].shape[:2]
            footprint = footprint[: 2 * h: 2, : 2 * w: 2]
        checks.check_black_white(frames, capture.exposures_s, capture.gains, footprint, capture.frame_labels(),
                                 capture.name, fc.dark_fraction, fc.saturated_fraction)


def frame_size(capture: ProbeCapture) -> tuple[int, int]:
    """The probe frames' (height, width) in pixels: a RAW bracket's mosaics', else its frames'."""
    if capture.raw is not None and len(capture.raw):
        return capture.raw[0].raw.shape[0], capture.raw[0].raw.shape[1]
    return capture.frames[0].shape[0], capture.frames[0].shape[1]


def unwrap_capture(capture: ProbeCapture, env_height: int | None = None, supersample: int | None = None) -> Unwrapped:
    """Merge the bracket and unwrap it into the world-frame equirect map.

    The unwrap's table comes first: the merge then covers only the pixels the unwrap reads (the
    ball's disc or the fisheye's circle, about two thirds of a frame-filling ball).
    """
    frames = list(capture.frames)
    if not frames:
        raise TakeError(f"{capture.name}: no probe frames", kind="missing_frame")
    img_h, img_w = frame_size(capture)
    geo = capture.geometry
    h = env_height or geo.default_env_height()
    t0 = time.perf_counter()
    try:
        geo.check_frame(img_w, img_h)
    except InputError as exc:
        raise take_error(capture.name, exc) from None
    ss = supersample or unwrap.auto_supersample(geo.pixels_per_sr, h)
    intr = capture.intrinsics
    if intr is not None and not (intr.width and intr.height):
        intr = Intrinsics(intr.fx, intr.fy, intr.cx, intr.cy, img_w, img_h, intr.distortion, intr.model)
    table = geo.remap_table(capture.probe_to_world, h, ss, intr)
    spans = table.footprint_spans(img_w, img_h)
    t_table = time.perf_counter() - t0
    t0 = time.perf_counter()
    if capture.raw is not None:
        m = _merge_mosaics(capture, spans)
    else:
        if frames[0].dtype not in (np.uint8, np.uint16):
            raise TakeError(f"{capture.name}: probe frames must be 8- or 16-bit images", kind="unreadable_image")
        inv, source, notes = _inverse_response(capture, 16 if frames[0].dtype == np.uint16 else 8)
        try:
            m = merge(frames, list(capture.exposures_s), list(capture.gains), inv, float(capture.radiance_per_unit),
                      spans=spans)
        except TakeError:
            raise
        except InputError as exc:  # the bracket itself (or radiance_per_unit's range): say which capture
            raise take_error(capture.name, exc) from None
        m.meta["response"] = source
        m.warnings[:0] = notes
    t_merge = time.perf_counter() - t0
    checks.check_consistency(m.meta.get("exposure_factors"), [1e6 * t for t in capture.exposures_s], capture.name)
    t0 = time.perf_counter()
    rad, valid = unwrap.apply(table, m.radiance, h)
    clip = unwrap.apply_mask(table, m.clipped, h) if m.clipped.any() else np.zeros((h, 2 * h), bool)
    rad, filled = unwrap.fill_unobserved(rad, valid)
    env = from_array(rad, capture.name)
    env.valid = valid
    env.clipped = clip
    preview = {"brackets": preview_brackets(frames, capture.frame_labels()), "merged": m.radiance}
    timings = {"merge": t_merge, "unwrap": time.perf_counter() - t0 + t_table}
    return Unwrapped(env, m, filled, preview, timings)


def _merge_mosaics(capture: ProbeCapture, spans: np.ndarray) -> Merged:
    """A RAW bracket merged per photosite (``processing.hdr.raw.merge_mosaic_bracket``: exposure
    screen, noise-optimal weights, each photosite's own clipping, one bilinear demosaic), scaled by
    ``radiance_per_unit`` and, as ``merge(spans=...)`` gives it, 0 and unflagged outside the spans."""
    from processing.hdr import raw

    mosaics = list(capture.raw or [])
    if len(mosaics) != len(capture.exposures_s) or len(mosaics) != len(capture.gains):
        raise TakeError(f"{capture.name}: {len(mosaics)} RAW mosaics for {len(capture.exposures_s)} exposures and "
                        f"{len(capture.gains)} gains", kind="manifest")
    rpu = float(capture.radiance_per_unit)
    try:
        if not (np.isfinite(rpu) and rpu > 0):
            raise InputError(f"radiance_per_unit must be positive, got {rpu}")
        exposed = [mo.exposed(t, g, raw.SATURATION_MARGIN) for mo, t, g in zip(mosaics, capture.exposures_s,
                                                                                 capture.gains)]
        cols = np.arange(mosaics[0].raw.shape[1])[None, :]
        m = raw.merge_mosaic_bracket(exposed, capture.raw_noise, footprint=(cols >= spans[:, :1]) & (cols < spans[:, 1:]))
    except TakeError:
        raise
    except InputError as exc:
        raise take_error(capture.name, exc) from None
    if rpu != 1.0:
        m.radiance *= np.float32(rpu)
        if not np.isfinite(m.radiance).all():
            raise TakeError(f"{capture.name}: the merge produced non-finite radiance (radiance_per_unit out of range)",
                            kind="implausible")
    m.meta["response"] = {"source": "RAW: linear photosites, no response"}
    return m


def process(capture: ProbeCapture, profile: planner.SceneProfile | None = None, *, options: BakeOptions | None = None,
            hooks: Hooks | None = None, frame_checks: FrameChecks | None = None,
            timings: dict[str, float] | None = None) -> Products | None:
    """Products from a probe bracket: checks, unwrap, plan, lights, bake.

    ``profile``: what the scene needs (``processing.bake.plan.SceneProfile``; default: every
    stage). ``options``: the bake's choices the profile does not make (SH window, lobe, light
    listing, half floats). ``timings``: filled with each stage's seconds as it completes (the
    products' ``timings_s`` hold them too). Returns None only when ``hooks.lights`` stopped it.
    """
    hooks = hooks or Hooks()
    profile = profile or planner.SceneProfile()
    stages: dict[str, float] = {} if timings is None else timings
    t0 = time.perf_counter()
    check_capture(capture, frame_checks)
    env_height = profile.env_height or capture.geometry.default_env_height()
    limits.check_map_memory(env_height, limits.memory_budget((frame_checks or FrameChecks()).max_memory_mb),
                            capture.name)
    stages["validate"] = time.perf_counter() - t0
    u = unwrap_capture(capture, env_height)
    stages.update(u.timings_s)
    hooks.unwrapped(u)
    products = bake_env(u.env, profile, options=options, hooks=hooks, timings=stages)
    if products is None:
        return None
    check_products(products, capture.name)
    if u.merged.meta:
        products.meta["merge"] = u.merged.meta
    warnings = list(u.merged.warnings) + unwrap.unobserved_warnings(u.filled_sr)  # too much filled in: say so
    if warnings:
        products.meta["warnings"] = warnings
    products.preview_inputs = u.preview
    return products


def check_products(products: Products, name: str) -> None:
    """Refuse products no renderer can use (``TakeError``, kind ``bad_products``): a map with a
    NaN or Inf, or a radiance or irradiance map that is zero everywhere (a bracket whose exposures,
    gains or response made every value underflow). Nothing of them is then published."""
    maps = [("radiance", products.env.radiance if products.env is not None else None),
            ("irradiance", products.irradiance)] + [(f"specular r={r:g}", m) for r, m in products.specular]
    for what, m in maps:
        if m is not None and not np.isfinite(m).all():
            raise TakeError(f"{name}: the {what} map came out non-finite; nothing was published", kind="bad_products")
    for what, m in maps[:2]:
        if m is not None and not float(np.max(m)) > 0:
            raise TakeError(f"{name}: the {what} map came out zero everywhere (check the exposures, gains, response "
                            "and radiance_per_unit); nothing was published", kind="bad_products")


def bake_env(env: EnvMap, profile: planner.SceneProfile | None = None, *, options: BakeOptions | None = None,
             hooks: Hooks | None = None, timings: dict[str, float] | None = None) -> Products | None:
    """The planned bake of an environment map (``process``'s stages 3-5; ``lightrig bake`` starts
    here from a map file). Arguments as ``process``'s."""
    hooks = hooks or Hooks()
    profile = profile or planner.SceneProfile()
    stages: dict[str, float] = {} if timings is None else timings
    p = planner.plan_stages(profile, options)
    t0 = time.perf_counter()
    decision = planner.decide_lights(env, p, profile.diffuse_target)
    stages["plan"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    ex = planner.extraction(env, p, decision)
    if decision.extract:
        stages["lights"] = time.perf_counter() - t0
    if not hooks.lights(env, ex):
        return None
    products = planner.bake_planned(env, p, decision, ex, timings=stages)
    stages.update(products.timings_s)
    products.timings_s = dict(stages)
    return products


# ------------------------------------------------------------------------------ the take adapter
def capture_from_take(take: Take) -> ProbeCapture:
    """The probe bracket of a take, as arrays (its frames decoded now, or mapped)."""
    recs = take.role("probe")
    if not recs:
        raise TakeError(f"take {take.root}: no probe frames", kind="missing_frame")
    for rec in take.frames:
        raw = take.raw_frame(rec)
        if raw is not None and raw.mosaic is not None:
            continue  # integer photosites: nothing to be NaN (and nothing developed)
        img = take.image(rec)
        if img.dtype.kind == "f" and not np.isfinite(img).all():
            n = int((~np.isfinite(img)).any(axis=-1).sum())
            raise TakeError(f"take {take.name}: frame {rec.file} has {n} NaN or Inf pixels", kind="non_finite")
    cam = take.camera("probe")
    try:
        intr = take.intrinsics("probe")
    except InputError as exc:
        raise TakeError(f"take {take.root}: cameras.probe.{exc}") from None
    raws = [take.raw_frame(r) for r in recs]
    _check_raw_exposures(take, recs, raws)
    # every frame a Bayer mosaic: merged per photosite; otherwise (X-Trans, Foveon) the developed frames
    bayer = all(r is not None and r.mosaic is not None for r in raws)
    frames = [quicklook16(r.mosaic) for r in raws] if bayer else [take.image(r) for r in recs]
    return ProbeCapture(
        frames=frames, exposures_s=[r.exposure_us * 1e-6 for r in recs],
        gains=[r.gain for r in recs], geometry=take.probe, probe_to_world=take.probe_to_world,
        response=cam.get("response"), intrinsics=intr, radiance_per_unit=float(cam.get("radiance_per_unit", 1.0)),
        labels=[f"{r.exposure_us} us" for r in recs], name=f"take {take.root}",
        raw=[r.mosaic for r in raws] if bayer else None, raw_noise=_raw_noise(take, cam) if bayer else None)


def _check_raw_exposures(take: Take, recs, raws: Sequence[RawDecoded | None]) -> None:
    """Refuse RAW probe frames whose own exposure time contradicts the manifest's (``TakeError``, kind
    ``exposures``), unless the manifest says its exposures were taken from the files (``exposure_source``)."""
    bad = []
    for rec, r in zip(recs, raws):
        if r is None or not (r.file_exposure_s or 0) > 0 or rec.extra.get("exposure_source") in ("exif", "file"):
            continue
        ratio = rec.exposure_us * 1e-6 / r.file_exposure_s
        if not 1 / RAW_EXPOSURE_TOLERANCE <= ratio <= RAW_EXPOSURE_TOLERANCE:
            bad.append(f"{rec.file} says {r.file_exposure_s:.6g} s, the manifest {rec.exposure_us} us")
    if bad:
        raise TakeError(f"take {take.root}: {len(bad)} of {len(recs)} RAW probe frames state an exposure time that "
                        f"contradicts the manifest's ({'; '.join(bad[:3])}): check exposure_us", kind="exposures")


def _raw_noise(take: Take, cam: dict) -> NoiseModel | None:
    """The probe sensor's noise from ``cameras.probe.raw.noise`` (``shot``, ``read`` in full-scale
    units at gain 1), None when the manifest gives none."""
    from processing.hdr.raw import NoiseModel

    noise = (cam.get("raw") or {}).get("noise") if isinstance(cam.get("raw"), dict) else None
    if noise is None:
        return None
    if not (isinstance(noise, dict) and is_number(noise.get("shot")) and is_number(noise.get("read"))):
        raise TakeError(f"take {take.root}: cameras.probe.raw.noise must be {{\"shot\": number, \"read\": number}}, "
                        f"got {noise!r}"[:300], kind="manifest")
    try:
        return NoiseModel(float(noise["shot"]), float(noise["read"]))
    except InputError as exc:
        raise TakeError(f"take {take.root}: cameras.probe.raw.noise: {exc}", kind="manifest") from None


def scene_exposure(take: Take) -> dict | None:
    """The scene frame's exposure record for the renderer (None without a scene frame)."""
    recs = take.role("scene")
    if not recs:
        return None
    cam = take.camera("scene")
    r = recs[0]
    return {"file": r.file, "exposure_us": r.exposure_us, "gain": r.gain,
            "radiance_per_unit": float(cam.get("radiance_per_unit", 1.0)),
            "response": cam.get("response", {"model": "srgb"})}


def take_source(take: Take) -> dict:
    """``maps.json`` ``source`` of a take's products."""
    return {"take": str(take.root), "probe": take.probe.type}


def annotate_products(products: Products, take: Take) -> Products:
    """What a take tells the products beyond the maps: its source, the scene camera's exposure and
    pose (for the renderer)."""
    products.meta["source"] = take_source(take)
    se = scene_exposure(take)
    if se is not None:
        products.meta["scene_exposure"] = se
    scam = take.camera("scene")
    if scam.get("intrinsics") and scam.get("camera_to_world") is not None:
        # The renderer's default scene is then seen through the real scene camera.
        products.meta["scene_camera"] = {"intrinsics": scam["intrinsics"], "camera_to_world": scam["camera_to_world"]}
    return products


def process_take(take: Take, profile: planner.SceneProfile | None = None, *, options: BakeOptions | None = None,
                 hooks: Hooks | None = None, frame_checks: FrameChecks | None = None,
                 timings: dict[str, float] | None = None) -> Products | None:
    """``process`` on a take's probe bracket, with the take's source and scene camera recorded."""
    products = process(capture_from_take(take), profile, options=options, hooks=hooks, frame_checks=frame_checks,
                       timings=timings)
    return None if products is None else annotate_products(products, take)
