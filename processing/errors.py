"""Errors that a user can cause (bad files, bad parameters) and that the CLI reports in one line.

Each error carries a ``kind``, named where the error is raised (never parsed from its message): the
daemon counts and quarantines bad takes by it, and docs/daemon.md lists them all (``KINDS``).
"""
from __future__ import annotations

# Every kind an error can have, with what it means (docs/daemon.md has the same table).
KINDS: dict[str, str] = {
    "input": "a file or value given is missing, unreadable or invalid",
    "manifest": "the take's manifest is malformed, or a value in it is out of range",
    "version": "the manifest's format or version is not one this lightrig reads",
    "path_escape": "a frame's path leaves the take directory (an absolute path, '..', a symlink out)",
    "missing_frame": "a frame the manifest lists is not there, or the take has no probe frames",
    "unreadable_image": "a frame cannot be decoded, or the frames differ in size, type or bit depth",
    "non_finite": "a frame or map holds NaN or Inf values",
    "all_black": "every frame of the bracket is dark over the probe",
    "all_white": "every frame of the bracket is saturated over the probe",
    "exposures": "the frames' brightness contradicts their stated exposure times",
    "implausible": "a value is finite but physically meaningless (a gain of 1e308, a focal length of 1e-300)",
    "too_large": "the take needs more pixels, frames or memory than the limits allow",
    "incomplete": "the take was still incomplete (files missing or changing) when its wait ran out",
    "bad_products": "the products came out empty or non-finite: nothing was published",
    "not_a_take": "the entry in IN is not a directory (a symlink, a file, a device)",
    "reserved_name": "the take's name is one of the daemon's own names in OUT",
    "output_occupied": "OUT already holds something of that name that the daemon did not make",
    "crashed_daemon": "the daemon died repeatedly while processing the take",
    "crashed_worker": "the batch's workers died repeatedly while processing the take (lightrig batch)",
    "unreadable": "the take's files could not be read (permissions, I/O errors)",
    "device": "a camera could not be opened, configured or read",
    "internal": "a bug: an error no check anticipated (reported with a traceback in the log)",
}


class LightrigError(Exception):
    """Base class of expected errors: the CLI prints ``error: <message>`` and exits non-zero.

    ``kind``: one of ``KINDS``, set by the class or where the error is raised.
    """

    exit_code = 2
    kind = "input"

    def __init__(self, message: str = "", kind: str | None = None):
        super().__init__(message)
        if kind is not None:
            if kind not in KINDS:
                raise ValueError(f"undocumented error kind {kind!r}")
            self.kind = kind

    def prefixed(self, context: str) -> LightrigError:
        """The same error (class and kind) with ``context: `` before its message."""
        return type(self)(f"{context}: {self}", kind=self.kind)


class InputError(LightrigError):
    """A file or value given by the user is missing, unreadable or invalid."""


class TakeError(InputError):
    """A take directory or its manifest is malformed (``kind`` says how)."""

    kind = "manifest"


def take_error(context: str, exc: LightrigError) -> TakeError:
    """``exc`` as a TakeError about ``context`` (a take or capture), keeping its kind; a generic
    input error becomes a manifest error (the take's values are what is wrong)."""
    return TakeError(f"{context}: {exc}", kind=exc.kind if exc.kind != "input" else TakeError.kind)


class DeviceError(LightrigError):
    """A camera could not be opened, configured or read."""

    exit_code = 3
    kind = "device"
