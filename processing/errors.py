"""Errors that a user can cause (bad files, bad parameters) and that the CLI reports in one line."""
from __future__ import annotations


class LightrigError(Exception):
    """Base class of expected errors: the CLI prints ``error: <message>`` and exits non-zero."""

    exit_code = 2


class InputError(LightrigError):
    """A file or value given by the user is missing, unreadable or invalid."""


class TakeError(InputError):
    """A take directory or its manifest is malformed."""


class DeviceError(LightrigError):
    """A camera could not be opened, configured or read."""

    exit_code = 3


class BracketError(TakeError):
    """A bracket no merge can use (all black, all white, NaN pixels, exposures that contradict the
    frames). ``kind`` names the failure for the daemon's error counts and quarantine."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind
