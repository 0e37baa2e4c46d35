"""Sweep results: the Parquet table (one row per run) and its summary (PNG figures, a Markdown table).

Figures: for every swept numeric parameter, the success rate and the steady bearing error (median
and interquartile band over the starts) against it, one line per law and formation. In a grid the
other swept parameters are held at their first listed value (the baseline: a one-factor slice);
in a random sweep the parameter is binned and the others are pooled.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .spec import PARAMETERS, SweepSpec

LABELS = {"noise_deg": "bearing noise, deg (per tangent axis)", "dropout": "bearing dropout probability",
          "fov_half_angle_deg": "field of view half-angle, deg (180: none)", "range_m": "camera range, m",
          "camera_rate_hz": "camera frames per second", "max_age_s": "bearing hold, s",
          "leader_speed": "leaders' speed, m/s"}
LOG_X = {"camera_rate_hz", "range_m"}
FILE = "runs.parquet"


def write_table(table: pa.Table, out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    path = out / FILE
    pq.write_table(table, path)
    return path


def read_table(path: Path) -> pa.Table:
    return pq.read_table(path)


def _col(table: pa.Table, name: str) -> np.ndarray:
    return np.asarray(table.column(name).to_pylist())


def _baseline_mask(table: pa.Table, spec: SweepSpec, *free: str) -> np.ndarray:
    """Rows where every swept parameter other than ``free`` has its first listed value."""
    keep = np.ones(table.num_rows, bool)
    fill = {"fov_half_angle_deg": 180.0, "range_m": np.inf, "camera_rate_hz": 1.0 / spec.sim.tc}
    for a in spec.parameters:
        if a.name in free or not a.swept or a.range is not None or not PARAMETERS[a.name].numeric:
            continue
        v0 = fill.get(a.name) if a.values[0] is None else float(a.values[0])
        keep &= _col(table, a.name) == v0
    for col in spec.swept_gains:  # gains at their first value
        law, gain = col.split(".", 1)
        axis = next(g for g in spec.laws[law] if g.name == gain)
        if axis.range is None:
            vals = _col(table, col)
            keep &= (_col(table, "law") != law) | (vals == float(axis.values[0]))
    return keep


def curves(table: pa.Table, spec: SweepSpec, x: str) -> dict:
    """(law, formation) -> {x, success, median, q25, q75, runs} along parameter ``x``."""
    xs = _col(table, x).astype(float)
    mask = _baseline_mask(table, spec, x) if spec.mode == "grid" else np.ones(table.num_rows, bool)
    if spec.mode == "random":
        edges = np.unique(np.quantile(xs, np.linspace(0, 1, 7)))
        centre = np.digitize(xs, edges[1:-1])
        xs = np.array([0.5 * (edges[k] + edges[k + 1]) for k in centre])
    law, form = _col(table, "law"), _col(table, "formation")
    ok, err = _col(table, "success").astype(bool), _col(table, "steady_bearing_error").astype(float)
    out = {}
    for key in dict.fromkeys(zip(law.tolist(), form.tolist())):
        sel = mask & (law == key[0]) & (form == key[1])
        levels = np.unique(xs[sel])
        rows = {"x": levels, "success": [], "median": [], "q25": [], "q75": [], "runs": []}
        for v in levels:
            s = sel & (xs == v)
            e = np.where(np.isfinite(err[s]), err[s], np.inf)
            rows["success"].append(ok[s].mean())
            rows["median"].append(np.median(e))
            rows["q25"].append(np.quantile(e, 0.25))
            rows["q75"].append(np.quantile(e, 0.75))
            rows["runs"].append(int(s.sum()))
        out[key] = {k: np.asarray(v) for k, v in rows.items()}
    return out


def plot_parameter(table: pa.Table, spec: SweepSpec, x: str, path: Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = curves(table, spec, x)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    styles = ["-", "--", ":", "-."]
    forms = list(dict.fromkeys(f for _, f in data))
    for k, ((law, form), c) in enumerate(data.items()):
        style = styles[forms.index(form) % len(styles)]
        label = law if len(forms) == 1 else f"{law}, {form}"
        line, = a1.plot(c["x"], 100 * c["success"], style, marker="o", label=label)
        med = np.where(np.isfinite(c["median"]), c["median"], np.nan)
        a2.plot(c["x"], med, style, marker="o", color=line.get_color(), label=label)
        a2.fill_between(c["x"], np.where(np.isfinite(c["q25"]), c["q25"], np.nan),
                        np.where(np.isfinite(c["q75"]), c["q75"], np.nan), color=line.get_color(), alpha=0.15)
    a1.set_ylabel("success, % of runs")
    a1.set_ylim(-3, 103)
    a2.set_ylabel("steady bearing error, sum over edges (rad)")
    a2.set_yscale("log")
    a2.axhline(spec.metrics.threshold, color="0.5", lw=0.8, ls="--")
    for a in (a1, a2):
        if x in LOG_X:
            a.set_xscale("log")
        a.set_xlabel(LABELS.get(x, x))
        a.grid(alpha=0.3)
    a1.legend(fontsize=8)
    base = "one-factor slice: other parameters at their first value" if spec.mode == "grid" else "binned, others pooled"
    fig.suptitle(f"{spec.name}: {x} ({base}; threshold {spec.metrics.threshold:g}, "
                 f"{spec.sim.duration:g} s runs)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_heatmap(table: pa.Table, spec: SweepSpec, x: str, y: str, path: Path) -> Path:
    """Success rate over two grid parameters (the others at their first value), one panel per law
    and formation."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xs, ys = _col(table, x).astype(float), _col(table, y).astype(float)
    law, form, ok = _col(table, "law"), _col(table, "formation"), _col(table, "success").astype(bool)
    keys = list(dict.fromkeys(zip(law.tolist(), form.tolist())))
    base = _baseline_mask(table, spec, x, y)
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys) + 1.0, 3.8), squeeze=False,
                             layout="constrained")
    xv, yv = np.unique(xs), np.unique(ys)
    for ax, key in zip(axes[0], keys):
        sel = base & (law == key[0]) & (form == key[1])
        grid = np.full((yv.size, xv.size), np.nan)
        for i, b in enumerate(yv):
            for j, a in enumerate(xv):
                s = sel & (xs == a) & (ys == b)
                if s.any():
                    grid[i, j] = 100 * ok[s].mean()
        im = ax.imshow(grid, origin="lower", vmin=0, vmax=100, cmap="viridis", aspect="auto")
        for i in range(yv.size):
            for j in range(xv.size):
                if np.isfinite(grid[i, j]):
                    ax.text(j, i, f"{grid[i, j]:.0f}", ha="center", va="center", fontsize=7,
                            color="w" if grid[i, j] < 60 else "k")
        ax.set_xticks(range(xv.size), [f"{v:g}" for v in xv])
        ax.set_yticks(range(yv.size), [f"{v:g}" for v in yv])
        ax.set_xlabel(LABELS.get(x, x), fontsize=8)
        ax.set_ylabel(LABELS.get(y, y), fontsize=8)
        ax.set_title(f"{key[0]}, {key[1]}: success %", fontsize=9)
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8)
    fig.suptitle(f"{spec.name}: success % (other parameters at their first value)", fontsize=9)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def summary_markdown(table: pa.Table, spec: SweepSpec) -> str:
    """One table per swept parameter: success rate and median steady error per law/formation."""
    out = [f"# Sweep `{spec.name}`: summary", "",
           f"{table.num_rows} runs; success = the summed bearing error falls below {spec.metrics.threshold:g} "
           f"and stays below until the end of the {spec.sim.duration:g} s run (offboard/core/metrics.py "
           f"convergence_time); steady error = RMS over the last {spec.metrics.steady_window:g} s.", ""]
    for x in spec.swept_parameters:
        if not PARAMETERS[x].numeric:
            continue
        data = curves(table, spec, x)
        out += [f"## {LABELS.get(x, x)}", "", "| law | formation | " + x + " | runs | success | median steady error |",
                "|---|---|---|---|---|---|"]
        for (law, form), c in data.items():
            for k, v in enumerate(c["x"]):
                med = c["median"][k]
                out.append(f"| {law} | {form} | {v:g} | {c['runs'][k]} | {100 * c['success'][k]:.0f} % | "
                           f"{'diverged' if not np.isfinite(med) else f'{med:.3g}'} |")
        out.append("")
    return "\n".join(out)


def write_report(table: pa.Table, spec: SweepSpec, out: Path) -> list[Path]:
    """runs.parquet, one PNG per swept numeric parameter, a heatmap of the first two, summary.md."""
    paths = [write_table(table, out)]
    numeric = [x for x in spec.swept_parameters if PARAMETERS[x].numeric]
    for x in numeric:
        paths.append(plot_parameter(table, spec, x, out / f"{x}.png"))
    grid_axes = [x for x in numeric if next(a for a in spec.parameters if a.name == x).range is None]
    if spec.mode == "grid" and len(grid_axes) >= 2:
        paths.append(plot_heatmap(table, spec, grid_axes[0], grid_axes[1], out / f"{grid_axes[0]}_x_{grid_axes[1]}.png"))
    (out / "summary.md").write_text(summary_markdown(table, spec) + "\n")
    paths.append(out / "summary.md")
    return paths
