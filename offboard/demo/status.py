"""``offboard demo``'s live status, drawn by ``offboard.offline.progress.StatusLine`` (rich, like
every console display of the project): one line per vehicle redrawn in place on a terminal, one
compact line per second otherwise."""

from __future__ import annotations

import sys

from ..formation import Formation
from ..offline.progress import StatusLine

MODE_SHORT = {"OFFBOARD": "OFFB", "POSCTL": "POSC", "HOLD": "HOLD", "TAKEOFF": "TKOF", "RTL": "RTL",
              "LAND": "LAND"}


class StatusPrinter:
    """~1 Hz progress of a demo flight. ``show`` redraws the block; ``message`` prints a line that
    stays (also when the live status is off: ``--quiet`` silences the status only)."""

    def __init__(self, formation: Formation, stream=None, enabled: bool = True):
        self.f = formation
        self.stream = stream if stream is not None else sys.stdout
        self.enabled = enabled
        self._line = StatusLine(self.stream, enabled=enabled)
        self._line.console.soft_wrap = True  # the compact line of 8+ vehicles is wider than 80 columns: keep it one line
        self.tty = self._line.tty

    def line_per_vehicle(self, t: float, modes, armed, pos, errs) -> list[str]:
        out = [f"t = {t:+6.1f} s  (t < 0: take-off, leaders to their start; t >= 0: formation flight)"]
        for k, a in enumerate(self.f.ids):
            role = "leader  " if self.f.is_leader(a) else "follower"
            e = "" if self.f.is_leader(a) else f"  bearing err {errs[k]:6.3f}"
            out.append(f"  {role} {a:>2}  {modes[k]:<8} {'armed   ' if armed[k] else 'disarmed'} "
                       f"alt {-pos[k, 2]:5.1f} m{e}")
        return out

    def compact(self, t: float, modes, armed, pos, errs) -> str:
        parts = []
        for k, a in enumerate(self.f.ids):
            m = MODE_SHORT.get(modes[k], modes[k][:4])
            e = "" if self.f.is_leader(a) else f" e{errs[k]:.2f}"
            parts.append(f"{a}:{m}{'+' if armed[k] else '-'}{-pos[k, 2]:.0f}m{e}")
        return f"t={t:+5.1f}s " + " ".join(parts)

    def show(self, t: float, modes, armed, pos, errs, rt: float = 1.0) -> None:
        """``rt``: simulator seconds per wall second over the last second (1.0 = real time)."""
        if not self.enabled:
            return
        lines = self.line_per_vehicle(t, modes, armed, pos, errs)
        head, sep, rest = lines[0].partition("  (")  # the speed before the explanation: narrow terminals cut the end
        lines[0] = f"{head}  simulator at {rt:.2f} x real time{sep}{rest}"
        self._line.show(lines, self.compact(t, modes, armed, pos, errs) + f" rt{rt:.2f}")

    def message(self, text: str) -> None:
        if self.enabled:
            self._line.message(text)
        else:
            print(text, file=self.stream, flush=True)

    def close(self) -> None:
        """Stop the live block (the last drawing stays on the terminal)."""
        self._line.close()
