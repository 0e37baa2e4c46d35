"""`offboard sweep SPEC.yaml [--out DIR] [--scheduler tcp://host:8786] [--workers N]`."""

from __future__ import annotations

import sys
from pathlib import Path

from ..configfile import ConfigError


def add_arguments(p) -> None:
    p.add_argument("spec", help="sweep spec (YAML), e.g. configs/sweeps/robustness.yaml")
    p.add_argument("--out", default=None, help="results folder (default: sweeps/<spec name>)")
    p.add_argument("--scheduler", default=None,
                   help="Dask scheduler address (tcp://host:8786): run the tasks on that cluster")
    p.add_argument("--workers", type=int, default=None, help="local processes (default: CPU count; 1: in this process)")
    p.add_argument("--no-plots", action="store_true", help="write the Parquet table only")
    p.add_argument("--replot", action="store_true", help="redraw the figures and summary from OUT/runs.parquet")
    p.add_argument("--dry-run", action="store_true", help="validate the spec, print the runs and tasks, run nothing")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args) -> int:
    from .report import write_report, write_table
    from .run import run_sweep
    from .spec import expand, load_spec
    from .task import describe, make_tasks

    try:
        spec = load_spec(args.spec)
    except ConfigError as exc:
        print(f"offboard sweep: {exc}", file=sys.stderr)
        return 2
    if args.workers is not None and args.workers < 1:
        print(f"offboard sweep: --workers: must be >= 1, got {args.workers}", file=sys.stderr)
        return 2
    if args.dry_run:
        tasks = make_tasks(spec, expand(spec))
        print(f"{spec.name}: {sum(t.size for t in tasks)} runs in {len(tasks)} tasks")
        for t in tasks:
            print(f"  {describe(t)}")
        return 0
    out = Path(args.out) if args.out else Path("sweeps") / spec.name
    if args.replot:
        from .report import FILE, read_table
        if not (out / FILE).is_file():
            print(f"offboard sweep: --replot: no {out / FILE}", file=sys.stderr)
            return 2
        for p in write_report(read_table(out / FILE), spec, out)[1:]:
            print(f"wrote {p}")
        return 0
    table = run_sweep(spec, scheduler=args.scheduler, workers=args.workers, progress=not args.quiet)
    paths = [write_table(table, out)] if args.no_plots else write_report(table, spec, out)
    for p in paths:
        print(f"wrote {p}")
    return 0
