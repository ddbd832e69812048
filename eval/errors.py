"""Exceptions of the evaluation package.

Every error about bad input is a :class:`ValueError` (or
:class:`FileNotFoundError`) subclass whose message names the file and what was
expected, so the command line can print it and exit with status 2.
"""

from __future__ import annotations


class EvalInputError(ValueError):
    """Input that cannot be scored: wrong shape, NaN, mismatched frames, ..."""


class DegenerateAlignmentError(EvalInputError):
    """The chosen alignment is not determined by the data (too few or collinear positions)."""


class EvalFileNotFoundError(FileNotFoundError):
    """A file or directory the evaluation needs does not exist."""
