"""The daemon with ``vehicle.backend: mavsdk`` flying the built-in simulator over real UDP: MAVSDK
does the connection, OFFBOARD start (confirmed from its flight-mode telemetry), arming, velocity
setpoints and telemetry; the daemon's loop, leader reference, envelope and log are the shared ones.
A blocked event loop (MAVSDK would resend the stale setpoint forever) ends in HOLD commanded by
the sender's watchdog thread, and the daemon re-enters OFFBOARD. Config: mavsdk + acceleration
is refused with file:line: field."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import numpy as np
import pytest

from offboard.config import config_from_dict, load_config
from offboard.demo.setup import swarm_documents
from offboard.daemon import Daemon
from offboard.flightlog import read_log
from offboard.formation_file import load_formation
from offboard.safety import Mode
from offboard.configfile import ConfigError
from sim_bridge.server import SimBridge

ROOT = Path(__file__).resolve().parents[1]
PENTAGON = ROOT / "configs" / "formations" / "pentagon.yaml"
V0 = 0.5  # leader reference: constant north velocity, m/s


def leader_doc(port_plan, tmp_path, **control) -> dict:
    doc = swarm_documents(PENTAGON, port_offset=port_plan.offset, altitude=3.0, log_dir=str(tmp_path),
                          rate_hz=25.0, reference={"profile": "constant", "velocity": [V0, 0, 0], "frame": "ned"},
                          extra={"timeouts": {"link_loss_s": 3.0}})[0]  # agent 1: a leader
    doc["vehicle"]["backend"] = "mavsdk"
    doc["control"].update(control)
    return doc


def test_config_rejects_mavsdk_with_acceleration(tmp_path, port_plan):
    import yaml

    doc = leader_doc(port_plan, tmp_path, setpoint="acceleration")
    path = tmp_path / "drone.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    with pytest.raises(ConfigError) as ei:
        load_config(path)
    msg = str(ei.value)
    assert msg.startswith(f"{path}:") and "control.setpoint" in msg and "mavsdk" in msg and "\n" not in msg
    doc["vehicle"]["backend"] = "sitl"
    with pytest.raises(ConfigError, match="vehicle.backend"):
        config_from_dict(doc)
    doc["vehicle"]["backend"], doc["control"]["setpoint"] = "mavsdk", "velocity"
    assert config_from_dict(doc).vehicle.backend == "mavsdk"
    del doc["vehicle"]["backend"]
    assert config_from_dict(doc).vehicle.backend == "pymavlink"


@pytest.mark.timeout(60)
async def test_mavsdk_leader_flies_the_reference_and_holds_on_stop(port_plan, tmp_path):
    f = load_formation(PENTAGON)
    cfg = config_from_dict(leader_doc(port_plan, tmp_path))
    async with SimBridge(f, None, port_plan, physics_hz=125.0, camera=False) as sim:
        d = Daemon(cfg, duration=30.0)
        task = asyncio.create_task(d.run())
        assert await sim.wait_for(lambda: d.sup.mode == Mode.FLYING, 25.0), d.sup.mode
        assert sim.mode(0) == "OFFBOARD" and sim.armed(0) and -sim.fleet.pos[0, 2] > 1.8  # climbed (truth; the EKF estimate differs by ~0.5 m)
        assert d.vehicle.state.mode == "OFFBOARD"  # the daemon's view: MAVSDK telemetry
        await asyncio.sleep(1.0)
        # the daemon flies PX4's estimate: the truth moves with it plus the estimate's wander
        # (the simulator's model: up to ~0.1 m/s over 4 s), so the daemon's view is judged
        x0, t0 = float(d.vehicle.state.position[0]), time.monotonic()
        truth_x0 = float(sim.fleet.pos[0, 0])
        await asyncio.sleep(4.0)
        dt = time.monotonic() - t0
        vx = (float(d.vehicle.state.position[0]) - x0) / dt
        truth_vx = (float(sim.fleet.pos[0, 0]) - truth_x0) / dt
        assert abs(vx - V0) < 0.1, vx  # moves with the reference velocity
        assert abs(truth_vx - V0) < 0.3, truth_vx

        # a blocked event loop: MAVSDK keeps resending the last setpoint, the watchdog thread
        # replaces it by zero velocity + HOLD; the daemon re-enters OFFBOARD afterwards
        time.sleep(1.5)
        modes = []
        assert await sim.wait_for(lambda: modes.append(sim.mode(0)) or "HOLD" in modes, 3.0), modes
        assert await sim.wait_for(lambda: d.sup.mode == Mode.FLYING and sim.mode(0) == "OFFBOARD", 15.0)
        assert any("re-entering OFFBOARD" in t[2] for t in d.summary()["transitions"])

        d.stop.set()
        summary = await asyncio.wait_for(task, 20.0)
        assert sim.mode(0) == "HOLD" and sim.armed(0)  # on_stop hold, confirmed by the simulator
    assert summary["exit_code"] == 0 and summary["final_mode"] == "HOLD", summary
    lg = read_log(summary["log"])
    assert lg.data["state"][-1] == "stopped" and set(lg.data["sp_kind"]) <= {"velocity", "none"}
    flying = lg.data["state"] == "flying"
    assert flying.sum() > 100 and np.all(np.isfinite(np.c_[lg.data["x"], lg.data["vx"]][flying]))
    assert np.allclose(lg.data["v0_x"][flying], V0) and (lg.data["mode"][flying] == "OFFBOARD").mean() > 0.9
