"""Processing stages, run time against error, beside peers and naive baselines.

Stages: ``unwrap`` (mirror ball to equirect: ours, cached and cold, against skylibs' orthographic
sphere conversion), ``sh`` (projection: ours against pyshtools when installed; error of SH9
irradiance, windowed or not), ``irradiance`` (our exact map against SH9 and the brute-force sum),
``specular`` (our lobe integral against importance sampling without light removal), ``lights``
(threshold + residual against median cut), ``scaling`` (cost against map width, fitted exponent).
Errors are the acceptance metric: luminance RMS over the mean reference luminance, against
brute-force integrals (processing.bake.reference) on fixed directions.
"""
from __future__ import annotations

import math

import numpy as np

from processing.bake import irradiance, lights, reference, specular
from processing.probe.geometry import probe_from_json
from processing.probe.intrinsics import Intrinsics as CameraIntrinsics
from processing.sphere import envmap, equirect, sh

from .common import real_probes, row, sun_sky, timed

METRIC = "rel_rms_luminance"

def _ball_table(geo: dict, intr, rot, out_h: int, supersample: int = 2):
    """The unwrap's table of a mirror-ball record, through its typed geometry."""
    return probe_from_json(geo).remap_table(rot, out_h, supersample, intr)



def _scenes(quick: bool) -> dict[str, np.ndarray]:
    s = {f"sun1e{k}": sun_sky(64 if quick else 128, 10.0**k) for k in ((2, 5) if quick else (2, 3, 4, 5))}
    s.update(real_probes())
    return s


def bench_irradiance(quick: bool) -> list[dict]:
    rows = []
    n = reference.fibonacci_sphere(100 if quick else 200)
    for name, img in _scenes(quick).items():
        env = envmap.from_array(img)
        ref = reference.irradiance(img, n) / np.pi
        t, E = timed(lambda: irradiance.irradiance_map(lights.extract(env)), 3)
        rows.append(row("irradiance", "lights+exact residual", {"map": name, "h": img.shape[0]}, t,
                        reference.rel_rms(equirect.sample(E.astype(np.float64), n), ref), METRIC))
        c = sh.project(env.radiance)
        for win in ("none", "auto"):
            bw = sh.auto_window(c)[0] if win == "auto" else None
            t, c2 = timed(lambda: sh.irradiance_over_pi(sh.project(env.radiance), bw), 3)
            rows.append(row("irradiance", f"SH9 window={win}", {"map": name, "h": img.shape[0]}, t,
                            reference.rel_rms(sh.evaluate(c2, n), ref), METRIC,
                            peer="SH9 (Ramamoorthi-Hanrahan)" if win == "none" else None))
        t, _ = timed(lambda: reference.irradiance(img, equirect.directions(32).reshape(-1, 3)), 1, 0)
        rows.append(row("irradiance", "brute force, 32x64 normals (the reference)", {"map": name, "h": img.shape[0]}, t,
                        None, None, peer="brute force"))
    return rows


def _hammersley(samples: int) -> tuple[np.ndarray, np.ndarray]:
    i = np.arange(samples)
    b = i.astype(np.uint32)
    b = ((b << 16) | (b >> 16)) & 0xFFFFFFFF
    b = ((b & 0x55555555) << 1) | ((b & 0xAAAAAAAA) >> 1)
    b = ((b & 0x33333333) << 2) | ((b & 0xCCCCCCCC) >> 2)
    b = ((b & 0x0F0F0F0F) << 4) | ((b & 0xF0F0F0F0) >> 4)
    b = ((b & 0x00FF00FF) << 8) | ((b & 0xFF00FF00) >> 8)
    return (i + 0.5) / samples, b.astype(np.float64) / 2.0**32


def _importance_sampled(img: np.ndarray, dirs: np.ndarray, roughness: float, samples: int) -> np.ndarray:
    """Karis' reference prefilter: GGX half-vectors from a Hammersley set, no mip filtering, no light removal."""
    a = max(roughness, 1e-3) ** 2
    u1, u2 = _hammersley(samples)
    ct = np.sqrt((1 - u1) / (1 + (a * a - 1) * u1))
    st = np.sqrt(1 - ct * ct)
    ph = 2 * np.pi * u2
    up = np.where(np.abs(dirs[:, 1:2]) < 0.99, [[0.0, 1.0, 0.0]], [[1.0, 0.0, 0.0]])
    tx = np.cross(up, dirs)
    tx /= np.linalg.norm(tx, axis=1, keepdims=True)
    ty = np.cross(dirs, tx)
    hv = ((st * np.cos(ph))[None, :, None] * tx[:, None] + (st * np.sin(ph))[None, :, None] * ty[:, None]
          + ct[None, :, None] * dirs[:, None])
    lv = 2 * np.einsum("nsk,nk->ns", hv, dirs)[..., None] * hv - dirs[:, None]
    nl = np.maximum(np.einsum("nsk,nk->ns", lv, dirs), 0.0)
    v = equirect.sample(img, lv.reshape(-1, 3)).reshape(len(dirs), samples, 3)
    return (v * nl[..., None]).sum(1) / np.maximum(nl.sum(1), 1e-30)[:, None]


def bench_specular(quick: bool) -> list[dict]:
    rows = []
    dirs = reference.fibonacci_sphere(200)[: 30 if quick else 60]
    levels = (0.25, 0.5) if quick else (0.25, 0.5, 0.75, 1.0)
    for name, img in _scenes(quick).items():
        env = envmap.from_array(img)
        ex = lights.extract(env)
        for r in levels:
            ref = reference.ggx_prefilter(img.astype(np.float64), dirs, r)
            t, lv = timed(lambda: specular.prefilter_level(ex, r), 3)
            rows.append(row("specular", "lights+exact residual", {"map": name, "roughness": r}, t,
                            reference.rel_rms(equirect.sample(lv.astype(np.float64), dirs), ref), METRIC))
            for ns in ((256,) if quick else (256, 1024)):
                t, p = timed(lambda: _importance_sampled(img.astype(np.float64), dirs, r, ns), 1, 0)
                # Seconds for a level of the same size as ours, from the per-direction cost in numpy.
                rows.append(row("specular", f"importance sampling {ns} (no light removal)", {"map": name, "roughness": r},
                                t / len(dirs) * 2 * (lv.shape[0] ** 2), reference.rel_rms(p, ref), METRIC,
                                peer="importance sampling (Karis 2013)"))
    return rows


def bench_lights(quick: bool) -> list[dict]:
    from processing.bake.median_cut import median_cut

    rows = []
    n = reference.fibonacci_sphere(150)
    for name, img in _scenes(quick).items():
        env = envmap.from_array(img)
        ref = reference.irradiance(img, n)
        t, ex = timed(lambda: lights.extract(env), 3)
        e_l = sum(np.maximum(n @ L.direction, 0)[:, None] * L.irradiance for L in ex.lights) if ex.lights else 0.0
        res_sh = sh.evaluate(sh.irradiance_over_pi(sh.project(ex.residual)), n) * np.pi
        rows.append(row("lights", "threshold + SH9 of residual", {"map": name, "lights": len(ex.lights)}, t,
                        reference.rel_rms(e_l + res_sh, ref), METRIC))
        rows.append(row("lights", "threshold, lights only (no residual)", {"map": name, "lights": len(ex.lights)}, t,
                        reference.rel_rms(e_l + 0 * res_sh, ref), METRIC, peer="naive: residual dropped"))
        for it in ((4,) if quick else (4, 6, 8)):
            t, mc = timed(lambda: median_cut(env, it), 1 if quick else 3)
            e_m = sum(np.maximum(n @ L.direction, 0)[:, None] * L.irradiance for L in mc)
            rows.append(row("lights", f"median cut {2 ** it}", {"map": name, "lights": 2 ** it}, t,
                            reference.rel_rms(e_m, ref), METRIC, peer="median cut (Debevec 2005)"))
    return rows


def bench_sh(quick: bool) -> list[dict]:
    rows = []
    n = reference.fibonacci_sphere(150)
    img = sun_sky(256 if quick else 512, 1e3)
    ref = reference.irradiance(img, n) / np.pi
    t, c = timed(lambda: sh.project(img), 5)
    rows.append(row("sh", "separable sums (exact solid angles)", {"h": img.shape[0]}, t,
                    reference.rel_rms(sh.evaluate(sh.irradiance_over_pi(c), n), ref), METRIC))
    try:
        import pyshtools  # noqa: F401
    except ImportError:
        return rows
    import pyshtools as pysh

    # Driscoll-Healy grids are N x 2N (sampling=2) with rows from the north pole, as ours are; one
    # expansion per colour channel, as lightrig projects all three. (Its 4-pi normalisation differs
    # from ours, so only time is compared.)
    planes = [np.ascontiguousarray(img[..., c], dtype=np.float64) for c in range(3)]
    t, _ = timed(lambda: [pysh.expand.SHExpandDH(pl, sampling=2, lmax_calc=2) for pl in planes], 3)
    rows.append(row("sh", "pyshtools SHExpandDH lmax=2, 3 channels", {"h": img.shape[0]}, t, None, None, peer="pyshtools"))
    return rows


def _ball_image(n: int, world, dist: float = 12.0):
    from sim.camera_model import Intrinsics
    from sim.probe_render import mirror_ball_geometry, render_mirror_ball

    f = 0.95 * (n / 2) / math.tan(math.asin(1 / dist))
    intr = Intrinsics(f, f, (n - 1) / 2, (n - 1) / 2, n, n)
    c = np.array([0.0, 0.0, dist])
    img = render_mirror_ball(world, intr, c, 1.0, np.diag([1.0, -1.0, -1.0]), supersample=2)
    return img, mirror_ball_geometry(intr, c, 1.0), intr


def bench_unwrap(quick: bool) -> list[dict]:
    from processing.probe import unwrap
    from sim.world import World

    rows = []
    n = 256 if quick else 1024
    out_h = n // 2
    world = World.from_dict({"sky": {"zenith": [0.6, 0.9, 1.8], "horizon": [1.5, 1.6, 1.8]},
                             "ground": {"radiance": [0.35, 0.3, 0.25]}})
    img, geo, intr = _ball_image(n, world)
    truth = world.render_equirect(out_h, supersample=2)
    rot = np.diag([1.0, -1.0, -1.0])
    k = CameraIntrinsics(intr.fx, intr.fy, intr.cx, intr.cy, n, n)

    def err(env, valid):
        d = equirect.directions(out_h)
        keep = valid & (d @ (rot @ [0, 0, 1.0]) < math.cos(math.radians(20)))  # away from the blind cone
        rel = np.abs(equirect.luminance(env[keep].astype(np.float64)) / equirect.luminance(truth[keep].astype(np.float64)) - 1)
        return float(np.sqrt(np.mean(rel**2)))

    table = _ball_table(geo, k, rot, out_h, 1)
    t, (env, valid) = timed(lambda: unwrap.apply(table, img, out_h), 7)
    rows.append(row("unwrap", "finite-distance ball, cached table", {"ball_px": n, "out": f"{2 * out_h}x{out_h}"}, t,
                    err(env, valid), "rel_rms_radiance"))
    t, _ = timed(lambda: _ball_table(geo, k, rot, out_h + 1, 1), 1, 0)  # a size not cached
    rows.append(row("unwrap", "finite-distance ball, building the table", {"ball_px": n}, t, None, None))
    t_o, (env_o, valid_o) = timed(lambda: unwrap.apply(_ball_table({**geo, "distance": None}, k, rot, out_h, 1), img, out_h), 5)
    rows.append(row("unwrap", "orthographic ball, cached table", {"ball_px": n}, t_o, err(env_o, valid_o), "rel_rms_radiance",
                    peer="orthographic approximation"))
    try:
        import envmap as skylibs
    except ImportError:
        return rows
    # skylibs' 'sphere' format is the orthographic mirror ball; crop to the ball's bounding square.
    r = geo["radius_px"]
    c0 = int(round(geo["center_px"][0] - r))
    crop = np.ascontiguousarray(img[c0 : c0 + int(round(2 * r)), c0 : c0 + int(round(2 * r))]).astype(np.float64)

    def sky():
        e = skylibs.EnvironmentMap(crop.copy(), "sphere")
        return e.convertTo("latlong", out_h).data

    t, lat = timed(sky, 3, 1)
    lat = np.nan_to_num(lat.astype(np.float32))
    rows.append(row("unwrap", "skylibs EnvironmentMap sphere->latlong", {"ball_px": n}, t,
                    err(lat, equirect.luminance(lat.astype(np.float64)) > 0), "rel_rms_radiance", peer="skylibs"))
    return rows


def bench_scaling(quick: bool) -> list[dict]:
    """Cost against map width (256 to 4096), per part, with the fitted exponent of time vs pixels.

    Per-part rows say what dominates at each size; ``dominant`` names the largest part.
    """
    rows = []
    widths = (256, 512, 1024) if quick else (256, 512, 1024, 2048, 4096)
    base = sun_sky(128, 1e4)
    parts_t: dict[str, list[float]] = {}
    for wdt in widths:
        img = equirect.upsample(base, wdt // 2)
        env = envmap.from_array(img)
        t_l, ex = timed(lambda: lights.extract(env), 3)
        t_i, _ = timed(lambda: irradiance.irradiance_map(ex), 3)
        t_s, _ = timed(lambda: sh.project(env.radiance), 3)
        parts = {"lights": t_l, "irradiance": t_i, "sh": t_s}
        for r in specular.DEFAULT_ROUGHNESS:
            parts[f"specular r={r:g}"], _ = timed(lambda: specular.prefilter_level(ex, r), 3)
        for k, v in parts.items():
            parts_t.setdefault(k, []).append(v)
        diffuse = t_l + t_i + t_s
        spec = sum(v for k, v in parts.items() if k.startswith("specular"))
        dominant = max(parts, key=parts.get)
        rows.append(row("scaling", "diffuse+lights", {"width": wdt}, diffuse, None, None))
        rows.append(row("scaling", "specular (all default levels)", {"width": wdt}, spec, None, None))
        rows.append(row("scaling", "all stages", {"width": wdt, "dominant": dominant}, diffuse + spec, None, None,
                        parts_ms={k: round(v * 1e3, 2) for k, v in parts.items()}))
    px = np.array(widths, float) ** 2 / 2
    totals = {"diffuse+lights": [sum(x) for x in zip(parts_t["lights"], parts_t["irradiance"], parts_t["sh"])],
              "specular (all default levels)": [sum(x) for x in
                                                zip(*(v for k, v in parts_t.items() if k.startswith("specular")))]}
    for name, ts in {**totals, **parts_t}.items():
        slope = float(np.polyfit(np.log(px), np.log(np.maximum(ts, 1e-9)), 1)[0])
        rows.append(row("scaling", f"{name}: fitted exponent of time vs pixels", {"widths": list(widths)}, 0.0, None, None,
                        exponent=slope))
    return rows


STAGES = {"unwrap": bench_unwrap, "sh": bench_sh, "irradiance": bench_irradiance, "specular": bench_specular,
          "lights": bench_lights, "scaling": bench_scaling}


def run(quick: bool = False, stages: tuple[str, ...] | None = None) -> list[dict]:
    out = []
    for name, fn in STAGES.items():
        if stages is None or name in stages:
            out += fn(quick)
    return out


def bench_end_to_end(quick: bool) -> list[dict]:
    """A simulated take (probe bracket + scene frame) to published products, and its accuracy."""
    import tempfile
    from dataclasses import replace
    from pathlib import Path

    from processing.bake.plan import file_profile
    from processing.formats.image_files import read_exr
    from processing.formats.products import write_products
    from processing.formats.take import read_take
    from processing.pipeline import process_take
    from rig.capture.record import record_sim_take

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        size = 256 if quick else 1024
        take_dir = record_sim_take(Path(tmp) / "take", seed=11, probe_size=size, scene_size=(160, 90))
        truth = read_exr(take_dir / "truth" / "environment.exr").astype(np.float64)
        n = reference.fibonacci_sphere(150)
        e_ref = reference.irradiance(truth, n) / np.pi
        counter = iter(range(1_000_000))
        full = file_profile()
        for label, profile in (("full product set", full), ("diffuse + lights only", replace(full, roughness=()))):

            def once():
                with read_take(take_dir) as take:
                    p = process_take(take, profile)
                write_products(p, Path(tmp) / f"out{next(counter)}")
                return p

            t, p = timed(once, 3 if quick else 5)
            err = reference.rel_rms(equirect.sample(p.irradiance.astype(np.float64), n), e_ref)
            rows.append(row("end_to_end", f"take -> products ({label})", {"probe_px": size, "brackets": 5}, t, err,
                            "irradiance rel_rms vs simulator truth"))
    return rows


STAGES["end_to_end"] = bench_end_to_end
