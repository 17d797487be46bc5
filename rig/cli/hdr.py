"""`lightrig hdr calibrate` and `lightrig hdr merge`: response calibration and bracket merging from files.

    lightrig hdr calibrate IMAGES... [EXPOSURES] --out response.json
    lightrig hdr merge IMAGES... [EXPOSURES] [--response response.json] --out merged.exr
    lightrig hdr merge RAWS... [EXPOSURES] [--space acescg] --out merged.exr

EXPOSURES, one source, one value per image in the same order: ``--exposure-s 1/1024,1/256,0.5``
(seconds, decimals or fractions, kept exact), ``--exposures-file FILE`` (one time in seconds per
line, as Memorial's ``shutter_times.txt``), ``--exposure-us LIST`` (integer microseconds), or the
images' EXIF (``--exposure-from-exif``, and the default when no exposure option is given).
``merge`` without ``--response`` calibrates from the same images first. It writes the merged
radiance (float32 OpenEXR), ``<stem>.clipped.png`` (8-bit mask: 255 where a pixel had no unclipped
sample, so its value is a lower bound; 128 where it was black in every frame; 0 elsewhere) and
``<stem>.json`` (exposures as given and in seconds, response used, frames used, warnings).
Existing outputs are kept unless ``--overwrite``. RAW frames (DNG, CR2, CR3, NEF, ARW; all of a
bracket or none) are linear: merged photosite by photosite with no response
(``processing.hdr.raw.merge_raw``), exposures from the files' own metadata by default. See docs/hdr.md.
"""
from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np

from processing.errors import InputError
from rig.cli.options import float_in, input_file, int_in, output_file

MAX_GAIN = 1e4  # an analogue gain multiplier (ISO 100 -> 1; sensors stop near 256)

log = logging.getLogger(__name__)


def _exposure_list(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            v = int(part)
        except ValueError:
            raise argparse.ArgumentTypeError(f"exposures are integer microseconds, got {part!r}") from None
        out.append(v)
    if not out:
        raise argparse.ArgumentTypeError("empty exposure list")
    return out


def _seconds_list(text: str):
    from processing.hdr.exposures import parse_seconds_list

    try:
        return parse_seconds_list(text, where=None)  # argparse names the option
    except InputError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _gain_list(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"gains are comma-separated numbers, got {text!r}") from None


EXPOSURE_OPTIONS = "--exposure-s, --exposures-file or --exposure-us"


def _bracket(args, paths: list[Path]):
    """The exposures from the one source given (the EXIF when none is), checked against the images."""
    from processing.hdr import exposures

    if args.exposure_us is not None:
        bad = [v for v in args.exposure_us if v <= 0]
        if bad:
            raise InputError(f"exposures must be positive integer microseconds, got {bad[0]}")
        br, option = exposures.given_bracket(exposures.from_microseconds(args.exposure_us), "--exposure-us"), "--exposure-us"
    elif args.exposure_s is not None:
        br, option = exposures.given_bracket(args.exposure_s, "--exposure-s"), "--exposure-s"
    elif args.exposures_file is not None:
        f = input_file(args.exposures_file, "--exposures-file")
        br, option = exposures.given_bracket(exposures.read_exposures_file(f), f"--exposures-file {f}"), "--exposures-file"
    else:
        br, option = _exif_bracket(args, paths), "the images' EXIF"
    exposures.check_count(br, len(paths), option)
    return br


def _exif_bracket(args, paths: list[Path]):
    from processing.formats.exif import read_exposure_exif
    from processing.hdr import exposures

    records = [read_exposure_exif(p) for p in paths]
    if not args.exposure_from_exif and any(r.exposure_s is None for r in records):
        raise InputError(f"no exposure times: give {EXPOSURE_OPTIONS}, one per image "
                         f"({sum(r.exposure_s is None for r in records)} of {len(paths)} images have no EXIF ExposureTime)")
    br = exposures.exif_bracket(records, [str(p) for p in paths],
                                allow_aperture=args.allow_varying or args.allow_varying_aperture,
                                allow_iso=args.allow_varying or args.allow_varying_iso)
    if br.gains is not None and args.gains is not None:
        raise InputError("--gains and the images' EXIF ISO both give the gains: drop --gains, or give the exposures "
                         f"with {EXPOSURE_OPTIONS}")
    return br


def _check_inputs(args) -> list[Path]:
    """Images, exposures, gains and the response file, checked before any image is decoded."""
    from processing.formats.image_files import JPEG_REFUSAL, is_jpeg

    paths = [input_file(p, "image") for p in args.images]
    jpegs = [p for p in paths if is_jpeg(p)]
    if jpegs and not args.allow_jpeg:
        raise InputError(f"{jpegs[0]}: {len(jpegs)} of {len(paths)} frames are JPEG, refused: {JPEG_REFUSAL}")
    args.bracket = _bracket(args, paths)
    if args.gains is not None:
        if len(args.gains) != len(paths):
            raise InputError(f"{len(paths)} images but {len(args.gains)} gains in --gains")
        bad = [v for v in args.gains if not (math.isfinite(v) and 0 < v <= MAX_GAIN)]
        if bad:
            raise InputError(f"gains must be multipliers in (0, {MAX_GAIN:g}], got {bad[0]:g}")
    if args.bracket.gains is not None:
        bad = [v for v in args.bracket.gains if v > MAX_GAIN]
        if bad:
            raise InputError(f"the EXIF ISO gives a gain of {bad[0]:g}, over the {MAX_GAIN:g} a sensor may have")
    if getattr(args, "response", None):
        input_file(args.response, "response")
    _check_raw(args, paths)
    return paths


def _check_raw(args, paths: list[Path]) -> None:
    """A bracket is all RAW or none; RAW is linear (no response to calibrate or apply) and not aligned."""
    from processing.formats.raw_frames import is_raw_name

    raws = [p for p in paths if is_raw_name(p)]
    args.raw = bool(raws)
    if not raws:
        raw_only = [o for o, on in (("--full-well-e", getattr(args, "full_well_e", None) is not None),
                                    ("--read-noise-e", getattr(args, "read_noise_e", None) is not None),
                                    ("--space", getattr(args, "space", "rec709") != "rec709"),
                                    ("--demosaic", getattr(args, "demosaic", "bilinear") != "bilinear")) if on]
        if raw_only:
            raise InputError(f"{raw_only[0]} is for RAW frames; these are PNG/TIFF (use --response for their camera)")
        return
    if len(raws) != len(paths):
        raise InputError(f"{raws[0]}: {len(raws)} of {len(paths)} frames are RAW: a bracket is all RAW or all "
                         "PNG/TIFF, not mixed")
    if args.hdr_command == "calibrate":
        raise InputError(f"{raws[0]}: RAW frames are linear: there is no response to calibrate (merge them with "
                         "`lightrig hdr merge`)")
    if getattr(args, "response", None):
        raise InputError("--response: RAW frames are linear, a response does not apply to them")
    if getattr(args, "align", False):
        raise InputError("--align: RAW brackets are not aligned (shoot them on a tripod)")


def _load(args) -> tuple[list[np.ndarray], np.ndarray, np.ndarray | None, list[str]]:
    from processing.formats.image_files import JPEG_WARNING, is_jpeg, read_ldr_image

    paths = [Path(p) for p in args.images]
    br = args.bracket
    gain_list = br.gains if br.gains is not None else args.gains
    gains = None if gain_list is None else np.asarray(gain_list, dtype=np.float64)
    # exact seconds to float64 only here, at the merge's door: float(Fraction) is correctly rounded
    t = np.asarray(br.seconds, dtype=np.float64)
    images = [read_ldr_image(p) for p in paths]
    warnings: list[str] = []
    jpegs = [p.name for p in paths if is_jpeg(p)]
    if jpegs:
        warnings.append(f"{len(jpegs)} of {len(paths)} frames are {JPEG_WARNING}")
    if getattr(args, "align", False):
        from processing.hdr.align import align_bracket

        images, shifts = align_bracket(images, t)
        if any(s != (0, 0) for s in shifts):
            warnings.append(f"aligned with shifts (dx, dy) {shifts}")
    return images, t, gains, warnings


def _us_record(br) -> list:
    """Effective exposures in microseconds, as integers where they are whole (as takes record them)."""
    return [int(v) if float(v).is_integer() else v for v in br.microseconds]


def _refuse_existing(paths: list[Path], inputs: list[str], overwrite: bool) -> None:
    for p in paths:
        output_file(p, overwrite, inputs=tuple(inputs), make_parents=False)


def _refuse_contradicting(factors, br, what: str) -> None:
    """As ``lightrig process`` does for a take: two or more frames whose brightness contradicts their
    exposure mean the exposure list itself is wrong (reversed, shifted, in the wrong unit)."""
    from processing.hdr.checks import check_consistency

    where = {"--exposure-us": "--exposure-us (the same order as the images, in microseconds)",
             "--exposure-s": "--exposure-s (the same order as the images, in seconds)",
             "exif": "the images' EXIF (a camera's recorded times are nominal), or give the exposures"}.get(
        br.source, f"{br.source} (the same order as the images, in seconds)")
    check_consistency(factors, br.microseconds, what, where=where, frames="the images")


# The calibration's residual: scatter of the fit, natural-log units of exposure (0.1 is about 10%).
GOOD_RESIDUAL, POOR_RESIDUAL = 0.3, 0.5


def _residual_advice(rms: list[float]) -> str | None:
    """What to do about a calibration whose residuals are past ``POOR_RESIDUAL`` (None when fine)."""
    if max(rms) <= POOR_RESIDUAL:
        return None
    return (f"the residuals are high (above {POOR_RESIDUAL}): the frames disagree with each other more than noise "
            "explains. Usual causes: motion between frames (shoot on a tripod, or pass --align), exposure times "
            "that are not what the camera did (auto exposure left on, nominal shutter speeds of a film or "
            "mechanical shutter), or frames more than 2 stops apart; check --exposure-us and re-shoot if needed")


def _say_warnings(warnings: list[str]) -> None:
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)


def cmd_calibrate(args) -> int:
    from processing.formats import jsonio
    from processing.hdr import debevec1997, response

    out = Path(args.out)
    _check_inputs(args)
    _refuse_existing([out], args.images, args.overwrite)
    t0 = time.perf_counter()
    images, t, g, notes = _load(args)
    extra = {} if args.samples is None else {"samples": args.samples}
    spec = debevec1997.calibrate(images, t, g, **extra, smoothness=args.smoothness,
                                 seed=args.seed, on_mismatch=args.on_mismatch)
    _refuse_contradicting(spec.get("exposure_factors"), args.bracket, "hdr calibrate")
    spec["exposures"] = args.bracket.record()
    spec["warnings"] = notes + spec["warnings"]
    spec["images"] = [Path(p).name for p in args.images]
    if args.camera:
        spec["camera"] = args.camera
    inv = response.inverse_table(spec, spec["bits"])
    jsonio.write_json(out, spec)
    _say_warnings(spec["warnings"])
    print(f"wrote {out}: {spec['bits']}-bit response from {len(spec['frames_used'])} of {len(images)} frames, "
          f"monotonic {response.is_monotonic(inv, strict=True)}, residual RMS "
          f"{', '.join(f'{v:.3f}' for v in spec['residual_rms'])} (natural log; a still, well-exposed bracket gives "
          f"under {GOOD_RESIDUAL}), {time.perf_counter() - t0:.2f} s")
    advice = _residual_advice(spec["residual_rms"])
    if advice:
        print(f"warning: {advice}", file=sys.stderr)
    return 0


def cmd_merge(args) -> int:
    from processing.hdr import debevec1997, merge, response

    out = Path(args.out)
    if out.suffix.lower() != ".exr":
        raise InputError(f"--out {out}: the merged image is written as OpenEXR; use a .exr name")
    mask_path = out.with_name(out.stem + ".clipped.png")
    meta_path = out.with_name(out.stem + ".json")
    _check_inputs(args)
    _refuse_existing([out, mask_path, meta_path], args.images, args.overwrite)
    t0 = time.perf_counter()
    if args.raw:
        return _merge_raw(args, out, mask_path, meta_path, t0)
    images, t, g, notes = _load(args)
    bits = 8 if images[0].dtype == np.uint8 else 16
    if args.response:
        spec = response.load_response_file(args.response)
        source = {"source": "file", "path": str(args.response)}
    else:
        spec = debevec1997.calibrate(images, t, g, on_mismatch=args.on_mismatch)
        notes += spec["warnings"]
        source = {"source": "calibrated from these images", "method": spec["method"],
                  "frames_used": spec["frames_used"]}
    inv = response.inverse_table(spec, bits)
    m = merge.merge(images, t, g, inv, args.radiance_per_unit, on_mismatch=args.on_mismatch)
    _refuse_contradicting(m.meta.get("exposure_factors"), args.bracket, "hdr merge")
    warnings = notes + m.warnings
    meta = {"images": [Path(p).name for p in args.images], "exposures_us": _us_record(args.bracket),
            "exposures": args.bracket.record(),
            "gains": None if g is None else g.tolist(), "response": source,
            "radiance_per_unit": args.radiance_per_unit, "mask": mask_path.name,
            "mask_values": {"255": "no unclipped sample: the value is a lower bound", "128": "black in every frame"},
            "warnings": warnings, **m.meta}
    _write_merged(m, meta, out, mask_path, meta_path)
    _say_warnings(warnings)
    h, w = m.radiance.shape[:2]
    print(f"wrote {out} ({w}x{h}), {mask_path.name}, {meta_path.name}: {len(m.meta['frames_used'])} frames, "
          f"{int(m.clipped.sum())} clipped and {int(m.black.sum())} black pixels, "
          f"radiance {float(m.radiance.min()):.4g} .. {float(m.radiance.max()):.4g}, {time.perf_counter() - t0:.2f} s")
    return 0


def _write_merged(m, meta: dict, out: Path, mask_path: Path, meta_path: Path) -> None:
    """The JSON, the mask, then the EXR (last: its presence means the set is complete)."""
    from processing.formats import image_files, jsonio

    mask = np.where(m.clipped, 255, np.where(m.black, 128, 0)).astype(np.uint8)
    jsonio.write_json(meta_path, meta)
    image_files.write_png(mask_path, np.repeat(mask[..., None], 3, axis=2))
    image_files.write_exr(out, m.radiance)


def _merge_raw(args, out: Path, mask_path: Path, meta_path: Path, t0: float) -> int:
    """RAW frames: merged in the mosaic domain (``processing.hdr.raw.merge_raw``), no response."""
    from processing.hdr.raw import NoiseModel, merge_raw

    br = args.bracket
    gains = br.gains if br.gains is not None else args.gains
    d = NoiseModel()
    full_well = args.full_well_e or 1.0 / d.shot
    read_e = args.read_noise_e if args.read_noise_e is not None else math.sqrt(d.read) * full_well
    noise = NoiseModel(1.0 / full_well, (read_e / full_well) ** 2)  # full-scale units at gain 1
    m = merge_raw(args.images, br.seconds, gains, noise=noise, space=args.space, demosaic=args.demosaic,
                  on_mismatch=args.on_mismatch)
    _refuse_contradicting(m.meta.get("exposure_factors"), br, "hdr merge")
    if args.radiance_per_unit != 1.0:
        m.radiance *= np.float32(args.radiance_per_unit)
        if not np.isfinite(m.radiance).all():
            raise InputError("merge produced non-finite radiance (--radiance-per-unit out of range)")
    meta = {"images": [Path(p).name for p in args.images], "exposures_us": _us_record(br), "exposures": br.record(),
            "gains": None if gains is None else [float(v) for v in gains], "response": {"source": "RAW (linear)"},
            "radiance_per_unit": args.radiance_per_unit, "mask": mask_path.name,
            "mask_values": {"255": "a photosite clipped in every frame: the value is a lower bound",
                            "128": "black (no positive estimate)"}, **m.meta, "warnings": list(m.warnings)}
    _write_merged(m, meta, out, mask_path, meta_path)
    _say_warnings(m.warnings)
    h, w = m.radiance.shape[:2]
    print(f"wrote {out} ({w}x{h}, {m.meta['space']}), {mask_path.name}, {meta_path.name}: {len(args.images)} RAW frames "
          f"merged in the {m.meta['domain'].split(' ')[0]} domain, {int(m.clipped.sum())} clipped and "
          f"{int(m.black.sum())} black pixels, radiance {float(m.radiance.min()):.4g} .. {float(m.radiance.max()):.4g}, "
          f"{time.perf_counter() - t0:.2f} s")
    return 0


def add_parser(subparsers, sim_subparsers=None) -> None:
    from processing.hdr.exposure_screen import MISMATCH_ACTIONS

    p = subparsers.add_parser("hdr", help="calibrate a camera response and merge exposure brackets")
    ss = p.add_subparsers(dest="hdr_command", required=True, metavar="SUBCOMMAND")

    def common(q, out_help):
        q.add_argument("images", nargs="+", help="8- or 16-bit PNG or TIFF frames of one bracket (JPEG: --allow-jpeg), "
                                                 "or RAW frames (DNG, CR2, CR3, NEF, ARW; merge only)")
        src = q.add_mutually_exclusive_group()
        src.add_argument("--exposure-s", type=_seconds_list, metavar="LIST",
                         help="comma-separated exposure of each image in seconds, decimals or fractions "
                              "(1/1024,1/256,0.5), kept exact")
        src.add_argument("--exposures-file", metavar="FILE",
                         help="exposure of each image in seconds, one per line (as shutter_times.txt)")
        src.add_argument("--exposure-us", type=_exposure_list, metavar="LIST",
                         help="comma-separated exposure of each image, integer microseconds")
        src.add_argument("--exposure-from-exif", action="store_true",
                         help="read ExposureTime, FNumber and ISO from the images' EXIF (the default when "
                              "no exposure option is given)")
        q.add_argument("--allow-varying-aperture", action="store_true",
                       help="EXIF: accept a bracket whose f-number changes (exposure scaled by (N_ref/N)^2)")
        q.add_argument("--allow-varying-iso", action="store_true",
                       help="EXIF: accept a bracket whose ISO changes (used as the gain ISO/ISO_lowest)")
        q.add_argument("--allow-varying", action="store_true", help="both of the above")
        q.add_argument("--gains", type=_gain_list, metavar="LIST",
                       help=f"comma-separated analogue gain multipliers, each in (0, {MAX_GAIN:g}] (default 1)")
        q.add_argument("--out", required=True, help=out_help)
        q.add_argument("--allow-jpeg", action="store_true",
                       help="merge JPEG frames anyway (lossy: colour balance off by up to 2x, docs/hdr.md)")
        q.add_argument("--align", action="store_true", help="align a handheld bracket first (median threshold bitmaps)")
        q.add_argument("--on-mismatch", choices=MISMATCH_ACTIONS, default="exclude",
                       help="a frame whose brightness contradicts its exposure: leave out (default), warn, or fail")
        q.add_argument("--overwrite", action="store_true", help="replace existing outputs")

    q = ss.add_parser("calibrate", help="recover the response curve (JSON) from a bracket")
    common(q, "response JSON to write (read by hdr merge --response and by takes' manifests)")
    q.add_argument("--camera", help="camera name recorded in the JSON")
    q.add_argument("--samples", type=int_in(50, 100_000), default=None,
                   help="pixels sampled per channel, 50..100000 (default: the calibration's own, 2000)")
    q.add_argument("--smoothness", type=float_in(0.0, 1e6), default=1.0,
                   help="curve smoothness weight, 0..1e6 (default 1)")
    q.add_argument("--seed", type=int_in(0, 2**32 - 1), default=0, help="pixel sampling order, 0..2^32-1 (default 0)")
    q.set_defaults(func=cmd_calibrate)

    q = ss.add_parser("merge", help="merge a bracket to scene-linear radiance (OpenEXR)")
    common(q, "merged radiance to write (.exr), with <stem>.clipped.png and <stem>.json beside it")
    q.add_argument("--response", help="response JSON (from `lightrig hdr calibrate`); default: calibrate from the images")
    q.add_argument("--radiance-per-unit", type=float_in(0.0, 1e30, lo_open=True), default=1.0,
                   help="absolute calibration: radiance of linear value 1 at 1 s, gain 1, in (0, 1e30] (default 1)")
    q.add_argument("--space", choices=["rec709", "acescg"], default="rec709",
                   help="RAW frames: the merged radiance's primaries, linear Rec.709 (default) or ACEScg")
    q.add_argument("--full-well-e", type=float_in(1.0, 1e7), default=None, metavar="E",
                   help="RAW frames: the sensor's full well at base ISO in electrons, 1..1e7 (default 20000), "
                        "for the noise-optimal weights")
    q.add_argument("--read-noise-e", type=float_in(0.0, 1e5), default=None, metavar="E",
                   help="RAW frames: read noise at base ISO in electrons, 0..1e5 (default 4)")
    q.add_argument("--demosaic", choices=["bilinear", "mhc"], default="bilinear",
                   help="RAW frames: demosaic of the merged mosaic, bilinear (least noise, default) or "
                        "Malvar-He-Cutler (sharper)")
    q.set_defaults(func=cmd_merge)
