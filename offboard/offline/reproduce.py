"""``offboard reproduce``: run the paper's Section 4 scenarios, write metrics.json, table2.md,
Figures 4-8 and the random sweep (sweep.json, sweep.png). See docs/reproduction.md.

    offboard reproduce [--case all|case1|case2|case3|sweep|NAME] [--out DIR] [--random N] [--seed S]
    python -m offboard.offline.reproduce --write-golden      # regenerate tests/golden/*.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from ..formation_file import load_formation
from offboard.configfile import ConfigError
from offboard.core.metrics import squeeze_run, to_jsonable
from offboard.core.plants import build_plant
from .progress import Progress
from .scenario import Scenario, load_scenario, scenario_paths

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_OUT = ROOT / "docs" / "results"
GOLDEN_DIR = ROOT / "tests" / "golden"
GROUPS = {"case1": ("case1_static", "case1_constant_v0", "case1_time_varying_v0"),
          "case2": ("case2_external_disturbance", "case2_parameter_perturbation"),
          "case3": ("case3_comparison",)}
FIGURE_TITLES = {4: "Figure 4: static formation (Case 1)", 5: "Figure 5: constant-velocity tracking (Case 1)",
                 6: "Figure 6: time-varying velocity tracking (Case 1)",
                 7: "Figure 7: external disturbance (top) and parameter perturbation (bottom) (Case 2)",
                 8: "Figure 8: proposed law (top) vs bearing-only PD (bottom) (Case 3)"}
LAW_SHORT = {"ndo_backstepping": "proposed", "bearing_pd": "PD"}

# Golden regression runs: small, fast variants of the paper's scenarios (tests/test_offline_golden.py).
GOLDEN = {
    "case3_short": dict(scenario="case3_comparison", duration=3.0, windows=((0.0, 1.5), (1.5, 3.0)),
                        disturbance={"kind": "step", "t0": 1.5, "value": [1, 1]}),
    "case1_static_short": dict(scenario="case1_static", duration=2.0, windows=((0.0, 2.0),), disturbance=None),
    # long enough for the proposed law to converge (non-null convergence times, converged regime)
    "case3_converged": dict(scenario="case3_comparison", duration=6.0, windows=((0.0, 4.5), (4.5, 6.0)),
                            disturbance={"kind": "step", "t0": 4.5, "value": [1, 1]}),
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--case", default="all",
                   help="all | case1 | case2 | case3 | sweep | a scenario name from configs/scenarios (default all)")
    p.add_argument("--out", default=str(DEFAULT_OUT), help=f"output directory (default {DEFAULT_OUT})")
    p.add_argument("--random", type=int, default=120, metavar="N",
                   help="random-formation runs per law in the sweep, plus perturbed paper-formation copies (0: no sweep; default 120; only with --case all|sweep)")
    p.add_argument("--seed", type=int, default=2023, help="seed of the random sweep (default 2023)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--write-golden", action="store_true", help="regenerate tests/golden/*.json and exit")


def select(case: str) -> list[str]:
    paths = scenario_paths()
    if case == "all":
        return [n for g in GROUPS.values() for n in g]
    if case == "sweep":
        return []
    if case in GROUPS:
        return list(GROUPS[case])
    if case in paths:
        return [case]
    raise ConfigError(f"--case: unknown case {case!r} (known: all, sweep, {', '.join(GROUPS)}, {', '.join(paths)})")


def run_one(sc: Scenario, quiet: bool) -> tuple[dict, dict]:
    """All laws of a scenario: (results by law, jsonable metrics)."""
    from .runs import run_scenario, scenario_metrics

    results, out = {}, {}
    for law in sc.laws:
        res = run_scenario(sc, law, progress=not quiet, label=f"{sc.name} [{LAW_SHORT.get(law, law)}]")
        m = to_jsonable(squeeze_run(scenario_metrics(sc, res)))
        m["wall_time_s"] = round(res.wall_time, 2)
        results[law], out[law] = res, m
    return results, out


def _fmt(x, unit: str = "") -> str:
    if x is None:
        return "n.c."
    return f"{x:.3g}{unit}"


def table2(sc: Scenario, metrics: dict) -> str:
    """Table 2 with the paper's numbers side by side, and whether the proposed law wins each cell."""
    paper = sc.paper.get("table2", {})
    laws = ("ndo_backstepping", "bearing_pd")
    w = [f"[{a:g}, {b:g}{']' if k == len(sc.windows) - 1 else ')'}" for k, (a, b) in enumerate(sc.windows)]
    rows = [("RMS(sum_i v~_i1)", "rms_velocity_error", 0, ""), ("RMS(sum_i v~_i2)", "rms_velocity_error", 1, ""),
            ("RMS(sum |g_ij - g*_ij|)", "rms_bearing_error", None, ""),
            ("Max CT(v~_i1)", "ct_velocity_error", 0, " s"), ("Max CT(v~_i2)", "ct_velocity_error", 1, " s"),
            ("Max CT(sum |g_ij - g*_ij|)", "ct_bearing_error", None, " s")]
    head = "| index | " + " | ".join(f"{LAW_SHORT[l]} {ww}: ours (paper)" for l in laws for ww in w) + \
           " | proposed better (ours) |"
    lines = [head, "|" + "---|" * (2 + len(laws) * len(w))]
    all_better = True
    for label, key, axis, unit in rows:
        cells, wins = [], []
        vals = {}
        for law in laws:
            for k in range(len(w)):
                ours = metrics[law]["windows"][k][key]
                ours = ours if axis is None else ours[axis]
                pap = paper.get(law, {}).get(key)
                pap = None if pap is None else (pap[k] if axis is None else pap[k][axis])
                vals[(law, k)] = ours
                cells.append(f"{_fmt(ours, unit)} ({_fmt(pap, unit)})")
        for k in range(len(w)):
            a, b = vals[("ndo_backstepping", k)], vals[("bearing_pd", k)]
            a = math.inf if a is None else a
            b = math.inf if b is None else b
            # convergence times: "better" = no later (both may sit at the window start)
            win = a <= b if key.startswith("ct") else a < b
            wins.append("yes" if win else "NO")
            all_better &= win
        lines.append(f"| {label} | " + " | ".join(cells) + " | " + " / ".join(wins) + " |")
    notes = [
        "",
        f"Scenario `{Path(sc.source).name}`: dt = {sc.dt:g} s, duration {sc.duration:g} s. "
        "RMS over the window of the sum over followers 3-6 of the velocity-error component; "
        "CT = earliest time in the window after which the error stays below 0.01 (per follower, max over "
        "followers, for the velocity rows); n.c. = not below 0.01 at the window's end.",
        f"Proposed law better than PD in every cell: **{'yes' if all_better else 'no'}**.",
    ]
    return "\n".join(lines + notes) + "\n"


def golden_metrics(name: str) -> dict:
    """The metrics of one golden regression run (see GOLDEN)."""
    from .runs import run_scenario, scenario_metrics

    spec = GOLDEN[name]
    path = scenario_paths()[spec["scenario"]]
    sc = load_scenario(path)
    changes = {"windows": spec["windows"], "duration": spec["duration"]}
    if spec["disturbance"] is not None:
        plant_spec = dict(sc.plant_spec, disturbance=spec["disturbance"])
        changes.update(plant=build_plant(plant_spec, name), plant_spec=plant_spec)
    sc = sc.replace(**changes)
    out = {"scenario": spec["scenario"], "duration": spec["duration"], "dt": sc.dt, "laws": {}}
    for law in sc.laws:
        res = run_scenario(sc, law)
        out["laws"][law] = to_jsonable(squeeze_run(scenario_metrics(sc, res)))
    return out


def write_golden(directory: Path = GOLDEN_DIR) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for name in GOLDEN:
        path = directory / f"{name}.json"
        path.write_text(json.dumps(golden_metrics(name), indent=1) + "\n")
        written.append(path)
    return written


def sweep_config(n_runs: int, seed: int):
    from .sweep import SweepConfig

    # n_runs counts random formations only (2 dimensions x starts each); the perturbed copies of the
    # paper's cube and pentagon come on top of them.
    per_dim = max(1, math.ceil(n_runs / 2 / SweepConfig.starts_per_formation))
    return SweepConfig(seed=seed, formations_per_dim=per_dim, paper_copies=max(1, per_dim // 5))


def run(args) -> int:
    if args.write_golden:
        for p in write_golden():
            print(f"wrote {p}")
        return 0
    try:
        names = select(args.case)
        scenarios = [load_scenario(scenario_paths()[n]) for n in names]
    except ConfigError as exc:
        print(f"offboard reproduce: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    all_metrics, results = {}, {}
    for sc in scenarios:
        res, m = run_one(sc, args.quiet)
        results[sc.name] = (sc, res)
        all_metrics[sc.name] = {"source": str(Path(sc.source).resolve().relative_to(ROOT)) if Path(sc.source).resolve().is_relative_to(ROOT) else sc.source,
                                "description": sc.description, "dt": sc.dt, "control_period": sc.control_period,
                                "duration": sc.duration, "windows": [list(w) for w in sc.windows],
                                "laws": m, "paper": sc.paper}
    if all_metrics:
        path = out / "metrics.json"
        if path.exists() and args.case != "all":  # a partial run updates, not replaces
            old = json.loads(path.read_text())
            old.update(all_metrics)
            all_metrics = old
        path.write_text(json.dumps(all_metrics, indent=1) + "\n")
        print(f"wrote {path}")
    if results:
        from .figures import figure_rows

        by_fig: dict[int, list] = {}
        for name, (sc, res) in results.items():
            if sc.figure is None:
                continue
            for law, r in res.items():
                label = sc.name if len(res) == 1 else f"{sc.name} [{LAW_SHORT.get(law, law)}]"
                by_fig.setdefault(sc.figure, []).append((label, sc, r))
        for fig, rows in sorted(by_fig.items()):
            p = figure_rows(rows, out / f"fig{fig}.png", FIGURE_TITLES.get(fig, f"Figure {fig}"))
            print(f"wrote {p}")
    if "case3_comparison" in results:
        sc, _ = results["case3_comparison"]
        text = "# Table 2, reproduced\n\nGenerated by `offboard reproduce`; ours (the paper's value in parentheses).\n\n" + \
            table2(sc, all_metrics["case3_comparison"]["laws"])
        (out / "table2.md").write_text(text)
        print(f"wrote {out / 'table2.md'}")
    if args.case in ("all", "sweep") and args.random > 0:
        from .figures import sweep_figure
        from .sweep import run_sweep

        cfg = sweep_config(args.random, args.seed)
        cube = load_formation(ROOT / "configs" / "formations" / "cube.yaml")
        pentagon = load_formation(ROOT / "configs" / "formations" / "pentagon.yaml")
        factory = None if args.quiet else (lambda label: Progress(label, 1))
        sweep = run_sweep(cfg, cube, pentagon, factory)
        (out / "sweep.json").write_text(json.dumps(to_jsonable(sweep), indent=1) + "\n")
        sweep_figure(sweep, out / "sweep.png")
        print(f"wrote {out / 'sweep.json'}, {out / 'sweep.png'}")
        for law, s in sweep["summary"].items():
            print(f"  {law}: {json.dumps(to_jsonable(s))}")
    print(f"offboard reproduce: done in {time.perf_counter() - start:.0f} s", file=sys.stderr)
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m offboard.offline.reproduce", description=__doc__.splitlines()[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
