"""Checks of numeric flags and config values, with messages that name the flag (torch-free).

A value out of range is refused (the command exits 2), never clamped or reinterpreted: a
negative ``--grad-clip`` would reverse the gradient, ``--batch 0`` would silently become 1.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from numbers import Real


class FlagError(ValueError):
    """A flag or config value is out of range; the message names it."""


def check_number(name: str, value, *, minimum: float | None = None, maximum: float | None = None,
                 above: float | None = None, integer: bool = False, optional: bool = True):
    """Return ``value`` if it is a finite number in range, else raise :class:`FlagError`.

    ``minimum``/``maximum`` are inclusive bounds, ``above`` an exclusive lower bound;
    ``integer`` also refuses 2.5 (and booleans); ``None`` passes when ``optional``.
    """
    if value is None:
        if optional:
            return None
        raise FlagError(f"{name} is required")
    if isinstance(value, bool) or not isinstance(value, Real):
        raise FlagError(f"{name} must be a number, got {value!r}")
    if integer and int(value) != value:
        raise FlagError(f"{name} must be an integer, got {value!r}")
    if not math.isfinite(value):
        raise FlagError(f"{name} must be a finite number, got {value!r}")
    if above is not None and not value > above:
        raise FlagError(f"{name} must be > {above:g}, got {value!r}")
    if minimum is not None and value < minimum:
        raise FlagError(f"{name} must be >= {minimum:g}, got {value!r}")
    if maximum is not None and value > maximum:
        raise FlagError(f"{name} must be <= {maximum:g}, got {value!r}")
    return int(value) if integer else value


def check_args(values: Mapping[str, object], rules: dict[str, dict]) -> None:
    """Apply :func:`check_number` to each ``values[dest]`` named in ``rules``
    (``{dest: {"minimum": 1, "integer": True}, ...}``); the flag is ``--dest-with-dashes``.
    ``values``: the flags' values by dest (``vars(args)``); dests it does not hold (suppressed
    defaults) are skipped."""
    for dest, rule in rules.items():
        if dest in values:
            check_number("--" + dest.replace("_", "-"), values[dest], **rule)


def glue_dash_values(argv: list[str] | None, flags: tuple[str, ...]) -> list[str]:
    """``--frames -3:8`` -> ``--frames=-3:8``: argparse takes a value that starts with a dash
    for an option and says only "expected one argument"; glued, the value reaches the
    flag's own check, which names what is wrong with it."""
    import sys

    argv = list(sys.argv[1:] if argv is None else argv)
    out: list[str] = []
    i = 0
    while i < len(argv):
        if (argv[i] in flags and i + 1 < len(argv) and argv[i + 1].startswith("-")
                and argv[i + 1][1:2].isdigit()):
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
            continue
        out.append(argv[i])
        i += 1
    return out
