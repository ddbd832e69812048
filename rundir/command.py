"""A command line's one error line: ``main()``'s body run, its expected errors turned into
``PROG: error: ...`` on stderr and exit 2 (torch-free, shared by vo-run, vo-depth and vo-eval).
"""

from __future__ import annotations

import sys
from collections.abc import Callable

from rundir.errors import os_error_text


def run_command(prog: str, body: Callable[[], int], errors: tuple[type[BaseException], ...],
                interrupted: str | None = None) -> int:
    """``body()``'s exit code; an error of ``errors`` (its text) or an :class:`OSError` (a full or
    read-only disk: :func:`rundir.errors.os_error_text`) is one line ``PROG: error: ...`` and
    exit 2. Ctrl-C: ``PROG: interrupted`` and exit 130 where ``interrupted`` (the line's text)
    is given, else it propagates."""
    try:
        return body()
    except errors as exc:
        text = str(exc)
    except OSError as exc:
        text = os_error_text(exc)
    except KeyboardInterrupt:
        if interrupted is None:
            raise
        print(f"{prog}: {interrupted}", file=sys.stderr)
        return 130
    print(f"{prog}: error: {text}", file=sys.stderr)
    return 2
