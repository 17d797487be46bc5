"""File formats at the edges: takes, image files, the products directory, the preview.

- ``take``: the take directory and its manifest (docs/take-format.md), read and validated once;
- ``tiff``: uncompressed TIFF frames read or memory-mapped under a read lease;
- ``image_files``: HDR maps (.hdr, .exr) and 8/16-bit images; ``jsonio``: strict JSON;
- ``products``: the products directory (docs/products.md), written whole and read back;
- ``preview``: the operator's contact sheet; ``atomic``: write-then-rename for files and directories;
- ``raw_frames``: RAW frames of takes (checked before decoding, developed to linear 16-bit);
  ``exif``: the exposure tags of JPEG, TIFF, PNG and RAW files; ``limits``, ``members``: what a
  take may hold, and its files opened as they are.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from processing._lazy import attach

__getattr__, __dir__, __all__ = attach(__name__, {
    "Take": "processing.formats.take", "read_take": "processing.formats.take", "write_take": "processing.formats.take",
    "FrameRecord": "processing.formats.take", "read_exr": "processing.formats.image_files",
    "write_exr": "processing.formats.image_files", "read_hdr_image": "processing.formats.image_files",
    "write_json": "processing.formats.jsonio", "write_products": "processing.formats.products",
    "ProductsWriter": "processing.formats.products", "atomic_dir": "processing.formats.atomic",
    "atomic_file": "processing.formats.atomic",
})

if TYPE_CHECKING:
    from processing.formats.atomic import atomic_dir, atomic_file
    from processing.formats.image_files import read_exr, read_hdr_image, write_exr
    from processing.formats.jsonio import write_json
    from processing.formats.products import ProductsWriter, write_products
    from processing.formats.take import FrameRecord, Take, read_take, write_take
