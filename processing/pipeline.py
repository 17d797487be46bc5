"""From a take to products: merge the probe bracket, unwrap, bake."""
from __future__ import annotations

import time

import numpy as np

from processing.bake.baker import BakeOptions, Products, bake
from processing.errors import InputError, TakeError
from processing.formats.take import Take
from processing.hdr import merge, response
from processing.probe import unwrap
from processing.sphere import envmap
from processing.sphere.envmap import EnvMap


def default_env_height(take: Take) -> int:
    """A power of two near the probe's angular resolution (ball radius or fisheye focal length)."""
    p = take.probe
    size = float(p.get("radius_px") or _fisheye_focal(p) * 1.57)
    h = 64
    while h * 2 <= size and h < 1024:
        h *= 2
    return h


def _fisheye_focal(p: dict) -> float:
    """Pixels per radian near the axis, whatever the fisheye model."""
    if "focal_px" in p:
        return float(p["focal_px"])
    k = p.get("K", {})
    return float(np.sqrt(float(k.get("fx", 256.0)) * float(k.get("fy", 256.0))))


def merge_role(take: Take, role: str = "probe", spans: np.ndarray | None = None) -> merge.Merged:
    recs = take.role(role)
    if not recs:
        raise TakeError(f"take {take.root}: no {role} frames")
    imgs = [take.image(r) for r in recs]
    cam = take.camera(role)
    bits = 16 if imgs[0].dtype == np.uint16 else 8
    if imgs[0].dtype not in (np.uint8, np.uint16):
        raise TakeError(f"take {take.root}: {role} frames must be 8- or 16-bit images")
    times = [r.exposure_us * 1e-6 for r in recs]
    gains = [r.gain for r in recs]
    spec = cam.get("response")
    source: dict = {"source": "manifest"}
    if spec is None:
        # No response recorded for this camera: recover it from the bracket itself (relative
        # radiance), falling back to sRGB only when the bracket cannot be calibrated.
        from processing.hdr import debevec1997

        try:
            spec = debevec1997.calibrate(imgs, times, gains)
            source = {"source": "calibrated from the bracket", "method": spec["method"],
                      "frames_used": spec["frames_used"], "residual_rms": spec["residual_rms"],
                      "warnings": spec["warnings"]}
        except InputError as exc:
            spec = None
            source = {"source": "srgb assumed", "reason": f"the bracket could not be calibrated: {exc}"}
    try:  # the camera's response, as the manifest gives it
        inv = response.inverse_table(spec, bits)
    except (InputError, TypeError, ValueError) as exc:
        raise TakeError(f"take {take.root}: cameras.{role}: {exc}") from None
    try:  # radiance_per_unit was checked with the manifest (a positive number)
        m = merge.merge(imgs, times, gains, inv, float(cam.get("radiance_per_unit", 1.0)), spans=spans)
    except TakeError:
        raise
    except InputError as exc:  # the bracket itself (or radiance_per_unit's range): say which take
        raise TakeError(f"take {take.root}: {exc}") from None
    m.meta["response"] = source
    if source.get("warnings"):
        m.warnings[:0] = [f"response calibration: {w}" for w in source["warnings"]]
    return m


def check_bracket_consistency(take: Take, m: merge.Merged, tolerance: float = 1.5) -> None:
    """Refuse a bracket whose frames disagree with their stated exposures in more than one frame.

    One outlier is a camera that ignored one request: the merge leaves it out and says so. Two or
    more mean the manifest's exposure times themselves are wrong (reversed, duplicated, in the
    wrong unit), and any radiance computed from them would be silently wrong.
    """
    factors = np.asarray((getattr(m, "meta", None) or {}).get("exposure_factors") or [], dtype=np.float64)
    ok = np.isfinite(factors)
    bad = ok & ((factors > tolerance) | (factors < 1.0 / tolerance))
    if bad.sum() >= 2:
        recs = take.role("probe")
        worst = [f"frame {i} ({recs[i].exposure_us} us looks like {recs[i].exposure_us * factors[i]:.0f} us)"
                 for i in np.nonzero(bad)[0][:3]]
        raise TakeError(f"take {take.root}: the probe frames' brightness contradicts their exposure times in "
                        f"{int(bad.sum())} frames ({'; '.join(worst)}): check the manifest's exposure_us values")


def env_from_take(take: Take, env_height: int | None = None, supersample: int | None = None) -> tuple[EnvMap, dict]:
    """Merge the probe bracket and unwrap it into the world-frame equirect map.

    The unwrap's table comes first: the merge then covers only the pixels the unwrap reads (the
    ball's disc or the fisheye's circle, about two thirds of a frame-filling ball).
    """
    recs = take.role("probe")
    if not recs:
        raise TakeError(f"take {take.root}: no probe frames")
    first = take.image(recs[0])
    img_h, img_w = first.shape[:2]
    h = env_height or default_env_height(take)
    p = take.probe
    rot = take.probe_to_world
    t0 = time.perf_counter()
    if supersample is None:
        density = p["radius_px"] ** 2 / 4.0 if p["type"] == "mirror_ball" else _fisheye_focal(p) ** 2
        supersample = unwrap.auto_supersample(density, h)
    if p["type"] == "mirror_ball":
        intr_json = take.camera("probe").get("intrinsics")
        intr = unwrap.Intrinsics.from_json(intr_json, img_w, img_h) if intr_json else None
        cu, cv = p["center_px"]
        r = p["radius_px"]
        if cu - r < -0.5 or cv - r < -0.5 or cu + r > img_w - 0.5 or cv + r > img_h - 0.5:
            raise TakeError(f"take {take.root}: the ball (centre {cu:.1f},{cv:.1f}, radius {r:.1f} px) leaves the {img_w}x{img_h} frame")
        table = unwrap.ball_table(p, intr, rot, h, supersample)
    else:
        table = unwrap.fisheye_table(p, rot, h, supersample)
    spans = table.footprint_spans(img_w, img_h)
    t_table = time.perf_counter() - t0
    t0 = time.perf_counter()
    m = merge_role(take, "probe", spans=spans)
    t_merge = time.perf_counter() - t0
    check_bracket_consistency(take, m)
    t0 = time.perf_counter()
    rad, valid = unwrap.apply(table, m.radiance, h)
    clip = unwrap.apply_mask(table, m.clipped, h) if m.clipped.any() else np.zeros((h, 2 * h), bool)
    rad, filled = unwrap.fill_unobserved(rad, valid)
    t_unwrap = time.perf_counter() - t0 + t_table
    env = envmap.from_array(rad, f"take {take.name}")
    env.valid = valid
    env.clipped = clip
    info = {"merge": t_merge, "unwrap": t_unwrap, "filled_sr": filled, "merged": m}
    return env, info


def scene_exposure(take: Take) -> dict | None:
    recs = take.role("scene")
    if not recs:
        return None
    cam = take.camera("scene")
    r = recs[0]
    return {"file": r.file, "exposure_us": r.exposure_us, "gain": r.gain,
            "radiance_per_unit": float(cam.get("radiance_per_unit", 1.0)),
            "response": cam.get("response", {"model": "srgb"})}


def annotate_products(products: Products, take: Take, info: dict) -> Products:
    """What a take tells the products beyond the maps: source, merge record and warnings, the scene
    camera's exposure and pose (for the renderer), and the preview's brackets."""
    products.meta["source"] = {"take": str(take.root), "probe": take.probe.get("type")}
    merge_meta = getattr(info["merged"], "meta", None)
    if merge_meta:
        products.meta["merge"] = merge_meta
    warnings = list(getattr(info["merged"], "warnings", []) or [])
    if warnings:
        products.meta["warnings"] = warnings
    se = scene_exposure(take)
    if se is not None:
        products.meta["scene_exposure"] = se
    scam = take.camera("scene")
    if scam.get("intrinsics") and scam.get("camera_to_world") is not None:
        # The renderer's default scene is then seen through the real scene camera.
        products.meta["scene_camera"] = {"intrinsics": scam["intrinsics"], "camera_to_world": scam["camera_to_world"]}
    products.preview_inputs = preview_inputs(take, info)
    return products


PREVIEW_FRAME_PX = 256  # the brackets are kept for the preview at about this size (its tiles are 128 px)


def preview_inputs(take: Take, info: dict) -> dict:
    """What the preview shows beyond the maps: the probe brackets (labelled, as small copies: every
    s-th pixel, about PREVIEW_FRAME_PX wide) and the merged image. Made once per take (kept in
    ``info``), so the frames themselves are not needed after the merge."""
    if "preview" not in info:
        brackets = []
        for r in take.role("probe"):
            img = take.image(r)
            step = max(1, max(img.shape[:2]) // PREVIEW_FRAME_PX)
            brackets.append((f"{r.exposure_us} us", np.ascontiguousarray(img[::step, ::step])))
        info["preview"] = {"brackets": brackets, "merged": info["merged"].radiance}
    return info["preview"]


def process_take(take: Take, options: BakeOptions | None = None, env_height: int | None = None) -> Products:
    env, info = env_from_take(take, env_height)
    products = bake(env, options)
    products.timings_s = {"merge": info["merge"], "unwrap": info["unwrap"], **products.timings_s}
    return annotate_products(products, take, info)
