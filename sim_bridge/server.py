"""The simulator process: N PX4-like vehicles behind real MAVLink 2 UDP links, one asyncio loop.
``SimBridge`` builds the parts (sim_bridge/parts.py) and a commander per vehicle, opens the links
(sim_bridge/links.py, messages to sim_bridge/dispatch.py) and PX4 SIH's display link, and steps
everything on the simulator clock (sim_bridge/clock.py): physics, failsafe timers, the setpoint
delay line, telemetry (sim_bridge/senders.py) and the camera.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections import Counter

import numpy as np

from offboard import signing
from offboard.core.ports import PortPlan
from offboard.core.rotation import to_dcm
from sim_bridge import telemetry as tm
from sim_bridge.clock import run_physics_clock
from sim_bridge.commander import Commander, Setpoint
from sim_bridge.dispatch import Dispatcher
from sim_bridge.links import GCS_LINK, OFFBOARD_LINK, Link
from sim_bridge.params import ParamTable
from sim_bridge.parts import Parts
from sim_bridge.senders import TruthLink, send_streams

log = logging.getLogger("sim_bridge.server")

# physics limit fields driven by PX4 parameters (name in VehicleLimits, scale from the param's unit)
PARAM_TO_LIMIT = {
    "MPC_XY_VEL_MAX": "mpc_xy_vel_max",
    "MPC_Z_VEL_MAX_UP": "mpc_z_vel_max_up",
    "MPC_Z_VEL_MAX_DN": "mpc_z_vel_max_dn",
    "MPC_ACC_HOR_MAX": "mpc_acc_hor_max",
    "MPC_ACC_UP_MAX": "mpc_acc_up_max",
    "MPC_ACC_DOWN_MAX": "mpc_acc_down_max",
    "MPC_TILTMAX_AIR": "mpc_tiltmax_air_deg",
    "MPC_LAND_SPEED": "land_speed",
}


class SimBridge:
    """N PX4-like vehicles. ``async with SimBridge(formation, world, port_plan) as sim: ...``

    ``world`` is a sim_bridge.world_config.WorldConfig (None: WorldConfig.default(formation, n)).
    ``speed`` scales sim time against the wall clock (2.0: twice as fast as real time).
    """

    def __init__(self, formation, world=None, port_plan: PortPlan | None = None, speed: float = 1.0, *,
                 estimate_error: bool = True, delay: bool = True, camera: bool = True,
                 physics_hz: float = 250.0, peer_timeout_s: float = 3.0, host: str = "127.0.0.1",
                 seed: int = 0, truth_link: bool = True, signing_key: bytes | None = None,
                 signing_link_id: int = 0):
        if not (speed > 0 and math.isfinite(speed)):
            raise ValueError(f"speed: must be a positive number, got {speed!r}")
        self.formation = formation
        n = formation.n
        if not 1 <= n <= 250:
            raise ValueError(f"{formation.source}: {n} vehicles; MAVLink system ids 1..250 allow at most 250")
        self.n = n
        if world is None:
            from sim_bridge.world_config import WorldConfig
            world = WorldConfig.default(formation, n)
        self.world = world
        self.port_plan = port_plan or PortPlan()
        self.speed = float(speed)
        self.dt = 1.0 / float(physics_hz)
        # telemetry is scheduled on a ~125 Hz tick (every 2nd step at 250 Hz): one attitude and
        # estimate evaluation serves all messages due in that tick (<= 8 ms timing jitter)
        self._tele_every = max(1, int(round(physics_hz / 125.0)))
        self.peer_timeout_s = float(peer_timeout_s)
        if signing_key is not None and len(signing_key) != signing.KEY_BYTES:
            raise ValueError(f"signing_key: must be {signing.KEY_BYTES} bytes, got {len(signing_key)}")
        self.signing_key = signing_key  # MAVLink 2 signing of every vehicle link (docs/mavlink.md, Signing)
        self.signing_link_id = int(signing_link_id)
        self.host = host
        self.counters: list[Counter] = [Counter() for _ in range(n)]
        self.t = 0.0
        self.steps = 0
        self.max_lag_s = 0.0  # worst lag behind the real-time schedule (s of wall time)
        self.busy_s = 0.0     # wall time spent stepping (physics, timers, telemetry, camera)
        self.stalls = 0       # times the clock fell > 0.2 s sim behind and was re-based
        self._build(estimate_error, delay, camera, seed)
        self.links: list[list[Link]] = []
        self.want_truth_link = bool(truth_link)
        self.truth_link: TruthLink | None = None  # the SIH display link, open while running
        self._task: asyncio.Task | None = None

    # ---- construction --------------------------------------------------------------------------
    def _build(self, estimate_error: bool, delay: bool, camera: bool, seed: int) -> None:
        self.parts = Parts(self.world, self.formation, self.n, estimate_error=estimate_error, delay=delay,
                           camera=camera, seed=seed)
        self.fleet = self.parts.fleet
        self.deadlines = np.full(self.n, math.inf)
        self.dispatch = Dispatcher(self)
        self.params = [ParamTable({"MAV_SYS_ID": k + 1},
                                  on_change=self._param_changed_cb(k)) for k in range(self.n)]
        self._push_limits_to_params()
        for name, value in getattr(self.world, "params", ()):  # the world's PX4 parameters at start
            if name in PARAM_TO_LIMIT:
                self.parts.set_limits(**{PARAM_TO_LIMIT[name]: value})
            for p in self.params:
                p.set_local(name, value)
        self.vehicles = [Commander(k, self.fleet, self.params[k], self.parts.home_ned[k], self.deadlines,
                                   self._apply_setpoint, airborne=bool(self.parts.airborne[k]), t=0.0,
                                   on_leave_offboard=self._leave_offboard)
                         for k in range(self.n)]
        for k, v in enumerate(self.vehicles):
            v._home_amsl = float(self.parts.home_lla[k, 2])
        self.schedule = tm.StreamSchedule(2 * self.n, [tm.ONBOARD_RATES, tm.GCS_RATES] * self.n,
                                          rng=np.random.default_rng(seed))
        self._att_cache: tuple[int, np.ndarray] | None = None
        # the due telemetry streams -> datagrams; tests swap in pymavlink's per-message sender (same bytes)
        self.send_streams = lambda links, cols, snap: send_streams(links, cols, snap, self.links, self.counters,
                                                                   self.vehicles)

    def _push_limits_to_params(self) -> None:
        limits = self.fleet.limits
        for name, field in PARAM_TO_LIMIT.items():
            for p in self.params:
                p.set_local(name, float(getattr(limits, field)))

    def _param_changed_cb(self, k: int):
        def changed(name: str, value: float) -> None:
            if name in PARAM_TO_LIMIT:
                # Fleet has one VehicleLimits for all vehicles: the change applies fleet-wide and
                # every vehicle's table follows, so what a client reads back is what flies.
                self.parts.set_limits(**{PARAM_TO_LIMIT[name]: value})
                for p in self.params:
                    p.set_local(name, value)
            self.vehicles[k]._reschedule(self.t)
        return changed

    # ---- lifecycle -----------------------------------------------------------------------------
    async def __aenter__(self) -> SimBridge:
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.stop()

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        pp = self.port_plan
        try:
            for k in range(self.n):
                pair = []
                for kind, local, remote in ((OFFBOARD_LINK, pp.vehicle_offboard(k), pp.client_offboard(k)),
                                            (GCS_LINK, pp.vehicle_gcs(k), pp.gcs())):
                    _, proto = await loop.create_datagram_endpoint(
                        lambda kind=kind, remote=remote, k=k: Link(self.dispatch, k, kind, (self.host, remote),
                                                                   self.counters[k], self.peer_timeout_s,
                                                                   self.signing_key, self.signing_link_id),
                        local_addr=(self.host, local))
                    pair.append(proto)
                self.links.append(pair)
        except OSError as exc:
            self._close_links()
            raise OSError(f"sim_bridge: cannot bind UDP port: {exc}") from None
        if self.want_truth_link:
            try:
                self.truth_link = TruthLink(self.host, [pp.truth(k) for k in range(self.n)])
            except OSError:
                self._close_links()
                raise
            self.truth_link.next_t = self.t
        self._task = asyncio.create_task(run_physics_clock(self), name="sim_bridge physics")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None
        self._close_links()

    def _close_links(self) -> None:
        if self.truth_link is not None:
            self.truth_link.close()
            self.truth_link = None
        for pair in self.links:
            for ln in pair:
                if ln.transport is not None:
                    ln.transport.close()
        self.links = []

    async def run(self, duration: float | None = None) -> None:
        """Run until cancelled, or for ``duration`` sim seconds."""
        if duration is None:
            await asyncio.Event().wait()
        await self.wait_sim(duration)

    # ---- accessors for tests and tools ---------------------------------------------------------
    def mode(self, k: int) -> str:
        return self.vehicles[k].mode

    def armed(self, k: int) -> bool:
        return self.vehicles[k].armed

    def sysid(self, k: int) -> int:
        return k + 1

    async def wait_sim(self, seconds: float) -> None:
        """Sleep until the simulator clock advanced by ``seconds``."""
        end = self.t + seconds
        while self.t < end:
            if self._task is not None and self._task.done():
                self._task.result()
                raise RuntimeError("physics task ended")
            await asyncio.sleep(min(0.01, max(0.001, (end - self.t) / self.speed)))

    async def wait_for(self, predicate, timeout_sim: float, poll: float = 0.01) -> bool:
        """Wait until ``predicate()`` holds or ``timeout_sim`` sim seconds passed; returns it."""
        end = self.t + timeout_sim
        while not predicate():
            if self.t >= end:
                return bool(predicate())
            await asyncio.sleep(poll)
        return True

    # ---- physics step --------------------------------------------------------------------------
    def _step(self) -> None:
        dt = self.dt
        t_next = (self.steps + 1) * dt
        parts = self.parts
        released = parts.delay.due_arrays(t_next)
        if released is not None:
            ks, kinds, rows = released
            vehicles = self.vehicles
            ok = np.array([vehicles[k].mode == "OFFBOARD" for k in ks.tolist()]) & self.fleet.armed[ks]
            if not ok.all():  # released after the vehicle left OFFBOARD: drop, clear its line
                for k in ks[~ok].tolist():
                    self._leave_offboard(k)
                ks, kinds, rows = ks[ok], kinds[ok], rows[ok]
            self.fleet.command_rows(ks, kinds, rows)
        events = self.fleet.step(dt)
        self.steps += 1
        self.t = t_next
        t = t_next
        for k, what in events or ():
            self.vehicles[k].on_physics_event(t, what)
        for k in np.nonzero(self.deadlines <= t)[0].tolist():
            self.vehicles[k].tick(t)
        truth = self.truth_link
        truth_due = truth is not None and t >= truth.next_t - 1e-9
        if self.steps % self._tele_every:
            if truth_due:
                truth.send(t, self.truth_snapshot(), self.counters)
            return
        links, cols = self.schedule.due(t)
        snap = None
        if len(links) and self.links:
            snap = self.snapshot()
            self.send_streams(links, cols, snap)
        if truth_due:
            truth.send(t, snap or self.truth_snapshot(), self.counters)
        if self.links:
            for k, datagram in parts.camera_due(t, self.wall_time(t)):
                self.links[k][OFFBOARD_LINK].transport.sendto(datagram, (self.host, self.port_plan.camera(k)))

    def wall_time(self, t: float) -> float:
        """UNIX time stamped on camera frames for sim time ``t``: the start time plus sim seconds
        (so frame rates and latencies are in sim time, like every other rate here)."""
        return self.parts.epoch0 + t

    def snapshot(self) -> tm.Snapshot:
        est_pos, est_vel = self.parts.estimator.estimate(self.fleet.pos, self.fleet.vel)
        return tm.Snapshot(self.t, self.fleet, est_pos, est_vel, self.parts.home_ned, self.parts.home_lla)

    def truth_snapshot(self) -> tm.Snapshot:
        """A Snapshot for truth-only messages (no estimate drawn, so the estimate's noise stream
        does not depend on the truth link)."""
        return tm.Snapshot(self.t, self.fleet, None, None, self.parts.home_ned, self.parts.home_lla)

    def body_to_ned(self, k: int) -> np.ndarray:
        if self._att_cache is None or self._att_cache[0] != self.steps:
            q, _ = self.fleet.attitude()
            self._att_cache = (self.steps, to_dcm(np.asarray(q, float)))
        return self._att_cache[1][k]

    def _apply_setpoint(self, k: int, sp: Setpoint) -> None:
        self.parts.delay.push(self.t, k, sp)
        self.dispatch.pushed_key[k] = self.dispatch.handling_key

    def _leave_offboard(self, k: int) -> None:
        self.parts.delay.clear(k)
        self.dispatch.pushed_key[k] = None
