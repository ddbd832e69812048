"""The one error base of every reader: a file the toolkit reads is missing or malformed.

Each message names the file (and the line). ``vo``'s ``SequenceError``, ``eval``'s
``EvalInputError`` and ``viz``'s ``RunDirError`` are this base or derive from it, so a
command line catches :class:`FormatError` (a :class:`ValueError`) and exits 2.
"""

from __future__ import annotations


class FormatError(ValueError):
    """A run directory, a KITTI text file or a sequence is malformed; the message names it."""


class FormatFileNotFoundError(FormatError, FileNotFoundError):
    """A file or directory that must exist does not."""


class RunDirError(FormatError):
    """A run directory (or a file it refers to) is malformed; the message names the file."""


class RunDirNotFoundError(RunDirError, FormatFileNotFoundError):
    """A run directory, or a file that must be in it, does not exist."""


class SequenceError(FormatError):
    """A sequence on disk is missing or does not have the expected layout."""


def os_error_text(exc: OSError) -> str:
    """A command line's one-line text of a disk error: ``FILE: reason`` (or the reason alone),
    e.g. ``/out/run.json: No space left on device``."""
    return f"{exc.filename + ': ' if exc.filename else ''}{exc.strerror or exc}"
