"""The stop action: the configured HOLD or LAND, confirmed from the vehicle's telemetry, while a
hold is streamed (where the vehicle takes a raw stream) so PX4 stays in a defined state."""

from __future__ import annotations

import asyncio

import numpy as np

from ..core.setpoint import SetpointError
from ..safety import Mode
from .record import EXIT_LEFT_OFFBOARD, EXIT_STOP_UNCONFIRMED

HOLD_STREAM_PERIOD_S = 0.05


async def stop_action(d) -> None:
    v = d.vehicle
    if v is None or not v.state.armed or d.outcome.exit_code == EXIT_LEFT_OFFBOARD:
        d.transition(Mode.STOPPED, "not armed: nothing to do" if v is None or not v.state.armed
                     else "vehicle under external control: no action")
        return
    if not v.state.link_age() <= d.cfg.timeouts.link_loss_s:
        d.transition(Mode.STOPPED, "link lost: the vehicle's own failsafe decides")
        return
    action = d.cfg.on_stop
    d.transition(Mode.STOPPING, f"on-stop action {action.upper()}")
    p, _ = d.position()
    hold = p.copy() if np.all(np.isfinite(p)) else d.hold_point

    async def stream():
        while True:  # keeps PX4 in a defined state until the new mode is confirmed
            pp, vv = d.position()
            safe, _ = d.envelope.apply(d.envelope.hold(hold, pp), pp, vv)
            try:
                v.send_setpoint(safe)
            except SetpointError as exc:  # cannot happen after the envelope
                d.log.error("vehicle %s: hold setpoint refused: %s", d.id, exc)
            await asyncio.sleep(HOLD_STREAM_PERIOD_S)

    timeout = d.cfg.timeouts.mode_confirm_s
    ok, error = False, None
    async with asyncio.TaskGroup() as tg:
        streamer = (tg.create_task(stream(), name=f"stop-hold-{d.id}")
                    if v.state.mode == "OFFBOARD" and v.streams_hold_on_stop else None)
        try:
            for _ in range(2):
                ok = await (v.set_mode("HOLD", confirm_timeout=timeout) if action == "hold"
                            else v.land(confirm_timeout=timeout))
                if ok:
                    break
        except Exception as e:  # raised after the group, as itself (not as an ExceptionGroup)
            error = e
        finally:
            if streamer is not None:
                streamer.cancel()
    if error is not None:
        raise error
    d.outcome.stop_mode = v.state.mode
    if ok:
        d.transition(Mode.STOPPED, f"{action.upper()} confirmed from HEARTBEAT (mode {v.state.mode})")
    else:
        d.outcome.exit_code = d.outcome.exit_code or EXIT_STOP_UNCONFIRMED
        d.outcome.reason = d.outcome.reason or f"on-stop {action.upper()} not confirmed: {v.last_error}"
        d.transition(Mode.STOPPED, d.outcome.reason + "; streaming stopped, PX4's failsafe decides")
