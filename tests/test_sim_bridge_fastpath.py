"""The simulator's fast paths give exactly what the straightforward code gives.

The vectorised DelayLine against the per-vehicle reference it replaced (kept here verbatim),
Fleet.command_rows against Fleet.command_setpoint.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import asyncio
import math
from collections import deque
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from offboard.formation_file import load_formation
from sim_bridge import telemetry as tm
from offboard.core.setpoint import Setpoint
from sim_bridge.dynamics import Fleet, as_kind
from sim_bridge.estimator import DelayLine, compose, setpoint_of_row
from sim_bridge.framing import FrameEncoder, decode_set_position_target_local_ned
from sim_bridge.position_control import VehicleLimits
from sim_bridge.server import SimBridge

# ---------------------------------------------------------------- reference delay line (pre-vectorisation)

class ReferenceDelayLine:
    """The DelayLine as it was before it was vectorised (commit 69fb486), kept as the reference.

    Delays setpoints of ``n`` vehicles: the horizontal part of a setpoint pushed at time t takes
    effect at t + delay_s_xy, its vertical part at t + delay_s_z.

    ``push(t, k, sp)``: sp a core Setpoint. ``due(t)`` -> [(k, Setpoint)] to pass to
    ``Fleet.command_setpoint`` (each vehicle at most once, only when its effective setpoint changed).
    ``clear(k)`` drops vehicle k's pending setpoints (call it when the vehicle leaves OFFBOARD, so a
    stale setpoint cannot override HOLD).
    Disabled or zero delay: a pushed setpoint is due at once.

    ``origin_ned`` (n, 3), optional: setpoints are pushed in each vehicle's LOCAL_NED (as received
    over MAVLink) and released in the physics' world NED: position += origin_ned[k] (the home).
    ``WorldConfig.make_delay_line()`` passes the homes, so the server must not add them again.
    """

    def __init__(self, n: int, delay_s_xy: float = 0.15, delay_s_z: float = 0.03, enabled: bool = True,
                 origin_ned: np.ndarray | None = None):
        self.n = int(n)
        self.origin = None if origin_ned is None else np.array(origin_ned, dtype=float).reshape(self.n, 3)
        self.enabled = bool(enabled)
        self.d_xy = float(delay_s_xy) if enabled else 0.0
        self.d_z = float(delay_s_z) if enabled else 0.0
        self._queue: list[deque] = [deque() for _ in range(self.n)]
        self._cur: list[list] = [[None, None] for _ in range(self.n)]  # (xy entry, z entry) in effect
        self._pending: set[int] = set()


    def push(self, t: float, k: int, sp) -> None:
        if not 0 <= k < self.n:
            raise IndexError(f"DelayLine: vehicle {k} out of range (n = {self.n})")
        self._queue[k].append((float(t), sp))
        self._pending.add(k)

    def clear(self, k: int) -> None:
        self._queue[k].clear()
        self._cur[k] = [None, None]
        self._pending.discard(k)

    def due(self, t: float) -> list[tuple[int, Setpoint]]:
        out = []
        eps = 1e-9
        for k in sorted(self._pending):
            q = self._queue[k]
            cur = self._cur[k]
            old = (cur[0], cur[1])
            for entry in q:  # time order: keep the newest entry old enough for each part
                if entry[0] <= t - self.d_xy + eps:
                    cur[0] = entry
                if entry[0] <= t - self.d_z + eps:
                    cur[1] = entry
            if cur[0] is not None and cur[1] is not None:
                oldest = min(cur[0][0], cur[1][0])
                while q and q[0][0] < oldest:
                    q.popleft()
            if q and q[-1] is cur[0] and q[-1] is cur[1]:
                self._pending.discard(k)
            # until both parts exist nothing is released: a setpoint missing an axis would free it
            if cur[0] is None or cur[1] is None or (cur[0] is old[0] and cur[1] is old[1]):
                continue
            sp = compose(cur[0][1], cur[1][1])
            if self.origin is not None and sp.position is not None:
                sp = Setpoint(sp.kind, sp.position + self.origin[k], sp.velocity, sp.acceleration, sp.yaw,
                              sp.yaw_rate)
            out.append((k, sp))
        return out


def random_setpoint(rng) -> Setpoint:
    """A random setpoint as commander.decode_setpoint produces them (all three groups possible)."""
    g = lambda p: np.round(rng.normal(size=3), 2) if rng.random() < p else None
    while True:
        pos, vel, acc = g(0.4), g(0.6), g(0.3)
        if pos is not None or vel is not None or acc is not None:
            break
    kind = "position" if pos is not None else ("velocity" if vel is not None else "acceleration")
    yaw = float(rng.normal()) if rng.random() < 0.3 else None
    yr = float(rng.normal()) if yaw is None and rng.random() < 0.3 else None
    return Setpoint(kind, pos, vel, acc, yaw, yr)


def same_setpoint(a: Setpoint, b: Setpoint) -> bool:
    if as_kind(a.kind) != as_kind(b.kind):
        return False
    for x, y in ((a.position, b.position), (a.velocity, b.velocity), (a.acceleration, b.acceleration)):
        if (x is None) != (y is None):
            return False
        if x is not None and not np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True):
            return False
    return a.yaw == b.yaw and a.yaw_rate == b.yaw_rate


@pytest.mark.parametrize("seed, d_xy, d_z", [(0, 0.15, 0.03), (1, 0.03, 0.15), (2, 0.0, 0.0), (3, 0.1, 0.1)])
def test_vectorised_delay_line_releases_what_the_reference_releases(seed, d_xy, d_z):
    rng = np.random.default_rng(seed)
    n = 7
    origin = rng.normal(size=(n, 3)) * 10
    fast = DelayLine(n, d_xy, d_z, origin_ned=origin)
    ref = ReferenceDelayLine(n, d_xy, d_z, origin_ned=origin)
    released = 0
    for step in range(1500):
        t = step * 0.004
        for k in range(n):
            if rng.random() < 0.08 + 0.3 * (k == 0):  # vehicle 0 floods, others at ~20 Hz
                for _ in range(1 + int(rng.random() < 0.1)):  # sometimes two in one step
                    sp = random_setpoint(rng)
                    fast.push(t, k, sp)
                    ref.push(t, k, sp)
            if rng.random() < 0.002:
                fast.clear(k)
                ref.clear(k)
        a, b = fast.due(t + 0.004), ref.due(t + 0.004)
        assert [k for k, _ in a] == [k for k, _ in b], f"t={t}"
        assert all(same_setpoint(x, y) for (_, x), (_, y) in zip(a, b)), f"t={t}: {a} != {b}"
        released += len(a)
    assert released > 1000
    assert len(fast._t) < 80  # only entries younger than the delay stay: the line does not grow


def test_compose_agrees_with_the_delay_line_rows():
    xy = Setpoint("velocity", None, np.array([1.0, 2.0, 3.0]), None, 0.5, None)
    z = Setpoint("position", np.array([5.0, 6.0, -7.0]), None, None, None, None)
    line = DelayLine(1, 0.5, 0.2)
    line.push(0.0, 0, xy)
    line.push(0.4, 0, z)
    (_, sp), = line.due(0.6)
    assert same_setpoint(sp, compose(xy, z))


def test_command_rows_sets_the_state_command_setpoint_sets():
    rng = np.random.default_rng(5)
    n = 6
    pos = np.column_stack([np.arange(n) * 5.0, np.zeros(n), np.full(n, -10.0)])
    f1 = Fleet(n, VehicleLimits(), pos, np.ones(n, bool))
    f2 = Fleet(n, VehicleLimits(), pos, np.ones(n, bool))
    line = DelayLine(n, 0.0, 0.0)
    for rnd in range(30):
        for k in range(n):
            if rng.random() < 0.7:
                sp = random_setpoint(rng)
                if rnd % 7 == 3 and k == 2:
                    sp = Setpoint("position", np.array([1.0, 2.0, -3.0]), None, None, 7.0, None)  # wraps
                line.push(rnd, k, sp)
        ks, kinds, rows = line.due_arrays(rnd)
        f1.command_rows(ks, kinds, rows)
        for k, kind, row in zip(ks.tolist(), kinds.tolist(), rows):
            f2.command_setpoint(k, setpoint_of_row(kind, row))
        for name in ("kind", "task", "pos_sp", "vel_sp", "acc_sp", "yaw_sp", "yaw_rate_sp", "_vz_up"):
            np.testing.assert_array_equal(getattr(f1, name), getattr(f2, name), err_msg=name)
        f1.step(0.004)
        f2.step(0.004)
    with pytest.raises(ValueError, match="vehicle 3"):
        f1.command_rows(np.array([3]), np.array([2]), np.array([[np.nan] * 3 + [math.inf, 0, 0] + [np.nan] * 5]))


# ---------------------------------------------------------------- telemetry encoder vs pymavlink


_NP_RANGES = {"u1": (0, 255), "i1": (-128, 127), "u2": (0, 65535), "i2": (-32768, 32767),
              "u4": (0, 2**32 - 1), "i4": (-2**31, 2**31 - 1), "u8": (0, 2**63 - 1), "i8": (-2**62, 2**62)}


def random_fields(cls, enc: FrameEncoder, rng, zero_tail: bool) -> dict:
    """Random values per field (fieldnames order); ``zero_tail``: the wire-last fields are zero,
    so MAVLink 2 truncates the payload."""
    vals = {}
    wire = list(cls.ordered_fieldnames)
    zeros = set(wire[len(wire) // 2:]) if zero_tail else set()
    for name in wire:
        dt = enc.dtype.fields[name][0]
        base, shape = (dt.base, dt.shape) if dt.shape else (dt, ())
        count = int(np.prod(shape)) if shape else 1

        def one(name=name, base=base):
            if name in zeros or rng.random() < 0.15:
                return 0.0 if base.kind == "f" else 0
            if base.kind == "f":
                return float(rng.normal() * 10.0 ** int(rng.integers(-3, 4)))
            lo, hi = _NP_RANGES[base.str.lstrip("<>|")]
            return int(rng.integers(lo, hi, endpoint=True))
        vals[name] = [one() for _ in range(count)] if shape else one()
    return vals


@pytest.mark.parametrize("msg_id", tm.STREAMS)
def test_frame_encoder_gives_pymavlinks_bytes(msg_id):
    cls = tm._CLASSES[msg_id]
    enc = tm.ENCODERS[msg_id]
    rng = np.random.default_rng(msg_id)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    m = 300
    rows = [random_fields(cls, enc, rng, zero_tail=bool(i % 3 == 0)) for i in range(m)]
    rows[0] = {name: ([0] * len(v) if isinstance(v, list) else 0) for name, v in rows[0].items()}  # all zero
    sysids = rng.integers(1, 251, m)
    seqs = np.arange(m) + 200  # wraps at 256
    expected = []
    for i, r in enumerate(rows):
        mav.srcSystem, mav.seq = int(sysids[i]), int(seqs[i]) % 256
        expected.append(cls(*[r[f] for f in cls.fieldnames]).pack(mav))
    rec = enc.payloads(m)
    for name in cls.ordered_fieldnames:
        rec[name] = [r[name] for r in rows]
    got = enc.frames(rec, seqs, sysids, 1)
    assert got == expected
    assert len({len(f) for f in got}) > 1  # some were truncated
    # and pymavlink reads them back
    parser = mavlink2.MAVLink(None)
    assert all(parser.decode(bytearray(f)).get_msgId() == msg_id for f in got)


def test_setpoint_fast_decoder_matches_pymavlink_and_rejects_what_is_not_a_good_frame():
    rng = np.random.default_rng(1)
    enc = mavlink2.MAVLink(None, srcSystem=245, srcComponent=190)
    parser = mavlink2.MAVLink(None)
    for i in range(300):
        vals = [int(rng.integers(0, 2**32)), *(float(np.float32(v)) if rng.random() < 0.8 else 0.0
                                               for v in rng.normal(size=11))]
        mask = int(rng.integers(0, 65536)) if i % 5 else 0
        frame = enc.set_position_target_local_ned_encode(vals[0], int(rng.integers(0, 256)), int(rng.integers(0, 256)),
                                                         int(rng.integers(0, 256)) if i % 7 else 0, mask,
                                                         *vals[1:]).pack(enc)
        src_sys, src_comp, fields = decode_set_position_target_local_ned(frame)
        m = parser.decode(bytearray(frame))
        assert (src_sys, src_comp) == (m.get_srcSystem(), m.get_srcComponent()) == (245, 190)
        ref = dict(zip(m.ordered_fieldnames, [getattr(m, f) for f in m.ordered_fieldnames]))
        assert dict(zip(m.ordered_fieldnames, fields)) == ref
    good = enc.set_position_target_local_ned_encode(0, 1, 1, 1, 3527, 0, 0, 0, 0.3, 0, -0.5, 0, 0, 0, 0, 0).pack(enc)
    assert decode_set_position_target_local_ned(good) is not None
    bad_crc = good[:-1] + bytes([good[-1] ^ 1])
    truncated = good[:-3]
    longer = good + b"\x00"
    other = enc.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(enc)
    v1 = bytes([0xFE]) + good[1:]
    signed = bytes([good[0], good[1], 1]) + good[3:]
    for data in (bad_crc, truncated, longer, other, v1, signed, b"", b"\xfd"):
        assert decode_set_position_target_local_ned(data) is None


# ---------------------------------------------------------------- the server's datagrams, fast vs reference


CUBE = Path(__file__).resolve().parents[1] / "configs" / "formations" / "cube.yaml"


def reference_send_streams(sim, links: np.ndarray, cols: np.ndarray, snap: tm.Snapshot) -> None:
    """The due streams through pymavlink, one message at a time: the oracle of the batched sender
    (sim_bridge.senders.send_streams), swapped in as ``sim.send_streams``."""
    used = []
    for li, c in zip(links.tolist(), cols.tolist()):
        k, kind = divmod(li, 2)
        ln = sim.links[k][kind]
        if ln.batch is None:
            ln.batch = bytearray()
            used.append(ln)
        tm.send(ln.mav, tm.STREAMS[c], k, snap, sim.vehicles[k],
                sim.counters[k]["bad_frames"] + sim.counters[k]["malformed"])
    for ln in used:
        ln.flush()
        ln.batch = None


class Capture(asyncio.DatagramProtocol):
    def __init__(self, port: int, log: list):
        self.port, self.log = port, log

    def datagram_received(self, data, addr):
        self.log.append((self.port, addr[1], data))


async def capture_run(port_plan, fast: bool) -> list:
    f = load_formation(CUBE)
    n = f.n
    loop = asyncio.get_running_loop()
    log: list = []
    sinks = []
    for port in [port_plan.client_offboard(k) for k in range(n)] + [port_plan.gcs()]:
        tr, _ = await loop.create_datagram_endpoint(lambda p=port: Capture(p, log), local_addr=("127.0.0.1", port))
        sinks.append(tr)
    enc = mavlink2.MAVLink(None, srcSystem=245, srcComponent=190)
    sim = SimBridge(f, None, port_plan, speed=1.0, camera=False, seed=3)
    if not fast:
        sim.send_streams = lambda links, cols, snap: reference_send_streams(sim, links, cols, snap)
    await sim.start()
    sim._task.cancel()  # the test drives the clock: identical runs
    try:
        async def deliver(k: int, frame: bytes, counter: str) -> None:
            before = sim.counters[k][counter]
            sinks[k].sendto(frame, ("127.0.0.1", port_plan.vehicle_offboard(k)))
            for _ in range(2000):
                if sim.counters[k][counter] > before:
                    return
                await asyncio.sleep(0.0005)
            raise AssertionError(f"vehicle {k}: {counter} not received")

        for i in range(1250):
            if i % 5 == 0:
                before = sum(sim.counters[k]["setpoints"] for k in range(n - 1))
                for k in range(n - 1):  # the last vehicle stays on the ground
                    sp = enc.set_position_target_local_ned_encode(0, k + 1, 1, 1, 3527, 0, 0, 0, 0.5 + 0.01 * (i % 3),
                                                                  0.0, -1.0 - 0.1 * k, 0, 0, 0, 0, 0.1 * k)
                    sinks[k].sendto(sp.pack(enc), ("127.0.0.1", port_plan.vehicle_offboard(k)))
                for _ in range(2000):  # all delivered before the next step: identical runs
                    if sum(sim.counters[k]["setpoints"] for k in range(n - 1)) == before + n - 1:
                        break
                    await asyncio.sleep(0.0002)
                else:
                    raise AssertionError("setpoints not received")
            if i == 270:
                for k in range(n - 1):
                    await deliver(k, enc.command_long_encode(k + 1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0).pack(enc), "commands")
                    await deliver(k, enc.command_long_encode(k + 1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(enc), "commands")
                await deliver(1, enc.command_long_encode(2, 1, 511, 0, tm.HIL_STATE_QUATERNION, 20000, 0, 0, 0, 0, 0)
                              .pack(enc), "commands")
                await deliver(2, enc.command_long_encode(3, 1, 511, 0, tm.ATTITUDE, 4000, 0, 0, 0, 0, 0).pack(enc),
                              "commands")
            sim._step()
            await asyncio.sleep(0)
        await asyncio.sleep(0.05)
        assert all(sim.mode(k) == "OFFBOARD" and sim.armed(k) for k in range(n - 1))
        assert sim.fleet.pos[0, 2] < -0.2  # lifted off (3 s spool-up)
    finally:
        await sim.stop()
        for tr in sinks:
            tr.close()
        await asyncio.sleep(0.05)  # let the transports close before the next run binds the ports
    return log


async def test_fast_telemetry_sends_the_reference_datagrams(port_plan):
    fast = await capture_run(port_plan, True)
    ref = await capture_run(port_plan, False)
    by_port = lambda log: {p: [d for q, _, d in log if q == p] for p in {q for q, _, _ in log}}
    a, b = by_port(fast), by_port(ref)
    assert set(a) == set(b) and len(a) == 9
    for p in a:
        assert a[p] == b[p], f"port {p}"
    # and the streams are there: HIL_STATE_QUATERNION (turned on) and sequence numbers wrapped
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    msgs = [m for d in a[port_plan.client_offboard(1)] for m in (parser.parse_buffer(d) or [])]
    types = {m.get_type() for m in msgs}
    assert {"HIL_STATE_QUATERNION", "LOCAL_POSITION_NED", "COMMAND_ACK", "HEARTBEAT"} <= types
    assert len(msgs) > 300 and all(m.get_type() != "BAD_DATA" for m in msgs)


async def test_server_counts_setpoint_frames_on_the_fast_path_like_pymavlink(port_plan):
    """Good, bad-CRC, wrong-target and MAVLink 1 setpoints to one vehicle: the counters say what
    pymavlink's path says (bad CRC -> bad_frames, wrong target -> wrong_target, never a setpoint)."""
    f = load_formation(CUBE)
    loop = asyncio.get_running_loop()
    tr, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol,
                                                local_addr=("127.0.0.1", port_plan.client_offboard(0)))
    enc = mavlink2.MAVLink(None, srcSystem=245, srcComponent=190)
    enc1 = mavlink2.MAVLink(None, srcSystem=245, srcComponent=190)
    enc1.WIRE_PROTOCOL_VERSION = "1.0"
    sp = lambda target, vx: enc.set_position_target_local_ned_encode(
        0, target, 1, 1, 3527, 0, 0, 0, vx, 0, 0, 0, 0, 0, 0, 0).pack(enc)
    good = sp(1, 0.5)
    bad_crc = good[:-1] + bytes([good[-1] ^ 0x55])
    v1 = enc1.set_position_target_local_ned_encode(0, 1, 1, 1, 3527, 0, 0, 0, 0.7, 0, 0, 0, 0, 0, 0, 0).pack(
        enc1, force_mavlink1=True)
    async with SimBridge(f, None, port_plan, speed=1.0, camera=False) as sim:
        c = sim.counters[0]
        for data in (good, bad_crc, sp(2, 0.5), sp(1, 0.0), v1, good[:-4]):
            tr.sendto(data, ("127.0.0.1", port_plan.vehicle_offboard(0)))
        assert await sim.wait_for(lambda: c["datagrams"] >= 6, 5.0)
        await asyncio.sleep(0.05)
        assert c["setpoints"] == 3  # good, the all-zero one (truncated payload), MAVLink 1
        assert c["bad_frames"] == 1 and c["wrong_target"] == 1 and c["truncated"] == 1
        assert c["frames"] == 4 and c["handler_errors"] == 0
        assert sim.vehicles[0].last_setpoint.velocity[0] == pytest.approx(0.7)
    tr.close()
