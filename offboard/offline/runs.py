"""Run a scenario with one control law: build the controller, simulate, compute the metrics."""

from __future__ import annotations

import numpy as np

from ..control import EdgeSet, make_controller
from .metrics import run_metrics
from .progress import Progress
from .scenario import Scenario
from .simulator import SimResult, simulate


def run_scenario(sc: Scenario, law: str, *, positions0: np.ndarray | None = None, gains: dict | None = None,
                 duration: float | None = None, dt: float | None = None, control_period: float | None = None,
                 integrator: str | None = None, progress: bool = False, label: str | None = None,
                 alphadot: str | None = None, ivp_method: str = "RK45") -> SimResult:
    """Simulate ``sc`` under ``law`` (gains from the scenario unless given). ``positions0``
    (B, n, d) runs a batch of starts; other overrides shorten or refine a run."""
    edges = EdgeSet.for_agents(sc.formation)
    p0 = sc.positions0 if positions0 is None else np.asarray(positions0, float)
    batch = 1 if p0.ndim == 2 else p0.shape[0]
    ctrl = make_controller(law, edges, sc.laws.get(law, {}) if gains is None else gains, batch_shape=(batch,))
    dt = sc.dt if dt is None else dt
    tc = control_period if control_period is not None else (dt if dt != sc.dt else sc.control_period)
    dur = sc.duration if duration is None else duration
    bar = None
    if progress:
        bar = Progress(label or f"{sc.name} [{law}]", 1)
    order = np.searchsorted(sc.formation.follower_idx, edges.agent_idx)
    res = simulate(sc.formation, sc.plant, ctrl, edges, sc.leader_velocity, p0,
                   np.broadcast_to(sc.follower_velocities0[order], (batch,) + sc.follower_velocities0.shape),
                   dt=dt, duration=dur, control_period=tc, log_interval=sc.log_interval,
                   integrator=integrator or sc.integrator, alphadot=alphadot or sc.alphadot, ivp_method=ivp_method,
                   progress=None if bar is None else (lambda k, n: (setattr(bar, "total", n), bar.update(k))))
    if bar is not None:
        bar.close()
    return res


def scenario_metrics(sc: Scenario, res: SimResult, duration: float | None = None) -> dict:
    """run_metrics over the scenario's windows (clipped to a shortened ``duration``)."""
    end = res.t[-1] if duration is None else duration
    windows = [(a, min(b, end)) for a, b in sc.windows if a < end - 1e-9]
    return run_metrics(res, windows, sc.threshold)
