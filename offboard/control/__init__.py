"""Formation control laws: pure numpy, discrete-time objects with explicit state, no I/O.

See docs/algorithm.md. The daemon (one agent per EdgeSet) and the offline simulator (all agents,
many runs along leading batch axes) use the same objects.
"""

from __future__ import annotations

from .backstepping import NDOBacksteppingController, bearing_term
from .bearing_based import BearingBasedReference
from .edges import EdgeSet
from .filters import ButterworthFilter, DirtyDerivative, saturate_norm
from .gains import BacksteppingGains, BearingBasedGains, PDGains, PlainGains, PX4LawGains, gains_from_dict
from .observer import NonlinearDisturbanceObserver, sinh_limited
from .pd import BearingOnlyPD
from .plain import BearingPlain
from .px4_law import PX4NDOController

LAWS = {
    "ndo_backstepping": (NDOBacksteppingController, BacksteppingGains),
    "bearing_pd": (BearingOnlyPD, PDGains),
    "bearing_plain": (BearingPlain, PlainGains),
    "ndo_px4": (PX4NDOController, PX4LawGains),
    # Not bearing-only (needs relative positions and velocities): a reference for the simulator.
    "bearing_based_reference": (BearingBasedReference, BearingBasedGains),
}


def make_controller(law: str, edges: EdgeSet, gains_dict: dict | None = None, batch_shape: tuple = ()):
    """A controller for ``law`` in LAWS; unknown laws or gain names raise a one-line ValueError."""
    if law not in LAWS:
        raise ValueError(f"unknown control law {law!r} (known: {', '.join(LAWS)})")
    cls, gains_cls = LAWS[law]
    return cls(edges, gains_from_dict(gains_cls, dict(gains_dict or {}), law), batch_shape)


__all__ = [
    "LAWS", "make_controller", "EdgeSet", "NDOBacksteppingController", "BearingOnlyPD", "BearingPlain", "PlainGains", "PX4NDOController", "PX4LawGains", "BearingBasedReference",
    "BacksteppingGains", "PDGains", "BearingBasedGains", "gains_from_dict", "bearing_term",
    "ButterworthFilter", "DirtyDerivative", "saturate_norm", "NonlinearDisturbanceObserver", "sinh_limited",
]
