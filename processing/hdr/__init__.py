"""HDR from brackets: the camera response, the merge to scene-linear radiance, and their checks.

- ``response``: response records (table, linear, gamma, sRGB) and their inverse tables;
- ``debevec1997``: the response recovered from a bracket (Debevec & Malik 1997, monotone);
- ``bracket``: a bracket's validation; ``merge``: the maximum-likelihood merge (``Merged``), with
  its compiled, OpenCV and numpy paths (``merge_compiled``, ``merge_opencv``, ``merge_numpy``);
- ``exposure_screen``: frames whose brightness contradicts their stated exposure;
- ``checks``: brackets no merge can use (black, white, inconsistent); ``align``: handheld brackets
  (Ward's median-threshold bitmaps);
- ``raw``, ``raw_mosaic``: RAW brackets (LibRaw), merged per photosite with noise-optimal weights;
  ``exposures``: exposure times as people give them.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from processing._lazy import attach

__getattr__, __dir__, __all__ = attach(__name__, {
    "Merged": "processing.hdr.merge", "Bracket": "processing.hdr.bracket", "check_bracket": "processing.hdr.bracket",
    "calibrate": "processing.hdr.debevec1997", "inverse_table": "processing.hdr.response",
    "load_response_file": "processing.hdr.response", "exposure_factors": "processing.hdr.exposure_screen",
    "align_bracket": "processing.hdr.align",
})

if TYPE_CHECKING:
    from processing.hdr.align import align_bracket
    from processing.hdr.bracket import Bracket, check_bracket
    from processing.hdr.debevec1997 import calibrate
    from processing.hdr.exposure_screen import exposure_factors
    from processing.hdr.merge import Merged
    from processing.hdr.response import inverse_table, load_response_file
