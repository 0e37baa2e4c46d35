"""The ``offboard`` command. Each subcommand lives in its own module exposing
``add_arguments(parser)`` and ``run(args) -> int``; modules are imported only when used."""

from __future__ import annotations

import argparse
import importlib
import sys

SUBCOMMANDS = {
    "check": ("offboard.check", "validate a formation file or a drone config"),
    "reproduce": ("offboard.offline.reproduce", "reproduce the paper's simulation section"),
    "sim": ("offboard.offline.world_adapter", "run the MAVLink multi-vehicle simulator"),
    "run": ("offboard.daemon_cli", "run the per-drone formation daemon from a config"),
    "plot": ("offboard.plot", "plot flight logs"),
    "demo": ("offboard.demo.cli", "fly a formation in the built-in simulator, one daemon per drone"),
    "camera": ("offboard.bearings.virtual_camera", "SITL virtual camera: bearings from GCS telemetry"),
    "sweep": ("offboard.sweep.cli", "sweep laws, gains, camera, disturbances, formations (local or Dask)"),
    "relay": ("offboard.faultrelay", "UDP fault-injection relay for a MAVLink link (loss, latency, blackouts)"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="offboard", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    chosen = sys.argv[1] if len(sys.argv) > 1 else None
    for name, (module, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        if name == chosen:  # import lazily: only the chosen subcommand pays for its imports
            importlib.import_module(module).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    if argv is not None:
        sys.argv = ["offboard", *argv]
    parser = build_parser()
    args = parser.parse_args(sys.argv[1:])
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    return int(importlib.import_module(args._module).run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
