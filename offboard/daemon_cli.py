"""``offboard run CONFIG [--start-at T] [--port-offset N] [--duration S]``: fly one drone.

SIGINT/SIGTERM (or ``--duration`` seconds of mission time) end the flight with the configured
on-stop action (HOLD or LAND, confirmed from HEARTBEAT) and a flushed log. The last line on
stdout is a one-line JSON summary. Exit codes: 0 clean stop, 2 bad config, 3 handshake failed,
4 on-stop action not confirmed, 5 the vehicle left OFFBOARD under external control.
"""

from __future__ import annotations

import asyncio
import logging
import signal
import sys


def add_arguments(p) -> None:
    p.add_argument("config", metavar="CONFIG", help="per-drone YAML config (see docs/daemon.md)")
    p.add_argument("--start-at", type=float, default=None, metavar="UNIX_TIME",
                   help="shared mission start time (UNIX seconds); overrides start.time in the config")
    p.add_argument("--port-offset", type=int, default=0, metavar="N",
                   help="add N to the MAVLink URL port and the bearing port (simulator port plans)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds of mission time (on-stop action, exit 0)")
    p.add_argument("--log", default=None, metavar="FILE", help="flight log path (default: log.dir/vehicle<ID>-<time>.csv)")
    p.add_argument("--verbose", "-v", action="count", default=0, help="more log output on stderr")


async def _serve(cfg, args) -> dict:
    from .daemon import Daemon

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        return await Daemon(cfg, start_at=args.start_at, duration=args.duration, stop=stop, log_path=args.log).run()
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)


def run(args) -> int:
    from .config import load_config
    from .daemon import summary_line
    from offboard.configfile import ConfigError

    logging.basicConfig(level=logging.WARNING - 10 * min(args.verbose, 2), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        cfg = load_config(args.config)
        if args.port_offset:
            cfg = cfg.with_port_offset(args.port_offset)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        summary = asyncio.run(_serve(cfg, args))
    except OSError as exc:  # e.g. the link's or the camera's UDP port is taken
        print(f"error: vehicle {cfg.vehicle.id}: cannot open {cfg.vehicle.url} or bearing port "
              f"{cfg.bearings.port}: {exc}", file=sys.stderr)
        return 1
    print(summary_line(summary), flush=True)
    return int(summary["exit_code"])
