"""A small training progress bar on stderr: step, loss terms, it/s, ETA.

On a terminal the bar redraws one line in place (at most ~10 times a second);
when stderr is not a TTY (logs, CI, torchrun capturing output) it stays quiet
except for one plain line every ``every_s`` seconds and one at the end.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Mapping
from typing import TextIO


def format_duration(seconds: float) -> str:
    """``3725`` → ``'1:02:05'``; ``65`` → ``'1:05'``."""
    if math.isnan(seconds) or math.isinf(seconds):
        return "?"
    seconds = round(max(0.0, seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Progress:
    """Progress of steps ``start+1 .. total``.

    Args:
        total: the last step number.
        start: steps already done (a resumed run starts there).
        stream: where to write (default ``sys.stderr``).
        enabled: False on non-zero ranks: nothing is written.
        every_s: period of the plain lines when the stream is not a TTY.
        width: bar width in characters.
    """

    def __init__(
        self,
        total: int,
        start: int = 0,
        stream: TextIO | None = None,
        enabled: bool = True,
        every_s: float = 30.0,
        width: int = 20,
    ) -> None:
        self.total = int(total)
        self.start = int(start)
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.every_s = every_s
        self.width = width
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._t0 = time.monotonic()
        self._last_draw = -1e9
        self._step = self.start
        self._terms: Mapping[str, float] = {}
        self._dirty = False

    def rate(self) -> float:
        """Steps per second since this bar started."""
        elapsed = time.monotonic() - self._t0
        done = self._step - self.start
        return done / elapsed if elapsed > 0 and done > 0 else 0.0

    def eta(self) -> float:
        r = self.rate()
        return (self.total - self._step) / r if r > 0 else float("inf")

    def line(self) -> str:
        """The current status as one line of text."""
        frac = 0.0 if self.total <= 0 else min(1.0, self._step / self.total)
        filled = round(frac * self.width)
        bar = "#" * filled + "-" * (self.width - filled)
        terms = " ".join(f"{k} {v:.4g}" for k, v in self._terms.items())
        r = self.rate()
        speed = f"{r:.2f} it/s" if r >= 1 or r == 0 else f"{1 / r:.2f} s/it"
        return (
            f"step {self._step}/{self.total} [{bar}] {terms} | {speed} | "
            f"elapsed {format_duration(time.monotonic() - self._t0)} ETA {format_duration(self.eta())}"
        )

    def update(self, step: int, terms: Mapping[str, float] | None = None) -> None:
        """Record that ``step`` is done, with its loss terms (floats)."""
        self._step = int(step)
        if terms is not None:
            self._terms = dict(terms)
        self._dirty = True
        if not self.enabled:
            return
        now = time.monotonic()
        if self.tty:
            if now - self._last_draw >= 0.1 or self._step >= self.total:
                self.stream.write("\r\x1b[K" + self.line())
                self.stream.flush()
                self._last_draw = now
                self._dirty = False
        elif now - self._last_draw >= self.every_s:
            self.stream.write(self.line() + "\n")
            self.stream.flush()
            self._last_draw = now
            self._dirty = False

    def write(self, message: str) -> None:
        """Print a message (a warning) without breaking the bar."""
        if not self.enabled:
            return
        if self.tty:
            self.stream.write("\r\x1b[K" + message + "\n" + self.line())
        else:
            self.stream.write(message + "\n")
        self.stream.flush()

    def close(self) -> None:
        """Finish the bar (one final line when anything changed since the last one)."""
        if not self.enabled:
            return
        if self.tty:
            self.stream.write("\r\x1b[K" + self.line() + "\n")
        elif self._dirty:
            self.stream.write(self.line() + "\n")
        self.stream.flush()
        self._dirty = False
