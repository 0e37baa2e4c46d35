"""Wire format round trips, the decoder's validation (every reason), and UdpBearingSource over real UDP
sockets with malformed input."""

import asyncio
import json
import os
import socket
from collections import Counter

import numpy as np
import pytest

from offboard.bearings import BearingMeasurement, UdpBearingSource, WireError, decode, decode_frame, encode
from offboard.bearings.book import BearingBook
from offboard.core.bearing_wire import BEARING_REASONS, FRAME_REASONS, MAX_BEARINGS, MAX_DATAGRAM, encode_measurements


def test_encode_decode_round_trip():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(3, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    data = encode(7, 1765678123.456, "frd", [2, 4, 9], v, sigma=[0.01, 0.02, 0.03], predicted=[False, True, False])
    ms = decode(data)
    assert [m.neighbour for m in ms] == [2, 4, 9]
    assert all(m.observer == 7 and m.frame == "frd" and m.timestamp == 1765678123.456 for m in ms)
    np.testing.assert_array_equal(np.array([m.vector for m in ms]), v)  # JSON floats round-trip exactly
    assert [m.sigma for m in ms] == [0.01, 0.02, 0.03]
    assert [m.predicted for m in ms] == [False, True, False]
    assert all(m.problem() is None for m in ms)


def test_encode_measurements_round_trip_keeps_per_bearing_time_and_covariance():
    cov = np.array([[1e-4, 2e-5], [2e-5, 3e-4]])
    src = [BearingMeasurement(3, 1, np.array([0.0, 1.0, 0.0]), "ned", 100.25, sigma=0.005),
           BearingMeasurement(3, 5, np.array([0.6, 0.0, 0.8]), "ned", 100.5, covariance=cov, predicted=True)]
    out = decode(encode_measurements(src))
    for a, b in zip(src, out):
        assert (a.observer, a.neighbour, a.frame, a.timestamp, a.sigma, a.predicted) == \
               (b.observer, b.neighbour, b.frame, b.timestamp, b.sigma, b.predicted)
        np.testing.assert_array_equal(a.vector, b.vector)
    np.testing.assert_array_equal(out[1].covariance, cov)


def test_empty_frame_names_its_observer():
    wf = decode_frame(encode(4, 10.0, "ned", [], np.zeros((0, 3))))
    assert (wf.vehicle, wf.t, wf.frame, wf.measurements) == (4, 10.0, "ned", [])


# (datagram, frame-level reason)
BAD = [
    (b"\xff\xfe random", "bad_json"),
    (b"[1, 2, 3]", "bad_type"),
    (b'{"type": "bearings", "v": 2, "vehicle": 1, "t": 0, "frame": "ned", "bearings": []}', "bad_version"),
    (b'{"type": "bearings", "v": true, "vehicle": 1, "t": 0, "frame": "ned", "bearings": []}', "bad_version"),
    (b'{"type": "bearings", "v": 1, "vehicle": "one", "t": 0, "frame": "ned", "bearings": []}', "bad_id"),
    (b'{"type": "bearings", "v": 1, "vehicle": 1, "frame": "ned", "bearings": []}', "bad_timestamp"),
    (b'{"type": "bearings", "v": 1, "vehicle": 1, "t": NaN, "frame": "ned", "bearings": []}', "bad_timestamp"),
    (b'{"type": "bearings", "v": 1, "vehicle": 1, "t": 1' + b"0" * 400 + b', "frame": "ned", "bearings": []}', "bad_timestamp"),
    (b'{"type": "bearings", "v": 1, "vehicle": 1, "t": 0, "frame": "enu", "bearings": []}', "bad_frame"),
    (b'{"type": "bearings", "v": 1, "vehicle": 1, "t": 0, "frame": "ned", "bearings": {}}', "bad_bearings"),
    (b'{"type": "bearings", "v": 1, "vehicle": 1, "t": 0, "frame": "ned", "bearings": [], "seq": -1}', "bad_seq"),
    (b"[" * 30000 + b"]" * 30000, "bad_json"),
    (b"A" * (MAX_DATAGRAM + 1), "oversize"),
]


@pytest.mark.parametrize("data,reason", BAD)
def test_decode_rejects_malformed_frames_with_a_reason(data, reason):
    with pytest.raises(WireError) as exc:
        decode(data)
    assert exc.value.reason == reason and reason in FRAME_REASONS


def _frame(*items, t=100.0, vehicle=1):
    return json.dumps({"type": "bearings", "v": 1, "vehicle": vehicle, "t": t, "frame": "ned",
                       "bearings": list(items)}).encode()


GOOD = {"id": 2, "u": [1.0, 0.0, 0.0]}
# (bearing object, bearing-level reason): each rejected alone, the valid bearing next to it kept
BAD_BEARINGS = [
    ([1, 2], "bad_bearing"),
    ({"u": [1, 0, 0]}, "bad_id"),
    ({"id": True, "u": [1, 0, 0]}, "bad_id"),
    ({"id": 3}, "bad_shape"),
    ({"id": 3, "u": [1, "x", 0]}, "bad_shape"),
    ({"id": 3, "u": [float("nan"), 0, 0]}, "nan"),
    ({"id": 3, "u": [0, 0, 0]}, "zero"),
    ({"id": 3, "u": [1.01, 0, 0]}, "non_unit"),
    ({"id": 3, "u": [1, 0, 0], "t": "now"}, "bad_timestamp"),
    ({"id": 3, "u": [1, 0, 0], "t": float("inf")}, "bad_timestamp"),
    ({"id": 3, "u": [1, 0, 0], "sigma": -0.1}, "bad_sigma"),
    ({"id": 3, "u": [1, 0, 0], "sigma": float("nan")}, "bad_sigma"),
    ({"id": 3, "u": [1, 0, 0], "sigma": "1"}, "bad_sigma"),
    ({"id": 3, "u": [1, 0, 0], "cov": [[1, 2]]}, "bad_covariance"),
    ({"id": 3, "u": [1, 0, 0], "cov": [[-1, 0], [0, -1]]}, "bad_covariance"),  # finite, not PSD
    ({"id": 3, "u": [1, 0, 0], "cov": [[1, 2], [2, 1]]}, "bad_covariance"),  # det < 0
    ({"id": 3, "u": [1, 0, 0], "cov": [[1, 0.5], [0, 1]]}, "bad_covariance"),  # not symmetric
    ({"id": 3, "u": [1, 0, 0], "cov": [[0, 3e-205], [3e-205, 0]]}, "bad_covariance"),  # det underflows (hypothesis)
    ({"id": 3, "u": [1, 0, 0], "cov": [[float("inf"), 0], [0, 1]]}, "bad_covariance"),
    ({"id": 3, "u": [1, 0, 0], "predicted": 1}, "bad_predicted"),
    ({"id": 3, "u": [1, 0, 0], "predicted": "yes"}, "bad_predicted"),
    ({"id": 1, "u": [1, 0, 0]}, "self_bearing"),
]


@pytest.mark.parametrize("item,reason", BAD_BEARINGS)
def test_decode_rejects_each_bad_bearing_and_keeps_the_valid_one(item, reason):
    wf = decode_frame(_frame(item, GOOD))
    assert [r.reason for r in wf.rejected] == [reason] and wf.rejected[0].index == 0
    assert reason in BEARING_REASONS
    assert [m.neighbour for m in wf.measurements] == [2] and wf.measurements[0].check() is None


def test_decode_rejects_duplicates_stale_future_observer_and_non_neighbours():
    dup = _frame(GOOD, {"id": 2, "u": [0.0, 1.0, 0.0]}, {"id": 3, "u": [0.0, 0.0, 1.0]})
    wf = decode_frame(dup)
    assert [r.reason for r in wf.rejected] == ["duplicate", "duplicate"] and [m.neighbour for m in wf.measurements] == [3]
    lim = dict(now=100.0, max_age_s=0.5, max_future_s=0.05)
    wf = decode_frame(_frame(GOOD, {"id": 3, "u": [1, 0, 0], "t": 99.0}, {"id": 4, "u": [1, 0, 0], "t": 100.1}), **lim)
    assert [(r.neighbour, r.reason) for r in wf.rejected] == [(3, "stale"), (4, "future")]
    for t, reason in [(99.0, "stale"), (100.2, "future")]:
        with pytest.raises(WireError) as exc:
            decode_frame(_frame(GOOD, t=t), **lim)
        assert exc.value.reason == reason
    with pytest.raises(WireError) as exc:
        decode_frame(_frame(GOOD, vehicle=5), observer=1)
    assert exc.value.reason == "wrong_observer"
    wf = decode_frame(_frame(GOOD, {"id": 9, "u": [1, 0, 0]}), neighbours=[2, 3])
    assert [(r.neighbour, r.reason) for r in wf.rejected] == [(9, "unknown_neighbour")]


def test_too_many_bearings_is_one_frame_rejection():
    items = [{"id": k, "u": [1, 0, 0]} for k in range(2, MAX_BEARINGS + 3)]
    with pytest.raises(WireError) as exc:
        decode_frame(_frame(*items))
    assert exc.value.reason == "bad_bearings"


def test_non_psd_covariance_never_reaches_the_book():
    """The hole of issue 11: [[-1, 0], [0, -1]] was accepted with a NaN equivalent sigma."""
    m = BearingMeasurement(1, 2, np.array([1.0, 0.0, 0.0]), "ned", 100.0, covariance=np.array([[-1.0, 0], [0, -1]]))
    assert m.check()[0] == "bad_covariance"
    book = BearingBook(1, [2])
    rep = book.ingest([m], 100.0)
    assert rep.accepted == 0 and rep.dropped == {"bad_covariance": 1}
    assert not book.snapshot(100.0).valid.any() and np.all(np.isfinite(book.snapshot(100.0).sigma))


async def _next(src, timeout=2.0):
    it = src.__aiter__()
    return await asyncio.wait_for(it.__anext__(), timeout)


async def test_udp_source_counts_every_rejection_by_reason_and_keeps_working():
    async with UdpBearingSource("127.0.0.1", 0, observer_id=1) as src:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        for data, _ in BAD:
            tx.sendto(data, ("127.0.0.1", src.port))
        tx.sendto(os.urandom(200), ("127.0.0.1", src.port))
        tx.sendto(b"", ("127.0.0.1", src.port))
        # a frame whose only bearing is invalid is counted per bearing and never queued
        tx.sendto(b'{"type":"bearings","v":1,"vehicle":1,"t":5,"frame":"ned","bearings":[{"id":2,"u":[NaN,0,0]}]}',
                  ("127.0.0.1", src.port))
        tx.sendto(encode(2, 5.0, "ned", [1], [[1.0, 0.0, 0.0]]), ("127.0.0.1", src.port))  # other observer
        tx.sendto(encode(1, 6.0, "ned", [3], [[0.0, 0.0, 1.0]]), ("127.0.0.1", src.port))
        good = await _next(src)
        tx.close()
        assert [(m.observer, m.neighbour, m.timestamp) for m in good] == [(1, 3, 6.0)]
        expected = Counter(r for _, r in BAD) + Counter({"bad_json": 2, "wrong_observer": 1})
        assert src.rejected_frames == expected
        assert src.rejected_bearings == Counter({"nan": 1})
        assert src.stats["datagrams"] == len(BAD) + 5 and src.stats["frames"] == 1
        assert "vehicle 2" in src.last_error and "wrong_observer" in src.last_error


async def test_udp_source_drops_oldest_when_consumer_is_slow_and_ends_on_close():
    src = UdpBearingSource("127.0.0.1", 0, observer_id=None, queue_size=4)
    await src.start()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for k in range(10):
        tx.sendto(encode(1, float(k), "ned", [2], [[1.0, 0.0, 0.0]]), ("127.0.0.1", src.port))
    tx.close()
    for _ in range(100):
        if src.stats["datagrams"] == 10:
            break
        await asyncio.sleep(0.01)
    await src.close()
    got = [frame[0].timestamp async for frame in src]
    assert got == [6.0, 7.0, 8.0, 9.0]
    assert src.stats["overflow"] == 6


def test_rejected_frames_never_advance_the_books_ordering():
    """Issue 11: real bearings were dropped as out_of_order behind accepted garbage. Garbage
    stamped just ahead (within max_future_s) with a non-PSD covariance, a non-boolean predicted,
    a duplicate pair or a wrong observer must leave the book's ordering where it was."""
    book = BearingBook(1, [2, 3], max_age_s=0.5, max_future_s=0.05)
    now = 100.0
    lim = dict(observer=1, neighbours=[2, 3], now=now, max_age_s=0.5, max_future_s=0.05)
    garbage = [
        _frame({"id": 2, "u": [1, 0, 0], "cov": [[-1, 0], [0, -1]]}, t=now + 0.04),
        _frame({"id": 2, "u": [1, 0, 0], "predicted": "yes"}, t=now + 0.04),
        _frame({"id": 2, "u": [1, 0, 0]}, {"id": 2, "u": [0, 1, 0]}, t=now + 0.04),
        _frame({"id": 2, "u": [1, 0, 0]}, t=now + 0.04, vehicle=3),
    ]
    for data in garbage:
        try:
            wf = decode_frame(data, **lim)
        except WireError:
            continue
        assert wf.measurements == []
        book.ingest(wf.measurements, now)
    real = decode_frame(_frame({"id": 2, "u": [0.0, 0.0, 1.0]}, {"id": 3, "u": [0.0, 1.0, 0.0]}, t=now), **lim)
    rep = book.ingest(real.measurements, now)
    assert rep.accepted == 2 and rep.dropped == {}
    snap = book.snapshot(now)
    assert snap.valid.all() and np.allclose(snap.g, [[0, 0, 1], [0, 1, 0]])
