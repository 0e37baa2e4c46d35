"""BearingBook: every drop reason, FRD -> NED at the measurement's own time, latest-wins."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from offboard.bearings import BearingBook, BearingMeasurement
from offboard.core import rotation as att
from offboard.core.rotation import AttitudeHistory
from offboard.bearings.book import DROP_REASONS

NOW = 1_765_678_000.0
X = np.array([1.0, 0.0, 0.0])


def bm(nb=2, v=X, frame="ned", t=NOW, obs=1, **kw):
    return BearingMeasurement(obs, nb, np.asarray(v, float), frame, t, **kw)


def test_each_invalid_kind_is_dropped_with_its_reason():
    book = BearingBook(1, [2, 3, 4], max_age_s=0.5, max_future_s=0.05)
    hist = AttitudeHistory()
    hist.add(NOW - 0.2, att.IDENTITY)
    hist.add(NOW - 0.1, att.IDENTITY)
    cases = {
        "nan": bm(v=[np.nan, 0, 0]),
        "zero": bm(v=[0, 0, 0]),
        "non_unit": bm(v=[2, 0, 0]),
        "unknown_neighbour": bm(nb=9),
        "wrong_observer": bm(obs=5),
        "self_bearing": bm(nb=1),
        "future": bm(t=NOW + 0.2),
        "stale": bm(t=NOW - 0.6),
        "no_attitude": bm(frame="frd", t=NOW - 0.4),  # before the attitude history starts
        "bad_sigma": bm(sigma=-1.0),
        "bad_timestamp": bm(t=float("inf")),
    }
    for reason, m in cases.items():
        assert reason in DROP_REASONS
        rep = book.ingest([m], NOW, hist)
        assert (rep.accepted, rep.dropped) == (0, {reason: 1}), reason
        assert rep.first_problem.startswith("vehicle 1: bearing to")
    assert not book.snapshot(NOW).valid.any()
    assert sum(book.dropped_totals.values()) == len(cases)
    rep = book.ingest([bm(frame="frd", t=NOW - 0.15)], NOW, None)  # body frame with no attitude at all
    assert rep.dropped == {"no_attitude": 1}
    rep = book.ingest([bm(frame="frd", t=NOW - 0.15)], NOW, hist)
    assert rep.accepted == 1 and rep.dropped == {}


def test_frd_bearing_uses_attitude_at_its_timestamp_not_the_latest():
    hist = AttitudeHistory()
    hist.add(NOW - 0.2, att.from_yaw(np.pi / 2))  # facing east when the frame was exposed
    hist.add(NOW - 0.1, att.from_yaw(np.pi / 2))
    hist.add(NOW, att.from_yaw(0.0))  # facing north now
    book = BearingBook(1, [2, 3])
    rep = book.ingest([bm(2, X, "frd", NOW - 0.15), bm(3, [0, 1, 0], "frd", NOW - 0.15)], NOW, hist)
    assert rep.accepted == 2
    snap = book.snapshot(NOW)
    np.testing.assert_allclose(snap.g[0], [0, 1, 0], atol=1e-12)  # body forward -> east
    np.testing.assert_allclose(snap.g[1], [-1, 0, 0], atol=1e-12)  # body right -> south
    book.ingest([bm(2, X, "frd", NOW - 0.05)], NOW, hist)  # halfway through the turn
    np.testing.assert_allclose(book.snapshot(NOW).g[0], [np.cos(np.pi / 4), np.sin(np.pi / 4), 0], atol=1e-12)


def test_latest_by_timestamp_wins_and_out_of_order_is_dropped():
    book = BearingBook(1, [2, 3], max_age_s=1.0)
    newer, older = bm(2, [0, 1, 0], t=NOW - 0.1), bm(2, [0, 0, 1], t=NOW - 0.3)
    rep = book.ingest([newer, older], NOW)  # arrive in the wrong order within one batch
    assert rep.accepted == 2  # both valid; applied in time order, so the newer one is held
    np.testing.assert_allclose(book.snapshot(NOW).g[0], [0, 1, 0])
    rep = book.ingest([bm(2, [0, 0, 1], t=NOW - 0.2)], NOW)  # a late datagram
    assert rep.dropped == {"out_of_order": 1}
    np.testing.assert_allclose(book.snapshot(NOW).g[0], [0, 1, 0])
    snap = book.snapshot(NOW)
    assert snap.ids.tolist() == [2, 3] and snap.valid.tolist() == [True, False]
    assert snap.age[0] == np.float64(NOW) - np.float64(NOW - 0.1) and np.isinf(snap.age[1])
    np.testing.assert_array_equal(snap.g[1], 0.0)


def test_snapshot_marks_stale_entries_invalid_and_keeps_sigma_and_predicted():
    book = BearingBook(1, [2, 3], max_age_s=0.5)
    cov = np.diag([4e-4, 0.0])
    book.ingest([bm(2, t=NOW, sigma=0.01), bm(3, [0, 0, 1], t=NOW, covariance=cov, predicted=True)], NOW)
    s = book.snapshot(NOW + 0.2)
    assert s.valid.tolist() == [True, True] and s.predicted.tolist() == [False, True]
    np.testing.assert_allclose(s.sigma, [0.01, np.sqrt(2e-4)])
    s = book.snapshot(NOW + 0.6)
    assert s.valid.tolist() == [False, False]
    np.testing.assert_allclose(s.g, [X, [0, 0, 1]])  # stale entries keep their last unit bearing


def test_predicted_can_be_rejected():
    book = BearingBook(1, [2], accept_predicted=False)
    rep = book.ingest([bm(predicted=True)], NOW)
    assert rep.dropped == {"predicted": 1} and not book.snapshot(NOW).valid.any()


def test_near_unit_vectors_are_made_exactly_unit():
    book = BearingBook(1, [2])
    book.ingest([bm(v=[1.0005, 0, 0])], NOW)
    assert np.linalg.norm(book.snapshot(NOW).g[0]) == 1.0


finite = st.floats(-3, 3, allow_nan=False)
anyfloat = st.one_of(finite, st.just(float("nan")), st.just(float("inf")), st.just(0.0))
measurement = st.builds(
    lambda obs, nb, v, frame, dt, pred: BearingMeasurement(obs, nb, np.array(v), frame, NOW + dt, predicted=pred),
    st.sampled_from([1, 1, 1, 2]), st.sampled_from([1, 2, 3, 4, 7]),
    st.one_of(st.lists(anyfloat, min_size=3, max_size=3),
              st.lists(finite, min_size=3, max_size=3).map(lambda v: (np.array(v) / (np.linalg.norm(v) or 1)).tolist())),
    st.sampled_from(["ned", "frd", "enu"]), st.one_of(st.floats(-1, 0.2), st.just(float("nan"))), st.booleans())


@settings(max_examples=100, deadline=None)
@given(st.lists(st.lists(measurement, max_size=6), max_size=5), st.floats(-3.2, 3.2), st.floats(-1.5, 1.5))
def test_book_never_outputs_a_non_unit_or_nan_bearing(batches, yaw, pitch):
    hist = AttitudeHistory(tolerance_s=0.0)
    hist.add(NOW - 0.3, att.from_euler(0.1, pitch, yaw))
    hist.add(NOW + 0.01, att.from_euler(-0.1, pitch / 2, -yaw))
    book = BearingBook(1, [2, 3, 4], max_age_s=0.5)
    total = 0
    for ms in batches:
        rep = book.ingest(ms, NOW, hist)
        assert rep.accepted + sum(rep.dropped.values()) == len(ms)
        assert set(rep.dropped) <= set(DROP_REASONS)
        total += len(ms)
        s = book.snapshot(NOW)
        assert np.all(np.isfinite(s.g)) and np.all(np.isfinite(s.sigma))
        np.testing.assert_allclose(np.linalg.norm(s.g[s.valid], axis=1), 1.0, atol=1e-12)
    assert book.accepted_total + sum(book.dropped_totals.values()) == total


def test_snapshot_in_the_order_the_book_was_given_the_controllers_edge_order():
    """The daemon gives the book its EdgeSet's neighbour order: the arrays go to the law as they are."""
    from offboard.config import load_config
    from offboard.control import EdgeSet

    cfg = load_config("configs/drones/sim-cube/drone3.yaml")
    f = cfg.formation
    edge_ids = [f.ids[j] for j in EdgeSet.for_agents(f, [cfg.vehicle.id]).neighbour]
    book = BearingBook(cfg.vehicle.id, edge_ids)
    vecs = {a: np.eye(3)[k % 3] * (1 if k < 3 else -1) for k, a in enumerate(edge_ids)}
    book.ingest([bm(nb=a, v=u, obs=cfg.vehicle.id) for a, u in reversed(vecs.items())], NOW)
    snap = book.snapshot(NOW)
    assert snap.ids.tolist() == edge_ids and snap.valid.all()
    assert np.array_equal(snap.g, np.array([vecs[a] for a in edge_ids]))
    near_unit = bm(nb=edge_ids[0], v=[1.0005, 0.0, 0.0], obs=cfg.vehicle.id, t=NOW + 0.01)
    assert book.ingest([near_unit], NOW + 0.01).accepted == 1  # within the one tolerance (1e-3) ...
    assert np.linalg.norm(book.snapshot(NOW + 0.01).g[0]) == 1.0  # ... and made exactly unit once
