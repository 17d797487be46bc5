"""``lightrig export PRODUCTS --format F [--format G ...] --out DIR``: products for other tools.

Formats (docs/interop.md): ``hdr`` (Radiance .hdr maps), ``cube`` (six-face and cross EXR),
``ktx2`` (cube maps with the specular mip chain), ``gltf`` (EXT_lights_image_based,
KHR_lights_punctual, the camera), ``usd`` (DomeLight, DistantLights, camera, shadow catcher), or
``all``. Each goes to ``DIR/<format>/``, published whole.
"""
from __future__ import annotations

import time
from pathlib import Path

from rig.cli.options import products_directory
from rig.cli.progress import Progress


def cmd_export(args) -> int:
    from processing.export.exporter import check_formats, check_out, export_products
    from processing.formats.products import load_products

    names = check_formats(args.format)
    products_directory(args.products)
    check_out(Path(args.out), names, args.overwrite)
    t0 = time.perf_counter()
    products = load_products(args.products)
    with Progress(f"exporting {args.products}", args.verbose) as progress:
        written = export_products(products, args.out, names, overwrite=args.overwrite,
                                  progress=lambda name, s: progress.stage_done(name, s))
    total = sum(len(v) for v in written.values())
    print(f"wrote {total} files in {args.out}/ ({', '.join(written)}), {time.perf_counter() - t0:.2f} s")
    return 0


def add_parser(subparsers, sim_subparsers=None) -> None:
    from processing.export import FORMATS

    p = subparsers.add_parser("export", help="write products as USD, glTF, KTX2, cube maps or .hdr (docs/interop.md)")
    p.add_argument("products", metavar="PRODUCTS", help="products directory (from process, bake or the daemon)")
    p.add_argument("--format", action="append", required=True, choices=[*FORMATS, "all"],
                   help="an export format (repeatable; all for every one)")
    p.add_argument("--out", required=True, help="directory to write DIR/<format>/ into (made if missing)")
    p.add_argument("--overwrite", action="store_true", help="replace earlier exports of the same formats")
    p.set_defaults(func=cmd_export)
