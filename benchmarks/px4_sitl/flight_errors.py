"""PX4's estimate error in formation flight, from the harness's camera records, against the
simulator's EstimateModel sampled the same way (docs/simulator.md, "Fidelity to PX4 SIH").

A trial folder of `run.py` holds `record.csv` (`offboard camera --record`: per sysid the
`estimate` rows, PX4's GLOBAL_POSITION_INT, and the `truth` rows, SIH's HIL_STATE_QUATERNION, both
NED about one reference) and `trial.json` (mission start). The error is estimate - truth, the
truth interpolated to the estimate's arrival times, resampled every ``DT`` s over the steady
window (mission time ``T0``-``T1``, the metrics' second half), per vehicle and axis (n, e, d).

    python benchmarks/px4_sitl/flight_errors.py docs/results/px4-sitl/raw/*_velocity-[0-9]   # PX4 figures
    python benchmarks/px4_sitl/flight_errors.py --model                  # + EstimateModel's, same windows
    python benchmarks/px4_sitl/flight_errors.py DIRS --leaders           # leaders' true hold, per axis
    python benchmarks/px4_sitl/flight_errors.py DIRS --export tests/data/px4_sih/formation_errors.csv.gz

Statistics (``error_stats``), per axis: ``sd`` std about each window's mean (pooled RMS), ``tau``
1/e time of the autocorrelation pooled over windows (biased low by the 30 s windows' mean
removal: compare with the model through the same estimator), ``offset`` RMS of the windows'
mean position error (EKF origin + the slow part), ``pv`` correlation of position and velocity
error in a window (PX4's EKF integrates its velocity error into its position), ``hf`` successive
differences' std / sqrt 2.
"""

from __future__ import annotations

import argparse
import csv
import gzip
import json
import math
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path[:0] = [str(HERE), str(ROOT)]

from sih_trace import acf_time  # noqa: E402

T0, T1, DT = 30.0, 60.0, 0.04
AXES = "ned"
EXPORT_DT = 0.2  # the committed extract: 5 Hz, mm and mm/s


def _record(path: Path) -> dict:
    """{(source, agent): (t (k,), values (k, 6): n e d vn ve vd)} sorted by time."""
    rows: dict = {}
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            rows.setdefault((r["source"], int(r["agent"])), []).append(
                [float(r[c]) for c in ("t", "n", "e", "d", "vn", "ve", "vd")])
    out = {}
    for key, v in rows.items():
        a = np.array(sorted(v))
        out[key] = (a[:, 0], a[:, 1:])
    return out


def trial_errors(trial: Path, t0: float = T0, t1: float = T1, dt: float = DT) -> dict:
    """{agent: {"role", "err" (m, 6) estimate - truth, "truth" (m, 6), "est" (m, 6)}} on the grid
    t0..t1 (mission time) of one trial folder."""
    trial = Path(trial)
    meta = json.loads((trial / "trial.json").read_text())
    rec = _record(trial / "record.csv")
    leaders = set(_leaders(meta))
    grid = meta["start_at"] + np.arange(t0, t1 - 1e-9, dt)
    out = {}
    for a in meta["ids"]:
        if ("estimate", a) not in rec or ("truth", a) not in rec:
            continue
        te, e = rec[("estimate", a)]
        tt, tv = rec[("truth", a)]
        E = np.stack([np.interp(grid, te, e[:, k]) for k in range(6)], axis=1)
        T = np.stack([np.interp(grid, tt, tv[:, k]) for k in range(6)], axis=1)
        out[a] = {"role": "leader" if a in leaders else "follower", "err": E - T, "truth": T, "est": E}
    return out


def _leaders(meta: dict) -> list[int]:
    from offboard.formation_file import load_formation
    f = load_formation((ROOT / meta["setup"]["formation"]).resolve())
    return [a for a in f.ids if f.is_leader(a)]


def windows_of(trials: list[Path], role: str | None = None, **kw) -> list[list[np.ndarray]]:
    """Per trial, the error windows (m, 6) of its vehicles (of ``role``)."""
    return [[v["err"] for v in trial_errors(t, **kw).values() if role is None or v["role"] == role] for t in trials]


def _xcorr(groups: list[list[np.ndarray]], c: int) -> float:
    """Mean correlation of column ``c`` between the vehicles of one trial (the common mode)."""
    cs = [np.corrcoef(g[i][:, c], g[k][:, c])[0, 1] for g in groups for i in range(len(g)) for k in range(i + 1, len(g))]
    return float(np.mean(cs)) if cs else math.nan


def error_stats(groups: list[list[np.ndarray]], dt: float) -> dict[str, float]:
    """Per axis (n, e, d) figures of error windows (m, 6), grouped per trial: pos_/vel_ sd, tau,
    hf, xc (correlation between the vehicles of a trial); offset; offset_rel (RMS of the
    difference of two vehicles' offsets); pv."""
    windows = [w for g in groups for w in g]
    out: dict[str, float] = {}
    for q, c0 in (("pos", 0), ("vel", 3)):
        for j, ax in enumerate(AXES):
            xs = [w[:, c0 + j] for w in windows]
            out[f"{q}_sd_{ax}"] = float(np.sqrt(np.mean([np.var(x) for x in xs])))
            out[f"{q}_tau_{ax}"] = acf_time(xs, dt)
            out[f"{q}_hf_{ax}"] = float(np.sqrt(np.mean([np.var(np.diff(x)) for x in xs]) / 2))
            out[f"{q}_xc_{ax}"] = _xcorr(groups, c0 + j)
    means = np.array([w[:, :3].mean(0) for w in windows])
    rel = np.array([g[i][:, :3].mean(0) - g[k][:, :3].mean(0) for g in groups
                    for i in range(len(g)) for k in range(i + 1, len(g))])
    for j, ax in enumerate(AXES):
        out[f"offset_{ax}"] = float(np.sqrt(np.mean(means[:, j] ** 2)))
        out[f"offset_rel_{ax}"] = float(np.sqrt(np.mean(rel[:, j] ** 2))) if rel.size else math.nan
        p = np.concatenate([w[:, j] - w[:, j].mean() for w in windows])
        v = np.concatenate([w[:, 3 + j] - w[:, 3 + j].mean() for w in windows])
        out[f"pv_{ax}"] = float(np.mean(p * v) / np.sqrt(np.mean(p * p) * np.mean(v * v)))
    return out


def model_windows(params=None, worlds: int = 60, n: int = 4, window_s: float = T1 - T0, dt: float = DT,
                  warmup_s: float = 55.0, seed: int = 0) -> list[list[np.ndarray]]:
    """EstimateModel's errors sampled like the records: ``worlds`` independent worlds of ``n``
    vehicles (one trial each), ``warmup_s`` of flight before the window (the climb and the first
    half), then one window of ``window_s`` every ``dt`` (white noise included)."""
    from sim_bridge.estimator import EstimateModel, EstimateParams
    rng = np.random.default_rng(seed)
    m = int(round(window_s / dt))
    z = np.zeros((n, 3))
    out = []
    for _ in range(worlds):
        est = EstimateModel(n, params or EstimateParams(), rng)
        for _ in range(int(round(warmup_s / dt))):
            est.update(dt)
        a = np.empty((m, n, 6))
        for i in range(m):
            est.update(dt)
            a[i, :, :3], a[i, :, 3:] = est.estimate(z, z)
        out.append([a[:, k] for k in range(n)])
    return out


def export(trials: list[Path], path: Path) -> int:
    """The steady windows as a small gzip CSV (every EXPORT_DT s, mm and mm/s): trial, agent, role,
    t, en ee ed evn eve evd. Returns the number of windows."""
    step = int(round(EXPORT_DT / DT))
    nw = 0
    with gzip.open(path, "wt", newline="") as f:
        f.write("# PX4 SIH formation flights (benchmarks/px4_sitl/run.py, setup square): estimate - truth "
                f"over mission time {T0:g}-{T1:g} s, every {EXPORT_DT:g} s; mm, mm/s\n")
        f.write(f"# made by: python benchmarks/px4_sitl/flight_errors.py ... --export {path.name}\n")
        w = csv.writer(f)
        w.writerow(["trial", "agent", "role", "t", "en", "ee", "ed", "evn", "eve", "evd"])
        for tr in trials:
            for a, v in trial_errors(tr).items():
                e = np.round(v["err"][::step] * 1000).astype(int)
                for i, row in enumerate(e):
                    w.writerow([f"{tr.parent.parent.name}/{tr.name}", a, v["role"], f"{T0 + i * EXPORT_DT:.1f}", *row.tolist()])
                nw += 1
    return nw


def load_export(path: Path) -> tuple[list[list[np.ndarray]], list[list[str]], float]:
    """(windows (m, 6) in m and m/s grouped per trial, their roles, dt) of an ``export`` file."""
    groups: dict = {}
    with gzip.open(path, "rt", newline="") as f:
        for r in csv.DictReader(line for line in f if not line.startswith("#")):
            groups.setdefault((r["trial"], r["agent"]), (r["role"], []))[1].append(
                [float(r[c]) for c in ("en", "ee", "ed", "evn", "eve", "evd")])
    trials: dict = {}
    for (trial, _), (role, v) in groups.items():
        trials.setdefault(trial, []).append((role, np.array(v) / 1000.0))
    return ([[w for _, w in g] for g in trials.values()], [[r for r, _ in g] for g in trials.values()], EXPORT_DT)


def leader_hold(trials: list[Path]) -> dict[str, float]:
    """The leaders' true position about its window mean (RMS per axis, m), its estimate's, and the
    RMS over trials of the two leaders' mean true offset from each other minus the nominal (the
    part no translation or scaling of the square absorbs: n and d for the east-west leader edge)."""
    tr_sd, est_sd, rel = [], [], []
    for t in trials:
        e = {a: v for a, v in trial_errors(t).items() if v["role"] == "leader"}
        for v in e.values():
            tr_sd.append(np.var(v["truth"][:, :3], axis=0))
            est_sd.append(np.var(v["est"][:, :3], axis=0))
        if len(e) == 2:
            (a, va), (b, vb) = sorted(e.items())
            rel.append((vb["truth"][:, :3] - vb["est"][:, :3]).mean(0) - (va["truth"][:, :3] - va["est"][:, :3]).mean(0))
    out = {}
    for j, ax in enumerate(AXES):
        out[f"truth_sd_{ax}"] = float(np.sqrt(np.mean([x[j] for x in tr_sd])))
        out[f"est_sd_{ax}"] = float(np.sqrt(np.mean([x[j] for x in est_sd])))
        out[f"relative_offset_{ax}"] = float(np.sqrt(np.mean([r[j] ** 2 for r in rel]))) if rel else math.nan
    return out


def _print(name: str, s: dict) -> None:
    keys = sorted(s)
    print(f"{name}:")
    for pre in ("pos_sd", "pos_tau", "pos_hf", "pos_xc", "vel_sd", "vel_tau", "vel_hf", "vel_xc", "offset",
                "offset_rel", "pv"):
        vals = [f"{s[f'{pre}_{ax}']:.3f}" for ax in AXES if f"{pre}_{ax}" in keys]
        if vals:
            print(f"  {pre:8s} n/e/d  {' / '.join(vals)}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("trials", nargs="*", type=Path, help="trial folders (OUT/raw/LAW-K of run.py)")
    p.add_argument("--model", action="store_true", help="also EstimateModel (defaults) sampled the same way")
    p.add_argument("--roles", action="store_true", help="leaders and followers separately")
    p.add_argument("--leaders", action="store_true", help="the leaders' true hold")
    p.add_argument("--export", type=Path, help="write the steady windows as a small gzip CSV")
    p.add_argument("--from-export", type=Path, help="statistics of an exported file")
    p.add_argument("--preset", choices=("defaults", "sih_hover"), default="defaults",
                   help="with --model: EstimateParams() or EstimateParams.sih_hover() (the hover fit)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="with --model: an EstimateParams field instead of its default (a Python literal)")
    a = p.parse_args(argv)
    trials = [t for t in a.trials if (t / "record.csv").exists()]
    rec = None
    if a.from_export:
        wins, _, dt = load_export(a.from_export)
        rec = error_stats(wins, dt)
        _print(f"{a.from_export} ({sum(map(len, wins))} windows)", rec)
    if trials:
        rec = error_stats(windows_of(trials), DT)
        _print(f"records ({len(trials)} trials)", rec)
        if a.roles:
            for role in ("leader", "follower"):
                _print(f"  {role}s", error_stats(windows_of(trials, role), DT))
        if a.leaders:
            print("leaders' hold:", {k: round(v, 3) for k, v in leader_hold(trials).items()})
    if a.model:
        import ast
        import dataclasses
        from sim_bridge.estimator import EstimateParams
        over = {k: ast.literal_eval(v) for k, v in (x.split("=", 1) for x in a.param)}
        base = EstimateParams.sih_hover() if a.preset == "sih_hover" else EstimateParams()
        m = error_stats(model_windows(dataclasses.replace(base, **over)), DT)
        _print(f"EstimateModel ({a.preset}{', ' + str(over) if over else ''})", m)
        if rec:
            print("model / record:", {k: round(m[k] / rec[k], 2) for k in rec if rec[k]})
    if a.export:
        print(f"wrote {a.export}: {export(trials, a.export)} windows, {a.export.stat().st_size} bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
