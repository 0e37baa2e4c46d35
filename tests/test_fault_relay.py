"""The fault relay (offboard/faultrelay.py): the pure fault model's statistics (seeded), and the
relay over real UDP sockets (loss, latency, duplication, blackout, replies to the learned peer)."""

from __future__ import annotations

import argparse
import asyncio
import socket

import numpy as np
import pytest

from offboard.faultrelay import FaultModel, FaultRelay, FaultSpec, add_arguments, spec_from_args

N = 100_000
T = np.arange(N) * 0.01  # 100 datagrams/s for 1000 s


def binomial_ok(k: int, n: int, p: float, z: float = 5.0) -> bool:
    return abs(k - n * p) <= z * np.sqrt(n * p * (1 - p)) + 1


@pytest.mark.parametrize("loss", [0.0, 0.1, 0.3])
def test_loss_rate(loss):
    idx, at, c = FaultModel(FaultSpec(loss=loss), seed=1).plan(T)
    assert c["received"] == N and c["sent"] == N - c["lost"] == idx.size
    assert binomial_ok(c["lost"], N, loss)
    assert np.all(at == T[idx])  # no latency: delivered on arrival, in order
    assert np.all(np.diff(idx) > 0)


def test_latency_jitter_and_reordering():
    spec = FaultSpec(latency_s=0.1, jitter_s=0.02)
    idx, at, _ = FaultModel(spec, seed=2).plan(T)
    delay = at - T[idx]
    assert delay.min() >= 0.0
    assert abs(delay.mean() - 0.1) < 1e-3 and abs(delay.std() - 0.02) < 1e-3
    inversions = np.count_nonzero(np.diff(idx) < 0)  # 10 ms spacing, 20 ms sigma: jitter reorders
    assert 0.1 * N < inversions < 0.6 * N
    idx2, _, _ = FaultModel(FaultSpec(reorder=0.05, reorder_s=0.03), seed=3).plan(T)
    late = np.count_nonzero(np.diff(idx2) < 0)
    assert binomial_ok(late, N, 0.05 * 0.95, z=6)  # each held-back datagram is passed by the next ones


def test_duplication_and_blackouts():
    spec = FaultSpec(duplicate=0.02, blackouts=((100.0, 1.0), (500.0, 5.0)))
    idx, at, c = FaultModel(spec, seed=4).plan(T)
    assert c["blackout"] == 100 + 500
    assert not np.any(((at >= 100) & (at < 101)) | ((at >= 500) & (at < 505)))
    assert binomial_ok(c["duplicated"], N - 600, 0.02)
    assert idx.size == N - 600 + c["duplicated"]
    assert np.unique(idx).size == N - 600


def test_seeded_and_independent_streams():
    a = FaultModel(FaultSpec(loss=0.2, jitter_s=0.01), seed=7).plan(T)
    b = FaultModel(FaultSpec(loss=0.2, jitter_s=0.01), seed=7).plan(T)
    c = FaultModel(FaultSpec(loss=0.2, jitter_s=0.01), seed=8).plan(T)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])
    # one datagram at a time (as the relay calls it) gives the same loss statistics
    m = FaultModel(FaultSpec(loss=0.2), seed=9)
    lost = sum(m.plan(np.array([t]))[2]["lost"] for t in T[:5000])
    assert binomial_ok(lost, 5000, 0.2)


@pytest.mark.parametrize("bad", [dict(loss=1.5), dict(loss=-0.1), dict(latency_s=float("nan")),
                                 dict(jitter_s=-1.0), dict(blackouts=((1.0, -2.0),))])
def test_bad_spec_names_the_field(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        FaultSpec(**bad)


def test_cli_arguments():
    p = argparse.ArgumentParser()
    add_arguments(p)
    args = p.parse_args(["--bind", "127.0.0.1:1000", "--to", ":2000", "--loss", "0.1", "--latency-ms", "100",
                         "--jitter-ms", "20", "--blackout", "10:1", "--blackout", "30:5"])
    spec = spec_from_args(args)
    assert args.to == ("127.0.0.1", 2000)
    assert spec.latency_s == 0.1 and spec.jitter_s == 0.02 and spec.blackouts == ((10.0, 1.0), (30.0, 5.0))
    with pytest.raises(SystemExit):
        p.parse_args(["--bind", "nonsense", "--to", ":2000"])


def _udp(port: int = 0) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", port))
    s.setblocking(False)
    return s


async def _drain(sock, seconds: float) -> list[tuple[float, bytes]]:
    loop = asyncio.get_running_loop()
    got, end = [], loop.time() + seconds
    while loop.time() < end:
        try:
            data = sock.recv(2048)
            got.append((loop.time(), data))
        except BlockingIOError:
            await asyncio.sleep(0.001)
    return got


async def test_relay_over_udp_loss_latency_duplicates_and_replies():
    far, near = _udp(), _udp()  # far: the daemon (udpin); near: the simulator side
    spec = FaultSpec(loss=0.3, latency_s=0.05, duplicate=0.1)
    async with FaultRelay(("127.0.0.1", 0), far.getsockname(), forward=spec, seed=11) as relay:
        n = 400
        for i in range(n):
            near.sendto(i.to_bytes(4, "big"), relay.bind)
            if i % 50 == 0:
                await asyncio.sleep(0.005)
        got = await _drain(far, 0.6)
        ids = [int.from_bytes(d, "big") for _, d in got]
        c = relay.counts()["forward"]
        assert c["received"] == n and len(ids) == c["sent"] == n - c["lost"] + c["duplicated"]
        assert binomial_ok(c["lost"], n, 0.3) and c["duplicated"] > 0
        assert len(set(ids)) == n - c["lost"]
        # the far end replies to the relay's socket; the relay sends it on to the learned peer
        far.sendto(b"reply", relay._b.get_extra_info("sockname"))
        back = await _drain(near, 0.3)
        assert [d for _, d in back] == [b"reply"]
    far.close()
    near.close()


async def test_relay_latency_and_blackout_over_udp():
    far, near = _udp(), _udp()
    async with FaultRelay(("127.0.0.1", 0), far.getsockname(), forward=FaultSpec(latency_s=0.1)) as relay:
        loop = asyncio.get_running_loop()
        t_sent = loop.time()
        near.sendto(b"a", relay.bind)
        got = await _drain(far, 0.4)
        assert len(got) == 1 and got[0][0] - t_sent >= 0.095
        relay.blackout(0.3)
        near.sendto(b"dark", relay.bind)
        assert await _drain(far, 0.35) == []
        near.sendto(b"light", relay.bind)
        assert [d for _, d in await _drain(far, 0.3)] == [b"light"]
        assert relay.counts()["forward"]["blackout"] == 1
    far.close()
    near.close()
