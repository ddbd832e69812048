"""Accuracy gate records: the figures a bench script measured, the thresholds they are held
to, and the file they were measured on; whether a gate passed is computed from the two, never
typed.

A figure is relative to its reference (``+0.009`` is 0.9 % worse than the teacher's, or than
fp32's). A threshold is either an upper bound on the figure (``0.02``: within +2 %) or a
``(low, high)`` pair (``(-0.01, 0.01)``: within +-1 %). Every threshold needs its figure: one
not measured, or not finite, fails the gate; figures without a threshold are recorded only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Gate:
    """One gate record (see the module docstring). ``sha256``: the file the figures were
    measured on; ``weights``: its name under ``vo/checkpoints``; ``measured_with``: how (the
    bench command, the backend and precision)."""

    figures: Mapping[str, float]
    thresholds: Mapping[str, float | tuple[float, float]]
    sha256: str | None = None
    weights: str | None = None
    measured_with: str = ""

    def failing(self) -> list[str]:
        """The gated figures outside their thresholds (or not measured), as
        ``name figure (gate bound)``."""
        out = []
        for name, bound in self.thresholds.items():
            value = self.figures.get(name)
            if value is None or not math.isfinite(value):
                out.append(f"{name} not measured")
                continue
            low, high = bound if isinstance(bound, tuple) else (-math.inf, bound)
            if not low <= value <= high:
                out.append(f"{name} {value:+.1%} (gate {_bound_text(bound)})")
        return out

    @property
    def passed(self) -> bool:
        """Every threshold met by its figure (a gate without thresholds gates nothing and does
        not pass)."""
        return bool(self.thresholds) and not self.failing()

    def describe(self) -> str:
        """The figures, as ``name +x.x%`` joined by commas ("not measured" when none)."""
        return ", ".join(f"{k} {v:+.1%}" for k, v in self.figures.items()) or "not measured"

    def thresholds_text(self) -> str:
        """The thresholds, as ``name within +x%`` / ``within +-x%`` joined by commas."""
        return ", ".join(f"{name} within {_bound_text(bound)}"
                         for name, bound in self.thresholds.items())

    def matches(self, path: Path) -> bool:
        """Whether ``path`` is the very file the gate was measured on (its SHA-256)."""
        from rundir.outputs import sha256_file

        return self.sha256 is not None and Path(path).is_file() and \
            sha256_file(path) == self.sha256


def _bound_text(bound: float | tuple[float, float]) -> str:
    """``+3%`` for an upper bound, ``+-1%`` for a symmetric pair, ``-1%..+2%`` otherwise."""
    if not isinstance(bound, tuple):
        return f"{bound:+.0%}"
    lo, hi = bound
    return f"+-{hi:.0%}" if math.isclose(-lo, hi) else f"{lo:+.0%}..{hi:+.0%}"
