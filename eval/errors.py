"""Exceptions of the evaluation package.

Every error about bad input is a :class:`ValueError` (or
:class:`FileNotFoundError`) subclass whose message names the file and what was
expected, so the command line can print it and exit with status 2.
"""

from __future__ import annotations

from rundir.errors import FormatError, FormatFileNotFoundError

#: Input that cannot be read or scored: wrong shape, NaN, mismatched frames, ... It is the
#: readers' one error base (:class:`rundir.errors.FormatError`), so a malformed run
#: directory or pose file read through :mod:`rundir` is an ``EvalInputError`` too.
EvalInputError = FormatError


class DegenerateAlignmentError(EvalInputError):
    """The chosen alignment is not determined by the data (too few or collinear positions)."""


#: A file or directory the evaluation needs does not exist.
EvalFileNotFoundError = FormatFileNotFoundError
