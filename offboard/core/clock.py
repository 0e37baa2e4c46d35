"""A clock in UNIX seconds that never steps, and the conversion of system-clock stamps onto it.

The system clock (``time.time()``, CLOCK_REALTIME) is set in steps, forward or back and by any
amount, when NTP, chrony, GPS or a VM host corrects it; on a companion computer that typically
happens minutes after boot, mid-flight. Ages (link loss), deadlines, mission time and the order
of stamps must not jump with it. ``now()`` is the system time at import plus the monotonic time
since, so it reads like UNIX time and advances with CLOCK_MONOTONIC, which is never stepped.

Stamps other parts of the host take on the system clock are brought onto ``now()``'s:
``from_system(t)`` for a stamp taken by another process (a camera's exposure stamp), and
``from_kernel(t)`` for the kernel's SO_TIMESTAMPNS receive stamps. ``system_step()`` is how far
the system clock has been set since import (0 until it is stepped; NTP's slewing moves both
clocks alike). ``system()`` reads the system clock through ``time.time``, so a test that
replaces ``time.time`` steps the clock of everything in its process that reads one.
"""

from __future__ import annotations

import time


def system() -> float:
    """The system clock (``time.time()``), stepped or not."""
    return time.time()


_MONO0 = time.monotonic()
_UNIX0 = time.time()


def now() -> float:
    """UNIX seconds that advance with the monotonic clock and never step."""
    return _UNIX0 + (time.monotonic() - _MONO0)


STEP_RESOLUTION_S = 1e-3  # below: the two clocks' read-out jitter and NTP's slew, not a step


def system_step() -> float:
    """Seconds the system clock has been set (forward > 0) since this module was imported; 0.0
    while that is under ``STEP_RESOLUTION_S`` (so unstepped stamps pass through exactly)."""
    step = system() - now()
    return step if abs(step) >= STEP_RESOLUTION_S else 0.0


def from_system(t: float) -> float:
    """A stamp another process took with the system clock (now), on ``now()``'s clock."""
    return t - system_step()


def from_kernel(t: float) -> float:
    """A kernel receive stamp (CLOCK_REALTIME) on ``now()``'s clock, by its age on that clock."""
    return now() - (time.clock_gettime(time.CLOCK_REALTIME) - t)
