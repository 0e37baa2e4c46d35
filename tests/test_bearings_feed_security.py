"""The bearing feed's network edge over real UDP sockets: loopback bind by default, the sender
allow-list, HMAC-SHA256 authenticated frames (key file permissions, unauthenticated / wrong-key /
replayed frames rejected and counted), and the sender example of docs/bearings.md run as written."""

import asyncio
import os
import re
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from offboard.bearings.sources import (AUTH_MAGIC, BearingFeedSecurity, KeyFileError, UdpBearingSource, load_key,
                                       sign)
from offboard.core.bearing_wire import encode

ROOT = Path(__file__).resolve().parents[1]
KEY = bytes(range(32))


def key_file(tmp_path, mode=0o600, text=None, name="drone1.key") -> Path:
    p = tmp_path / name
    p.write_text(KEY.hex() + "\n" if text is None else text)
    os.chmod(p, mode)
    return p


def frame(t=None, seq=None, vehicle=1, ids=(2,)):
    return encode(vehicle, time.time() if t is None else t, "ned", list(ids), np.tile([1.0, 0.0, 0.0], (len(ids), 1)),
                  seq=seq)


async def settle(src, n, timeout=3.0):
    t0 = time.time()
    while src.stats["datagrams"] < n and time.time() - t0 < timeout:
        await asyncio.sleep(0.01)
    assert src.stats["datagrams"] == n, src.stats


def frames_queued(src) -> list:
    out = []
    q = src._queue._q
    while not q.empty():
        out.append(q.get_nowait())
    return out


def sender(host="127.0.0.1") -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((host, 0))
    return s


async def test_binds_to_loopback_by_default():
    async with UdpBearingSource(port=0) as src:
        assert src._sock.getsockname()[0] == "127.0.0.1"
    assert BearingFeedSecurity().host == "127.0.0.1"


async def test_only_allowed_senders_are_heard():
    sec = BearingFeedSecurity(allowed_senders=("127.0.0.2", "127.0.1.0/24"))
    async with UdpBearingSource(port=0, observer_id=1, security=sec) as src:
        a, b, c = sender("127.0.0.1"), sender("127.0.0.2"), sender("127.0.1.7")
        for s in (a, b, c):
            s.sendto(frame(), ("127.0.0.1", src.port))
        await settle(src, 3)
        assert src.rejected_frames == {"not_allowed": 1} and "127.0.0.1" in src.last_error
        assert src.stats["frames"] == 2 and len(frames_queued(src)) == 2
        for s in (a, b, c):
            s.close()


def test_key_file_must_be_owner_only(tmp_path):
    assert load_key(key_file(tmp_path)) == KEY
    assert load_key(key_file(tmp_path, 0o400, name="ro.key")) == KEY
    for mode in (0o640, 0o604, 0o660, 0o644):
        p = key_file(tmp_path, mode, name=f"k{mode:o}.key")
        with pytest.raises(KeyFileError, match=re.escape(str(p)) + f".*mode {mode:04o}.*chmod 600"):
            load_key(p)
    with pytest.raises(KeyFileError, match="missing.key"):
        load_key(tmp_path / "missing.key")
    with pytest.raises(KeyFileError, match="hex"):
        load_key(key_file(tmp_path, text="not a key", name="text.key"))
    with pytest.raises(KeyFileError, match="too short"):
        load_key(key_file(tmp_path, text="abcd", name="short.key"))
    # the source refuses to start with a group-readable key: the error names the file
    p = key_file(tmp_path, 0o644, name="open.key")
    with pytest.raises(KeyFileError, match=re.escape(str(p))):
        UdpBearingSource(port=0, security=BearingFeedSecurity(key_file=str(p), require_auth=True))


@pytest.mark.parametrize("kw,field", [
    (dict(host="localhost"), "bearings.host"),
    (dict(host="10.0.0.300"), "bearings.host"),
    (dict(allowed_senders="10.0.0.1"), "bearings.allowed_senders"),
    (dict(allowed_senders=("10.0.0.1", "camera")), r"bearings.allowed_senders\[1\]"),
    (dict(require_auth=True), "bearings.require_auth"),
    (dict(require_auth="yes", key_file="k"), "bearings.require_auth"),
    (dict(replay_window_s=0), "bearings.replay_window_s"),
    (dict(replay_window_s=float("nan")), "bearings.replay_window_s"),
    (dict(key_file=""), "bearings.key_file"),
])
def test_security_settings_name_the_bad_field(kw, field):
    with pytest.raises(ValueError, match=field):
        BearingFeedSecurity(**kw)


def test_security_from_yaml_keys():
    sec = BearingFeedSecurity.from_dict({"host": "0.0.0.0", "allowed_senders": ["192.168.1.20"], "key_file": "/k",
                                         "require_auth": True, "replay_window_s": 1.0})
    assert sec.allowed_senders == ("192.168.1.20",) and sec.require_auth
    with pytest.raises(ValueError, match="bearings.allowed_sender: unknown key"):
        BearingFeedSecurity.from_dict({"allowed_sender": []})


async def test_authenticated_feed_rejects_and_counts_unsigned_wrong_key_and_replayed(tmp_path):
    sec = BearingFeedSecurity(key_file=str(key_file(tmp_path)), require_auth=True, replay_window_s=1.0)
    async with UdpBearingSource(port=0, observer_id=1, security=sec) as src:
        tx, dst = sender(), ("127.0.0.1", src.port)
        now = time.time()
        good = sign(KEY, frame(now, seq=10))
        sends = [
            frame(now, seq=11),                                  # unauthenticated
            sign(bytes(32), frame(now, seq=12)),                 # wrong key
            good[:-1] + bytes([good[-1] ^ 1]),                   # tampered payload
            AUTH_MAGIC + b"short",                               # truncated tag
            sign(KEY, frame(now, seq=None)),                     # no seq: cannot be replay-checked
            sign(KEY, frame(now, seq=13, vehicle=2)),            # valid signature, invalid frame
            sign(KEY, encode(1, now, "ned", [2], [[2.0, 0, 0]], seq=14)),  # every bearing invalid (emptied)
            good,                                                # accepted (seq 10: 13, 14 did not advance it)
            good,                                                # the same datagram again: replayed
            sign(KEY, frame(now, seq=9)),                        # older counter: replayed
            sign(KEY, frame(now - 5.0, seq=20)),                 # outside the replay window
            sign(KEY, frame(now, seq=21)),                       # accepted
        ]
        for d in sends:
            tx.sendto(d, dst)
        await settle(src, len(sends))
        assert src.rejected_frames == {"unauthenticated": 1, "bad_signature": 3, "replayed": 4,
                                       "wrong_observer": 1}, src.rejected_frames
        assert src.stats["frames"] == 2 and len(frames_queued(src)) == 2
        assert src.stats["emptied"] == 1 and src.rejected_bearings == {"non_unit": 1}
        tx.close()


async def test_optional_auth_accepts_unsigned_but_still_checks_signed(tmp_path):
    sec = BearingFeedSecurity(key_file=str(key_file(tmp_path)), require_auth=False)
    async with UdpBearingSource(port=0, observer_id=1, security=sec) as src:
        tx, dst = sender(), ("127.0.0.1", src.port)
        tx.sendto(frame(), dst)
        tx.sendto(sign(bytes(32), frame(seq=1)), dst)
        tx.sendto(sign(KEY, frame(seq=2)), dst)
        await settle(src, 3)
        assert src.rejected_frames == {"bad_signature": 1} and src.stats["frames"] == 2
        tx.close()


def _doc_sender() -> str:
    text = (ROOT / "docs" / "bearings.md").read_text()
    m = re.search(r"### Authenticated sender.*?```python\n(.*?)```", text, re.S)
    assert m, "docs/bearings.md: section 'Authenticated sender' with a python block"
    return m.group(1)


async def test_the_documented_sender_reaches_an_authenticated_feed(tmp_path):
    code = _doc_sender()
    assert len(code.strip().splitlines()) <= 10
    assert set(re.findall(r"^import (.*)$", code, re.M)[0].replace(" ", "").split(",")) <= {"hmac", "json", "socket", "time"}
    kf = key_file(tmp_path, name="drone3.key")
    sec = BearingFeedSecurity(key_file=str(kf), require_auth=True, allowed_senders=("127.0.0.1",))
    async with UdpBearingSource(port=0, observer_id=3, security=sec) as src:
        code = code.replace("/etc/offboard/drone3.key", str(kf)).replace('"192.168.1.50", 15542', f'"127.0.0.1", {src.port}')

        class Done(Exception):
            pass

        calls = []

        def detect():
            if len(calls) == 3:
                raise Done
            calls.append(1)
            time.sleep(0.01)
            return [(2, (1.0, 0.0, 0.0)), (4, (0.0, 1.0, 0.0))]

        with pytest.raises(Done):
            exec(code, {"detect": detect})
        await settle(src, 3)
        got = frames_queued(src)
        assert src.rejected_total == 0 and len(got) == 3 and [m.neighbour for m in got[0]] == [2, 4]


def test_flood_budget_keeps_a_proven_sender_whole_and_counts_every_datagram():
    """A flood at 100x the camera rate from one sender (timestamps simulated, no clock): the real
    camera, proven by its first valid frame, keeps every frame; every flood datagram is counted once,
    either by its validation reason or as rate_limited (dropped before parsing)."""
    src = UdpBearingSource(port=0, observer_id=1, neighbours=[2, 3], max_age_s=0.5, max_future_s=0.05)
    queued = []
    src._queue = type("Q", (), {"put": lambda self, f: queued.append(f)})()
    cam, flood = ("127.0.0.1", 40000), ("127.0.0.1", 40001)
    t0 = 1000.0
    src.datagram(frame(t0, ids=(2, 3)), cam, t0)  # the camera's first frame proves it
    bad = [b"{", frame(t0, vehicle=4), encode(1, t0, "ned", [2], [[2.0, 0.0, 0.0]])]  # bad_json, wrong_observer, non_unit
    n_flood, n_real = 0, 0
    for i in range(30000):  # 10 s at 3000/s
        now = t0 + i / 3000.0
        src.datagram(bad[i % 3].replace(b'"t":1000.0', f'"t":{now}'.encode()), flood, now)
        n_flood += 1
        if i % 100 == 0:
            src.datagram(frame(now, ids=(2, 3)), cam, now)
            n_real += 1
    assert len(queued) == n_real + 1  # no real frame displaced
    assert src.stats["datagrams"] == n_flood + n_real + 1
    assert src.stats["frames"] + src.stats["emptied"] + sum(src.rejected_frames.values()) == src.stats["datagrams"]
    limited = src.rejected_frames["rate_limited"]
    checked = n_flood - limited
    assert abs(checked - (300 + 600 * 10)) <= 2, checked  # burst + 600/s shared by unproven senders
    assert src.rejected_frames["bad_json"] + src.rejected_frames["wrong_observer"] + src.rejected_bearings["non_unit"] == checked


def test_for_drone_builds_the_feed_of_a_drone_config():
    from offboard.config import config_from_dict
    from offboard.demo.setup import swarm_documents

    doc = swarm_documents(ROOT / "configs" / "drones" / "px4-sitl" / "square.yaml", port_offset=7)[2]
    cfg = config_from_dict(doc)
    src = UdpBearingSource.for_drone(cfg)
    assert src.observer_id == cfg.vehicle.id and src.neighbours == tuple(cfg.neighbours)
    assert (src.max_age_s, src.max_future_s) == (cfg.bearings.max_age_s, cfg.bearings.max_future_s)
    assert src.port == cfg.bearings.port and src.bind_host == cfg.bearings.host


async def test_a_proven_camera_gets_a_lane_a_flood_cannot_fill():
    """While the daemon does not read (a starved process), a flood from another socket fills the
    feed's buffer until the kernel drops; the proven camera's frames wait in their own lane."""
    async with UdpBearingSource(port=0, observer_id=1) as src:
        cam, flood = sender(), sender()
        dst = ("127.0.0.1", src.port)
        cam.sendto(frame(), dst)
        await settle(src, 1)
        assert src.stats["lanes"] == 1
        loop = asyncio.get_running_loop()
        lane = next(iter(src._lanes.values()))
        loop.remove_reader(lane.fileno())  # nobody reads for a while
        if src._rest is not None:
            src._rest.cancel()
        loop.remove_reader(src._sock.fileno())
        junk = b"{\"type\":\"bearings\",\"v\":1,\"vehicle\":1,\"t\":0,\"frame\":\"enu\",\"bearings\":[" + b" " * 900 + b"]}"
        flood.setblocking(False)
        sent = 0
        for _ in range(20000):  # ~20 MB: far beyond the 4 MiB receive buffer
            try:
                flood.sendto(junk, dst)
                sent += 1
            except BlockingIOError:
                await asyncio.sleep(0)
        for _ in range(10):
            cam.sendto(frame(), dst)
        src._drain(src._sock)
        while src._sock is not None and src.stats["datagrams"] < 1 + sent:
            before = src.stats["datagrams"]
            src._drain(src._sock)
            if src.stats["datagrams"] == before:
                break
        src._drain(lane)
        assert src.refresh_kernel_drops() > 0  # the flood overflowed its buffer
        assert src.stats["frames"] == 11  # and no camera frame was lost
        cam.close()
        flood.close()


async def test_stamps_are_judged_at_arrival_not_when_a_stalled_daemon_reads():
    """A frame stamped 1 s ahead that sat 1 s in the socket (a stalled daemon) is still future:
    the kernel's arrival stamp is the feed's now (found by the full-size flood benchmark)."""
    async with UdpBearingSource(port=0, observer_id=1, max_age_s=0.5, max_future_s=0.05) as src:
        loop = asyncio.get_running_loop()
        if src._rest is not None:
            src._rest.cancel()
        loop.remove_reader(src._sock.fileno())
        tx = sender()
        tx.sendto(frame(time.time() + 1.0), ("127.0.0.1", src.port))
        time.sleep(1.0)  # the event loop is stalled
        src._drain(src._sock)
        assert src.rejected_frames == {"future": 1} and src.stats["frames"] == 0
        tx.close()
