"""Exposure times as people have them: ``1/1024``, ``0.5``, a shutter-times file, or the frames' EXIF.

Times are kept as exact ``fractions.Fraction`` seconds from the text to the merge call, which takes
float64 seconds (``Bracket.seconds``): ``float(Fraction)`` is correctly rounded, and a power-of-two
time such as 1/1024 s is exact in binary. Only hardware controls quantise (to whole microseconds or
lines); a bracket typed or read from files keeps what it was given.

A bracket from EXIF carries each frame's f-number and ISO too. A change of either inside a
bracket is refused unless allowed: it is usually a camera left in an automatic mode, not a plan.
When allowed, the aperture enters the effective exposure as ``t * (N_ref / N)^2`` (the light
reaching the sensor goes as the inverse square of the f-number; ``N_ref`` is the bracket's
smallest f-number) and the ISO enters as a gain multiplier ``ISO / ISO_ref`` (``ISO_ref`` the
bracket's lowest ISO).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

from processing.errors import InputError

MAX_EXPOSURES = 64  # frames in one bracket, as a take allows (processing.formats.limits.MAX_FRAMES)
MAX_FILE_BYTES = 64 << 10  # an exposures file is a few dozen short lines
MAX_TEXT = 40  # characters in one exposure value ("1/1024", "0.000976562")
# Shutter times a camera can take: 1/1000000 s to one day. Outside is a typo or the wrong unit.
MIN_SECONDS, MAX_SECONDS = Fraction(1, 10**6), Fraction(86400)


def parse_seconds(text: str, where: str | None = "exposure") -> Fraction:
    """One exposure time in seconds, exactly: a decimal (``0.5``, ``2``, ``1e-3``) or a fraction
    (``1/1024``, ``1/2.5``).

    Raises
    ------
    InputError
        Not a number, not positive and finite, or outside ``MIN_SECONDS`` .. ``MAX_SECONDS``.
    """
    pre = f"{where}: " if where else ""
    s = text.strip()
    if not s or len(s) > MAX_TEXT:
        raise InputError(f"{pre}expected seconds such as 1/1024 or 0.5, got {text!r}")
    parts = s.split("/")
    try:
        if len(parts) > 2:
            raise ValueError(s)
        # Fraction("0.1") is exactly 1/10, unlike Fraction(0.1): the text is what the user meant.
        value = Fraction(parts[0].strip()) / Fraction(parts[1].strip()) if len(parts) == 2 else Fraction(s)
    except (ValueError, ZeroDivisionError):
        raise InputError(f"{pre}expected seconds such as 1/1024 or 0.5, got {text!r}") from None
    if not MIN_SECONDS <= value <= MAX_SECONDS:
        raise InputError(f"{pre}{text.strip()} s is outside {float(MIN_SECONDS):g} .. {float(MAX_SECONDS):g} s "
                         "(exposures are in seconds here; --exposure-us takes microseconds)")
    return value


def parse_seconds_list(text: str, where: str | None = "--exposure-s") -> list[tuple[str, Fraction]]:
    """Comma-separated seconds: ``[(text, seconds), ...]`` in order (``where`` prefixes messages)."""
    pre = f"{where}: " if where else ""
    parts = [p.strip() for p in text.split(",") if p.strip()]
    if not parts:
        raise InputError(f"{pre}empty exposure list")
    if len(parts) > MAX_EXPOSURES:
        raise InputError(f"{pre}{len(parts)} exposures, more than the {MAX_EXPOSURES} a bracket may have")
    return [(p, parse_seconds(p, where)) for p in parts]


def read_exposures_file(path: str | os.PathLike) -> list[tuple[str, Fraction]]:
    """An exposures file: one time in seconds per line (decimal or fraction, as ``parse_seconds``),
    in the order of the images; blank lines and ``#`` comments are skipped. Debevec's Memorial
    ``shutter_times.txt`` (``32``, ``16``, ... ``1/1024``) is one."""
    p = Path(path)
    try:
        size = p.stat().st_size
        if size > MAX_FILE_BYTES:
            raise InputError(f"--exposures-file {p}: {size} bytes, too big for a list of exposure times")
        raw = p.read_bytes()
    except OSError as exc:
        raise InputError(f"--exposures-file {p}: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise InputError(f"--exposures-file {p}: not a text file") from None
    out = []
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if line:
            out.append((line, parse_seconds(line, f"--exposures-file {p} line {n}")))
    if not out:
        raise InputError(f"--exposures-file {p}: no exposure times in it")
    if len(out) > MAX_EXPOSURES:
        raise InputError(f"--exposures-file {p}: {len(out)} exposures, more than the {MAX_EXPOSURES} a bracket may have")
    return out


def from_microseconds(values: list[int]) -> list[tuple[str, Fraction]]:
    """``--exposure-us`` integers as exact seconds."""
    return [(str(v), Fraction(int(v), 10**6)) for v in values]


def seconds_text(t: Fraction) -> str:
    """An exact time as short text: ``"1/1024"``, ``"32"``, ``"1/3"``."""
    return str(t.numerator) if t.denominator == 1 else f"{t.numerator}/{t.denominator}"


@dataclass
class Bracket:
    """A bracket's exposures: what was given and the exact effective values the merge uses.

    ``given``: each frame's exposure as given (text); ``times``: exact seconds as given;
    ``f_numbers``/``isos``: from EXIF (None where unknown); ``effective``: exact seconds after the
    aperture (``t * (N_ref/N)^2``); ``gains``: multipliers (None: all 1); ``source``: where they came from.
    """

    source: str
    given: list[str]
    times: list[Fraction]
    effective: list[Fraction]
    gains: list[float] | None = None
    f_numbers: list[Fraction | None] | None = None
    isos: list[float | None] | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def seconds(self) -> list[float]:
        """Effective exposures as float64 seconds: the merge's input (correctly rounded)."""
        return [float(t) for t in self.effective]

    @property
    def microseconds(self) -> list[float]:
        """Effective exposures in microseconds (for messages and the ``exposures_us`` records)."""
        return [float(t * 10**6) for t in self.effective]

    def record(self) -> dict:
        """The JSON record: as given (text), exact (fractions as text) and float seconds."""
        rec = {"source": self.source, "given": list(self.given),
               "seconds_exact": [seconds_text(t) for t in self.times],
               "seconds": [float(t) for t in self.times]}
        if self.f_numbers is not None:
            rec["f_numbers"] = [None if n is None else float(n) for n in self.f_numbers]
        if self.isos is not None:
            rec["isos"] = list(self.isos)
        if self.effective != self.times:
            rec["effective_seconds_exact"] = [seconds_text(t) for t in self.effective]
            rec["effective_seconds"] = self.seconds
        if self.gains is not None:
            rec["gains"] = list(self.gains)
        return rec


def given_bracket(values: list[tuple[str, Fraction]], source: str, gains: list[float] | None = None) -> Bracket:
    """A bracket from typed or listed times (no aperture, gains as given)."""
    times = [t for _, t in values]
    return Bracket(source=source, given=[s for s, _ in values], times=times, effective=list(times), gains=gains)


def _varies(values) -> bool:
    known = [v for v in values if v is not None]
    return len(set(known)) > 1


def exif_bracket(records: list, names: list[str], allow_aperture: bool = False, allow_iso: bool = False) -> Bracket:
    """A bracket from each frame's EXIF (``processing.formats.exif.ExposureExif``, in image order).

    Every frame must have an exposure time. A bracket whose f-number or ISO changes is refused
    unless ``allow_aperture`` / ``allow_iso``; then the f-number scales the effective exposure by
    ``(N_ref/N)^2`` and the ISO becomes the gain ``ISO/ISO_ref`` (refs: smallest f-number, lowest
    ISO). A frame missing an f-number or ISO that the others vary in cannot be placed and is refused.
    """
    missing = [n for n, r in zip(names, records) if r.exposure_s is None]
    if missing:
        raise InputError(f"{missing[0]}: no EXIF ExposureTime ({len(missing)} of {len(names)} images lack it); "
                         "give the exposures with --exposure-s, --exposures-file or --exposure-us")
    times = [r.exposure_s for r in records]
    f_numbers = [r.f_number for r in records]
    isos = [r.iso for r in records]
    effective = list(times)
    gains = None
    if _varies(f_numbers):
        if not allow_aperture:
            raise InputError(f"the aperture changes within the bracket (f/{_span(f_numbers)}): a bracket is "
                             "normally shot at one aperture; pass --allow-varying-aperture to fold it into the exposure")
        _all_known(f_numbers, names, "FNumber")
        ref = min(f_numbers)
        effective = [t * (ref / n) ** 2 for t, n in zip(times, f_numbers)]
    if _varies(isos):
        if not allow_iso:
            raise InputError(f"the ISO changes within the bracket (ISO {_span(isos)}): pass --allow-varying-iso "
                             "to use it as a gain")
        _all_known(isos, names, "ISO")
        ref = min(isos)
        gains = [float(v) / float(ref) for v in isos]
    given = [seconds_text(t) for t in times]
    return Bracket(source="exif", given=given, times=times, effective=effective, gains=gains,
                   f_numbers=f_numbers, isos=isos)


def _span(values) -> str:
    known = sorted(float(v) for v in values if v is not None)
    return f"{known[0]:g} .. {known[-1]:g}"


def _all_known(values, names, tag: str) -> None:
    missing = [n for n, v in zip(names, values) if v is None]
    if missing:
        raise InputError(f"{missing[0]}: no EXIF {tag}, though it changes between the other images")


def check_count(bracket: Bracket, n_images: int, option: str) -> None:
    """One line when the exposures do not match the images one for one."""
    if len(bracket.times) != n_images:
        raise InputError(f"{n_images} images but {len(bracket.times)} exposures in {option}")
    if not all(math.isfinite(float(t)) and t > 0 for t in bracket.effective):
        raise InputError(f"{option}: exposures must be positive")
