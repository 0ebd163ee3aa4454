"""Progress display for the CLIs: a bar with ETA on a terminal, plain log lines otherwise."""

from __future__ import annotations

import sys
import time
from typing import TextIO

__all__ = ["ProgressPrinter"]


class ProgressPrinter:
    """Callable ``(done, total, message)`` that draws progress on a stream.

    Parameters
    ----------
    label : str
        What is being counted ("capture").
    stream : text stream
        Default ``sys.stderr``.
    log_every_s : float
        Without a terminal, at most one line per this many seconds (and the last one).
    """

    def __init__(self, label: str, *, stream: TextIO | None = None, log_every_s: float = 5.0):
        self.label = label
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.log_every_s = log_every_s
        self._start = time.monotonic()
        self._last_log = -1e9
        self._task = None

    def __call__(self, done: int, total: int, message: str) -> None:
        task = message.split()[0] if message else ""
        if task != self._task:  # a new phase (shots, then scans) restarts the ETA
            if self.tty and self._task is not None:
                self.stream.write("\n")
            self._task, self._start = task, time.monotonic()
        elapsed = time.monotonic() - self._start
        eta = f"{elapsed / done * (total - done):.0f}s" if done else "?"
        if self.tty:
            width = 30
            filled = int(width * done / max(total, 1))
            bar = "#" * filled + "-" * (width - filled)
            self.stream.write(
                f"\r{self.label} [{bar}] {done}/{total} {message:<12} "
                f"{elapsed:5.0f}s elapsed, ETA {eta:>5}"
            )
            if done == total:
                self.stream.write("\n")
            self.stream.flush()
        elif done == total or elapsed - self._last_log >= self.log_every_s:
            self._last_log = elapsed
            self.stream.write(
                f"{self.label}: {done}/{total} {message} ({elapsed:.0f}s, ETA {eta})\n"
            )
            self.stream.flush()
