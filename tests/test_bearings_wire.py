"""Wire format round trips, and UdpBearingSource over real UDP sockets with malformed input."""

import asyncio
import os
import socket

import numpy as np
import pytest

from offboard.bearings import BearingMeasurement, UdpBearingSource, WireError, decode, decode_frame, encode
from offboard.core.bearing_wire import MAX_DATAGRAM, encode_measurements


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


BAD = [
    b"\xff\xfe random",
    b"[1, 2, 3]",
    b'{"type": "bearings", "v": 2, "vehicle": 1, "t": 0, "frame": "ned", "bearings": []}',
    b'{"type": "bearings", "v": 1, "vehicle": "one", "t": 0, "frame": "ned", "bearings": []}',
    b'{"type": "bearings", "v": 1, "vehicle": 1, "frame": "ned", "bearings": []}',
    b'{"type": "bearings", "v": 1, "vehicle": 1, "t": 0, "frame": "enu", "bearings": []}',
    b'{"type": "bearings", "v": 1, "vehicle": 1, "t": 0, "frame": "ned", "bearings": [{"id": 2}]}',
    b'{"type": "bearings", "v": 1, "vehicle": 1, "t": 0, "frame": "ned", "bearings": [{"id": 2, "u": [1, "x", 0]}]}',
    b'{"type": "bearings", "v": 1, "vehicle": 1, "t": 0, "frame": "ned", "bearings": [{"id": true, "u": [1, 0, 0]}]}',
    b'{"type": "bearings", "v": 1, "vehicle": 1, "t": 1e999999999999999999999999999999, "frame": "ned", "bearings": []}'.replace(b"1e999999999999999999999999999999", b"1" + b"0" * 400),
    b'{"type": "bearings", "v": 1, "vehicle": 1, "t": 0, "frame": "ned", "bearings": [{"id": 2, "u": [1, 0, 0], "cov": [[1, 2]]}]}',
    b"[" * 30000 + b"]" * 30000,
]


@pytest.mark.parametrize("data", BAD)
def test_decode_rejects_malformed_with_wire_error(data):
    with pytest.raises(WireError):
        decode(data)


def test_decode_returns_nan_values_for_problem_to_reject():
    data = b'{"type":"bearings","v":1,"vehicle":1,"t":NaN,"frame":"ned","bearings":[{"id":2,"u":[NaN,0,0]}]}'
    (m,) = decode(data)
    assert m.check()[0] == "nan"


async def _next(src, timeout=2.0):
    it = src.__aiter__()
    return await asyncio.wait_for(it.__anext__(), timeout)


async def test_udp_source_counts_malformed_and_keeps_working():
    async with UdpBearingSource("127.0.0.1", 0, observer_id=1) as src:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        bad = BAD + [os.urandom(200), b"", b"A" * (MAX_DATAGRAM + 100)]
        for data in bad:
            tx.sendto(data, ("127.0.0.1", src.port))
        # NaN in JSON decodes (values are the book's job) and is delivered, not counted as malformed
        tx.sendto(b'{"type":"bearings","v":1,"vehicle":1,"t":5,"frame":"ned","bearings":[{"id":2,"u":[NaN,0,0]}]}',
                  ("127.0.0.1", src.port))
        tx.sendto(encode(2, 5.0, "ned", [1], [[1.0, 0.0, 0.0]]), ("127.0.0.1", src.port))  # other observer
        tx.sendto(encode(1, 6.0, "ned", [3], [[0.0, 0.0, 1.0]]), ("127.0.0.1", src.port))
        first = await _next(src)
        assert first[0].check()[0] == "nan"
        good = await _next(src)
        tx.close()
        assert [(m.observer, m.neighbour, m.timestamp) for m in good] == [(1, 3, 6.0)]
        assert src.stats["malformed"] == len(bad)
        assert src.stats["oversize"] == 1
        assert src.stats["wrong_observer"] == 1
        assert src.stats["datagrams"] == len(bad) + 3
        assert "vehicle 2" in src.last_error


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
