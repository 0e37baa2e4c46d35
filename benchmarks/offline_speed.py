"""Offline simulation speed (issue 12): sim-seconds per wall-second, in one interleaved run, of
(a) a plain vectorised numpy RK4 of the NDO backstepping law written below as a user would,
(b) offboard/offline today (offboard.offline.simulator.simulate), (c) the compiled batch simulator
(offboard.batch.simulate), with ratios against (a). Jobs: the cube (8 UAVs, 20 s) at dt 5e-4 and
1e-3, 100 runs batched, 1,000 Monte-Carlo runs (random starts, bearing noise, disturbance), cost
growth with agents (k-nearest formations up to 1,000 agents) and with runs. JIT compile time is
measured in a child process with an empty numba cache.

    python benchmarks/offline_speed.py [--quick] [--json docs/results/performance/offline_speed.json]
                                       [--plot docs/results/performance/growth.png]

Prints figures, never asserts them (docs/performance.md records a run).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numba  # noqa: E402

from offboard import batch  # noqa: E402
from offboard.batch.montecarlo import MonteCarloSpec, knn_formation, monte_carlo_inputs  # noqa: E402
from offboard.control import EdgeSet, make_controller  # noqa: E402
from offboard.core.motion import LeaderVelocity  # noqa: E402
from offboard.core.plants import DoubleIntegrator  # noqa: E402
from offboard.offline import simulator as numpy_sim  # noqa: E402
from offboard.offline.scenario import load_scenario, scenario_paths  # noqa: E402

GAINS = {"k1": 90, "k2": 10, "r": 100, "m1": 5, "m2": 2, "m3": 2, "m4": 2}
console = Console()


# ------------------------------------------------------------------ (a) plain numpy RK4, as a user writes it

def plain_numpy_rk4(p0, fidx, lidx, ii, jj, obs, gstar, dt, duration, paper_plant=True, disturbance=None,
                    sigma=0.0, seed=0, log_every=10, k1=90.0, k2=10.0, kc=2.0, r=100.0, m=(5.0, 2.0, 2.0, 2.0),
                    tau=0.02, sos=None):
    """NDO backstepping (eqs. 6, 16, 17, 21; observer fed the applied u, predicted hold, one RK4
    sub-step), Butterworth SOS on u, static leaders, the paper plant (cos u + u + 2p + 2v [sin t,
    cos t, sin^2 t]) or a double integrator + disturbance(t), RK4 with u held. (B, n, d) starts."""
    rng = np.random.default_rng(seed)
    B, n, d = p0.shape
    na = fidx.size
    S = np.zeros((na, obs.size))
    S[obs, np.arange(obs.size)] = 1.0
    pf, vf = p0[:, fidx].copy(), np.zeros((B, na, d))
    p = p0.copy()
    vh, E = vf.copy(), np.zeros_like(vf)
    zi = np.zeros((0 if sos is None else sos.shape[0], 2, B, na, d))
    alpha_prev, ad = None, np.zeros_like(vf)
    m1, m2, m3, m4 = m
    log = []

    def accel(t, pp, vv, u):
        if paper_plant:
            c = np.array([np.sin(t), np.cos(t), np.sin(t) ** 2])[:d]
            return np.cos(u) + u + 2.0 * pp + 2.0 * vv * c
        return u if disturbance is None else u + disturbance(t)

    def obs_rhs(x, e, vm, u):
        return e + u, -r * r * m1 * np.sinh(m2 * (x - vm)) - r * r * m3 * np.sinh(m4 * e / r)

    steps = int(round(duration / dt))
    for k in range(steps):
        t = k * dt
        p[:, fidx] = pf
        e = p[:, jj] - p[:, ii]
        g = e / np.linalg.norm(e, axis=-1, keepdims=True)
        if sigma:
            g = g + sigma * rng.standard_normal(g.shape)
            g = g / np.linalg.norm(g, axis=-1, keepdims=True)
        b = S @ (-(gstar - g * np.sum(g * gstar, axis=-1, keepdims=True)))
        alpha = k1 * b
        if alpha_prev is not None:
            ad = 2.0 * (alpha - alpha_prev) / (2 * tau + dt) + (2 * tau - dt) / (2 * tau + dt) * ad
        alpha_prev = alpha
        u = -k2 * (vf - alpha) + ad + kc * b - E
        y = u
        for s in range(zi.shape[0]):
            b0, b1, b2, _, a1, a2 = sos[s]
            out = b0 * y + zi[s, 0]
            zi[s, 0] = b1 * y - a1 * out + zi[s, 1]
            zi[s, 1] = b2 * y - a2 * out
            y = out
        slope = E + u                          # observer, one RK4 step over dt
        a1_, b1_ = obs_rhs(vh, E, vf, u)
        a2_, b2_ = obs_rhs(vh + 0.5 * dt * a1_, E + 0.5 * dt * b1_, vf + 0.5 * dt * slope, u)
        a3_, b3_ = obs_rhs(vh + 0.5 * dt * a2_, E + 0.5 * dt * b2_, vf + 0.5 * dt * slope, u)
        a4_, b4_ = obs_rhs(vh + dt * a3_, E + dt * b3_, vf + dt * slope, u)
        vh = vh + dt / 6 * (a1_ + 2 * a2_ + 2 * a3_ + a4_)
        E = E + dt / 6 * (b1_ + 2 * b2_ + 2 * b3_ + b4_)
        c1 = accel(t, pf, vf, u)               # plant RK4, u held
        c2 = accel(t + dt / 2, pf + dt / 2 * vf, vf + dt / 2 * c1, u)
        c3 = accel(t + dt / 2, pf + dt / 2 * (vf + dt / 2 * c1), vf + dt / 2 * c2, u)
        c4 = accel(t + dt, pf + dt * (vf + dt / 2 * c2), vf + dt * c3, u)
        pf = pf + dt / 6 * (vf + 2 * (vf + dt / 2 * c1) + 2 * (vf + dt / 2 * c2) + (vf + dt * c3))
        vf = vf + dt / 6 * (c1 + 2 * c2 + 2 * c3 + c4)
        if k % log_every == 0:
            log.append(p.copy())
    p[:, fidx] = pf
    return p, np.array(log)


# ------------------------------------------------------------------ jobs

class Case:
    """A formation, plant and starts, runnable by (a), (b) and (c)."""

    def __init__(self, formation, plant, p0, lv=None, noise=None, paper_plant=True, disturbance=None, sigma=0.0):
        self.f, self.plant, self.p0 = formation, plant, p0
        self.lv = lv or LeaderVelocity(tuple([0.0] * formation.dim))
        self.edges = EdgeSet.for_agents(formation)
        self.noise, self.paper_plant, self.disturbance, self.sigma = noise, paper_plant, disturbance, sigma

    @property
    def runs(self):
        return self.p0.shape[0]

    def a(self, dt, duration):
        e = self.edges
        sos = make_controller("ndo_backstepping", e, GAINS).filter.design(dt)
        t = time.perf_counter()
        plain_numpy_rk4(self.p0, e.agent_idx, np.setdiff1d(np.arange(self.f.n), e.agent_idx),
                        e.agent_idx[e.observer], e.neighbour, e.observer, e.g_star, dt, duration,
                        self.paper_plant, self.disturbance, self.sigma, sos=sos)
        return time.perf_counter() - t

    def _ctrl(self):
        c = make_controller("ndo_backstepping", self.edges, GAINS, batch_shape=(self.runs,))
        return c if self.noise is None else batch.NoisyBearings(c, self.noise)

    def b(self, dt, duration, progress=None, log_interval=0.01):
        t = time.perf_counter()
        numpy_sim.simulate(self.f, self.plant, self._ctrl(), self.edges, self.lv, self.p0, dt=dt, duration=duration,
                           log_interval=log_interval, progress=progress)
        return time.perf_counter() - t

    def c(self, dt, duration, progress=None, parallel=None, log_interval=0.01):
        t, cpu = time.perf_counter(), time.process_time()
        res = batch.simulate(self.f, self.plant, self._ctrl(), self.edges, self.lv, self.p0, dt=dt,
                             duration=duration, log_interval=log_interval, progress=progress, parallel=parallel)
        self.last_cpu = time.process_time() - cpu   # CPU seconds of every thread of this process
        return time.perf_counter() - t, res


def cube_case(runs=1, dt=None):
    sc = load_scenario(scenario_paths()["case1_static"])
    p0 = np.broadcast_to(sc.positions0, (runs,) + sc.positions0.shape).copy()
    return sc, Case(sc.formation, sc.plant, p0)


def knn_case(n, seed=0):
    rng = np.random.default_rng(seed)
    f = knn_formation(rng, n)
    p0 = (f.nominal_positions + rng.uniform(-0.2, 0.2, f.nominal_positions.shape))[None]
    p0[:, f.leader_idx] = f.nominal_positions[f.leader_idx]
    return Case(f, DoubleIntegrator(), p0, paper_plant=False)


def compile_time() -> dict:
    """First-call time in a fresh process with an empty numba cache (compile), and with the cache."""
    code = ("import time; t = time.perf_counter(); import numpy as np; from offboard import batch; "
            "from offboard.offline.scenario import load_scenario, scenario_paths; from offboard.control import EdgeSet, make_controller; "
            "sc = load_scenario(scenario_paths()['case1_static']); e = EdgeSet.for_agents(sc.formation); "
            "t1 = time.perf_counter(); "
            "[batch.simulate(sc.formation, sc.plant, make_controller(law, e, {}, batch_shape=(B,)), e, sc.leader_velocity, "
            "np.broadcast_to(sc.positions0, (B, 8, 3)), dt=1e-3, duration=0.01) for law in ('ndo_backstepping', 'bearing_pd') for B in (1, 2)]; "
            "print(time.perf_counter() - t1)")
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, NUMBA_CACHE_DIR=tmp, PYTHONPATH=str(ROOT))
        for label in ("cold (compile, empty cache)", "warm (load from cache)"):
            r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, cwd=ROOT)
            out[label] = float(r.stdout.strip().splitlines()[-1]) if r.returncode == 0 else r.stderr[-300:]
    return out


def bar():
    return Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                    TimeElapsedColumn(), console=console, transient=True)


def tracked(prog, label):
    task = prog.add_task(label, total=1)
    return lambda k, n: prog.update(task, total=n, completed=k)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short durations everywhere (a smoke run)")
    ap.add_argument("--json", default=None, help="write the figures here")
    ap.add_argument("--plot", default=None, help="write the growth figure (PNG) here")
    args = ap.parse_args(argv)
    q = 0.1 if args.quick else 1.0
    rows, out = [], {"machine": {"python": platform.python_version(), "numpy": np.__version__,
                                 "numba": numba.__version__, "threads": numba.get_num_threads(),
                                 "cpus": os.cpu_count(), "load_before": os.getloadavg()}}

    def row(job, a=None, b=None, c=None, note=""):
        rows.append((job, a, b, c, note))
        console.print(f"  {job}: plain {a and f'{a:.3g}'}  sim {b and f'{b:.3g}'}  batch {c and f'{c:.4g}'} sim-s/wall-s"
                      f"  batch/plain {c / a if a and c else float('nan'):.1f}x  {note}")

    console.print("[bold]JIT[/]: compiling in a child process ...")
    out["compile_s"] = compile_time()
    console.print(f"  {out['compile_s']}")
    sc, cube = cube_case()
    cube.c(1e-3, 0.01)                                # load the compiled kernels in this process
    batch_c = cube_case(2)[1]
    batch_c.c(1e-3, 0.01)

    # 1-2: one cube run, interleaved a, b, c (3 rounds, best of)
    for dt in (5e-4, 1e-3):
        T = 20.0 * q
        ta, tb, tc = [], [], []
        with bar() as prog:
            for rep in range(2):
                ta.append(cube.a(dt, T))
                tb.append(cube.b(dt, T, tracked(prog, f"offboard/offline cube dt {dt:g} ({rep + 1}/2)")))
                tc += [cube.c(dt, T, parallel=False)[0] for _ in range(2)]
        row(f"cube 8 UAVs {T:g} s dt {dt:g} 1 run", T / min(ta), T / min(tb), T / min(tc), "best of 2 / 2 / 4")
    out["single_run"] = rows[-2:]

    # 3: 100 runs batched (aggregate sim-s per wall-s = runs * T / wall)
    B, dt = 100, 5e-4
    _, c100 = cube_case(B)
    Tab, T = 2.0 * q, 20.0 * q
    with bar() as prog:
        ta = c100.a(dt, Tab)
        tb = c100.b(dt, Tab, tracked(prog, "offboard/offline 100 runs"))
        tser, _ = c100.c(dt, T, tracked(prog, "batch 100 runs, 1 thread"), parallel=False)
        tpar, _ = c100.c(dt, T, tracked(prog, f"batch 100 runs, {numba.get_num_threads()} threads"), parallel=True)
    row(f"cube 100 runs dt {dt:g}, 1 thread", B * Tab / ta, B * Tab / tb, B * T / tser, f"(a), (b) timed on {Tab:g} s")
    row(f"cube 100 runs dt {dt:g}, {numba.get_num_threads()} threads", B * Tab / ta, B * Tab / tb, B * T / tpar)

    # 4: 1,000 Monte-Carlo runs, cube, 20 s, dt 1e-3, random starts + bearing noise + disturbance
    spec = MonteCarloSpec(runs=1000)
    edges = EdgeSet.for_agents(sc.formation)
    p0, noise, dist = monte_carlo_inputs(sc.formation, edges.m, spec)
    mc = Case(sc.formation, DoubleIntegrator(dist), p0, noise=noise, paper_plant=False, disturbance=dist,
              sigma=spec.noise_sigma)
    T, dt = 20.0 * q, 1e-3
    with bar() as prog:
        ta = mc.a(dt, 0.2 * q)
        twall, res = mc.c(dt, T, tracked(prog, "batch 1,000 Monte-Carlo runs"), log_interval=0.1)
    final = res.bearing_error[-1]
    undisturbed = res.bearing_error[min(np.searchsorted(res.t, spec.t0 - 1e-9), res.t.size - 1)]
    out["monte_carlo"] = {"runs": spec.runs, "duration": T, "dt": dt, "wall_s": twall, "cpu_s": mc.last_cpu,
                          "plain_projected_wall_s": ta * T / (0.2 * q),
                          "before_disturbance_lt_0.05": float(np.mean(undisturbed < 5e-2)),
                          "before_disturbance_median": float(np.median(undisturbed)),
                          "final_lt_0.05": float(np.mean(final < 5e-2)),
                          "final_bearing_error_median": float(np.median(final)),
                          "final_bearing_error_p95": float(np.percentile(final, 95)),
                          "min_distance_min": float(res.min_distance.min()), "spec": spec.__dict__}
    row(f"Monte-Carlo 1,000 runs x {T:g} s dt {dt:g}", spec.runs * 0.2 * q / ta, None, spec.runs * T / twall,
        f"wall {twall:.1f} s (target <= 120 s), CPU {mc.last_cpu:.1f} s over {numba.get_num_threads()} threads; "
        f"plain projected {ta * T / (0.2 * q):.0f} s")
    console.print(f"  bearing error < 0.05 (noise floor ~0.02) before the disturbance: "
                  f"{100 * out['monte_carlo']['before_disturbance_lt_0.05']:.1f} %, at the end {100 * np.mean(final < 5e-2):.1f} %, "
                  f"final bearing error median {np.median(final):.3g}, p95 {np.percentile(final, 95):.3g}")

    # 5: growth with agents (1 run, knn formations, dt 1e-3)
    growth_n = []
    ns = (8, 30, 100, 300, 1000)
    with bar() as prog:
        task = prog.add_task("growth vs agents", total=len(ns))
        for n in ns:
            case = knn_case(n)
            m = case.edges.m
            Tc = round(max(0.2, 2.0 * q * 100 / n), 2)
            tc = min(case.c(1e-3, Tc, parallel=False, log_interval=0.1)[0] for _ in range(2))
            steps = Tc / 1e-3
            Ta = 0.05 if n >= 300 else 0.2
            ta = case.a(1e-3, Ta)
            tb = case.b(1e-3, Ta, log_interval=0.1) if n <= 300 else None
            growth_n.append({"agents": n, "edges": m, "us_per_step_batch": 1e6 * tc / steps,
                             "ns_per_edge_step_batch": 1e9 * tc / steps / m,
                             "us_per_step_plain": 1e6 * ta / (Ta / 1e-3),
                             "us_per_step_sim": None if tb is None else 1e6 * tb / (Ta / 1e-3)})
            prog.advance(task)
    out["growth_agents"] = growth_n
    t = Table(title="cost per control step vs agents (1 run, dt 1e-3)")
    for col in ("agents", "directed edges", "plain numpy us", "offboard/offline us", "batch us", "batch ns/edge", "batch/plain"):
        t.add_column(col, justify="right")
    for g in growth_n:
        t.add_row(str(g["agents"]), str(g["edges"]), f"{g['us_per_step_plain']:.0f}",
                  "-" if g["us_per_step_sim"] is None else f"{g['us_per_step_sim']:.0f}",
                  f"{g['us_per_step_batch']:.1f}", f"{g['ns_per_edge_step_batch']:.0f}",
                  f"{g['us_per_step_plain'] / g['us_per_step_batch']:.0f}x")
    console.print(t)

    # 6: growth with runs (cube, dt 1e-3)
    growth_b = []
    Bs = (1, 10, 100, 1000)
    with bar() as prog:
        task = prog.add_task("growth vs runs", total=len(Bs))
        for B in Bs:
            _, case = cube_case(B)
            Tc = round(max(0.5, 20.0 * q / B ** 0.5), 2)
            ts = case.c(1e-3, Tc, parallel=False, log_interval=0.1)[0]
            tp = case.c(1e-3, Tc, parallel=True, log_interval=0.1)[0] if B > 1 else ts
            Ta = 0.2 * q
            ta = case.a(1e-3, Ta)
            steps = Tc / 1e-3
            growth_b.append({"runs": B, "us_per_run_step_serial": 1e6 * ts / steps / B,
                             "us_per_run_step_parallel": 1e6 * tp / steps / B,
                             "us_per_run_step_plain": 1e6 * ta / (Ta / 1e-3) / B})
            prog.advance(task)
    out["growth_runs"] = growth_b
    t = Table(title="cost per run and control step vs runs (cube, dt 1e-3)")
    for col in ("runs", "plain numpy us", "batch 1 thread us", f"batch {numba.get_num_threads()} threads us", "threads gain"):
        t.add_column(col, justify="right")
    for g in growth_b:
        t.add_row(str(g["runs"]), f"{g['us_per_run_step_plain']:.1f}", f"{g['us_per_run_step_serial']:.2f}",
                  f"{g['us_per_run_step_parallel']:.2f}", f"{g['us_per_run_step_serial'] / g['us_per_run_step_parallel']:.2f}x")
    console.print(t)

    t = Table(title="sim-seconds per wall-second (ratios against the plain numpy RK4)")
    for col in ("job", "(a) plain numpy", "(b) offboard/offline", "(c) batch", "(b)/(a)", "(c)/(a)", "note"):
        t.add_column(col)
    for job, a, b, c, note in rows:
        t.add_row(job, f"{a:.3g}" if a else "-", f"{b:.3g}" if b else "-", f"{c:.4g}" if c else "-",
                  f"{b / a:.1f}x" if a and b else "-", f"{c / a:.0f}x" if a and c else "-", note)
    console.print(t)
    out["rows"] = [dict(zip(("job", "plain", "sim", "batch", "note"), r)) for r in rows]
    out["machine"]["load_after"] = os.getloadavg()
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1, default=str))
    if args.plot:
        plot(out, args.plot)


def plot(out, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    g = out["growth_agents"]
    n = [x["agents"] for x in g]
    ax1.loglog(n, [x["us_per_step_plain"] for x in g], "o-", label="(a) plain numpy RK4")
    sim = [(x["agents"], x["us_per_step_sim"]) for x in g if x["us_per_step_sim"]]
    ax1.loglog(*zip(*sim), "s-", label="(b) offboard/offline")
    ax1.loglog(n, [x["us_per_step_batch"] for x in g], "^-", label="(c) batch (numba, 1 thread)")
    ax1.set_xlabel("agents (k-nearest formation, ~4.8 directed edges per agent)")
    ax1.set_ylabel("wall time per control step (us)")
    ax1.set_title("cost vs agents (1 run)")
    ax1.grid(True, which="both", alpha=0.3)
    ax1.legend()
    g = out["growth_runs"]
    B = [x["runs"] for x in g]
    ax2.loglog(B, [x["us_per_run_step_plain"] * x["runs"] for x in g], "o-", label="(a) plain numpy RK4")
    ax2.loglog(B, [x["us_per_run_step_serial"] * x["runs"] for x in g], "^-", label="(c) batch, 1 thread")
    ax2.loglog(B, [x["us_per_run_step_parallel"] * x["runs"] for x in g], "v-",
               label=f"(c) batch, {out['machine']['threads']} threads")
    ax2.set_xlabel("runs (cube, 8 UAVs)")
    ax2.set_ylabel("wall time per control step of the batch (us)")
    ax2.set_title("cost vs runs (dt 1e-3)")
    ax2.grid(True, which="both", alpha=0.3)
    ax2.legend()
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
