"""MAVLink dispatch: what the simulator does with each message a vehicle's link receives
(SET_POSITION_TARGET_LOCAL_NED to the commander, COMMAND_LONG/COMMAND_INT, the PARAM protocol,
stream-rate and message requests). Replies go out on the receiving link."""

from __future__ import annotations

import logging
import math

from offboard.core.setpoint import MAV_FRAME_BODY_NED, MAV_FRAME_LOCAL_NED
from offboard.core.setpoint import decode as decode_setpoint
from sim_bridge import telemetry as tm
from sim_bridge.commander import ACCEPTED, DENIED, FAILED
from sim_bridge.links import Link, addressed

log = logging.getLogger("sim_bridge.dispatch")

MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
MAV_CMD_GET_HOME_POSITION = 410


class Dispatcher:
    """Handles the messages of every link of ``sim`` (a SimBridge: its clock ``t``, ``vehicles``
    (commanders), ``params``, stream ``schedule``, ``snapshot()``, ``body_to_ned(k)``).

    ``pushed_key[k]``: the raw fields of the last LOCAL_NED setpoint pushed into vehicle k's delay
    line; the same setpoint again (MAVSDK re-sends every 50 ms) is proof of life only."""

    def __init__(self, sim):
        self.sim = sim
        self.pushed_key: list[tuple | None] = [None] * sim.n
        self.handling_key: tuple | None = None  # the fields of the setpoint being handled now

    def for_me(self, link: Link, target_system: int, target_component: int, broadcast_ok: bool) -> bool:
        if addressed(link.k, target_system, target_component, broadcast_ok):
            return True
        link.counters["wrong_target"] += 1
        return False

    def handle(self, link: Link, m) -> None:
        sim = self.sim
        typ = m.get_type()
        k = link.k
        if typ == "SET_POSITION_TARGET_LOCAL_NED":
            self.handle_setpoint(link, m.target_system, m.target_component, m.coordinate_frame, m.type_mask,
                                 m.x, m.y, m.z, m.vx, m.vy, m.vz, m.afx, m.afy, m.afz, m.yaw, m.yaw_rate)
        elif typ in ("COMMAND_LONG", "COMMAND_INT"):
            if not self.for_me(link, m.target_system, m.target_component, True):
                return
            if typ == "COMMAND_LONG":
                p = [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7]
            else:
                p = [m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z]
            self.command(link, m, p)
        elif typ in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            if not self.for_me(link, m.target_system, m.target_component, False):
                return
            table = sim.params[k]
            if typ == "PARAM_REQUEST_LIST":
                replies = table.request_list()
            elif typ == "PARAM_REQUEST_READ":
                replies = table.request_read(m.param_id, m.param_index)
            else:
                replies = table.set(m.param_id, m.param_value, m.param_type)
            for r in replies:
                link.mav.param_value_send(r.name.encode(), r.wire_value, r.kind, r.count, r.index)
        else:
            link.counters["other_messages"] += 1

    def handle_setpoint(self, link: Link, target_system: int, target_component: int, frame: int, mask: int,
                        x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate) -> None:
        """SET_POSITION_TARGET_LOCAL_NED's fields (from pymavlink or the fast decoder)."""
        sim = self.sim
        if not self.for_me(link, target_system, target_component, False):
            return
        k = link.k
        v = sim.vehicles[k]
        key = None
        if frame == MAV_FRAME_LOCAL_NED:
            key = (mask, x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate)
            if key == self.pushed_key[k] and v.mode == "OFFBOARD" and v.armed:
                # the same setpoint again (MAVSDK re-sends every 50 ms): proof of life only,
                # the delay line already holds it
                link.counters["setpoints"] += 1
                v.on_setpoint(sim.t, v.last_setpoint, apply=False)
                return
        body = sim.body_to_ned(k) if frame == MAV_FRAME_BODY_NED else None
        sp = decode_setpoint(frame, mask, (x, y, z), (vx, vy, vz), (afx, afy, afz), yaw, yaw_rate, body)
        if isinstance(sp, str):
            link.counters["setpoints_ignored"] += 1
            v.ignored_setpoints += 1
            log.debug("vehicle %d: setpoint ignored: %s", k + 1, sp)
            return
        link.counters["setpoints"] += 1
        self.handling_key = key
        try:
            v.on_setpoint(sim.t, sp)
        finally:
            self.handling_key = None

    def command(self, link: Link, m, p: list[float]) -> None:
        sim = self.sim
        k = link.k
        cmd = m.command
        link.counters["commands"] += 1
        then_send = None
        if cmd == MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id = int(p[0]) if math.isfinite(p[0]) else -1
            if msg_id == tm.HEARTBEAT or not math.isfinite(p[1]):
                result = FAILED  # PX4 refuses to change the HEARTBEAT rate
            else:
                ok = sim.schedule.set_interval(2 * k + link.kind, msg_id, p[1], sim.t)
                result = ACCEPTED if ok else FAILED
        elif cmd == MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(p[0]) if math.isfinite(p[0]) else -1
            result = ACCEPTED if msg_id in tm.REQUESTABLE else DENIED
            then_send = msg_id if result == ACCEPTED else None
        elif cmd == MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result, then_send = ACCEPTED, tm.AUTOPILOT_VERSION
        elif cmd == MAV_CMD_GET_HOME_POSITION:
            result, then_send = ACCEPTED, tm.HOME_POSITION
        else:
            result = sim.vehicles[k].command(sim.t, cmd, p)
            # HEARTBEAT first, so a client's armed()/flight_mode() is fresh when the ACK arrives
            tm.send(link.mav, tm.HEARTBEAT, k, sim.snapshot(), sim.vehicles[k])
        link.mav.command_ack_send(cmd, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        if then_send is not None:
            tm.send(link.mav, then_send, k, sim.snapshot(), sim.vehicles[k])
