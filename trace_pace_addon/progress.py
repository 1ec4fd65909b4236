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

    `sub(start, end)` gives a child whose 0..1 maps onto start..end of this one, so nested stages
    report into one bar without knowing where they sit.
    """

    def __init__(self, callback: Optional[Callable[[float, str], None]] = None,
                 should_cancel: Optional[Callable[[], bool]] = None,
                 start: float = 0.0, end: float = 1.0):
        self._callback = callback
        self._should_cancel = should_cancel
        self._start = start
        self._end = end

    def report(self, fraction: float, message: str = "") -> None:
        if self._should_cancel is not None and self._should_cancel():
            raise Cancelled(message or "cancelled")
        if self._callback is not None:
            f = min(max(float(fraction), 0.0), 1.0)
            self._callback(self._start + f * (self._end - self._start), message)

    def sub(self, start: float, end: float) -> "Progress":
        span = self._end - self._start
        return Progress(self._callback, self._should_cancel,
                        self._start + start * span, self._start + end * span)


def ensure(progress: Optional[Progress]) -> Progress:
    """A silent Progress when the caller passed none, so jobs can always call report()."""
    return progress if progress is not None else Progress()


class TerminalProgress:
    """A one-line progress bar on stderr (a line per 10% when stderr is not a terminal)."""

    def __init__(self, stream=None):
        self.stream = sys.stderr if stream is None else stream
        self.tty = self.stream.isatty()
        self.last_decile = -1
        self.start = time.monotonic()

    def __call__(self, fraction: float, message: str) -> None:
        elapsed = time.monotonic() - self.start
        if self.tty:
            bar = "#" * int(fraction * 30)
            self.stream.write(f"\r[{bar:<30}] {fraction * 100:5.1f}% {elapsed:6.1f}s {message[:40]:<40}")
            if fraction >= 1.0:
                self.stream.write("\n")
        elif int(fraction * 10) > self.last_decile:
            self.last_decile = int(fraction * 10)
            self.stream.write(f"{fraction * 100:5.1f}% {elapsed:6.1f}s {message}\n")
        self.stream.flush()


def terminal_progress() -> Progress:
    """A Progress that prints to the terminal (TerminalProgress)."""
    return Progress(TerminalProgress())
