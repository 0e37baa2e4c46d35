"""``offboard check PATH...``: validate formation files and drone configs."""

from __future__ import annotations

import sys
import numpy as np

from .configfile import ConfigError, LocatedYaml
from .formation import Formation
from .formation_file import load_formation


def add_arguments(p) -> None:
    p.add_argument("paths", nargs="+", metavar="PATH", help="formation file(s) or drone config(s)")
    p.add_argument("--quiet", "-q", action="store_true", help="print only errors")


def describe(f: Formation) -> str:
    rep = f.uniqueness()
    lines = [f"formation {f.name} ({f.source}): {f.n} agents, {f.m} edges, {f.dim}D, frame {f.frame}",
             f"  leaders:   {list(f.leaders)}",
             f"  followers: {list(f.followers)}",
             "  edges (i -> j: g*_ij):"]
    for (i, j), g in zip(f.edges, f.bearings):
        lines.append(f"    {f.ids[i]:>3} -> {f.ids[j]:<3} [{', '.join(f'{x:+.4f}' for x in g)}]")
    verdict = "unique" if rep.unique else f"NOT unique (under-constrained: {list(rep.underconstrained)})"
    lines.append(f"  target: {verdict}; lambda_min(B_ff) = {rep.lambda_min:.6g}, cond(B_ff) = {rep.condition_number:.6g}")
    if f.leader_positions is not None:
        target = f.target()
        lines.append("  target shape for the stored leader positions:")
        for a, p in zip(f.ids, target):
            tag = "L" if f.is_leader(a) else " "
            lines.append(f"    {tag} {a:>3}: [{', '.join(f'{x:+8.3f}' for x in np.round(p, 6) + 0.0)}]")
    return "\n".join(lines)


def _is_drone_config(path: str) -> bool:
    """A mapping with a ``vehicle`` section; raises ConfigError for a file that is no YAML mapping."""
    data = LocatedYaml(path).mapping("vehicle, formation, ... (a drone config) or agents, leaders, edges, frame "
                                     "(a formation file)")
    return "vehicle" in data


def run(args) -> int:
    """Exit 0 if every file is valid, else 2; each bad file gives one ``error: file:line: field: what`` line."""
    status = 0
    for path in args.paths:
        try:
            if _is_drone_config(path):
                from .config import load_config  # drone configs arrive with the daemon

                cfg = load_config(path)
                if not args.quiet:
                    print(f"config {path}: OK: vehicle {cfg.vehicle.id}, role {cfg.role}, formation {cfg.formation.name}")
            else:
                f = load_formation(path)
                if not args.quiet:
                    print(describe(f))
        except ConfigError as exc:
            print(f"error: {exc}", file=sys.stderr)
            status = 2
    return status
