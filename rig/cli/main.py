"""lightrig command line: a thin layer over library calls.

Each command parses its arguments, configures logging and progress, calls one library function,
and turns expected errors (``LightrigError``) into a one-line message and a non-zero exit code.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from processing.errors import LightrigError

log = logging.getLogger("lightrig")


# Command groups that live in their own modules: each exposes add_parser(subparsers), which adds
# its sub-command(s) with ``set_defaults(func=...)``.
COMMAND_MODULES: tuple[str, ...] = (
    "rig.cli.daemon", "rig.cli.capture", "rig.cli.devices", "rig.cli.bench", "rig.cli.hdr", "rig.cli.calibrate",
)


def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def _scene_profile(args):
    """The scene profile of a one-shot ``bake``/``process``: ``--config`` (the daemon's profile
    file; its [daemon] and [http] sections are not used here) or the defaults with ZIP-compressed
    EXR, overridden by ``--roughness`` and ``--env-height``."""
    from dataclasses import replace

    from processing.bake.plan import file_profile

    if getattr(args, "config", None):
        from processing.daemon.service import load_config

        profile = load_config(args.config)[0]
    else:
        profile = file_profile()
    kw = {}
    if getattr(args, "roughness", None) is not None:
        kw["roughness"] = tuple(args.roughness)
    if getattr(args, "env_height", None):
        kw["env_height"] = args.env_height
    return replace(profile, **kw)


def _bake_options(args):
    """The bake's own choices from the command line (the profile gives roughness and sizes)."""
    from processing.bake.baker import BakeOptions

    kw = {}
    for key in ("sh_window", "specular_method"):
        if getattr(args, key, None):
            kw[key] = args[key] if isinstance(args, dict) else getattr(args, key)
    if getattr(args, "half", False):
        kw["half_float"] = True
    if getattr(args, "median_cut", None):
        kw["lights_method"] = "median_cut"
        kw["median_cut_iterations"] = _log2_lights(args.median_cut)
    return BakeOptions(**kw)


def _log2_lights(n: int) -> int:
    k = int(n).bit_length() - 1
    if n < 1 or 1 << k != n:
        raise LightrigError(f"--median-cut takes a power of two number of lights (1, 2, 4, ... 4096), got {n}")
    return k


def cmd_bake(args) -> int:
    from processing.formats import image_files
    from processing.formats.products import write_products
    from processing.pipeline import bake_env
    from processing.sphere import envmap

    t0 = time.perf_counter()
    env = envmap.from_array(image_files.read_hdr_image(args.env), str(args.env))
    products = bake_env(env, _scene_profile(args), options=_bake_options(args))
    products.meta["source"] = {"map": str(args.env)}
    write_products(products, args.out, overwrite=args.overwrite)
    _report_products(products, args.out, time.perf_counter() - t0)
    return 0


def cmd_process(args) -> int:
    from processing.formats.products import write_products
    from processing.formats.take import read_take
    from processing.pipeline import process_take

    t0 = time.perf_counter()
    profile, options = _scene_profile(args), _bake_options(args)
    with read_take(args.take) as take:
        products = process_take(take, profile, options=options)
    write_products(products, args.out, overwrite=args.overwrite)
    _report_products(products, args.out, time.perf_counter() - t0)
    return 0


def _report_products(products, out, seconds: float) -> None:
    lights = products.lights
    print(f"wrote {out}/maps.json: {len(products.specular)} specular levels, {len(lights)} lights, {seconds:.2f} s")
    for note in products.env.repairs:
        print(f"  repaired: {note}")
    for note in products.meta.get("warnings", []):
        print(f"  warning: {note}")
    if lights:
        L = lights[0]
        d = ", ".join(f"{v:+.3f}" for v in L.direction)
        print(f"  main light: direction ({d}), {L.angular_radius_deg:.2f} deg radius, "
              f"irradiance {L.luminance:.4g}{' (clipped: lower bound)' if L.clipped else ''}")


def cmd_render(args) -> int:
    from processing.render import render_composite, save_result
    from processing.render.scene import load_scene

    scene = load_scene(args.scene) if args.scene else None
    if args.object:
        from processing.render.scene import default_scene, object_from_table, parse_object_spec

        scene = scene or default_scene()
        scene.objects = [object_from_table(parse_object_spec(spec), f"--object {i + 1}", "command line", Path.cwd())
                         for i, spec in enumerate(args.object)]
    res = render_composite(args.products, args.background, scene)
    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise LightrigError(f"{out} already exists (choose another --out, or pass --overwrite)")
    save_result(res, out)
    if args.exr:
        save_result(res, out.with_suffix(".exr"))
    h, w = res.composite_srgb.shape[:2]
    print(f"wrote {out} ({w}x{h}), frame time {res.frame_time_s * 1e3:.1f} ms")
    return 0


def cmd_sim_record(args) -> int:
    from rig.capture.record import record_sim_take

    t0 = time.perf_counter()
    path = record_sim_take(args.out, seed=args.seed, world=args.world, rig=args.rig, probe=args.probe,
                           frame_format=args.frame_format)
    print(f"wrote take {path} in {time.perf_counter() - t0:.2f} s")
    return 0


def cmd_demo(args) -> int:
    from rig.demo import run_demo

    return run_demo(args.out, seed=args.seed, world=args.world, overwrite=args.overwrite)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="lightrig", description="Light-probe capture and image-based lighting.")
    ap.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def roughness_opts(p):
        p.add_argument("--roughness", type=_floats, help="specular roughness levels, e.g. 0,0.25,0.5,0.75,1")
        p.add_argument("--sh-window", choices=["none", "hanning", "auto"],
                       help="SH9 band window for sh.json (default none, the most accurate; auto: the weakest "
                            "Hanning window under which SH9 irradiance is not negative)")
        p.add_argument("--specular-method", choices=["ggx", "phong"], help="prefilter lobe (default ggx split sum)")
        p.add_argument("--median-cut", type=int, metavar="N",
                       help="list N median-cut lights (Debevec 2005) in lights.json instead of the extracted lights")
        p.add_argument("--half", action="store_true", help="write EXR maps as half floats (values past 65504 clamped, recorded)")
        p.add_argument("--overwrite", action="store_true", help="replace an existing products directory")
        p.add_argument("--config", help="scene profile TOML, as the daemon's (materials, shadows, output sizes); "
                                        "--roughness overrides its roughness")

    p = sub.add_parser("demo", help="simulated capture, processing and render, compared with ground truth")
    p.add_argument("--out", default="demo-out", help="output directory (default demo-out)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--world", help="world TOML (default: the packaged world)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier demo's outputs")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("bake", help="bake products from an equirect .hdr or .exr map")
    p.add_argument("env")
    p.add_argument("--out", required=True)
    roughness_opts(p)
    p.set_defaults(func=cmd_bake)

    p = sub.add_parser("process", help="bake products from a take directory")
    p.add_argument("take")
    p.add_argument("--out", required=True)
    p.add_argument("--env-height", type=int, help="equirect height of the unwrapped map (default from the probe size)")
    roughness_opts(p)
    p.set_defaults(func=cmd_process)

    p = sub.add_parser("render", help="composite a virtual object lit by products over a scene frame")
    p.add_argument("products")
    p.add_argument("--background", required=True, help="scene frame (8-bit sRGB PNG or linear EXR)")
    p.add_argument("--out", required=True, help="composite PNG (or .exr)")
    p.add_argument("--scene", help="scene TOML (objects, materials, camera); default: a sphere on the ground")
    p.add_argument("--object", action="append", metavar="SPEC",
                   help="an object, replacing the scene's: 'sphere radius=0.3 position=0.5,0.3,0 roughness=0.2 "
                        "metalness=1 albedo=0.9,0.6,0.2' or 'mesh.obj scale=0.5 position=0,0,0' (repeatable)")
    p.add_argument("--exr", action="store_true", help="also write the linear composite as EXR")
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("sim", help="the simulated rig")
    ss = p.add_subparsers(dest="sim_command", required=True, metavar="SUBCOMMAND")
    q = ss.add_parser("record", help="record a take from the simulated rig")
    q.add_argument("--out", required=True)
    q.add_argument("--seed", type=int, default=1)
    q.add_argument("--world", help="world TOML (default: the packaged world)")
    q.add_argument("--rig", help="simulated rig TOML (default: the packaged rig)")
    q.add_argument("--probe", choices=["mirror_ball", "fisheye"], help="override the rig's probe type")
    q.add_argument("--frame-format", choices=["png", "tiff"], default="png",
                   help="frame files: png (compact) or uncompressed tiff (fast to read)")
    q.set_defaults(func=cmd_sim_record)
    import importlib

    for name in COMMAND_MODULES:
        # each module adds its commands; ``ss`` lets it add `lightrig sim ...` sub-commands too
        importlib.import_module(name).add_parser(sub, ss)
    return ap


def _terminate(signum, frame) -> None:
    # SIGTERM unwinds like Ctrl-C, so every temporary output is removed on the way out.
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    import signal

    # File names may hold any bytes: what cannot be printed as UTF-8 is printed escaped, not refused.
    for stream in (sys.stdout, sys.stderr):
        if hasattr(stream, "reconfigure"):
            stream.reconfigure(errors="backslashreplace")
    args = build_parser().parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    # The daemon installs its own handlers (first signal finishes the take in hand).
    if args.command != "daemon" and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        try:
            signal.signal(signal.SIGTERM, _terminate)
        except ValueError:  # not the main thread (tests calling main() from a worker)
            pass
    try:
        return int(args.func(args) or 0)
    except LightrigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (OSError, MemoryError) as exc:
        # Disk full, permission denied and the like are the user's environment, not a bug.
        print(f"error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
