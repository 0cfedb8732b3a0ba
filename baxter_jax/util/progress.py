"""A dependency-free progress line for long runs (optimizations, sensitivity sweeps)."""

from __future__ import annotations

import math
import sys
import time
from typing import IO


def _seconds(s: float) -> str:
    s = max(0.0, s)
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min"


class ProgressBar:
    """One line on stderr: label, done/total, a bar, the caller's fields, elapsed time and ETA.

    On a terminal the line is redrawn in place; elsewhere (a log file, a pipe) a line is written for
    the first update, then at most every `interval_s` seconds, and for the last. The ETA leaves out the
    first step, which carries the compilation.
    """

    def __init__(
        self,
        label: str,
        total: int,
        *,
        unit: str = "",
        stream: IO[str] | None = None,
        width: int = 20,
        interval_s: float = 10.0,
    ) -> None:
        self.label, self.total, self.unit, self.width = label, max(int(total), 1), unit, width
        self.stream = stream if stream is not None else sys.stderr
        self.interval_s = interval_s
        self.done = 0
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._start = time.perf_counter()
        self._first: tuple[float, int] | None = None  # (time, count) of the first update
        self._last = -math.inf
        self._pending: str | None = None
        self._ended = False

    def update(self, done: int | None = None, info: str = "") -> None:
        """Set the count (one more if None) and show `info` after the bar."""
        self.done = self.done + 1 if done is None else int(done)
        now = time.perf_counter()
        if self._first is None:
            self._first = (now, self.done)
        self._pending = self._line(now, info)
        if self._tty or self.done >= self.total or now - self._last >= self.interval_s:
            self._flush(now)

    def close(self) -> None:
        """Show the last state if it was held back, and end the line."""
        if self._pending is not None:
            self._flush(time.perf_counter())
        if self._tty and not self._ended:
            self.stream.write("\n")
            self.stream.flush()
            self._ended = True

    def _line(self, now: float, info: str) -> str:
        filled = min(self.width, (self.width * self.done) // self.total)
        bar = "#" * filled + "-" * (self.width - filled)
        first_time, first_done = self._first or (now, self.done)
        if self.done >= self.total:
            eta = "done"
        elif self.done > first_done:
            eta = f"ETA {_seconds((now - first_time) / (self.done - first_done) * (self.total - self.done))}"
        else:
            eta = "ETA --"
        fields = f" {info}" if info else ""
        return (
            f"{self.label} {self.done}/{self.total}{self.unit} [{bar}]{fields}  "
            f"{_seconds(now - self._start)} elapsed, {eta}"
        )

    def _flush(self, now: float) -> None:
        self.stream.write(("\r" + self._pending) if self._tty else self._pending + "\n")
        if self._tty and self.done >= self.total:
            self.stream.write("\n")
            self._ended = True
        self.stream.flush()
        self._pending = None
        self._last = now
