"""One progress/cancel channel for every long job (planning, simulation, baking, data generation), and the
terminal's progress printer that the command line and the evaluators report through."""
from __future__ import annotations

import sys
import time
from typing import Callable, Optional


class Cancelled(Exception):
    """Raised inside a job when its user asked to stop; callers leave their state untouched."""


class Progress:
    """Reports (fraction, message) to a callback and raises Cancelled when `should_cancel()` says so.

    `sub(start, end, prefix)` gives a child whose 0..1 maps onto start..end of this one and whose messages
    start with `prefix` (the stage it is, e.g. "TRACE plan 2, 2.0 s: "), so nested stages report into one
    bar, and say where they are, without knowing where they sit.
    """

    def __init__(self, callback: Optional[Callable[[float, str], None]] = None,
                 should_cancel: Optional[Callable[[], bool]] = None,
                 start: float = 0.0, end: float = 1.0, prefix: str = ""):
        self._callback = callback
        self._should_cancel = should_cancel
        self._start = start
        self._end = end
        self._prefix = prefix

    def report(self, fraction: float, message: str = "") -> None:
        if self._should_cancel is not None and self._should_cancel():
            raise Cancelled(message or "cancelled")
        if self._callback is not None:
            f = min(max(float(fraction), 0.0), 1.0)
            self._callback(self._start + f * (self._end - self._start), self._prefix + message if message else message)

    def sub(self, start: float, end: float, prefix: str = "") -> "Progress":
        span = self._end - self._start
        return Progress(self._callback, self._should_cancel,
                        self._start + start * span, self._start + end * span, self._prefix + prefix)


MIN_ETA_FRACTION, MIN_ETA_SECONDS = 0.02, 1.0  # before both, an estimate of the time left is noise


class Clock:
    """Time left, extrapolated from the time taken for the fraction done so far (`now`: a monotonic clock)."""

    def __init__(self, now: Callable[[], float] = time.monotonic):
        self._now = now
        self.start = now()

    def elapsed(self) -> float:
        return self._now() - self.start

    def remaining(self, fraction: float) -> Optional[float]:
        """Seconds left at `fraction` done; None while too little is done to tell."""
        elapsed = self.elapsed()
        if fraction < MIN_ETA_FRACTION or elapsed < MIN_ETA_SECONDS:
            return None
        return elapsed * (1.0 - min(fraction, 1.0)) / fraction


def format_remaining(seconds: Optional[float]) -> str:
    """"about 40 s left", "about 3 min left"; "" when unknown."""
    if seconds is None:
        return ""
    if seconds < 90:
        return f"about {max(1, round(seconds))} s left"
    return f"about {round(seconds / 60)} min left"


def ensure(progress: Optional[Progress]) -> Progress:
    """A silent Progress when the caller passed none, so jobs can always call report()."""
    return progress if progress is not None else Progress()


class TerminalProgress:
    """A one-line progress bar on stderr (a line per 10% when stderr is not a terminal)."""

    def __init__(self, stream=None):
        self.stream = sys.stderr if stream is None else stream
        self.tty = self.stream.isatty()
        self.last_decile = -1
        self.clock = Clock()

    def __call__(self, fraction: float, message: str) -> None:
        elapsed = self.clock.elapsed()
        left = format_remaining(self.clock.remaining(fraction)) if fraction < 1.0 else ""
        if self.tty:
            bar = "#" * int(fraction * 30)
            self.stream.write(f"\r[{bar:<30}] {fraction * 100:5.1f}% {elapsed:6.1f}s {message[:48]:<48} {left:<18}")
            if fraction >= 1.0:
                self.stream.write("\n")
        elif int(fraction * 10) > self.last_decile:
            self.last_decile = int(fraction * 10)
            self.stream.write(f"{fraction * 100:5.1f}% {elapsed:6.1f}s {message}" + (f" ({left})" if left else "") + "\n")
        self.stream.flush()


def terminal_progress() -> Progress:
    """A Progress that prints to the terminal (TerminalProgress)."""
    return Progress(TerminalProgress())
