"""The bearing path's plain-float fast paths against the numpy code they replaced (kept here
verbatim as the reference): ``AttitudeHistory.at_many`` and ``BearingBook.ingest`` give the same
attitudes, the same accepted/dropped counts and first problem, and the same book contents;
the quick validity look never accepts what ``BearingMeasurement.check`` rejects (hypothesis)."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from offboard.bearings import BearingBook, BearingMeasurement
from offboard.bearings.book import IngestReport, _plainly_valid, equivalent_sigma
from offboard.core import rotation as att
from offboard.core.rotation import IDENTITY, AttitudeHistory, slerp

NOW = 1_765_678_000.0
pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")  # check() on huge vectors


class ReferenceHistory(AttitudeHistory):
    def _ordered(self):  # the samples in time order, as the old ring buffer gave them
        return super()._ordered()

    def at_many(self, ts) -> tuple[np.ndarray, np.ndarray]:
        """Attitudes (k, 4) at times (k,) and a (k,) bool mask of which are known."""
        ts = np.asarray(ts, dtype=float).reshape(-1)
        out = np.tile(IDENTITY, (ts.size, 1))
        if not self._count:
            return out, np.zeros(ts.size, bool)
        t, q = self._ordered()
        ok = np.isfinite(ts) & (ts >= t[0] - self.tolerance_s) & (ts <= t[-1] + self.tolerance_s)
        tc = np.clip(np.where(ok, ts, t[0]), t[0], t[-1])
        hi = np.clip(np.searchsorted(t, tc, side="left"), 0, t.size - 1)
        lo = np.maximum(hi - 1, 0)
        dt = t[hi] - t[lo]
        s = np.where(dt > 0, (tc - t[lo]) / np.where(dt > 0, dt, 1.0), 0.0)
        s = np.where(hi == lo, 0.0, s)
        out[ok] = slerp(q[lo[ok]], q[hi[ok]], s[ok])
        return out, ok


class ReferenceBook(BearingBook):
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
            found = m.check()  # the unit-norm tolerance is BearingMeasurement's, the only one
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

        if keep:
            slots = np.array([s for s, _ in keep], dtype=int)
            g = np.array([np.asarray(m.vector, float) for _, m in keep])
            ts = np.array([m.timestamp for _, m in keep])
            body = np.array([m.frame == "frd" for _, m in keep])
            ok = np.ones(len(keep), bool)
            if body.any():
                if attitude is None:
                    q, known = np.tile(att.IDENTITY, (int(body.sum()), 1)), np.zeros(int(body.sum()), bool)
                else:
                    q, known = attitude.at_many(ts[body])
                g[body] = att.rotate(q, g[body])
                ok[np.flatnonzero(body)[~known]] = False
            g /= np.linalg.norm(g, axis=-1, keepdims=True)  # within check()'s tolerance: make exactly unit
            for r in np.flatnonzero(~ok):
                drop("no_attitude", keep[r][1], f"no attitude at t = {ts[r]:.3f}")
            # in timestamp order so that the newest of the batch wins; ties: the later one wins
            order = [r for r in np.argsort(ts, kind="stable") if ok[r]]
            accepted = 0
            for r in order:
                s, m = slots[r], keep[r][1]
                if ts[r] < self._t[s]:
                    drop("out_of_order", m, f"older than the bearing held ({self._t[s] - ts[r]:.3f} s)")
                    continue
                self._g[s], self._t[s], self._pred[s] = g[r], ts[r], m.predicted
                self._sigma[s] = equivalent_sigma(m, self.default_sigma_rad)
                accepted += 1
        else:
            accepted = 0
        self.accepted_total += accepted
        self.dropped_totals.update(dropped)
        return IngestReport(accepted, dict(dropped), first[0] if first else None)


def history(stamps, yaws, maxlen):
    h, r = AttitudeHistory(maxlen, 0.05), ReferenceHistory(maxlen, 0.05)
    for t, y in zip(stamps, yaws):
        q = att.from_euler(0.1 * y, -0.05, y)
        assert h.add(t, q) == r.add(t, q)
    return h, r


stamps = st.lists(st.sampled_from([0.0, 0.0, 0.02, 0.033, 0.1, 0.5]), min_size=0, max_size=40).map(
    lambda d: list(NOW - 1.0 + np.cumsum(d)))


@settings(max_examples=300, deadline=None)
@given(ts=stamps, yaws=st.lists(st.floats(-3.1, 3.1), min_size=40, max_size=40), maxlen=st.sampled_from([1, 4, 16]),
       query=st.lists(st.one_of(st.floats(NOW - 1.2, NOW + 12), st.just(float("nan")), st.just(float("inf"))),
                      max_size=6))
def test_at_many_equals_the_numpy_lookup(ts, yaws, maxlen, query):
    h, r = history(ts, yaws, maxlen)
    if ts:
        query = query + [ts[0], ts[-1], ts[len(ts) // 2], ts[-1] + 0.05, ts[0] - 0.05]
    q, ok = h.at_many(query)
    q_ref, ok_ref = r.at_many(query)
    assert ok.tolist() == ok_ref.tolist() and q.shape == q_ref.shape == (len(query), 4)
    np.testing.assert_allclose(q, q_ref, atol=1e-12)
    assert h.span == r.span and len(h) == len(r)


unit = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(
    lambda v: np.linalg.norm(v) > 1e-3).map(lambda v: np.array(v) / np.linalg.norm(v))
vector = st.one_of(unit, unit.map(lambda v: v * 1.00099), unit.map(lambda v: v * 1.00101), unit.map(lambda v: v * 0.999),
                   st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=3, max_size=3).map(np.array),
                   st.just(np.zeros(3)), st.just(np.array([1, 0, 0])), st.just(np.ones(4) / 2))
measurement = st.builds(
    BearingMeasurement, observer=st.sampled_from([1, 1, 1, 5]), neighbour=st.sampled_from([1, 2, 3, 4, 9]),
    vector=vector, frame=st.sampled_from(["ned", "frd", "frd", "enu"]),
    timestamp=st.one_of(st.floats(NOW - 0.7, NOW + 0.1), st.just(float("nan")), st.just(int(NOW))),
    sigma=st.one_of(st.none(), st.floats(-0.1, 0.1), st.just(float("nan"))),
    covariance=st.one_of(st.none(), st.just(np.eye(2) * 1e-4)), predicted=st.one_of(st.booleans(), st.just(1)))


@settings(max_examples=400, deadline=None)
@given(m=measurement)
def test_the_quick_look_never_accepts_what_check_rejects(m):
    if _plainly_valid(m):
        assert m.check() is None


@settings(max_examples=300, deadline=None)
@given(frames=st.lists(st.lists(measurement, max_size=6), min_size=1, max_size=4), attitude=st.booleans(),
       predicted_ok=st.booleans())
def test_ingest_equals_the_numpy_ingest(frames, attitude, predicted_ok):
    books = [cls(1, [2, 3, 4], max_age_s=0.5, max_future_s=0.05, accept_predicted=predicted_ok)
             for cls in (BearingBook, ReferenceBook)]
    h, _ = history(list(NOW - 0.6 + 0.033 * np.arange(20)), list(np.linspace(-1, 1, 20)), 64)
    for frame in frames:
        got = [b.ingest(frame, NOW, h if attitude else None) for b in books]
        assert got[0] == got[1]
        for a in ("_t", "_pred", "_sigma"):
            np.testing.assert_array_equal(getattr(books[0], a), getattr(books[1], a))
        np.testing.assert_allclose(books[0]._g, books[1]._g, atol=1e-12)
    assert books[0].accepted_total == books[1].accepted_total and books[0].dropped_totals == books[1].dropped_totals
