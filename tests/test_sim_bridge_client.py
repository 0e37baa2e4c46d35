"""Shared helpers for the sim_bridge tests (no tests here): a small formation, and a pymavlink client
(``mavutil.mavlink_connection('udpin:...')``, a codec we did not write) usable from asyncio tests."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import asyncio
import time

from pymavlink import mavutil

TRIO_YAML = """\
name: trio
frame: enu
agents: [1, 2, 3]
leaders: [1, 2]
edges:
  - [3, 1, [-0.7071067811865476, -0.7071067811865476]]
  - [3, 2, [0.7071067811865476, -0.7071067811865476]]
leader_positions:
  1: [0, 0]
  2: [4, 0]
"""

OFFBOARD_MODE = 6 << 16


def trio(tmp_path):
    from offboard.formation_file import load_formation
    p = tmp_path / "trio.yaml"
    p.write_text(TRIO_YAML)
    return load_formation(p)


def main_mode(hb) -> int:
    return (hb.custom_mode >> 16) & 0xFF


class Client:
    """pymavlink over UDP, listening on ``port`` like an offboard program (udpin)."""

    def __init__(self, port: int, sysid: int = 245, compid: int = 190, host: str = "127.0.0.1"):
        self.m = mavutil.mavlink_connection(f"udpin:{host}:{port}", source_system=sysid,
                                            source_component=compid)
        self.log: list = []  # every message received, in order: (monotonic time, msg)
        self._seen = 0

    def close(self) -> None:
        self.m.close()

    def pump(self) -> None:
        while True:
            msg = self.m.recv_match(blocking=False)
            if msg is None:
                return
            if msg.get_type() != "BAD_DATA":
                self.log.append((time.monotonic(), msg))

    async def wait(self, pred, timeout: float = 5.0, *, since: int | None = None):
        """The first message with pred(msg) received after index ``since`` of the log (None: after
        everything already queued now, i.e. a fresh one)."""
        end = time.monotonic() + timeout
        if since is None:
            self.pump()
            since = len(self.log)
        start = since
        while True:
            self.pump()
            for i in range(start, len(self.log)):
                if pred(self.log[i][1]):
                    return self.log[i][1]
            start = len(self.log)
            if time.monotonic() > end:
                raise TimeoutError("no matching message within %.1f s" % timeout)
            await asyncio.sleep(0.002)

    def mark(self) -> int:
        self.pump()
        return len(self.log)

    async def wait_type(self, typ: str, timeout: float = 5.0, sysid: int | None = None, since: int | None = None,
                        **fields):
        def pred(m):
            if m.get_type() != typ or (sysid is not None and m.get_srcSystem() != sysid):
                return False
            return all(getattr(m, k) == v for k, v in fields.items())
        return await self.wait(pred, timeout, since=since)

    async def connect(self, timeout: float = 5.0):
        """Wait for the first HEARTBEAT (mavutil then knows where to send)."""
        return await self.wait_type("HEARTBEAT", timeout, since=0)

    async def command(self, cmd: int, *params: float, target: int = 1, timeout: float = 3.0) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        since = self.mark()
        self.m.mav.command_long_send(target, 1, cmd, 0, *p)
        ack = await self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, timeout, since=since)
        return ack.result

    def setpoint(self, mask: int, *, target: int = 1, frame: int = 1, pos=(0, 0, 0), vel=(0, 0, 0),
                 acc=(0, 0, 0), yaw: float = 0.0, yaw_rate: float = 0.0) -> None:
        self.m.mav.set_position_target_local_ned_send(0, target, 1, frame, mask, *pos, *vel, *acc, yaw, yaw_rate)

    async def stream(self, mask: int, period: float, stop: asyncio.Event | None = None, **kw) -> None:
        """Send one setpoint every ``period`` wall seconds until cancelled (or ``stop`` is set);
        ``kw`` may be changed while streaming through ``self.sp``."""
        self.sp = dict(mask=mask, **kw)
        while stop is None or not stop.is_set():
            self.setpoint(**self.sp)
            await asyncio.sleep(period)

    async def param(self, name: str, timeout: float = 3.0, target: int = 1):
        since = self.mark()
        self.m.mav.param_request_read_send(target, 1, name.encode(), -1)
        return await self.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, timeout, since=since)

    async def param_set(self, name: str, wire_value: float, ptype: int, timeout: float = 3.0, target: int = 1):
        since = self.mark()
        self.m.mav.param_set_send(target, 1, name.encode(), wire_value, ptype)
        return await self.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, timeout, since=since)
