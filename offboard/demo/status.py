"""``offboard demo``'s live status: one line per vehicle redrawn in place on a terminal, one
compact line per second otherwise."""

from __future__ import annotations

import sys

from ..formation import Formation

MODE_SHORT = {"OFFBOARD": "OFFB", "POSCTL": "POSC", "HOLD": "HOLD", "TAKEOFF": "TKOF", "RTL": "RTL",
              "LAND": "LAND"}


class StatusPrinter:
    """~1 Hz progress. On a terminal: one line per vehicle, redrawn in place. Otherwise: one
    compact line per second (logs and CI stay readable)."""

    def __init__(self, formation: Formation, stream=None, enabled: bool = True):
        self.f = formation
        self.stream = stream if stream is not None else sys.stdout
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._drawn = 0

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
        if self.tty:
            lines = self.line_per_vehicle(t, modes, armed, pos, errs)
            lines[0] += f"  simulator at {rt:.2f} x real time"
            if self._drawn:
                self.stream.write(f"\x1b[{self._drawn}F")
            self.stream.write("".join(f"\x1b[2K{ln}\n" for ln in lines))
            self._drawn = len(lines)
        else:
            self.stream.write(self.compact(t, modes, armed, pos, errs) + f" rt{rt:.2f}\n")
        self.stream.flush()

    def message(self, text: str) -> None:
        self._drawn = 0
        print(text, file=self.stream, flush=True)
