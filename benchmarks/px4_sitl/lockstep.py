"""The harness's formation flown on the simulator's models in lockstep, free of machine load.

`run.py --backend sim` flies real processes in real time (`offboard sim`, `offboard camera`, one
daemon per vehicle); on a loaded machine they starve (the simulator's telemetry dropped from 100
to 60 per second at load 12 on 2 cores, and ndo_px4's followers then swung metres vertically).
This script flies the same thing in one process, in simulated time: sim_bridge's Fleet with its
default VehicleLimits, EstimateModel and DelayLine, the setup's homes and formation, leaders on
PX4's position hold at their slot, followers on the law (the daemon's gains, velocity setpoints at
50 Hz, limited to the daemon's 3 m/s), bearings from the truth every 1/30 s with their age (the
camera), the followers' reported velocity = PX4's estimate. Mission 60 s after a 20 s hold;
metrics as run.py's (benchmarks/px4_sitl/metrics.py: follower-edge error from the truth, median
over the second half; leader floor).

    python benchmarks/px4_sitl/lockstep.py --laws plain_velocity,px4_velocity,paper_velocity --trials 10
    python benchmarks/px4_sitl/lockstep.py --estimate-preset sih_hover      # the hover-fitted model
    python benchmarks/px4_sitl/lockstep.py --leader-floor 24                 # the leaders alone: the floor
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import yaml

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path[:0] = [str(HERE), str(ROOT)]

import metrics  # noqa: E402

from offboard.config import DAEMON_GAINS  # noqa: E402
from offboard.control import EdgeSet, make_controller  # noqa: E402
from offboard.formation_file import load_formation  # noqa: E402
from offboard.core.setpoint import Setpoint  # noqa: E402
from sim_bridge.dynamics import Fleet  # noqa: E402
from sim_bridge.estimator import DelayLine, EstimateModel, EstimateParams  # noqa: E402
from sim_bridge.position_control import VehicleLimits  # noqa: E402

DT = 0.005
CONTROL_HZ, CAMERA_HZ = 50.0, 30.0
HOLD_S, DURATION_S = 20.0, 60.0
MAX_SPEED = 3.0


def gains_of(law: dict) -> dict:
    """The daemon's controller gains for a setups.yaml law (offboard.config.ControlConfig.controller_gains)."""
    out = dict(DAEMON_GAINS[law["law"]])
    out.update(max_speed=MAX_SPEED, max_accel=3.0)
    if law["law"] == "ndo_px4":
        out["mode"] = law.get("setpoint", "velocity")
    out.update(law.get("gains") or {})
    return out


def fly(setup: dict, law: dict, seed: int, estimate: EstimateParams) -> dict:
    f = load_formation((ROOT / setup["formation"]).resolve()).embed_3d().to_frame("ned")
    n = f.n
    target = f.target()
    alt = float(setup.get("altitude", 5.0))
    homes = np.array([[h[0], h[1], -alt] for h in setup["homes"]], float)
    start = homes.copy()
    leaders = np.asarray(f.leader_idx)
    start[leaders] = target[leaders]
    rng = np.random.default_rng(seed)
    est = EstimateModel(n, estimate, rng)
    fleet = Fleet(n, VehicleLimits(), start, np.ones(n, bool), estimator=est)
    line = DelayLine(n)
    edges = EdgeSet.for_agents(f)
    fi = np.asarray(edges.agent_idx)
    ctrl = make_controller(law["law"], edges, gains_of(law))
    ctrl_every = int(round(1.0 / CONTROL_HZ / DT))
    cam_every = int(round(1.0 / CAMERA_HZ / DT))
    log_every = int(round(1.0 / metrics.RATE_HZ / DT))
    steps_hold, steps = int(round(HOLD_S / DT)), int(round((HOLD_S + DURATION_S) / DT))
    g = valid = None
    t_cam = 0.0
    P = []
    for i in range(steps):
        t = i * DT
        if i % cam_every == 0:
            g, valid = edges.measured_from_positions(fleet.pos)
            t_cam = t
        if i % ctrl_every == 0:
            for k in leaders:  # PX4's position hold at the slot (the daemon's pos_vel setpoint)
                line.push(t, int(k), Setpoint.pos_vel(target[k], np.zeros(3), yaw=0.0))
            if i < steps_hold:
                for k in fi:
                    line.push(t, int(k), Setpoint.pos_vel(start[k], np.zeros(3), yaw=0.0))
            else:
                _, v_est = est.estimate(fleet.pos, fleet.vel)
                age = np.full(valid.shape, t - t_cam + 0.01)
                z = np.zeros((fi.size, 3))
                ctrl.step(1.0 / CONTROL_HZ, g, valid, v_est[fi], z, z, age=age)
                u = np.asarray(ctrl.velocity_command, float).reshape(fi.size, 3)
                s = np.linalg.norm(u, axis=1, keepdims=True)
                u = u * np.minimum(1.0, MAX_SPEED / np.maximum(s, 1e-9))
                for r, k in enumerate(fi):
                    line.push(t, int(k), Setpoint.vel(u[r], yaw=0.0))
        for k, sp in line.due(t):
            fleet.command_setpoint(k, sp)
        fleet.step(DT)
        if i >= steps_hold and (i - steps_hold) % log_every == 0:
            P.append(fleet.pos.copy())
    P = np.array(P)
    E = np.asarray(f.edges)
    d = target[E[:, 1]] - target[E[:, 0]]
    g_star = d / np.linalg.norm(d, axis=-1, keepdims=True)
    is_leader = np.array([f.is_leader(a) for a in f.ids])
    fmask = ~(is_leader[E[:, 0]] & is_leader[E[:, 1]])
    fe = metrics.edge_errors(P, E, g_star)[:, fmask].sum(axis=1)
    tm = np.arange(P.shape[0]) / metrics.RATE_HZ
    half = tm >= DURATION_S / 2
    floor = metrics.leader_floor(P, E, g_star, np.flatnonzero(~is_leader), fmask, formation=f)
    iu = np.triu_indices(n, 1)
    sep = np.linalg.norm(P[:, :, None] - P[:, None, :], axis=-1)[:, iu[0], iu[1]]
    return {"truth_follower_edges": float(np.median(fe[half])), "leader_floor": float(np.nanmedian(floor[half])),
            "settle_time_s": metrics.settle_time(tm, fe, metrics.SETTLE_THRESHOLD),
            "min_separation_m": float(sep.min())}


def leader_floor_only(setup: dict, estimate: EstimateParams, worlds: int = 24) -> dict:
    """The leader floor without followers: the leaders on their position hold for 60 s, the floor
    (metrics.leader_floor) every 0.3 s over 30-60 s, median per world; and the leaders' relative
    true position (mean over 30-60 s) minus the nominal, RMS per axis."""
    f = load_formation((ROOT / setup["formation"]).resolve()).embed_3d().to_frame("ned")
    T = f.target()
    E = np.asarray(f.edges)
    d = T[E[:, 1]] - T[E[:, 0]]
    gs = d / np.linalg.norm(d, axis=-1, keepdims=True)
    isl = np.array([f.is_leader(a) for a in f.ids])
    mask = ~(isl[E[:, 0]] & isl[E[:, 1]])
    li = np.flatnonzero(isl)
    floors, rel = [], []
    for w in range(worlds):
        est = EstimateModel(f.n, estimate, np.random.default_rng(100 + w))
        fleet = Fleet(f.n, VehicleLimits(), T, np.ones(f.n, bool), estimator=est)
        for k in range(f.n):
            fleet.command(k, "position", pos=T[k], vel=np.zeros(3))
        P = []
        for i in range(6000):
            fleet.step(0.01)
            if i >= 3000 and i % 100 == 0:
                P.append(fleet.pos.copy())
        P = np.array(P)
        floors.append(float(np.nanmedian(metrics.leader_floor(P, E, gs, np.flatnonzero(~isl), mask, every=3,
                                                               formation=f))))
        rel.append((P[:, li[1]] - P[:, li[0]]).mean(0) - (T[li[1]] - T[li[0]]))
    rel = np.array(rel)
    return {"floor_median": float(np.median(floors)), "floor_quartiles": np.percentile(floors, [25, 75]).tolist(),
            "leader_relative_rms_ned": np.sqrt((rel ** 2).mean(0)).tolist()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--setup", type=Path, default=HERE / "setups.yaml")
    p.add_argument("--setup-name", default="square")
    p.add_argument("--laws", default="plain_velocity,px4_velocity,paper_velocity")
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--estimate-preset", choices=("default", "sih_hover"), default="default")
    p.add_argument("--json", type=Path, help="write the per-trial figures here")
    p.add_argument("--leader-floor", type=int, metavar="WORLDS", help="only the leaders: the floor over WORLDS worlds")
    a = p.parse_args(argv)
    data = yaml.safe_load(a.setup.read_text())
    setup = data["setups"][a.setup_name]
    est = EstimateParams.sih_hover() if a.estimate_preset == "sih_hover" else EstimateParams()
    if a.leader_floor:
        r = leader_floor_only(setup, est, a.leader_floor)
        print(f"leader floor ({a.estimate_preset}, {a.leader_floor} worlds): median {r['floor_median']:.3f}, quartiles "
              f"{r['floor_quartiles'][0]:.3f}-{r['floor_quartiles'][1]:.3f}; leaders' relative position, RMS n/e/d "
              + " / ".join(f"{x:.2f}" for x in r["leader_relative_rms_ned"]) + " m")
        return 0
    out = {}
    for name in a.laws.split(","):
        law = data["laws"][name]
        rs = [fly(setup, law, seed, est) for seed in range(1, a.trials + 1)]
        out[name] = rs
        med = {k: float(np.median([r[k] for r in rs if r[k] is not None])) for k in rs[0] if k != "settle_time_s"}
        settled = [r["settle_time_s"] for r in rs if r["settle_time_s"] is not None]
        per = ", ".join(f"{r['truth_follower_edges']:.3f}" for r in rs)
        print(f"{name}: truth {med['truth_follower_edges']:.3f} (per trial {per}), floor {med['leader_floor']:.3f}, "
              f"settle {np.median(settled) if settled else float('nan'):.1f} s ({len(settled)}/{len(rs)}), "
              f"min separation {min(r['min_separation_m'] for r in rs):.2f} m", flush=True)
    if a.json:
        a.json.write_text(json.dumps({"estimate": a.estimate_preset, "trials": out}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
