"""Renderer frame time: 1280 x 720, 0 / 1 / 4 shadow-casting lights, with and without sky occlusion.

The products are baked by the real pipeline from a synthetic sky with four suns (sim.world), the
scene is the default sphere plus a box, supersample 2 (the default). The frame time is the
renderer's own (``RenderResult.frame_time_s``: GL timer on hardware, submit-to-glFinish wall time on
Mesa llvmpipe), median over several frames of one render call; the GL renderer string is reported
with every row, so rows from a software and a hardware context are never confused. Peer: the same
renderer with no shadows and no sky occlusion, measured in the same run (``ratio`` column).

    python -m benchmarks.render_bench [--quick] [--json rows.json] [--size 1280x720]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

try:
    from .common import row
except ImportError:  # run as a script: python benchmarks/render_bench.py
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from benchmarks.common import row  # noqa: E402


def _products(tmp: Path) -> Path:
    from processing.bake.baker import bake
    from processing.formats.products import write_products
    from processing.sphere import envmap
    from sim.world import World

    suns = [{"azimuth_deg": az, "elevation_deg": el, "angular_radius_deg": 0.8, "radiance": [r] * 3}
            for az, el, r in ((40, 35, 3e4), (160, 50, 8e3), (250, 25, 4e3), (320, 60, 2e3))]
    w = World.from_dict({"sky": {"zenith": [0.6, 0.9, 1.8], "horizon": [1.5, 1.6, 1.8]},
                         "ground": {"radiance": [0.35, 0.3, 0.25]}, "sun": suns})
    env = envmap.from_array(w.render_equirect(256, supersample=2), "render_bench sky")
    return write_products(bake(env), tmp / "products")


def _scene(casters: int, ambient: int):
    from processing.render import Camera, Material, Scene, SceneObject, look_at

    sc = Scene(objects=[SceneObject("sphere", radius=0.5, position=(0, 0.5, 0)),
                        SceneObject("box", size=(0.6, 0.6, 0.6), position=(1.0, 0.3, -0.3), rotation_deg=(0, 30, 0),
                                    material=Material((0.9, 0.3, 0.2), 0.6, 0.0))],
               shadow_casters=casters, ambient_samples=ambient)
    sc.camera = Camera(camera_to_world=look_at((0, 1.6, 3.2), (0, 0.3, 0)))
    return sc


def run(quick: bool = False, size: tuple[int, int] | None = None, frames: int | None = None) -> list[dict]:
    """Frame-time rows {stage: 'render', method, params, seconds, error: None, error_metric: None,
    peer: None} plus ``ratio`` (against no shadows, no sky occlusion, same run) and ``renderer``.

    Full runs are at 1280x720; quick runs (a smoke test) at 320x180 with fewer frames.
    """
    from processing.render import render_composite
    from processing.render.context import get_context

    frames = frames or (2 if quick else 7)
    w, h = size or ((320, 180) if quick else (1280, 720))
    ctx = get_context()
    renderer = f"{ctx.info.get('GL_RENDERER')} ({ctx.info.get('GL_VERSION')})"
    bg = np.full((h, w, 3), 0.3, np.float32)
    configs = [(k, a) for a in ((16,) if quick else (0, 16)) for k in (0, 1, 4)]
    if (0, 0) not in configs:
        configs.insert(0, (0, 0))
    rows, base = [], None
    with tempfile.TemporaryDirectory(prefix="render_bench_") as tmp:
        prod = _products(Path(tmp))
        render_composite(prod, bg[:90, :160].copy(), _scene(1, 16))          # compile the shaders
        for k, a in configs:
            res = render_composite(prod, bg, _scene(k, a), timing_frames=frames)
            t = res.frame_time_s
            if (k, a) == (0, 0):
                base = t
            rows.append(row("render", f"moderngl casters={k} ambient={a}",
                            {"width": w, "height": h, "casters": k, "ambient_samples": a, "supersample": 2,
                             "frames": frames, "objects": 2}, t, None, None, None,
                            ratio=t / base if base else None, renderer=renderer, timer=res.info["timer"]))
    return rows


def _print(rows: list[dict]) -> None:
    print(f"renderer: {rows[0]['renderer']}; timer: {rows[0]['timer']}")
    print(f"{'casters':>7} {'ambient':>7} {'median ms':>10} {'x no-shadow':>12}")
    for r in rows:
        p = r["params"]
        print(f"{p['casters']:>7} {p['ambient_samples']:>7} {r['seconds'] * 1e3:>10.1f} {r['ratio']:>12.2f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 frames, sky occlusion on only")
    ap.add_argument("--json", help="also write the rows as JSON")
    ap.add_argument("--size", default="1280x720", help="WIDTHxHEIGHT (default 1280x720)")
    ap.add_argument("--frames", type=int, help="frames per configuration (median)")
    args = ap.parse_args(argv)
    try:
        w, h = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        print(f"error: --size must be WIDTHxHEIGHT, got {args.size!r}", file=sys.stderr)
        return 2
    from processing.errors import LightrigError

    try:
        rows = run(args.quick, (w, h), args.frames)
    except LightrigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    _print(rows)
    if args.json:
        from processing.formats.jsonio import write_json

        write_json(args.json, rows)
    return 0


if __name__ == "__main__":
    from .common import run_main

    sys.exit(run_main(main))
