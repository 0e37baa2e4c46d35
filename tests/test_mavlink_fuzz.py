"""Hostile MAVLink (benchmarks/mavlink_fuzz.py, smaller) at the simulator's ports and at a flying
follower's autopilot port: nothing crashes, memory stays bounded, the daemon's stream keeps its
target, neither the daemon nor the simulator sends anything to the garbage sender, foreign
commands change nothing, the formation keeps its error."""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest

from benchmarks import mavlink_fuzz as fz


N = 40_000
RATE = 4000.0


def test_generator_covers_every_kind_and_is_seeded():
    from pymavlink.dialects.v20 import common as m
    a, b = fz.pool(3, 3, 400), fz.pool(3, 3, 400)
    assert a == b
    assert {k for _, k in a} == set(fz.KINDS)
    mav = m.MAVLink(None)
    mav.robust_parsing = True
    got = {}
    for data, kind in a:
        mav.buf, mav.buf_index = bytearray(), 0
        for msg in mav.parse_buffer(data) or []:
            got.setdefault(kind, set()).add(msg.get_type())
    assert got["bad_crc"] == {"BAD_DATA"}
    assert "SET_POSITION_TARGET_LOCAL_NED" in got["setpoint_foreign"]
    assert "COMMAND_LONG" in got["disarm_foreign"] and "HEARTBEAT" in got["heartbeat_foreign"]
    assert any(t.startswith("UNKNOWN_") for t in got["unknown_id"])


@pytest.fixture(scope="module")
def flight():
    return asyncio.run(fz.fly(N, RATE, settle=10.0, seed=4, progress=lambda *a: None))


def test_no_crash(flight):
    assert flight["exit_codes"] == [0, 0, 0, 0], flight.get("stderr")
    assert flight["sim_alive"]
    assert flight["fuzz"]["sender"]["sent"] == N


def test_memory_bounded(flight):
    f = flight["fuzz"]
    assert f["daemon_rss_mb"][1] - f["daemon_rss_mb"][0] < 30.0, f["daemon_rss_mb"]
    assert f["sim_rss_mb"][1] - f["sim_rss_mb"][0] < 30.0, f["sim_rss_mb"]


def test_stream_target_unchanged(flight):
    f = flight["fuzz"]
    peers = list(f["daemon_peer_for_vehicle"])
    assert len(peers) == 1 and peers[0] != "null", peers  # one address for its vehicle all along
    fuzz_ports = {a[1] for a in f["sender"]["addresses"]}
    assert json.loads(peers[0])[1] not in fuzz_ports
    back = [f["sender"]["received_sim_socket"], f["sender"]["received_daemon_socket"]]
    assert sum(int(b.get(str(fz.SETPOINT_ID), 0)) for b in back) == 0, back
    sim = f["sim"][fz.FOLLOWER]
    assert sim.get("setpoints", sim.get("frames", 0)) > 0, sim  # the simulator kept hearing the daemon
    assert f["daemon_link"].get("bad_crc", 0) + f["daemon_link"].get("parse_errors", 0) > 0, f["daemon_link"]


def test_foreign_commands_had_no_effect(flight):
    f = flight["fuzz"]
    assert f["not_offboard_armed"] == {}, f["not_offboard_armed"]
    assert flight["modes_after"] == ["OFFBOARD"] * 4 and all(flight["armed_after"])
    assert f["daemon_mode"] == flight["calm"]["daemon_mode"]


def test_formation_keeps_its_error(flight):
    c, f = flight["calm"], flight["fuzz"]
    assert np.isfinite(f["truth_error_median"])
    assert f["truth_error_median"] <= 1.5 * c["truth_error_median"] + 0.1, (c["truth_error_median"],
                                                                             f["truth_error_median"])


def test_daemon_sends_nothing_to_the_garbage_sender(flight):
    # the daemon's link follows only its autopilot (offboard/mavlink/link.py, follow): foreign
    # HEARTBEATs and frames never move where its stream and its own HEARTBEAT go
    f = flight["fuzz"]
    assert f["sender"]["received_daemon_socket"] == {}, f["sender"]["received_daemon_socket"]
    assert f["daemon_remote"][0] == f["daemon_remote"][1], f["daemon_remote"]


def test_simulator_sends_nothing_to_the_garbage_sender(flight):
    # the simulator's links follow only a client addressing the vehicle (sim_bridge/links.py):
    # frames for sysid 200, other vehicles' HEARTBEATs and garbage never take its telemetry
    f = flight["fuzz"]
    assert f["sender"]["received_sim_socket"] == {}, f["sender"]["received_sim_socket"]
    assert sum(s.get("peer_refused", 0) for s in f["sim"]) > 0, f["sim"]
