"""The ball locator on simulated chrome balls that show what real ones do near their rim (issue #17).

Each set is one rig (``sim.calibration_rig.default_scene`` of its seed) and one ball, of a
reflectivity drawn from ``--reflectivity`` (0.7-0.95); each of its views turns the world anew and
places, drawn per view, a reflected horizon 0.5-3 px inside the rim (85% of views) and a small
bright light 0.4-3 px inside it (50%), each on a side drawn at random
(``sim.calibration_views.render_hazard_ball_view``; a view without a horizon has the world upright
behind the ball, sky behind its top, ground behind its bottom). Every view is located on its own
(``rig.calibration.ball.locate_ball``, through the sensor's own inverse response or, with
``--srgb``, the sRGB curve) and checked (``self_check``); the views of a set are combined as the
calibration step combines them (``combine``, the median). Truth is the projection of the true sphere.
With ``--lens`` the optical blur acts before the pixel's area, a lens's continuous PSF
(``render_radiance``'s ``lens``), instead of the few-tap kernel on the pixel grid that the
project's rendered sets have. ``--ball-distance K`` moves the ball and its marker K times as far from
the camera (the ball's image radius, about 60 px, over K). ``--jpeg Q`` passes every view through
JPEG at quality Q (OpenCV's libjpeg, 4:2:0) before it is located, as a webcam's MJPG or a camera's
JPEG would deliver it; ``--bayer`` through an RGGB mosaic demosaiced by OpenCV's bilinear filter
(on the codes: a camera demosaics before its tone curve, so this is the harsher order);
``--defocus R`` blurs every view by a defocused lens's disk of radius R px, in linear light.

Targets: centre within 0.15 px and radius within 0.1 px, per view and per set; a view off them that
the self-check passes is *missed*, a view within them that it fails a *false alarm*.

    python -m benchmarks.ball_hazards [--sets 18] [--views 5] [--first 100] [--reflectivity LO HI]
                                      [--srgb] [--lens] [--ball-distance K] [--jpeg Q] [--bayer]
                                      [--defocus R] [--json FILE]

Prints a line per view and the summary; ``--json`` writes the rows and the summary.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

CENTRE_TARGET_PX = 0.15
RADIUS_TARGET_PX = 0.1


def set_views(seed: int, n_views: int, reflectivity: tuple[float, float] = (0.7, 0.95), only: int | None = None,
              lens: bool = False, distance: float = 1.0):
    """The rig of set ``seed`` and its views: (scene, [(hazards, codes, truth), ...]); ``only``: render
    that view alone (the others' hazards are still drawn, so it is the same view); ``lens``: the blur
    before the pixel's area; ``distance``: the ball (and its marker) that many times as far from the
    probe camera as the rig draws it, so its image radius (about 60 px) scales by about 1 / distance."""
    from dataclasses import replace

    from sim.calibration_rig import default_scene
    from sim.calibration_views import BallHazards, _default_board, render_hazard_ball_view

    spec = _default_board("mirror_ball")
    rng = np.random.default_rng(7000 + seed)
    rho = float(rng.uniform(*reflectivity))
    sc = default_scene(np.random.default_rng(seed))
    if distance != 1.0:
        sc = replace(sc, ball=replace(sc.ball, center=sc.ball.center * float(distance)))
    views = []
    for v in range(n_views if only is None else only + 1):
        horizon = float(rng.uniform(0.5, 3.0)) if rng.uniform() < 0.85 else None
        side = float(rng.uniform(0, 360))
        light = float(rng.uniform(0.4, 3.0)) if rng.uniform() < 0.5 else None
        hz = BallHazards(reflectivity=rho, horizon_inside_px=horizon, horizon_side_deg=side,
                         rim_light_inside_px=light, rim_light_side_deg=side + float(rng.uniform(-120, 120)))
        if only is None or v == only:
            codes, truth = render_hazard_ball_view(sc, spec, hz, seed * 10 + v, lens=lens)
            views.append((hz, codes, truth))
    return sc, views


def defocus_kernel(radius_px: float) -> np.ndarray:
    """A defocused lens's PSF: a uniform disk of ``radius_px``, each pixel's share of it by 8 x 8
    sub-samples, normalised to sum 1."""
    n = int(math.ceil(radius_px)) + 1
    yy, xx = np.mgrid[-n:n + 1, -n:n + 1].astype(float)
    sub = (np.arange(8) + 0.5) / 8 - 0.5
    k = sum(((yy + a) ** 2 + (xx + b) ** 2 <= radius_px * radius_px).astype(float) for a in sub for b in sub)
    return k / k.sum()


def degrade(codes: np.ndarray, jpeg: int | None = None, bayer: bool = False, defocus_px: float = 0.0) -> np.ndarray:
    """8-bit RGB (or, without ``bayer``, grey) codes as a camera's pipeline might hand them over:
    defocused by a disk of ``defocus_px`` in linear light (through the simulated sensor's response
    and back; its noise is blurred with it), through an RGGB mosaic and OpenCV's bilinear demosaic
    (``bayer``), then JPEG at quality ``jpeg`` (None: none)."""
    import cv2

    out = np.ascontiguousarray(codes)
    if defocus_px > 0:
        from sim.calibration_views import default_sensor

        table = np.asarray(default_sensor().response.inverse(np.arange(256) / 255.0), float)
        lin = cv2.filter2D(table[out].astype(np.float32), -1, defocus_kernel(defocus_px).astype(np.float32),
                           borderType=cv2.BORDER_REFLECT)
        out = np.clip(np.round(np.interp(lin, table, np.arange(256))), 0, 255).astype(np.uint8)
    if bayer:
        raw = np.empty(out.shape[:2], out.dtype)
        raw[0::2, 0::2], raw[0::2, 1::2] = out[0::2, 0::2, 0], out[0::2, 1::2, 1]
        raw[1::2, 0::2], raw[1::2, 1::2] = out[1::2, 0::2, 1], out[1::2, 1::2, 2]
        out = cv2.cvtColor(raw, cv2.COLOR_BayerBG2RGB)   # OpenCV names an RGGB mosaic BG (from its second row)
    if jpeg is not None:
        grey = out.ndim == 2
        ok, buf = cv2.imencode(".jpg", out if grey else np.ascontiguousarray(out[..., ::-1]),
                               [cv2.IMWRITE_JPEG_QUALITY, int(jpeg)])
        if not ok:
            raise RuntimeError("OpenCV could not encode a JPEG")
        dec = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR)
        out = dec if grey else np.ascontiguousarray(dec[..., ::-1])
    return out


def run(sets: int = 18, n_views: int = 5, first: int = 100, srgb: bool = False,
        reflectivity: tuple[float, float] = (0.7, 0.95), say=print, lens: bool = False, distance: float = 1.0,
        jpeg: int | None = None, bayer: bool = False, defocus_px: float = 0.0) -> dict:
    """Locate the ball in every view of ``sets`` sets; returns {"views": [...], "sets": [...], "summary": {...}}."""
    from rig.calibration import ball
    from sim.calibration_views import _default_board, default_sensor

    spec = _default_board("mirror_ball")
    inverse = None if srgb else default_sensor().response.inverse(np.arange(256) / 255.0)
    rows, set_rows, times = [], [], []
    for seed in range(first, first + sets):
        sc, views = set_views(seed, n_views, reflectivity, lens=lens, distance=distance)
        K, dist = sc.probe_cam.K, np.array(sc.probe_cam.distortion)
        found = []
        for v, (hz, codes, truth) in enumerate(views):
            codes = degrade(codes, jpeg, bayer, defocus_px)
            row = {"set": seed, "view": v, "reflectivity": hz.reflectivity, "horizon_inside_px": hz.horizon_inside_px,
                   "light_inside_px": hz.rim_light_inside_px, "true_radius_px": float(truth["radius_px"])}
            t0 = time.perf_counter()
            try:
                r = ball.locate_ball(codes, spec, K, dist, name=f"{seed}/{v}", inverse=inverse)
            except ball.CalibrationError as exc:
                rows.append({**row, "refused": str(exc)})
                say(f"{seed}/{v}: refused: {exc}")
                continue
            seconds = time.perf_counter() - t0
            times.append(seconds)
            # the peer: the marker's prediction alone, which locate_ball starts from (its time: the marker's pose)
            t0 = time.perf_counter()
            ball.marker_pose(codes, spec, K, dist)
            marker_seconds = time.perf_counter() - t0
            found.append(r)
            dc = float(np.linalg.norm(r.center_px - np.asarray(truth["center_px"])))
            dr = float(r.radius_px - truth["radius_px"])
            problems = ball.self_check([r])
            off = dc > CENTRE_TARGET_PX or abs(dr) > RADIUS_TARGET_PX
            rows.append({**row, "centre_error_px": dc, "radius_error_px": dr, "reflectivity_found": r.reflectivity,
                         "centre_sigma_px": r.center_sigma_px, "off_target": off, "flagged": bool(problems),
                         "seconds": seconds, "marker_centre_error_px":
                             float(np.linalg.norm(r.predicted_center_px - np.asarray(truth["center_px"]))),
                         "marker_seconds": marker_seconds})
            say(f"{seed}/{v}: centre {dc:.3f} px, radius {dr:+.3f} px, reflectivity {r.reflectivity:.3f} "
                f"(true {hz.reflectivity:.3f}), check {'FAIL' if problems else 'pass'}"
                + (" <- off the targets" + ("" if problems else ", MISSED") if off else ""))
        if found:
            fitted, _ = ball.combine(found, K, dist, "pinhole", None)
            truth = views[0][2]
            set_rows.append({"set": seed, "views": len(found),
                             "centre_error_px": float(np.linalg.norm(np.asarray(fitted.center_px) - truth["center_px"])),
                             "radius_error_px": float(fitted.radius_px - truth["radius_px"])})
    located = [r for r in rows if "refused" not in r]
    summary = {
        "views": len(rows), "refused": len(rows) - len(located),
        "off_target": sum(r["off_target"] for r in located),
        "missed": sum(r["off_target"] and not r["flagged"] for r in located),
        "false_alarms": sum(r["flagged"] and not r["off_target"] for r in located),
        "worst_centre_px": max((r["centre_error_px"] for r in located), default=math.nan),
        "worst_radius_px": max((abs(r["radius_error_px"]) for r in located), default=math.nan),
        "sets": len(set_rows),
        "sets_off_target": sum(s["centre_error_px"] > CENTRE_TARGET_PX or abs(s["radius_error_px"]) > RADIUS_TARGET_PX
                               for s in set_rows),
        "worst_set_centre_px": max((s["centre_error_px"] for s in set_rows), default=math.nan),
        "worst_set_radius_px": max((abs(s["radius_error_px"]) for s in set_rows), default=math.nan),
        "median_seconds_per_view": float(np.median(times)) if times else math.nan,
        "linearised_through": "sRGB" if srgb else "the sensor's inverse response",
        "blur": "a lens's, before the pixel" if lens else "on the pixel grid",
        "ball_distance_scale": distance,
        "jpeg_quality": jpeg, "bayer": bayer, "defocus_px": defocus_px,
        "median_radius_px": float(np.median([r["true_radius_px"] for r in located])) if located else math.nan,
    }
    return {"views": rows, "sets": set_rows, "summary": summary}


def bench_rows(quick: bool = False) -> list[dict]:
    """``lightrig bench`` stage ``ball``: the locator against the marker's prediction alone (the seed
    paper's method: the ball's centre from the ArUco marker's pose and the ball's known offset), on
    hazard sets' views (quick: set 108's first three; else sets 100-105, five views each). Error:
    the median centre error (px) against the true sphere; time: the median per view."""
    from .common import row

    first, sets, n_views = (108, 1, 3) if quick else (100, 6, 5)
    views = [v for v in run(sets, n_views, first, say=lambda _line: None)["views"] if "refused" not in v]
    if not views:
        return []
    params = {"views": len(views), "sets": list(range(first, first + sets))}
    metric = "ball centre error px (median over views, against the true sphere)"
    ours = [v["centre_error_px"] for v in views]
    marker = [v["marker_centre_error_px"] for v in views]
    return [row("ball", "lightrig ball locator (rim, silhouette in linear light)", params,
                float(np.median([v["seconds"] for v in views])), float(np.median(ours)), metric,
                worst_centre_px=max(ours), worst_radius_px=max(abs(v["radius_error_px"]) for v in views)),
            row("ball", "marker prediction alone (ArUco pose + ball offset)", params,
                float(np.median([v["marker_seconds"] for v in views])), float(np.median(marker)), metric,
                peer="seed paper's method", worst_centre_px=max(marker))]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.ball_hazards", description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", type=int, default=18)
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--first", type=int, default=100, help="the first set's seed")
    ap.add_argument("--reflectivity", type=float, nargs=2, default=(0.7, 0.95), metavar=("LO", "HI"),
                    help="each set's ball reflectivity is drawn from this range")
    ap.add_argument("--srgb", action="store_true", help="linearise through sRGB (no calibrated response)")
    ap.add_argument("--lens", action="store_true", help="render the blur before the pixel's area (a lens's PSF)")
    ap.add_argument("--ball-distance", type=float, default=1.0, metavar="K",
                    help="the ball K times as far as the rig draws it (its image radius, about 60 px, over K)")
    ap.add_argument("--jpeg", type=int, metavar="Q", help="pass every view through JPEG at quality Q (1-100)")
    ap.add_argument("--bayer", action="store_true", help="pass every view through an RGGB mosaic and a bilinear demosaic")
    ap.add_argument("--defocus", type=float, default=0.0, metavar="R",
                    help="defocus every view by a disk of R px (0-4) in linear light")
    ap.add_argument("--json", type=Path, help="write the rows and the summary here")
    a = ap.parse_args(argv)
    if a.sets < 1 or a.views < 1:
        print("error: --sets and --views must be at least 1", file=sys.stderr)
        return 2
    if not 0.5 <= a.ball_distance <= 2.5:
        print("error: --ball-distance must be between 0.5 and 2.5 (the ball must stay in view and resolved)", file=sys.stderr)
        return 2
    if a.jpeg is not None and not 1 <= a.jpeg <= 100:
        print("error: --jpeg must be a quality from 1 to 100", file=sys.stderr)
        return 2
    if not 0.0 <= a.defocus <= 4.0:
        print("error: --defocus must be a disk radius from 0 to 4 px", file=sys.stderr)
        return 2
    lo, hi = a.reflectivity
    if not 0.05 < lo <= hi < 1.0:
        print("error: --reflectivity needs 0.05 < LO <= HI < 1", file=sys.stderr)
        return 2
    out = run(a.sets, a.views, a.first, a.srgb, (lo, hi), lens=a.lens, distance=a.ball_distance,
              jpeg=a.jpeg, bayer=a.bayer, defocus_px=a.defocus)
    s = out["summary"]
    print(f"{s['views']} views ({s['refused']} refused): {s['off_target']} off the targets, {s['missed']} of them "
          f"missed by the self-check, {s['false_alarms']} false alarms; worst centre {s['worst_centre_px']:.3f} px, "
          f"radius {s['worst_radius_px']:.3f} px. {s['sets']} sets combined: {s['sets_off_target']} off, worst centre "
          f"{s['worst_set_centre_px']:.3f} px, radius {s['worst_set_radius_px']:.3f} px. "
          f"{s['median_seconds_per_view']:.2f} s per view (median); ball radius {s['median_radius_px']:.0f} px (median)")
    if a.json:
        tmp = a.json.with_name(a.json.name + ".tmp")
        tmp.write_text(json.dumps(out, indent=1))
        tmp.replace(a.json)
    return 0


if __name__ == "__main__":
    from .common import run_main

    sys.exit(run_main(main))
