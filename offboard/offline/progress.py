"""Progress bars and live status lines, both drawn by rich (one library for every console display).

- ``Progress(label, total)``: a bar on stderr. On a terminal rich redraws it in place; otherwise
  (logs, CI) one line is printed at every quarter, so a log stays short.
- ``StatusLine()``: a block of lines redrawn in place (rich ``Live``) on a terminal, one compact
  line per update otherwise; ``message()`` prints above the block without disturbing it.

Both are cheap to call often: rich refreshes at a fixed rate from its own thread, and ``update``
only records the new value.
"""

from __future__ import annotations

import sys
import time

from rich.console import Console, Group
from rich.live import Live
from rich.progress import BarColumn, MofNCompleteColumn, TaskProgressColumn, TextColumn, TimeElapsedColumn
from rich.progress import Progress as _RichProgress
from rich.text import Text


def _console(stream) -> Console:
    return Console(file=stream if stream is not None else sys.stderr, highlight=False, soft_wrap=False)


class Progress:
    """``update(done)`` of ``total`` (``total`` may be reassigned while running), ``close()``
    returns the elapsed seconds. ``counts=True`` shows "done/total" (runs) instead of a percentage."""

    def __init__(self, label: str, total: int, stream=None, enabled: bool = True, counts: bool = False):
        self.label, self._total = label, max(int(total), 1)
        self.enabled = enabled
        self.console = _console(stream)
        self.tty = self.console.is_terminal
        self.start = time.perf_counter()
        self._done = 0
        self._next_quarter = 0.25
        self._bar: _RichProgress | None = None
        if enabled and self.tty:
            amount = MofNCompleteColumn() if counts else TaskProgressColumn()
            self._bar = _RichProgress(TextColumn("{task.description:<40}", markup=False), BarColumn(bar_width=30), amount,
                                      TimeElapsedColumn(), console=self.console, refresh_per_second=8)
            self._task = self._bar.add_task(label, total=self._total)
            self._bar.start()

    @property
    def total(self) -> int:
        return self._total

    @total.setter
    def total(self, value: int) -> None:
        value = max(int(value), 1)
        if value != self._total and self._bar is not None:
            self._bar.update(self._task, total=value)
        self._total = value

    def update(self, done: int) -> None:
        if not self.enabled:
            return
        self._done = done
        if self._bar is not None:
            self._bar.update(self._task, completed=min(done, self._total))
            return
        frac = min(done / self._total, 1.0)
        if frac >= self._next_quarter:
            while frac >= self._next_quarter:
                self._next_quarter += 0.25
            self.console.print(f"{self.label}: {100 * frac:.0f}% ({time.perf_counter() - self.start:.1f}s)",
                               markup=False)

    def advance(self, amount: int = 1) -> None:
        self.update(self._done + amount)

    def close(self) -> float:
        elapsed = time.perf_counter() - self.start
        if self.enabled:
            self.update(self._total)
            if self._bar is not None:
                self._bar.stop()
                self._bar = None
        return elapsed

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class StatusLine:
    """A live status block: ``show(lines, plain)`` redraws ``lines`` (a list of strings) in place
    on a terminal; elsewhere it prints ``plain`` (default: the lines joined by two spaces) as one
    line. ``message(text)`` prints a line above the block. Use as a context manager or ``close()``."""

    def __init__(self, stream=None, enabled: bool = True, refresh_per_second: float = 4.0):
        self.enabled = enabled
        self.console = _console(stream if stream is not None else sys.stdout)
        self.tty = self.console.is_terminal
        self._live: Live | None = None
        self._refresh = refresh_per_second

    def show(self, lines: list[str] | str, plain: str | None = None) -> None:
        if not self.enabled:
            return
        lines = [lines] if isinstance(lines, str) else list(lines)
        if not self.tty:
            self.console.print(plain if plain is not None else "  ".join(lines), markup=False)
            return
        block = Group(*(Text(ln, no_wrap=True, overflow="ellipsis") for ln in lines))
        if self._live is None:
            self._live = Live(block, console=self.console, refresh_per_second=self._refresh, transient=False)
            self._live.start()
        else:
            self._live.update(block)

    def message(self, text: str) -> None:
        """A line that stays (printed above the live block on a terminal)."""
        if self.enabled:
            self.console.print(text, markup=False)

    def close(self) -> None:
        if self._live is not None:
            self._live.stop()
            self._live = None

    def __enter__(self) -> "StatusLine":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
