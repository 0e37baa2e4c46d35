"""Figures 4-8 of the paper (trajectories, bearing error, velocity error) and the sweep plot.
matplotlib with the Agg backend; files only."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .scenario import Scenario  # noqa: E402
from .simulator import SimResult  # noqa: E402

LAW_LABEL = {"ndo_backstepping": "proposed (NDO backstepping)", "bearing_pd": "bearing-only PD"}


def _trajectories(ax, sc: Scenario, res: SimResult, k: int = 0) -> None:
    f = sc.formation
    p = res.p[:, k]
    d = p.shape[-1]
    ok = np.all(np.isfinite(p), axis=(1, 2))
    p = p[ok]
    lead = set(int(i) for i in f.leader_idx)
    for i in range(f.n):
        col = "tab:red" if i in lead else "tab:blue"
        xs = [p[:, i, a] for a in range(d)]
        ax.plot(*xs, color=col, lw=0.8, alpha=0.8)
        ax.scatter(*[x[:1] for x in xs], color=col, marker="o", s=12)
        ax.scatter(*[x[-1:] for x in xs], color=col, marker="^", s=18)
    for i, j in f.edges:  # the final formation
        ax.plot(*[[p[-1, i, a], p[-1, j, a]] for a in range(d)], color="0.4", lw=0.6, ls="--")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if d == 3:
        ax.set_zlabel("z (m)")
    else:
        ax.set_aspect("equal", adjustable="datalim")


def _bearing(ax, res: SimResult, k: int = 0) -> None:
    ax.plot(res.t, res.bearing_error[:, k], color="k", lw=1)
    ax.set_yscale("log")
    ax.set_xlabel("t (s)")
    ax.set_ylabel(r"$\sum \|g_{ij} - g^*_{ij}\|$")
    ax.axhline(0.01, color="0.6", lw=0.6, ls=":")
    ax.grid(alpha=0.3)


def _velocity(ax, sc: Scenario, res: SimResult, k: int = 0) -> None:
    ve = res.velocity_error[:, k]
    d = ve.shape[-1]
    colors = ["tab:blue", "tab:orange", "tab:green"]
    for a in range(d):
        for i in range(ve.shape[1]):
            ax.plot(res.t, ve[:, i, a], color=colors[a], lw=0.6, alpha=0.8,
                    label=f"axis {a + 1}" if i == 0 else None)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(r"$v_i - v_0$ (m/s)")
    finite = ve[np.isfinite(ve)]
    if finite.size:
        lim = np.percentile(np.abs(finite), 99.5) * 1.1 + 1e-3
        ax.set_ylim(-lim, lim)
    ax.legend(fontsize=7, loc="upper right")
    ax.grid(alpha=0.3)


def figure_rows(rows: list[tuple[str, Scenario, SimResult]], path: Path, title: str) -> Path:
    """One row per (label, scenario, result): trajectories | bearing error | velocity error."""
    fig = plt.figure(figsize=(15, 4.2 * len(rows)))
    for r, (label, sc, res) in enumerate(rows):
        d = sc.formation.dim
        ax = fig.add_subplot(len(rows), 3, 3 * r + 1, projection="3d" if d == 3 else None)
        _trajectories(ax, sc, res)
        ax.set_title(f"{label}: trajectories", fontsize=9)
        ax = fig.add_subplot(len(rows), 3, 3 * r + 2)
        _bearing(ax, res)
        ax.set_title(f"{label}: bearing error", fontsize=9)
        ax = fig.add_subplot(len(rows), 3, 3 * r + 3)
        _velocity(ax, sc, res)
        ax.set_title(f"{label}: velocity error", fontsize=9)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def sweep_figure(sweep: dict, path: Path) -> Path:
    """CDF of the undisturbed convergence time and histogram of the final bearing error per law."""
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for law, runs in sweep["runs"].items():
        lab = LAW_LABEL.get(law, law)
        ct = np.sort([r["ct_bearing_error"][0] for r in runs])
        ct = np.where(np.isfinite(ct), ct, np.nan)
        axes[0].step(np.nan_to_num(ct, nan=sweep["windows"][0][1] * 1.05), np.arange(1, ct.size + 1) / ct.size,
                     where="post", label=lab)
        fin = np.array([r["final_bearing_error"] for r in runs], float)
        fin = np.where(np.isfinite(fin), fin, 1e2)
        axes[1].hist(np.log10(np.maximum(fin, 1e-12)), bins=30, alpha=0.6, label=lab)
        md = np.array([r["min_distance"] for r in runs], float)
        pu = np.array([r["peak_u"] for r in runs], float)
        axes[2].scatter(md, pu, s=10, alpha=0.6, label=lab)
    axes[0].set_xlabel("convergence time of the bearing error, undisturbed window (s)")
    axes[0].set_ylabel("fraction of runs converged")
    axes[1].set_xlabel("log10 final bearing error (disturbed)")
    axes[1].set_ylabel("runs")
    axes[2].set_xscale("log")
    axes[2].set_yscale("log")
    axes[2].set_xlabel("minimum inter-agent distance (m)")
    axes[2].set_ylabel("peak |u| (m/s^2)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    n = len(next(iter(sweep["runs"].values())))
    fig.suptitle(f"Sweep: {n} runs per law, random formations and perturbed paper formations (double integrator, step disturbance at "
                 f"{sweep['windows'][1][0]:g} s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
