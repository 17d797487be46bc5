"""``lightrig demo``: the whole IBL cycle on the simulated rig, compared with its ground truth."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from processing.bake import reference
from processing.errors import InputError
from processing.formats.atomic import atomic_dir
from processing.formats.image_files import read_exr
from processing.formats.jsonio import write_json
from processing.sphere import equirect


def _truth_main_light(take: Path) -> dict | None:
    lights = json.loads((take / "truth" / "lights.json").read_text())
    lights = lights["lights"] if isinstance(lights, dict) else lights
    if not lights:
        return None
    return max(lights, key=lambda L: float(np.asarray(L["irradiance"]) @ reference.LUMA))


def compare_with_truth(take: Path, products) -> dict:
    """Recovered main light and maps against the simulator's ground truth (independent references)."""
    out: dict = {}
    truth = _truth_main_light(take)
    if truth is not None and products.extraction.lights:
        L = products.extraction.lights[0]
        # The extracted light is the radiance above the sky it sits on: compare like with like.
        bg = np.asarray(truth.get("background_irradiance", [0.0, 0.0, 0.0]), float)
        e_true = float((np.asarray(truth["irradiance"]) - bg) @ reference.LUMA)
        out["main_light"] = {
            "direction": [float(v) for v in L.direction],
            "true_direction": [float(v) for v in truth["direction"]],
            "direction_error_deg": reference.angle_deg(L.direction, truth["direction"]),
            "irradiance_luminance": L.luminance,
            "true_irradiance_luminance": e_true,
            "irradiance_error_rel": (L.luminance - e_true) / e_true if e_true > 0 else None,
            "angular_radius_deg": L.angular_radius_deg,
            "true_angular_radius_deg": float(truth["angular_radius_deg"]),
            "clipped": L.clipped,
        }
    # Two questions: how close the products are to the world (capture, merge, unwrap and bake
    # together), and how close the bake is to exact for the map it was given (the bake alone).
    env_true = read_exr(take / "truth" / "environment.exr").astype(np.float64)
    env_own = products.env.radiance.astype(np.float64)
    n = reference.fibonacci_sphere(200)
    irr = equirect.sample(products.irradiance.astype(np.float64), n)
    out["irradiance_rel_rms_vs_truth"] = reference.rel_rms(irr, reference.irradiance(env_true, n) / np.pi)
    out["irradiance_rel_rms_bake"] = reference.rel_rms(irr, reference.irradiance(env_own, n) / np.pi)
    for r, lvl in products.specular:
        if r >= 0.25:
            # The acceptance metric's levels (roughness 0.25 and up), against full-resolution integrals.
            got = equirect.sample(lvl.astype(np.float64), n[:60])
            out[f"specular_r{r:.2f}_rel_rms_vs_truth"] = reference.rel_rms(got, reference.ggx_prefilter(env_true, n[:60], r))
            out[f"specular_r{r:.2f}_rel_rms_bake"] = reference.rel_rms(got, reference.ggx_prefilter(env_own, n[:60], r))
    return out


def run_demo(out: str | Path, seed: int = 1, world: str | Path | None = None, overwrite: bool = False,
             console=None) -> int:
    """The whole cycle on the simulated rig into a new directory ``out``: a take (``take/``), its
    products (``products/``), a composite (``composite.png``, ``.exr``) and ``summary.json``, compared
    with the simulator's ground truth and printed as a table.

    An existing ``out`` is replaced only with ``overwrite``, and only if it is an earlier demo's;
    nothing is published unless every stage succeeds.
    """
    from rich.console import Console

    console = console or Console(stderr=False)
    out = Path(out)
    if out.exists():
        if not overwrite:
            raise InputError(f"{out} already exists (pass --overwrite to replace an earlier demo)")
        if not (out / "summary.json").is_file():
            raise InputError(f"{out} exists and is not a lightrig demo directory; refusing to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_dir(out, replace=overwrite) as tmp:
        summary = _run_cycle(tmp, seed, world, console, out)
        write_json(tmp / "summary.json", summary)
    _print_summary(summary, out, console)
    return 0


def _run_cycle(tmp: Path, seed: int, world: str | Path | None, console, final: Path) -> dict:
    """Capture, process, render and compare into ``tmp`` (renamed to ``final`` when all is done);
    returns the summary record."""
    from processing.bake.plan import file_profile
    from processing.formats.products import write_products
    from processing.formats.take import read_take
    from processing.pipeline import process_take
    from processing.render import render_composite, save_result
    from rig.capture.record import record_sim_take

    t_all = time.perf_counter()
    timings: dict[str, float] = {}
    with console.status("recording a take from the simulated rig...") as status:
        t0 = time.perf_counter()
        take_dir = record_sim_take(tmp / "take", seed=seed, world=world,
                                   progress=lambda what, i, n: status.update(f"capturing {what} {i}/{n}..."))
        timings["capture"] = time.perf_counter() - t0
        status.update("merging, unwrapping and baking...")
        t0 = time.perf_counter()
        take = read_take(take_dir)
        products = process_take(take, file_profile())
        # the take is recorded under its final name: the temporary directory is gone after the rename
        products.meta["source"] = {**products.meta.get("source", {}), "take": str(final / "take")}
        write_products(products, tmp / "products")
        timings["process"] = time.perf_counter() - t0
        status.update("rendering the composite...")
        t0 = time.perf_counter()
        scene_rec = take.role("scene")[0]
        res = render_composite(tmp / "products", take_dir / scene_rec.file)
        save_result(res, tmp / "composite.png")
        save_result(res, tmp / "composite.exr")
        timings["render"] = time.perf_counter() - t0
        status.update("comparing with ground truth...")
        cmp = compare_with_truth(take_dir, products)
    timings["total"] = time.perf_counter() - t_all
    return {"seed": seed, "timings_s": timings, "stage_timings_s": products.timings_s,
            "frame_time_s": res.frame_time_s, "comparison": cmp,
            "outputs": {"take": "take", "products": "products", "composite": "composite.png"}}


def _print_summary(summary: dict, out: Path, console) -> None:
    from rich.table import Table

    cmp, timings = summary["comparison"], summary["timings_s"]
    table = Table(title=f"lightrig demo (seed {summary['seed']}) vs simulator ground truth")
    table.add_column("quantity")
    table.add_column("recovered", justify="right")
    table.add_column("truth", justify="right")
    table.add_column("error vs truth", justify="right")
    table.add_column("bake alone", justify="right")
    ml = cmp.get("main_light")
    if ml:
        fmt = lambda v: "(" + ", ".join(f"{x:+.3f}" for x in v) + ")"  # noqa: E731
        table.add_row("main light direction", fmt(ml["direction"]), fmt(ml["true_direction"]),
                      f"{ml['direction_error_deg']:.3f} deg")
        table.add_row("main light irradiance (lum.)", f"{ml['irradiance_luminance']:.4g}",
                      f"{ml['true_irradiance_luminance']:.4g}", f"{100 * ml['irradiance_error_rel']:+.2f} %")
        table.add_row("main light angular radius", f"{ml['angular_radius_deg']:.2f} deg",
                      f"{ml['true_angular_radius_deg']:.2f} deg", "")
    table.add_row("irradiance map (rel. RMS)", "", "", f"{100 * cmp['irradiance_rel_rms_vs_truth']:.2f} %",
                  f"{100 * cmp['irradiance_rel_rms_bake']:.2f} %")
    for k, v in cmp.items():
        if k.startswith("specular_") and k.endswith("_vs_truth"):
            own = cmp[k.replace("_vs_truth", "_bake")]
            table.add_row(k.replace("_rel_rms_vs_truth", "").replace("_", " ") + " (rel. RMS)", "", "",
                          f"{100 * v:.2f} %", f"{100 * own:.2f} %")
    console.print(table)
    console.print("error vs truth: the whole chain (capture, merge, unwrap, bake) against the simulated world; "
                  "bake alone: the products against exact integrals of the unwrapped map they were baked from")
    console.print(f"capture {timings['capture']:.2f} s, process {timings['process']:.2f} s, render {timings['render']:.2f} s "
                  f"(frame {1e3 * summary['frame_time_s']:.0f} ms), total {timings['total']:.2f} s")
    console.print(f"outputs in {out}/: take/, products/maps.json, products/preview.jpg, composite.png, summary.json")
