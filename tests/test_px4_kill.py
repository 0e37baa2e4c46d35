"""A daemon SIGKILLed mid-flight, on real PX4 SITL (SIH) and on the built-in simulator, through
benchmarks/px4_sitl/kill.py: one leader hovering in OFFBOARD, its `offboard run` process killed;
the autopilot's offboard-loss failsafe (COM_OF_LOSS_T, COM_OBL_RC_ACT = 5: Hold) seen by an
observer on the GCS link; the daemon restarted (same config, same --start-at): the autopilot
returns to OFFBOARD with its first setpoints, and it rejoins without a jump in its setpoints and
stops cleanly. The PX4 case is skipped, with the reason, where no PX4
build ($PX4_SITL_BUILD or ../shared/px4-sitl/) or no private network namespace (root) is available."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from px4_env import px4_skip_reason

ROOT = Path(__file__).resolve().parents[1]
KILL = ROOT / "benchmarks" / "px4_sitl" / "kill.py"


def _px4_skip_reason():
    return px4_skip_reason(1)


def _fly(backend: str, out: Path) -> dict:
    r = subprocess.run([sys.executable, str(KILL), "--out", str(out), "--backend", backend, "--obl-act", "5"],
                       capture_output=True, text=True, timeout=200, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((out / "kill.json").read_text())
    print(json.dumps({k: res[k] for k in ("backend", "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "kill", "rejoin")}, indent=1))
    return res


def _check(res: dict) -> None:
    loss_t, kill, rejoin = res["COM_OF_LOSS_T"], res["kill"], res["rejoin"]
    assert res["COM_OBL_RC_ACT"] == 5
    assert res["heartbeats_per_s"] > 5  # the observer's HEARTBEAT requests are answered: mode seen within ~50 ms
    # PX4's failsafe: Hold, still armed and airborne, not before COM_OF_LOSS_T after the last setpoint
    # and soon after it (PX4: 1.05 s; + the observer's 50 ms polling; wall clock on a shared machine)
    assert kill["failsafe_mode"] == "HOLD" and kill["armed"] and kill["altitude_m"] > 3.0, kill
    assert loss_t - 0.02 <= kill["last_setpoint_to_failsafe_s"] <= loss_t + 0.6, kill
    assert kill["last_setpoint_before_kill_s"] < 0.2  # the stream was alive up to the kill
    assert kill["mode_after_2s"] == "HOLD"
    # the restarted daemon took the vehicle back into OFFBOARD and flies its reference: the leader's
    # first position target is the one before the kill (mission time went on; a static reference)
    assert rejoin["mode_flying"] == "OFFBOARD"
    # PX4's offboard loss is a mode fallback: the user's OFFBOARD comes back by itself with the first
    # setpoints (PX4: 40-70 ms), before the daemon's handshake asks for it (after 1.2 s of stream)
    assert rejoin["first_setpoint_to_offboard_s"] < 0.6, rejoin
    # no jump, on PX4 and on the simulator alike: the leader's position targets go on from the one
    # before the kill, its velocity commands change smoothly (the velocity law is ramped from the
    # handshake's hold), and nothing exceeds the limit. Where it finds itself far from its reference
    # (PX4's estimate can wander in HOLD; the simulator's model more), it flies back at up to the limit.
    if rejoin["first_position_target_to_last_before_kill_m"] is not None:
        assert rejoin["first_position_target_to_last_before_kill_m"] < 0.3, rejoin
        assert rejoin["largest_position_target_step_m"] < 0.3, rejoin
    if rejoin["largest_velocity_step_mps"] is not None:
        assert rejoin["largest_velocity_step_mps"] < 0.5, rejoin
    assert rejoin["max_speed_setpoint_mps"] <= 3.0 + 1e-3, rejoin  # limits.max_speed
    _check_stop(res)


def _check_stop(res: dict) -> None:
    assert res["stop"]["exit_code"] == 0 and res["stop"]["final_mode"] == "HOLD", res["stop"]


@pytest.mark.timeout(240)
@pytest.mark.skipif(_px4_skip_reason() is not None, reason=str(_px4_skip_reason()))
def test_sigkill_on_px4_sitl_failsafe_then_rejoin(tmp_path):
    _check(_fly("px4", tmp_path / "px4"))


@pytest.mark.timeout(240)
def test_sigkill_on_the_simulator_matches_px4(tmp_path):
    _check(_fly("sim", tmp_path / "sim"))
