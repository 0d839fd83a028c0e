"""One progress helper for every long loop (tuning, calibration, sweeps).

On a terminal it rewrites a single line; in a log file (stderr not a TTY) it
prints a short line at most every ``interval`` seconds, plus the last one, so a
log never holds a thousand-character line of carriage returns.
"""

from __future__ import annotations

import shutil
import sys
import time
from typing import TextIO


class Progress:
    """Progress of ``total`` units of work, with a free-form status message.

    Example:
        >>> bar = Progress("sweep", 4, stream=sys.stdout, interval=0.0)  # doctest: +SKIP
        >>> bar.update(2, "120 runs/s")  # doctest: +SKIP
    """

    def __init__(self, label: str, total: int, *, stream: TextIO | None = None, interval: float = 10.0,
                 enabled: bool = True):
        self.label, self.total, self.interval, self.enabled = label, max(int(total), 1), interval, enabled
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self._last_print = -float("inf")
        self._open_line = False

    def _line(self, done: int, message: str) -> str:
        elapsed = time.perf_counter() - self.t0
        width = 20
        filled = min(width, int(width * done / self.total))
        text = f"{self.label} [{'#' * filled}{'.' * (width - filled)}] {done}/{self.total} {elapsed:6.0f} s"
        return f"{text}  {message}" if message else text

    def update(self, done: int, message: str = "") -> None:
        """Report ``done`` units finished; prints according to the stream's kind."""
        if not self.enabled:
            return
        line = self._line(done, message)
        now = time.perf_counter()
        if self.tty:
            cols = shutil.get_terminal_size((120, 20)).columns
            print("\r" + line[: cols - 1].ljust(cols - 1), end="", file=self.stream, flush=True)
            self._open_line = True
        elif done >= self.total or now - self._last_print >= self.interval:
            print(line, file=self.stream, flush=True)
            self._last_print = now

    def close(self, message: str = "") -> None:
        """End the progress line (and print ``message`` on its own line, if any)."""
        if not self.enabled:
            return
        if self._open_line:
            print(file=self.stream, flush=True)
            self._open_line = False
        if message:
            print(message, file=self.stream, flush=True)
