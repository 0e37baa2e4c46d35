"""``offboard demo`` command line: arguments and exit codes (0 converged, 1 failed or not converged,
2 bad arguments, 130 interrupted)."""

from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path

from .setup import FORMATIONS, LAWS, PROFILES, DemoError


class _Deprecated(argparse.Action):
    """An old option spelling: stores like the new one and says so on stderr."""

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"offboard demo: note: {option_string} is now --{self.dest}", file=sys.stderr)
        setattr(namespace, self.dest, values)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--formation", default="cube_braced",
                   help=f"{' | '.join(FORMATIONS)} | PATH (default cube_braced: the paper's cube with 7 diagonals, "
                        f"5x stiffer; cube: the paper's 11 edges, whose lower layer sags: docs/results/demo_altitude.md)")
    p.add_argument("--profile", choices=PROFILES, default="constant",
                   help="leader motion profile: static, constant v0, time-varying v0, or constant v0 in wind "
                        "(default constant)")
    p.add_argument("--scenario", choices=PROFILES, dest="profile", default=argparse.SUPPRESS, action=_Deprecated,
                   help=argparse.SUPPRESS)  # the old spelling of --profile
    p.add_argument("--law", choices=LAWS, default="ndo_px4",
                   help="follower control law (default ndo_px4, the one that flies PX4 best: docs/px4-sitl.md)")
    p.add_argument("--setpoint", choices=("velocity", "acceleration"), default="velocity",
                   help="setpoint type the daemons stream (default velocity)")
    p.add_argument("--noise-deg", type=float, default=0.5, help="bearing noise, deg per axis (default 0.5)")
    p.add_argument("--no-estimate-error", action="store_true",
                   help="the simulator reports the truth (no PX4-like estimate error; for experiments)")
    p.add_argument("--gain", action="append", default=[], metavar="NAME=VALUE",
                   help="override a gain of the follower law (repeatable; for experiments)")
    p.add_argument("--duration", type=float, default=40.0,
                   help="formation flight after the take-off phase, s (default 40; the whole run is ~30 s longer)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default ./demo-out/<UTC time>/)")
    p.add_argument("--port-offset", type=int, default=None,
                   help="UDP port offset (default: a free one; forced offsets must be free)")
    p.add_argument("--bound", type=float, default=None,
                   help="convergence bound on each follower's bearing error over the final window "
                        "(default 0.3 per edge of the follower, about 17 deg)")
    p.add_argument("--final-window", type=float, default=5.0, help="final window for the criterion, s (default 5)")
    p.add_argument("--lead", type=float, default=None,
                   help="seconds from the daemons' launch to the formation start (default: 16 + 1.4 per vehicle)")
    p.add_argument("--seed", type=int, default=1, help="simulator seed (start positions, noise)")
    p.add_argument("--quiet", action="store_true", help="no live status")


def run(args: argparse.Namespace) -> int:
    from .run import main

    try:
        return asyncio.run(main(args))
    except DemoError as exc:
        print(f"offboard demo: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("offboard demo: interrupted", file=sys.stderr)
        return 130
