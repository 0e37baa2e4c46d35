"""Pure parts of the MAVLink side: PX4 bytewise parameter encoding, the parameter table, the
type_mask rules and the telemetry scheduler (no sockets)."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from sim_bridge import telemetry as tm
from sim_bridge.params import (
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    ParamTable,
    int_to_wire,
    wire_to_int,
)
from offboard.core.setpoint import Setpoint
from offboard.core.setpoint import decode as decode_setpoint


@given(st.integers(min_value=-(2**31), max_value=2**31 - 1))
def test_int32_bytewise_roundtrip(v):
    # bit patterns of float32 NaNs cannot survive a Python float (signalling NaNs are quietened);
    # pymavlink has the same limit. PX4 integer parameters are far from these values.
    assume(((v >> 23) & 0xFF) != 0xFF)
    w = int_to_wire(v)
    assert struct.pack("<f", w) == struct.pack("<i", v)
    assert wire_to_int(w) == v


def test_param_table_set_read_and_refusals():
    changed = []
    t = ParamTable({"MAV_SYS_ID": 4}, on_change=lambda n, v: changed.append((n, v)))
    lst = t.request_list()
    assert [p.index for p in lst] == list(range(len(lst))) and all(p.count == len(lst) for p in lst)
    (sysid,) = t.request_read(b"MAV_SYS_ID\0\0\0\0\0\0", -1)
    assert sysid.kind == MAV_PARAM_TYPE_INT32 and wire_to_int(sysid.wire_value) == 4
    assert t.request_read(b"NOPE", -1) == [] and t.request_read(b"", 999) == []
    (r,) = t.set(b"COM_OBL_RC_ACT", int_to_wire(5), MAV_PARAM_TYPE_INT32)
    assert wire_to_int(r.wire_value) == 5 and changed == [("COM_OBL_RC_ACT", 5.0)]
    (r,) = t.set(b"COM_OBL_RC_ACT", int_to_wire(42), MAV_PARAM_TYPE_INT32)  # out of range
    assert wire_to_int(r.wire_value) == 5
    (r,) = t.set(b"MAV_SYS_ID", int_to_wire(9), MAV_PARAM_TYPE_INT32)  # read-only
    assert wire_to_int(r.wire_value) == 4
    (r,) = t.set(b"COM_OF_LOSS_T", math.inf, MAV_PARAM_TYPE_REAL32)
    assert r.wire_value == 1.0
    assert t.set(b"UNKNOWN_P", 1.0, MAV_PARAM_TYPE_REAL32) == []
    assert t.rejected_sets == 4 and len(changed) == 1


def _rz(yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_decode_setpoint_kinds_yaw_and_body_rotation():
    sp = decode_setpoint(1, 2503, (0, 0, 0), (1, 2, 3), (0, 0, 0), 0.5, 0.2, None)
    assert isinstance(sp, Setpoint) and sp.kind == "velocity" and sp.yaw == 0.5 and sp.yaw_rate is None
    sp = decode_setpoint(1, 1087, (0, 0, 0), (0, 0, 0), (1, 0, 0), 0.5, 0.2, None)
    assert sp.kind == "acceleration" and sp.yaw is None and sp.yaw_rate == 0.2 and sp.velocity is None
    sp = decode_setpoint(1, 2496, (1, 2, -3), (0.5, 0, 0), (0, 0, 0), 0.1, 0, None)
    assert sp.kind == "position" and sp.velocity.tolist() == [0.5, 0, 0] and sp.acceleration is None
    sp = decode_setpoint(1, 0, (1, 2, -3), (0.5, 0, 0), (0, 0, 1), 0.1, 0.3, None)  # yaw wins
    assert sp.yaw == 0.1 and sp.yaw_rate is None and sp.acceleration.tolist() == [0, 0, 1]
    sp = decode_setpoint(8, 1479, (0, 0, 0), (1, 0, -1), (0, 0, 0), 0, 0, _rz(math.pi / 2))
    assert sp.velocity == pytest.approx([0, 1, -1])
    sp = decode_setpoint(8, 3135, (0, 0, 0), (0, 0, 0), (0, 2, 0), 0, 0, _rz(math.pi / 2))
    assert sp.acceleration == pytest.approx([-2, 0, 0])


@pytest.mark.parametrize("frame,mask,vel,why", [
    (7, 3527, (1, 0, 0), "frame"), (1, 3527 | 512, (1, 0, 0), "force"), (1, 3527 | 8, (1, 0, 0), "partial"),
    (1, 3583, (1, 0, 0), "no position"), (1, 3527, (math.nan, 0, 0), "non-finite"),
    (8, 2552, (0, 0, 0), "BODY_NED"), (1, 3527 & ~2048, (1, 0, 0), "yaw"),
])
def test_decode_setpoint_refusals(frame, mask, vel, why):
    yaw_rate = math.inf if why == "yaw" else 0.0
    r = decode_setpoint(frame, mask, (0, 0, 0), vel, (0, 0, 0), 0.0, yaw_rate, np.eye(3))
    assert isinstance(r, str) and why in r


def test_stream_schedule_rates_intervals_and_no_bursts():
    s = tm.StreamSchedule(2, [tm.ONBOARD_RATES, tm.GCS_RATES])
    counts = np.zeros((2, len(tm.STREAMS)), int)
    t = 0.0
    for _ in range(10 * 125):  # 10 s on a 125 Hz tick
        t += 1 / 125
        links, cols = s.due(t)
        np.add.at(counts, (links, cols), 1)
    lpn = tm.COLUMN[tm.LOCAL_POSITION_NED]
    assert 295 <= counts[0, lpn] <= 305 and counts[1, lpn] == 0
    assert 9 <= counts[0, tm.COLUMN[tm.HEARTBEAT]] <= 11
    assert s.set_interval(0, tm.HIL_STATE_QUATERNION, 100000, t)
    assert not s.set_interval(0, 12345, 100000, t)
    s.set_interval(0, tm.LOCAL_POSITION_NED, -1, t)
    links, cols = s.due(t + 100.0)  # far behind: one message each, never a burst
    assert len(links) == len(set(zip(links.tolist(), cols.tolist())))
    assert (0, lpn) not in set(zip(links.tolist(), cols.tolist()))
