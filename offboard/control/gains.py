"""Controller gains as frozen, validated dataclasses (see docs/algorithm.md for every default).

A bad value raises ``ValueError("<Class>.<field>: <what>, got <value>")``. Protection limits are
``None`` by default: the literal law of the paper. A flying daemon sets them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

OBSERVER_INPUTS = ("applied", "filtered")
OBSERVER_HOLDS = ("predicted", "zoh")


def _check(obj, name: str, *, positive=False, nonneg=False, optional=False, integer=False) -> None:
    val = getattr(obj, name)
    where = f"{type(obj).__name__}.{name}"
    if val is None:
        if optional:
            return
        raise ValueError(f"{where}: required, got None")
    if isinstance(val, bool) or not isinstance(val, (int, float)):
        raise ValueError(f"{where}: must be a number, got {val!r}")
    if integer and int(val) != val:
        raise ValueError(f"{where}: must be an integer, got {val!r}")
    if not math.isfinite(val):
        raise ValueError(f"{where}: must be finite, got {val!r}")
    if positive and not val > 0:
        raise ValueError(f"{where}: must be > 0, got {val!r}")
    if nonneg and not val >= 0:
        raise ValueError(f"{where}: must be >= 0, got {val!r}")


@dataclass(frozen=True)
class BacksteppingGains:
    """NDO + Butterworth + backstepping law (paper eqs. 6, 16, 17, 21), Case 1-3 gains.

    filter_cutoff_hz: Butterworth cut-off; clamped to 0.45 / dt if it reaches Nyquist.
    k_cross: gain of the coupling-cancelling term of eq. 21 (the paper's factor 2).
    """

    k1: float = 90.0
    k2: float = 10.0
    r: float = 100.0
    m1: float = 5.0
    m2: float = 2.0
    m3: float = 2.0
    m4: float = 2.0
    k_cross: float = 2.0
    alphadot_tau: float = 0.02
    filter_order: int = 2
    filter_cutoff_hz: float = 10.0
    observer_input: str = "applied"
    max_speed: float | None = None
    max_accel: float | None = None
    observer_arg_limit: float | None = None
    observer_max_substep: float = 1e-3
    observer_hold: str = "predicted"

    def __post_init__(self) -> None:
        for name in ("k1", "k2", "r", "alphadot_tau", "filter_cutoff_hz", "observer_max_substep"):
            _check(self, name, positive=True)
        for name in ("m1", "m2", "m3", "m4", "k_cross"):
            _check(self, name, nonneg=True)
        _check(self, "filter_order", positive=True, integer=True)
        if self.filter_order > 8:
            raise ValueError(f"BacksteppingGains.filter_order: must be 1..8, got {self.filter_order!r}")
        for name in ("max_speed", "max_accel", "observer_arg_limit"):
            _check(self, name, positive=True, optional=True)
        if self.observer_input not in OBSERVER_INPUTS:
            raise ValueError(f"BacksteppingGains.observer_input: must be one of {OBSERVER_INPUTS}, "
                             f"got {self.observer_input!r}")
        if self.observer_hold not in OBSERVER_HOLDS:
            raise ValueError(f"BacksteppingGains.observer_hold: must be one of {OBSERVER_HOLDS}, "
                             f"got {self.observer_hold!r}")

    @property
    def protected(self) -> bool:
        return any(x is not None for x in (self.max_speed, self.max_accel, self.observer_arg_limit))


@dataclass(frozen=True)
class PDGains:
    """Bearing-only PD law (paper eq. 30), the paper's Case 3 gains."""

    kp: float = 98.7
    kd: float = 87.4
    gdot_tau: float = 0.02
    max_accel: float | None = None

    def __post_init__(self) -> None:
        _check(self, "kp", positive=True)
        _check(self, "kd", nonneg=True)
        _check(self, "gdot_tau", positive=True)
        _check(self, "max_accel", positive=True, optional=True)


@dataclass(frozen=True)
class PlainGains:
    """Plain bearing-only velocity law: v = v0 + k b; kv is the velocity-error gain used in
    acceleration mode. k = 3 was tuned on PX4 SIH (docs/px4-sitl.md)."""

    k: float = 3.0
    kv: float = 2.0
    max_speed: float | None = None
    max_accel: float | None = None

    def __post_init__(self) -> None:
        _check(self, "k", positive=True)
        _check(self, "kv", positive=True)
        _check(self, "max_speed", positive=True, optional=True)
        _check(self, "max_accel", positive=True, optional=True)


PX4_LAW_MODES = ("velocity", "acceleration")


@dataclass(frozen=True)
class PX4LawGains:
    """The PX4 law (offboard/control/px4_law.py). tau_loop: PX4's velocity loop as a first-order
    lag, identified on SIH (docs/simulator.md); k2 = 1 / tau_loop makes the velocity setpoint a
    lead on v_des. ki: bearing-integral gain (integral time k1 / ki s); d_max bounds it (m/s).
    ``mode`` is set from ``control.setpoint`` by the daemon."""

    k1: float = 3.0
    ki: float = 0.6
    integrate_below: float = 0.3
    d_max: float = 0.5
    k2: float = 2.0
    tau_loop: float = 0.5
    vdes_tau: float = 0.3
    kw: float = 0.8
    rate_tau: float = 0.15
    predict_ahead_s: float = 0.0
    use_observer: bool = True
    r: float = 2.0
    m1: float = 1.0
    m2: float = 1.0
    m3: float = 1.0
    m4: float = 1.0
    observer_arg_limit: float | None = 3.0
    observer_max_substep: float = 0.02
    mode: str = "velocity"
    max_speed: float | None = None
    max_accel: float | None = None

    def __post_init__(self) -> None:
        for name in ("k1", "k2", "tau_loop", "vdes_tau", "rate_tau", "r", "d_max", "integrate_below",
                     "observer_max_substep"):
            _check(self, name, positive=True)
        for name in ("ki", "kw", "predict_ahead_s", "m1", "m2", "m3", "m4"):
            _check(self, name, nonneg=True)
        for name in ("max_speed", "max_accel", "observer_arg_limit"):
            _check(self, name, positive=True, optional=True)
        if not isinstance(self.use_observer, bool):
            raise ValueError(f"PX4LawGains.use_observer: must be true or false, got {self.use_observer!r}")
        if self.mode not in PX4_LAW_MODES:
            raise ValueError(f"PX4LawGains.mode: must be one of {PX4_LAW_MODES}, got {self.mode!r}")


@dataclass(frozen=True)
class BearingBasedGains:
    """Zhao-Zelazo bearing-based double-integrator law (needs relative positions)."""

    kp: float = 10.0
    kv: float = 20.0
    max_accel: float | None = None

    def __post_init__(self) -> None:
        _check(self, "kp", positive=True)
        _check(self, "kv", positive=True)
        _check(self, "max_accel", positive=True, optional=True)


def gains_from_dict(cls, values: dict, law: str = ""):
    """Build ``cls(**values)``; an unknown key is a ValueError naming it and the known ones."""
    known = [f.name for f in fields(cls)]
    for key in values:
        if key not in known:
            what = f" for law {law!r}" if law else ""
            raise ValueError(f"{cls.__name__}: unknown gain {key!r}{what} (known: {', '.join(known)})")
    return cls(**values)
