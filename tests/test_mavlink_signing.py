"""MAVLink 2 signing (docs/mavlink.md, Signing) over real UDP: the daemon's pymavlink vehicle and
the simulator both signed fly the handshake; an attacker socket (pymavlink with no key, with a
wrong key, and replaying captured signed frames) sends commands and setpoints to the simulator and
to the daemon's port: rejected, counted by reason, no effect on the vehicle; the persisted
timestamp keeps a restarted daemon accepted; key files and the config section."""

from __future__ import annotations

import asyncio
import os
import socket
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from offboard import signing  # noqa: E402
from offboard.formation_file import load_formation  # noqa: E402
from offboard.mavlink import setpoints as sps  # noqa: E402
from offboard.mavlink.link import MavlinkLink, _MAVLink  # noqa: E402
from offboard.mavlink.px4 import MavlinkVehicle, ParamError  # noqa: E402
from offboard.mavlink.signing import LinkSigning, main as signing_main, setup_signing  # noqa: E402

KEY = bytes(range(32))
WRONG = bytes(range(1, 33))
SPEED = 2.0


def write_key(path, key=KEY, mode=0o600):
    path.write_text(key.hex() + "\n")
    os.chmod(path, mode)
    return path


# ---------------------------------------------------------------- key files, timestamps, framing


def test_key_file_hex_raw_and_refusals(tmp_path):
    assert signing.load_key(write_key(tmp_path / "hex.key")) == KEY
    raw = tmp_path / "raw.key"
    raw.write_bytes(WRONG)
    os.chmod(raw, 0o600)
    assert signing.load_key(raw) == WRONG
    loose = write_key(tmp_path / "loose.key", mode=0o644)
    with pytest.raises(signing.KeyFileError, match=r"loose.key: mode 0644 lets group/other access it"):
        signing.load_key(loose)
    short = tmp_path / "short.key"
    short.write_text("abcd\n")
    os.chmod(short, 0o600)
    with pytest.raises(signing.KeyFileError, match="short.key: must hold a 32-byte key"):
        signing.load_key(short)
    with pytest.raises(signing.KeyFileError, match="missing.key"):
        signing.load_key(tmp_path / "missing.key")


def test_new_key_command_writes_0600_and_never_overwrites(tmp_path, capsys):
    p = tmp_path / "drone.key"
    assert signing_main(["--new-key", str(p)]) == 0
    assert (p.stat().st_mode & 0o777) == 0o600 and len(signing.load_key(p)) == 32
    before = p.read_text()
    assert signing_main(["--new-key", str(p)]) == 2
    assert p.read_text() == before and "exists" in capsys.readouterr().err


def test_timestamp_store_never_goes_back(tmp_path):
    store = signing.TimestampStore(tmp_path / "ts")
    now = time.time()
    assert store.initial(now) == signing.signing_timestamp(now)  # nothing persisted: the clock
    ahead = signing.signing_timestamp(now) + 500 * signing.UNITS_PER_S  # a clock that later went back
    store.save(ahead)
    assert (tmp_path / "ts").stat().st_mode & 0o777 == 0o600
    assert signing.TimestampStore(tmp_path / "ts").initial(now) == ahead + signing.RESTART_MARGIN
    later = now + 10_000
    assert signing.TimestampStore(tmp_path / "ts").initial(later) == signing.signing_timestamp(later)


def test_sign_frame_is_byte_identical_to_pymavlink():
    ref = mavlink2.MAVLink(None, srcSystem=3, srcComponent=1)
    setup_signing(ref, KEY, link_id=7, timestamp=123456789)
    plain = mavlink2.MAVLink(None, srcSystem=3, srcComponent=1)

    class State:  # the part of pymavlink's MAVLinkSigning that sign_frame uses
        secret_key, link_id, timestamp = KEY, 7, 123456789
    st = State()
    for msg_fn in (lambda m: m.heartbeat_encode(2, 12, 0, 0, 4),
                   lambda m: m.attitude_encode(1000, 0.1, -0.2, 3.0, 0.0, 0.0, 0.0),
                   lambda m: m.local_position_ned_encode(5, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0)):
        want = msg_fn(ref).pack(ref)
        got = signing.sign_frame(msg_fn(plain).pack(plain), st, msg_fn(plain).crc_extra)
        assert got == want
    assert st.timestamp == ref.signing.timestamp


def test_verify_counts_reasons_and_a_forgery_never_moves_a_stream():
    tx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    setup_signing(tx, KEY)
    forger = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    setup_signing(forger, WRONG, timestamp=tx.signing.timestamp + 10**9)  # far in the future
    rx = _MAVLink(None)
    setup_signing(rx, KEY)
    good = tx.heartbeat_encode(6, 8, 0, 0, 4).pack(tx)
    rx.decode(bytearray(good))
    for frame in (forger.heartbeat_encode(6, 8, 0, 0, 4).pack(forger), good,
                  mavlink2.MAVLink(None, 1, 191).heartbeat_encode(6, 8, 0, 0, 4).pack(mavlink2.MAVLink(None, 1, 191))):
        with pytest.raises(mavlink2.MAVError):
            rx.decode(bytearray(frame))
    assert signing.rejections(rx.signing) == {"unsigned": 1, "wrong_key": 1, "replayed": 1, "old": 0}
    rx.decode(bytearray(tx.heartbeat_encode(6, 8, 0, 0, 4).pack(tx)))  # the genuine stream goes on


# ---------------------------------------------------------------- over UDP


class Attacker:
    """A UDP socket speaking pymavlink as sysid 1 / compid 191 (the daemon's ids): no key, a
    wrong key, or raw bytes (a captured frame replayed)."""

    def __init__(self, key: bytes | None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
        if key is not None:
            setup_signing(self.mav, key)

    def send(self, addr, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), addr)

    def raw(self, addr, data: bytes) -> None:
        self.sock.sendto(data, addr)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
async def signed_sim(port_plan):
    from sim_bridge.server import SimBridge

    formation = load_formation("configs/formations/pentagon.yaml")
    async with SimBridge(formation, None, port_plan, speed=SPEED, camera=False, truth_link=False,
                         signing_key=KEY) as s:
        yield s


async def signed_vehicle(port_plan, k, store_path=None, key=KEY, url=None):
    """A signed MavlinkVehicle with its background work (HEARTBEAT, timestamp saving) running."""
    sig = LinkSigning(key, 0, None if store_path is None else signing.TimestampStore(store_path))
    url = url or f"udpin://127.0.0.1:{port_plan.client_offboard(k)}"
    v = await MavlinkVehicle.open(url, k + 1, signing=sig)
    task = asyncio.create_task(v.run())
    close = v.aclose

    async def aclose():
        task.cancel()
        await close()
        await asyncio.sleep(0.05)  # the transport's socket closes on the next loop turn
    v.aclose = aclose
    return v


def sim_rejections(sim, k):
    return {r: sim.counters[k][f"sig_{r}"] for r in signing.REASONS}


async def test_signed_handshake_and_attacks_on_the_simulator(signed_sim, port_plan):
    sim, k = signed_sim, 0
    vehicle_port = ("127.0.0.1", port_plan.vehicle_offboard(k))
    v = await signed_vehicle(port_plan, k)
    attackers = {name: Attacker(key) for name, key in (("unsigned", None), ("wrong_key", WRONG))}
    try:
        await v.wait_heartbeat(3.0)
        assert v.link.stats["sig_good"] > 0  # the simulator's telemetry is signed (fast path signed too)
        assert await v.set_param("COM_OF_LOSS_T", 1.5) == pytest.approx(1.5)
        res = await v.enter_offboard(lambda: sps.velocity((0.0, 0.0, 0.0)), climb_to=2.0, climb_speed=1.5,
                                     rate_hz=20.0, mode_timeout=3.0)
        assert res["attempts"] == 1 and sim.mode(k) == "OFFBOARD" and sim.armed(k)

        # a captured signed PARAM_SET of the daemon, replayed after the daemon set another value
        first = v.link.mav.param_set_encode(k + 1, 1, b"COM_OF_LOSS_T", 2.5, mavlink2.MAV_PARAM_TYPE_REAL32)
        v.link.send(first)
        captured = bytes(first.get_msgbuf())
        await asyncio.sleep(0.3)
        assert await v.set_param("COM_OF_LOSS_T", 2.0) == pytest.approx(2.0)

        sender = sps.SetpointSender(v, stall_timeout=1.0)
        start = sim.fleet.pos[k].copy()
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:  # the daemon holds; attackers push it up and away at 100 Hz
            sender.send(sps.velocity((0.0, 0.0, 0.0)))
            for a in attackers.values():
                tm = int(time.monotonic() * 1000) & 0xFFFFFFFF
                a.send(vehicle_port, a.mav.set_position_target_local_ned_encode(
                    tm, k + 1, 1, 1, 3527,
                    0, 0, 0, 5.0, 5.0, -3.0, 0, 0, 0, 0, 0))
                a.send(vehicle_port, a.mav.command_long_encode(k + 1, 1, mavlink2.MAV_CMD_NAV_LAND, 0,
                                                               0, 0, 0, 0, 0, 0, 0))
                a.send(vehicle_port, a.mav.param_set_encode(k + 1, 1, b"COM_OF_LOSS_T", 9.0,
                                                            mavlink2.MAV_PARAM_TYPE_REAL32))
            attackers["unsigned"].raw(vehicle_port, captured)
            await asyncio.sleep(0.02)
        await asyncio.sleep(0.3)
        push = np.array([5.0, 5.0, -3.0]) / np.linalg.norm([5.0, 5.0, -3.0])
        moved = float((sim.fleet.pos[k] - start) @ push)  # along the attackers' push (velocity holds drift)
        rej = sim_rejections(sim, k)
        assert rej["unsigned"] >= 100 and rej["wrong_key"] >= 100 and rej["replayed"] >= 50, rej
        assert moved < 1.0, (moved, sim.fleet.pos[k] - start)  # 6.6 m/s for 2 s would be 13 m
        assert sim.mode(k) == "OFFBOARD" and sim.armed(k)  # no LAND
        assert await v.get_param("COM_OF_LOSS_T") == pytest.approx(2.0)  # neither 9.0 nor the replayed 2.5
    finally:
        for a in attackers.values():
            a.close()
        await v.aclose()


async def test_attacks_on_the_daemon_port_are_rejected_and_counted(signed_sim, port_plan):
    k = 1
    v = await signed_vehicle(port_plan, k)
    daemon_port = ("127.0.0.1", port_plan.client_offboard(k))
    captured = []
    v.link.add_listener(lambda m: captured.append(bytes(m.get_msgbuf())) if m.get_type() == "HEARTBEAT" else None)
    a_none, a_wrong = Attacker(None), Attacker(WRONG)
    for a in (a_none, a_wrong):
        a.mav.srcSystem, a.mav.srcComponent = k + 1, 1  # pose as the autopilot
    try:
        await v.wait_heartbeat(3.0)
        assert v.state.mode == "HOLD" and not v.state.armed
        land_armed = lambda a: a.mav.heartbeat_encode(  # noqa: E731
            mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4,
            mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 100925440, 4)
        for _ in range(50):
            a_none.send(daemon_port, land_armed(a_none))
            a_wrong.send(daemon_port, land_armed(a_wrong))
            a_none.raw(daemon_port, captured[0])  # a signed HEARTBEAT of the simulator, again
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.2)
        st = v.link.stats
        assert st["sig_unsigned"] == 50 and st["sig_wrong_key"] == 50 and st["sig_replayed"] == 50, st
        assert v.state.mode == "HOLD" and not v.state.armed  # never believed
        assert v.link.remote is not None and v.link.remote[1] == port_plan.vehicle_offboard(k)
        assert await v.get_param("MAV_SYS_ID") == k + 1  # the link to the real vehicle still works
    finally:
        a_none.close()
        a_wrong.close()
        await v.aclose()


async def test_restart_keeps_timestamps_increasing(signed_sim, port_plan, tmp_path):
    """A daemon whose clock is behind the timestamps it used before (no RTC, clock stepped back
    30 s) is still accepted after a restart because the timestamp persisted; without the store the
    simulator rejects the restarted daemon's frames as replays. udpout: the daemon speaks first
    (over udpin it only sends after hearing the autopilot, and then adopts the newer timestamp)."""
    sim, k = signed_sim, 2
    url = f"udpout://127.0.0.1:{port_plan.vehicle_offboard(k)}"
    store = tmp_path / "drone.key.timestamp"
    ahead = signing.signing_timestamp() + 30 * signing.UNITS_PER_S
    store.write_text(f"{ahead}\n")
    v = await signed_vehicle(port_plan, k, store, url=url)
    try:
        assert v.link.mav.signing.timestamp == ahead + signing.RESTART_MARGIN
        await v.wait_heartbeat(3.0)
        assert await v.get_param("MAV_SYS_ID") == k + 1
        used = v.link.mav.signing.timestamp
    finally:
        await v.aclose()
    assert int(store.read_text()) == used  # saved at close

    v = await signed_vehicle(port_plan, k, store, url=url)  # restart: persisted + margin
    try:
        assert v.link.mav.signing.timestamp > used
        await v.wait_heartbeat(3.0)
        assert await v.get_param("MAV_SYS_ID") == k + 1
    finally:
        await v.aclose()
    assert sim_rejections(sim, k) == {r: 0 for r in signing.REASONS}

    v = await signed_vehicle(port_plan, k, None, url=url)  # the same restart without the store: the clock only
    try:
        with pytest.raises(ParamError, match="no PARAM_VALUE for MAV_SYS_ID"):
            await v.get_param("MAV_SYS_ID", timeout=0.3, retries=2)
        assert sim_rejections(sim, k)["replayed"] >= 3
    finally:
        await v.aclose()


async def test_unsigned_client_gets_nothing_done_but_signed_telemetry(signed_sim, port_plan):
    """An unsigned daemon (no key) sees the simulator's signed telemetry but pymavlink without a key
    ignores signatures: its commands are what is refused (counted as unsigned)."""
    sim, k = signed_sim, 3
    link = await MavlinkLink.open(f"udpin://127.0.0.1:{port_plan.client_offboard(k)}")
    v = MavlinkVehicle(link, k + 1)
    try:
        await v.wait_heartbeat(3.0)
        with pytest.raises(ParamError, match="no PARAM_VALUE for MAV_SYS_ID"):
            await v.get_param("MAV_SYS_ID", timeout=0.3, retries=2)
        assert sim_rejections(sim, k)["unsigned"] >= 2
    finally:
        await link.close()


# ---------------------------------------------------------------- the daemon from its config


async def test_signed_daemons_fly_the_square_from_their_configs(port_plan, tmp_path):
    """Four daemons whose configs set ``signing`` fly the square on the signed simulator; an attacker
    floods a follower's vehicle port with unsigned and wrong-key setpoints meanwhile."""
    from offboard.config import config_from_dict
    from offboard.demo.setup import swarm_documents
    from offboard.daemon import Daemon
    from offboard.safety import Mode
    from sim_bridge.server import SimBridge

    square = "configs/drones/px4-sitl/square.yaml"
    f = load_formation(square)
    key = write_key(tmp_path / "fleet.key")
    docs = swarm_documents(square, port_offset=port_plan.offset, altitude=3.0, log_dir=str(tmp_path),
                           extra={"bearings": {"max_age_s": 1.5}, "timeouts": {"link_loss_s": 5.0}}, rate_hz=25.0)
    for i, d in enumerate(docs):
        d["signing"] = {"key_file": str(key), "link_id": i + 1}
    cfgs = [config_from_dict(d) for d in docs]
    assert cfgs[0].signing.key_file == str(key) and cfgs[0].signing.timestamp_file is None
    k = 3
    a_none, a_wrong = Attacker(None), Attacker(WRONG)
    async with SimBridge(f, None, port_plan, physics_hz=125.0, signing_key=KEY) as sim:
        stop = asyncio.Event()
        ds = [Daemon(c, start_at=time.time() + 10.0, duration=60.0, stop=stop) for c in cfgs]
        tasks = [asyncio.create_task(d.run()) for d in ds]
        try:
            assert await sim.wait_for(lambda: all(d.sup.mode == Mode.FLYING for d in ds), 40.0), \
                [d.sup.mode for d in ds]
            p0 = sim.fleet.pos[k].copy()
            port = ("127.0.0.1", port_plan.vehicle_offboard(k))
            for _ in range(100):
                for a in (a_none, a_wrong):
                    a.send(port, a.mav.set_position_target_local_ned_encode(0, k + 1, 1, 1, 3527, 0, 0, 0,
                                                                            0.0, 0.0, 3.0, 0, 0, 0, 0, 0))
                await asyncio.sleep(0.01)
            rej = sim_rejections(sim, k)
            assert rej["unsigned"] >= 100 and rej["wrong_key"] >= 100, rej
            assert sim.fleet.pos[k, 2] - p0[2] < 0.5  # 3 m/s down for 1 s would be 3 m (NED z)
            assert all(d.sup.mode == Mode.FLYING for d in ds) and sim.mode(k) == "OFFBOARD"
        finally:
            stop.set()
            results = await asyncio.gather(*tasks)
            a_none.close()
            a_wrong.close()
    assert [r["exit_code"] for r in results] == [0] * f.n, results
    assert all(sim_rejections(sim, j) == {r: 0 for r in signing.REASONS} for j in range(f.n) if j != k)
    assert int((tmp_path / "fleet.key.timestamp").read_text()) > signing.signing_timestamp() - 100 * signing.UNITS_PER_S


ATTACKER = """\
import os, socket, sys
os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as m2
from offboard.mavlink.signing import setup_signing
host, port, target, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
for key in (None, bytes(range(1, 33))):
    mav = m2.MAVLink(None, srcSystem=1, srcComponent=191)
    if key is not None:
        setup_signing(mav, key)
    for _ in range(n):  # force-arm, then takeoff
        s.sendto(mav.command_long_encode(target, 1, 400, 0, 1, 21196, 0, 0, 0, 0, 0).pack(mav), (host, port))
        s.sendto(mav.command_long_encode(target, 1, 22, 0, 0, 0, 0, 0, 0, 0, 10).pack(mav), (host, port))
"""


async def test_attacker_process_cannot_arm_a_signed_vehicle(signed_sim, port_plan):
    sim, k = signed_sim, 4
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-c", ATTACKER, "127.0.0.1", str(port_plan.vehicle_offboard(k)), str(k + 1), "200",
        cwd=str(Path(__file__).resolve().parents[1]))
    assert await asyncio.wait_for(proc.wait(), 30) == 0
    await asyncio.sleep(0.5)
    rej = sim_rejections(sim, k)
    assert 200 <= rej["unsigned"] <= 400 and 200 <= rej["wrong_key"] <= 400, rej  # loopback may drop a few
    assert not sim.armed(k) and sim.mode(k) == "HOLD" and sim.counters[k]["bad_frames"] == 0
