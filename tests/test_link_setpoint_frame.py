"""The precompiled SET_POSITION_TARGET_LOCAL_NED layout against pymavlink's own encoder: the same
bytes for every setpoint kind, yaw usage, frame, sequence number and ids; a signed link goes
through pymavlink and still verifies."""

from __future__ import annotations

import os

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from offboard.core.setpoint import Setpoint  # noqa: E402
from offboard.mavlink import setpoints as sps  # noqa: E402
from offboard.mavlink.setpoint_frame import PackedSetpoint  # noqa: E402

f32 = st.one_of(st.floats(-1e6, 1e6, width=32), st.sampled_from([0.0, -0.0, 1e-30]))
vec = st.lists(f32, min_size=3, max_size=3).map(lambda v: np.array(v, float))
yaw = st.one_of(st.none(), f32)


@st.composite
def setpoints(draw):
    kind = draw(st.sampled_from(["velocity", "acceleration", "position", "position_velocity"]))
    frame = draw(st.sampled_from(["local_ned", "body_ned"]))
    y, rate = draw(yaw), None
    if y is None and kind in ("velocity", "acceleration"):
        rate = draw(yaw)
    build = {"velocity": lambda: Setpoint.vel(draw(vec), yaw=y, yaw_rate=rate, frame=frame),
             "acceleration": lambda: Setpoint.acc(draw(vec), yaw=y, yaw_rate=rate, frame=frame),
             "position": lambda: Setpoint.pos(draw(vec), yaw=y, frame=frame),
             "position_velocity": lambda: Setpoint.pos_vel(draw(vec), draw(vec), yaw=y, frame=frame)}
    return build[kind]()


def packed(sp, ts, tc, boot) -> PackedSetpoint:
    vec9 = sps._plainly_sendable(sp)
    assert vec9 is not None
    return PackedSetpoint(boot, ts, tc, sps.FRAMES[sp.frame], sps.type_mask(sp), *vec9, sp.yaw or 0.0,
                          sp.yaw_rate or 0.0)


@settings(max_examples=400, deadline=None)
@given(sp=setpoints(), seq=st.integers(0, 255), src=st.integers(1, 255), comp=st.integers(0, 255),
       ts=st.integers(0, 255), tc=st.integers(0, 255), boot=st.integers(0, 0xFFFFFFFF))
def test_bytes_equal_pymavlinks_encoder(sp, seq, src, comp, ts, tc, boot):
    mav = mavlink2.MAVLink(None, srcSystem=src, srcComponent=comp)
    mav.seq = seq
    want = sps.encode(sp, mav, ts, tc, boot).pack(mav)
    assert packed(sp, ts, tc, boot).pack(mav) == want


def test_an_all_zero_payload_keeps_one_byte_as_pymavlink_does():
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    p = PackedSetpoint(0, 0, 0, 0, 0, *([0.0] * 11))
    assert p.pack(mav) == p.message(mav).pack(mav) and p.pack(mav)[1] == 1


def test_a_signed_link_signs_the_packed_setpoint():
    key = bytes(range(32))
    tx, rx = mavlink2.MAVLink(None, srcSystem=3, srcComponent=191), mavlink2.MAVLink(None, srcSystem=1)
    for m in (tx, rx):
        m.signing.secret_key, m.signing.link_id, m.signing.timestamp = key, 0, 1
    tx.signing.sign_outgoing = True
    sp = sps.velocity((1.0, -2.0, 0.5), yaw=0.25)
    data = packed(sp, 1, 1, 1234).pack(tx)
    assert data[2] & mavlink2.MAVLINK_IFLAG_SIGNED
    got = rx.parse_buffer(data)
    assert got and got[0].get_type() == "SET_POSITION_TARGET_LOCAL_NED" and rx.signing.goodsig_count == 1
    assert (got[0].vx, got[0].vy, got[0].yaw, got[0].type_mask) == (1.0, -2.0, 0.25, 2503)


def test_unusual_but_valid_setpoints_still_go_out_through_pymavlink():
    sp = Setpoint("velocity", velocity=[1, 2, 3])  # a list, ints: valid for check(), not the fast layout
    assert sps._plainly_sendable(sp) is None and sps.checked(sp) is sp
