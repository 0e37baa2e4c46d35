"""Bookkeeping from raw bearing measurements to the NED unit bearings a controller uses. Pure.

One ``BearingBook`` per observer: ``ingest`` validates, rotates body-frame bearings into NED with
the attitude at the measurement's own timestamp, and keeps the latest bearing per neighbour;
``snapshot`` gives fixed-order arrays in the order of ``neighbour_ids`` as given (the daemon
gives the controller's edge order, so the arrays go to the law as they are) with a validity mask. Every rejected
measurement is counted under one reason code (``DROP_REASONS``; see docs/bearings.md).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from ..core import rotation as att
from ..core.measurement import FRAMES, PROBLEM_CODES, BearingMeasurement
from ..core.rotation import AttitudeHistory

DROP_REASONS = PROBLEM_CODES + ("wrong_observer", "unknown_neighbour", "future", "stale",
                                "no_attitude", "predicted", "out_of_order")


class ArrivedFrame(list):
    """One camera frame's measurements (a list, as every source yields) and ``arrival``: when its
    datagram reached this host (UNIX s; the kernel's receive stamp, SO_TIMESTAMPNS, where the
    source has one). The daemon's latency figure starts there."""

    __slots__ = ("arrival",)

    def __init__(self, measurements, arrival: float) -> None:
        super().__init__(measurements)
        self.arrival = arrival


@dataclass(frozen=True)
class IngestReport:
    accepted: int
    dropped: dict = field(default_factory=dict)  # reason code -> count (only reasons that occurred)
    first_problem: str | None = None  # one-line description of the first drop, for the log


@dataclass(frozen=True)
class BearingSnapshot:
    """Arrays in the book's neighbour order (``neighbour_ids`` as given): ``ids`` (k,), ``g`` (k, 3) NED unit bearings
    (zeros where never received; the last accepted bearing where stale; always finite),
    ``valid`` (k,) bool (received and not older than max_age), ``age`` (k,) s (inf if never),
    ``predicted`` (k,) bool, ``sigma`` (k,) rad per tangent axis."""

    ids: np.ndarray
    g: np.ndarray
    valid: np.ndarray
    age: np.ndarray
    predicted: np.ndarray
    sigma: np.ndarray

    @property
    def n_valid(self) -> int:
        return int(self.valid.sum())


def _plainly_valid(m: BearingMeasurement) -> bool:
    """True only where ``m.check()`` certainly finds nothing (the common, well-formed case, in
    plain floats); False sends the measurement to ``check()``, which names the problem."""
    v, ts, sig = m.vector, m.timestamp, m.sigma
    if (m.frame not in FRAMES or type(v) is not np.ndarray or v.dtype != np.float64 or v.shape != (3,)
            or m.covariance is not None or type(m.predicted) is not bool or m.observer == m.neighbour
            or not isinstance(ts, float) or not ts - ts == 0.0
            or not (sig is None or (isinstance(sig, float) and sig >= 0 and sig - sig == 0.0))):
        return False
    x, y, z = v.tolist()
    return abs(x * x + y * y + z * z - 1.0) < 1.9e-3  # |norm - 1| < 0.95e-3, inside check()'s 1e-3 (NaN: False)


def equivalent_sigma(m: BearingMeasurement, default: float) -> float:
    """Isotropic per-axis sigma (rad) of a measurement: sigma, sqrt(trace(cov)/2), or default."""
    if m.sigma is not None:
        return float(m.sigma)
    if m.covariance is not None:
        return float(np.sqrt(max(np.trace(np.asarray(m.covariance, float)), 0.0) / 2.0))
    return default


class BearingBook:
    """Latest NED bearing per neighbour of ``observer_id``.

    ``max_age_s``: older measurements are dropped on ingest ("stale") and invalid in snapshots;
    ``max_future_s``: timestamps more than this ahead of ``now`` are dropped ("future");
    ``accept_predicted``: tracker predictions are kept (and flagged) unless False;
    ``default_sigma_rad``: sigma reported for measurements that state none.
    """

    def __init__(self, observer_id: int, neighbour_ids, max_age_s: float = 0.5,
                 max_future_s: float = 0.05, *, accept_predicted: bool = True,
                 default_sigma_rad: float = float(np.radians(1.0))):
        self.observer_id = int(observer_id)
        self.ids = np.asarray([int(a) for a in neighbour_ids], dtype=int)
        if len(set(self.ids.tolist())) != self.ids.size:
            raise ValueError(f"vehicle {observer_id}: duplicate neighbour ids {self.ids.tolist()}")
        if self.observer_id in self.ids:
            raise ValueError(f"vehicle {observer_id}: is listed as its own neighbour")
        if not (max_age_s > 0 and max_future_s >= 0):
            raise ValueError(f"vehicle {observer_id}: need max_age_s > 0 and max_future_s >= 0")
        self.max_age_s = float(max_age_s)
        self.max_future_s = float(max_future_s)
        self.accept_predicted = accept_predicted
        self.default_sigma_rad = float(default_sigma_rad)
        self._slot = {a: k for k, a in enumerate(self.ids.tolist())}
        k = self.ids.size
        self._g = np.zeros((k, 3))
        self._t = np.full(k, -np.inf)
        self._pred = np.zeros(k, bool)
        self._sigma = np.full(k, self.default_sigma_rad)
        self.accepted_total = 0
        self.dropped_totals: Counter = Counter()

    def ingest(self, measurements: list[BearingMeasurement], now: float,
               attitude: AttitudeHistory | None = None) -> IngestReport:
        """Validate and store ``measurements`` (any order) at time ``now`` (UNIX s)."""
        dropped: Counter = Counter()
        first: list[str] = []

        def drop(reason: str, m, what: str) -> None:
            dropped[reason] += 1
            if not first:
                first.append(f"vehicle {self.observer_id}: bearing to {getattr(m, 'neighbour', '?')} "
                             f"dropped ({reason}): {what}")

        keep: list[tuple[int, BearingMeasurement]] = []
        for m in measurements:
            if not isinstance(m, BearingMeasurement):
                drop("bad_shape", m, f"not a BearingMeasurement: {type(m).__name__}")
                continue
            # the unit-norm tolerance is BearingMeasurement's, the only one; check() only when the
            # plain-float look is not sure (it names the problem)
            found = None if _plainly_valid(m) else m.check()
            if found is not None:
                drop(found[0], m, found[1])
            elif m.observer != self.observer_id:
                drop("wrong_observer", m, f"measured by vehicle {m.observer}")
            elif m.neighbour not in self._slot:
                drop("unknown_neighbour", m, f"{m.neighbour} is not a neighbour {self.ids.tolist()}")
            elif m.timestamp - now > self.max_future_s:
                drop("future", m, f"timestamp {m.timestamp - now:.3f} s ahead of now")
            elif now - m.timestamp > self.max_age_s:
                drop("stale", m, f"{now - m.timestamp:.3f} s old (max {self.max_age_s})")
            elif m.predicted and not self.accept_predicted:
                drop("predicted", m, "predicted bearings are rejected by configuration")
            else:
                keep.append((self._slot[m.neighbour], m))

        accepted = 0
        if keep:
            # one frame's bearings as one array: one attitude lookup, one rotation, one normalisation
            ts = [float(m.timestamp) for _, m in keep]
            g = np.array([m.vector for _, m in keep], float).reshape(-1, 3)
            ok = np.ones(len(keep), bool)
            body = np.array([m.frame == "frd" for _, m in keep])
            if body.any():
                if attitude is None:
                    ok[body] = False
                else:
                    q, known = attitude.at_many(np.asarray(ts)[body])
                    g[body] = att.rotate(q, g[body])
                    ok[body] = known
            g /= np.linalg.norm(g, axis=1, keepdims=True)  # within check()'s tolerance: make exactly unit
            g, ok = g.tolist(), ok.tolist()
            for r in range(len(keep)):
                if not ok[r]:
                    drop("no_attitude", keep[r][1], f"no attitude at t = {ts[r]:.3f}")
            # in timestamp order so that the newest of the batch wins; ties: the later one wins
            for r in sorted(range(len(keep)), key=ts.__getitem__):
                if not ok[r]:
                    continue
                s, m = keep[r]
                held = float(self._t[s])
                if ts[r] < held:
                    drop("out_of_order", m, f"older than the bearing held ({held - ts[r]:.3f} s)")
                    continue
                self._g[s], self._t[s], self._pred[s] = g[r], ts[r], m.predicted
                self._sigma[s] = equivalent_sigma(m, self.default_sigma_rad)
                accepted += 1
        self.accepted_total += accepted
        self.dropped_totals.update(dropped)
        return IngestReport(accepted, dict(dropped), first[0] if first else None)

    def snapshot(self, now: float) -> BearingSnapshot:
        age = now - self._t  # inf where never received
        valid = np.isfinite(age) & (age <= self.max_age_s) & (age >= -self.max_future_s)
        return BearingSnapshot(self.ids.copy(), self._g.copy(), valid, age, self._pred.copy(),
                               self._sigma.copy())

    def clear(self) -> None:
        """Forget every bearing (e.g. after a camera restart); totals are kept."""
        self._g[:] = 0.0
        self._t[:] = -np.inf
        self._pred[:] = False
