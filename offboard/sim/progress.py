"""A tiny progress bar on stderr (no dependency): redraws in place on a terminal, otherwise prints
a line every 25 %. Throttled so that it costs nothing in a simulation loop."""

from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, label: str, total: int, stream=None, enabled: bool = True):
        self.label, self.total = label, max(int(total), 1)
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.start = time.perf_counter()
        self._next_draw = 0.0
        self._next_quarter = 0.25

    def update(self, done: int) -> None:
        if not self.enabled:
            return
        frac = min(done / self.total, 1.0)
        now = time.perf_counter()
        if self.tty:
            if now >= self._next_draw or done >= self.total:
                self._next_draw = now + 0.1
                bar = "#" * int(30 * frac)
                self.stream.write(f"\r{self.label:<40} [{bar:<30}] {100 * frac:5.1f}% {now - self.start:6.1f}s")
                self.stream.flush()
        elif frac >= self._next_quarter:
            while frac >= self._next_quarter:
                self._next_quarter += 0.25
            self.stream.write(f"{self.label}: {100 * frac:.0f}% ({now - self.start:.1f}s)\n")
            self.stream.flush()

    def close(self) -> float:
        elapsed = time.perf_counter() - self.start
        if self.enabled:
            self.update(self.total)
            if self.tty:
                self.stream.write("\n")
                self.stream.flush()
        return elapsed
