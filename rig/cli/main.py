"""lightrig command line: a thin layer over library calls.

Each command parses its arguments, configures logging and progress, calls one library function,
and turns expected errors (``LightrigError``) into a one-line message and a non-zero exit code.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path

from processing.errors import InputError, LightrigError
from rig.cli.options import Parser, float_in, float_list, input_file, int_in, output_directory, output_file, products_directory
from rig.cli.progress import Progress

MIN_ENV_HEIGHT, MAX_ENV_HEIGHT = 16, 2048  # as the scene profile's [output] env_height

log = logging.getLogger("lightrig")


# Command groups that live in their own modules: each exposes add_parser(subparsers), which adds
# its sub-command(s) with ``set_defaults(func=...)``.
COMMAND_MODULES: tuple[str, ...] = (
    "rig.cli.daemon", "rig.cli.capture", "rig.cli.devices", "rig.cli.bench", "rig.cli.hdr", "rig.cli.calibrate",
    "rig.cli.export", "rig.cli.batch", "rig.cli.view",
)


MAX_MEDIAN_CUT = 4096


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
        kw["roughness"] = tuple(sorted(args.roughness))
    if getattr(args, "env_height", None):
        kw["env_height"] = args.env_height
    return replace(profile, **kw)


def _bake_options(args):
    """The bake's own choices from the command line (the profile gives roughness and sizes)."""
    from processing.bake.baker import BakeOptions

    kw = {}
    for key in ("sh_window", "specular_method"):
        if getattr(args, key, None):
            kw[key] = getattr(args, key)
    if getattr(args, "half", False):
        kw["half_float"] = True
    if getattr(args, "median_cut", None):
        kw["lights_method"] = "median_cut"
        kw["median_cut_iterations"] = _log2_lights(args.median_cut)
    return BakeOptions(**kw)


def _log2_lights(n: int) -> int:
    k = int(n).bit_length() - 1
    if n < 1 or 1 << k != n or n > MAX_MEDIAN_CUT:
        raise LightrigError(f"--median-cut takes a power of two number of lights (1, 2, 4, ... {MAX_MEDIAN_CUT}), got {n}")
    return k


def _three_angles(text: str) -> tuple[float, float, float]:
    vals = float_list(-360.0, 360.0, 3, distinct=False)(text)
    if len(vals) != 3:
        raise argparse.ArgumentTypeError(f"expected three angles RX,RY,RZ in degrees, got {text!r}")
    return vals


def _check_map_memory(env_height: int | None, what: str) -> None:
    """Refuse, before any work, a map size this machine's memory cannot bake."""
    if env_height:
        from processing.formats import limits

        limits.check_map_memory(env_height, limits.memory_budget(), what)


def _map_rotation(yaw, rotate):
    """The rotation ``bake`` applies to an external map: ``--rotate RX,RY,RZ`` (R = Rz Ry Rx),
    then ``--yaw`` about +Y; None for neither."""
    import numpy as np

    from processing.sphere.rotate import euler_deg

    if yaw is None and rotate is None:
        return None
    r = euler_deg(*rotate) if rotate is not None else np.eye(3)
    return euler_deg(0.0, yaw or 0.0, 0.0) @ r


def cmd_bake(args) -> int:
    from processing.formats import image_files, limits
    from processing.formats.products import write_products
    from processing.pipeline import bake_env
    from processing.sphere import envmap
    from processing.sphere.rotate import rotate_map

    env_path = input_file(args.env, "map")
    output_directory(args.out, args.overwrite, marker="maps.json")
    rotation = _map_rotation(args.yaw, args.rotate)
    profile, options = _scene_profile(args), _bake_options(args)
    # The map's own size, from its header, before it is decoded.
    with open(env_path, "rb") as f:
        size = limits.declared_size(f.fileno())
    if size is not None:
        w, h, _ = size
        if w * h > limits.MAX_FRAME_PIXELS:
            raise InputError(f"map {env_path}: declares {w} x {h} pixels, over the {limits.MAX_FRAME_PIXELS // 10**6} MP "
                             "a map may have")
        limits.check_map_memory(max(h, w // 2), limits.memory_budget(), f"map {env_path}")
    t0 = time.perf_counter()
    with Progress(f"baking {env_path.name}", args.verbose) as progress:
        stages = progress.timings()
        t_read = time.perf_counter()
        env = envmap.from_array(image_files.read_hdr_image(env_path), str(env_path))  # validated: finite, 2:1
        stages["read"] = time.perf_counter() - t_read
        if rotation is not None:
            t_rot = time.perf_counter()
            env = envmap.from_array(rotate_map(env.radiance, rotation), str(env_path))
            stages["rotate"] = time.perf_counter() - t_rot
        products = bake_env(env, profile, options=options, timings=stages)
        products.meta["source"] = {"map": str(args.env)}
        if rotation is not None:
            products.meta["source"]["rotation"] = {"yaw_deg": args.yaw, "rotate_deg": args.rotate,
                                                   "matrix": rotation.tolist()}
        t_write = time.perf_counter()
        write_products(products, args.out, overwrite=args.overwrite)
        stages["write"] = time.perf_counter() - t_write
    _report_products(products, args.out, time.perf_counter() - t0)
    return 0


def cmd_process(args) -> int:
    from processing.formats.products import write_products
    from processing.formats.take import read_take
    from processing.pipeline import process_take

    output_directory(args.out, args.overwrite, marker="maps.json")
    profile, options = _scene_profile(args), _bake_options(args)
    _check_map_memory(profile.env_height, f"take {args.take}")
    t0 = time.perf_counter()
    with Progress(f"processing {args.take}", args.verbose) as progress:
        stages = progress.timings()
        t_read = time.perf_counter()
        with read_take(args.take) as take:
            stages["read"] = time.perf_counter() - t_read
            products = process_take(take, profile, options=options, timings=stages)
        t_write = time.perf_counter()
        write_products(products, args.out, overwrite=args.overwrite)
        stages["write"] = time.perf_counter() - t_write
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


def _render_outputs(args) -> list[Path]:
    """The files ``render`` will write, each checked before any work."""
    out = output_file(args.out, args.overwrite, suffixes=(".png", ".exr"))
    outs = [out]
    if args.exr and out.suffix.lower() != ".exr":
        outs.append(output_file(out.with_suffix(".exr"), args.overwrite, what="--exr"))
    return outs


def cmd_render(args) -> int:
    from processing.formats.products import load_products
    from processing.render import render_composite, save_result
    from processing.render.scene import default_scene, load_scene, object_from_table, parse_object_spec

    outs = _render_outputs(args)
    background = input_file(args.background, "background")
    products_directory(args.products)
    scene = load_scene(input_file(args.scene, "scene")) if args.scene else None
    if args.object:
        scene = scene or default_scene()
        scene.objects = [object_from_table(parse_object_spec(spec), f"--object {i + 1}", "command line", Path.cwd())
                         for i, spec in enumerate(args.object)]
        scene.validate()
    products = load_products(args.products)
    res = render_composite(products, background, scene)
    for out in outs:
        save_result(res, out)
    h, w = res.composite_srgb.shape[:2]
    if scene is not None and scene.camera is not None:
        cam = "the scene file's camera"
    else:
        cam = "the take's scene camera" if products.meta.get("scene_camera") else "the default camera at (0, 1, 3)"
    print(f"wrote {', '.join(str(o) for o in outs)} ({w}x{h}), seen by {cam}, frame time {res.frame_time_s * 1e3:.1f} ms")
    return 0


def cmd_sim_record(args) -> int:
    from rig.capture.record import record_sim_take

    if Path(args.out).exists() or Path(args.out).is_symlink():
        raise InputError(f"take {args.out} already exists; choose another --out (takes are never overwritten)")
    if not Path(args.out).parent.is_dir():
        raise InputError(f"--out {args.out}: the directory {Path(args.out).parent} does not exist")
    t0 = time.perf_counter()
    with Progress("recording a simulated take", args.verbose) as progress:
        if args.raw:  # the probe bracket as Bayer mosaics in DNG files
            from sim.raw_take import record_raw_take

            path = record_raw_take(args.out, seed=args.seed, world=args.world, rig=args.rig, probe=args.probe,
                                   progress=progress.step)
        else:
            path = record_sim_take(args.out, seed=args.seed, world=args.world, rig=args.rig, probe=args.probe,
                                   frame_format=args.frame_format, progress=progress.step)
    print(f"wrote take {path} in {time.perf_counter() - t0:.2f} s")
    return 0


def cmd_demo(args) -> int:
    from rig.demo import run_demo

    return run_demo(args.out, seed=args.seed, world=args.world, overwrite=args.overwrite)


def build_parser() -> argparse.ArgumentParser:
    from processing.bake.plan import MAX_LEVELS

    ap = Parser(prog="lightrig", description="Light-probe capture and image-based lighting.")
    ap.add_argument("-v", "--verbose", action="count", default=0,
                    help="more log output: -v lists each stage and its time, -vv adds debug messages")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def roughness_opts(p):
        p.add_argument("--roughness", type=float_list(0.0, 1.0, MAX_LEVELS), metavar="LIST",
                       help=f"specular roughness levels, comma-separated, each in [0, 1], at most {MAX_LEVELS}, "
                            "e.g. 0,0.25,0.5,0.75,1; '' for diffuse only (default: the profile's)")
        p.add_argument("--sh-window", choices=["none", "hanning", "auto"],
                       help="SH9 band window for sh.json (default none, the most accurate; auto: the weakest "
                            "Hanning window under which SH9 irradiance is not negative)")
        p.add_argument("--specular-method", choices=["ggx", "phong"], help="prefilter lobe (default ggx split sum)")
        p.add_argument("--median-cut", type=int_in(1, MAX_MEDIAN_CUT), metavar="N",
                       help="list N median-cut lights (Debevec 2005) in lights.json instead of the extracted lights "
                            f"(a power of two, 1..{MAX_MEDIAN_CUT})")
        p.add_argument("--half", action="store_true", help="write EXR maps as half floats (values past 65504 clamped, recorded)")
        p.add_argument("--overwrite", action="store_true",
                       help="replace an existing products directory (only one lightrig wrote: it holds maps.json)")
        p.add_argument("--config", help="scene profile TOML, as the daemon's (materials, shadows, output sizes); "
                                        "--roughness overrides its roughness")

    p = sub.add_parser("demo", help="simulated capture, processing and render, compared with ground truth")
    p.add_argument("--out", default="demo-out", help="output directory (default demo-out)")
    p.add_argument("--seed", type=int_in(0, 2**32 - 1), default=1,
                   help="the simulated sensor's noise and the world's random seed (0..2^32-1, default 1)")
    p.add_argument("--world", help="world TOML (default: the packaged world)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier demo's outputs")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("bake", help="bake products from an equirect .hdr or .exr map")
    p.add_argument("env", metavar="MAP", help="equirectangular environment map (.hdr or .exr, scene-linear, 2:1)")
    p.add_argument("--yaw", type=float_in(-360.0, 360.0), metavar="DEG",
                   help="turn the map about +Y by DEG (-360..360; right-handed: 90 turns what faced -Z, the map's "
                        "centre, to face -X), for maps whose forward is not lightrig's -Z")
    p.add_argument("--rotate", type=_three_angles, metavar="RX,RY,RZ",
                   help="rotate the map by R = Rz Ry Rx, angles in degrees (-360..360 each), before --yaw")
    p.add_argument("--out", required=True, help="products directory to create (maps.json and the maps)")
    roughness_opts(p)
    p.set_defaults(func=cmd_bake)

    p = sub.add_parser("process", help="bake products from a take directory")
    p.add_argument("take", metavar="TAKE", help="take directory (manifest.json and its frames)")
    p.add_argument("--out", required=True, help="products directory to create (maps.json and the maps)")
    p.add_argument("--env-height", type=int_in(MIN_ENV_HEIGHT, MAX_ENV_HEIGHT), metavar="ROWS",
                   help=f"rows of the unwrapped equirect map ({MIN_ENV_HEIGHT}..{MAX_ENV_HEIGHT}; "
                        "default from the probe's size)")
    roughness_opts(p)
    p.set_defaults(func=cmd_process)

    p = sub.add_parser("render", help="composite a virtual object lit by products over a scene frame")
    p.add_argument("products", metavar="PRODUCTS", help="products directory (from process, bake or the daemon)")
    p.add_argument("--background", required=True, help="scene frame (8-bit sRGB PNG or linear EXR)")
    p.add_argument("--out", required=True, help="composite: .png (encoded as the camera's response) or .exr (linear)")
    p.add_argument("--scene", help="scene TOML (objects, materials, camera); default: a sphere on the ground, "
                                   "seen by the take's scene camera")
    p.add_argument("--object", action="append", metavar="SPEC",
                   help="an object, replacing the scene's: 'sphere radius=0.3 position=0.5,0.3,0 roughness=0.2 "
                        "metalness=1 albedo=0.9,0.6,0.2' or 'mesh.obj scale=0.5 position=0,0,0' (repeatable)")
    p.add_argument("--exr", action="store_true", help="also write the linear composite as EXR beside the PNG")
    p.add_argument("--overwrite", action="store_true", help="replace existing output files")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("sim", help="the simulated rig")
    ss = p.add_subparsers(dest="sim_command", required=True, metavar="SUBCOMMAND")
    q = ss.add_parser("record", help="record a take from the simulated rig")
    q.add_argument("--out", required=True, help="take directory to create (never overwritten)")
    q.add_argument("--seed", type=int_in(0, 2**32 - 1), default=1,
                   help="the simulated sensor's noise seed (0..2^32-1, default 1)")
    q.add_argument("--world", help="world TOML (default: the packaged world)")
    q.add_argument("--rig", help="simulated rig TOML (default: the packaged rig)")
    q.add_argument("--probe", choices=["mirror_ball", "fisheye"], help="override the rig's probe type")
    q.add_argument("--frame-format", choices=["png", "tiff"], default="png",
                   help="frame files: png (compact) or uncompressed tiff (fast to read)")
    q.add_argument("--raw", action="store_true",
                   help="probe frames as RAW: Bayer mosaics in DNG files (black level, noise, clipping)")
    q.set_defaults(func=cmd_sim_record)
    import importlib

    for name in COMMAND_MODULES:
        # each module adds its commands; ``ss`` lets it add `lightrig sim ...` sub-commands too
        importlib.import_module(name).add_parser(sub, ss)
    return ap


def _quiet_opencv(verbose: int) -> None:
    """OpenCV's own log lines ("[ERROR:0@0.1] loadsave.cpp ...", "[ WARN ] ... V4L2") are not for
    the operator: lightrig reports the one-line reason itself. -vv lets them through."""
    if verbose >= 2:
        return
    os.environ.setdefault("OPENCV_LOG_LEVEL", "OFF")  # read when cv2 is first imported
    if "cv2" in sys.modules:
        try:
            cv2 = sys.modules["cv2"]
            cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
        except AttributeError:
            pass


def _terminate(signum, frame) -> None:
    # SIGTERM unwinds like Ctrl-C, so every temporary output is removed on the way out.
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    import signal

    # File names may hold any bytes: what cannot be printed as UTF-8 is printed escaped, not refused.
    for stream in (sys.stdout, sys.stderr):
        if hasattr(stream, "reconfigure"):
            stream.reconfigure(errors="backslashreplace")
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # a usage error (one line, already printed) or --help: its status, returned
        return exc.code if isinstance(exc.code, int) else 2
    _quiet_opencv(args.verbose)
    # -v is the stages' progress lines (rig.cli.progress); the library's INFO log needs -vv
    level = logging.WARNING if args.verbose < 2 else logging.DEBUG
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
