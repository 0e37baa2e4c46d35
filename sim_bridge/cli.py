"""``python -m sim_bridge`` (and, with paper scenario files too, ``offboard sim``:
offboard/offline/world_adapter.py): run the PX4-like MAVLink multi-vehicle simulator until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import sys

from offboard import signing

log = logging.getLogger("sim_bridge.cli")


WORLD_HELP = "world YAML (configs/worlds/: spawn, homes, estimate/delay/camera, wind, plants)"


def add_arguments(p: argparse.ArgumentParser, scenario_help: str = WORLD_HELP) -> None:
    p.add_argument("--formation", required=True, help="formation YAML (e.g. configs/formations/cube.yaml)")
    p.add_argument("--world", "--scenario", dest="scenario", metavar="FILE", help=scenario_help)  # --scenario: old spelling
    p.add_argument("--speed", type=float, default=1.0, help="sim time per wall time (default 1.0 = real time)")
    p.add_argument("--port-offset", type=int, default=0, help="added to every PX4 SITL port (default 0)")
    p.add_argument("--no-estimate-error", action="store_true", help="telemetry reports the truth")
    p.add_argument("--no-delay", action="store_true", help="setpoints reach the physics at once")
    p.add_argument("--no-camera", action="store_true", help="do not send simulated bearing datagrams")
    p.add_argument("--no-truth-link", action="store_true",
                   help="do not send the SIH display link (HIL_STATE_QUATERNION of the truth, 25 Hz, to 19410+k+offset)")
    p.add_argument("--homes", metavar="N,E;N,E;...",
                   help="vehicles on the ground at these points (metres north, east of the world origin; "
                        "one per agent in formation order), each home under it; overrides the spawn of "
                        "--world. Write --homes=... when the first value is negative")
    p.add_argument("--duration", type=float, help="stop after this many sim seconds")
    p.add_argument("--physics-hz", type=float, default=250.0, help="fixed physics step rate (default 250)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the estimate/camera noise")
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing: the vehicles sign everything and accept only frames signed with this "
                        "key (32 bytes, 64 hex digits, mode 0600; docs/mavlink.md, Signing)")
    p.add_argument("--signing-link-id", type=int, default=0, help="the vehicles' signing link id (default 0)")
    p.add_argument("-v", "--verbose", action="store_true", help="log mode changes and failsafes")


def parse_homes(text: str, n: int) -> list[tuple[float, float, float]]:
    """``"N,E;N,E;..."`` (or N,E,0) -> n ground points (world NED); ValueError naming the problem."""
    import math
    items = [x.strip() for x in text.split(";") if x.strip()]
    if len(items) != n:
        raise ValueError(f"--homes: {len(items)} points for {n} vehicles")
    out = []
    for item in items:
        try:
            v = [float(x) for x in item.split(",")]
        except ValueError:
            raise ValueError(f"--homes: {item!r} is not N,E") from None
        if len(v) not in (2, 3) or not all(math.isfinite(x) for x in v) or (len(v) == 3 and v[2] != 0):
            raise ValueError(f"--homes: {item!r} is not N,E (on the ground)")
        out.append((v[0], v[1], 0.0))
    return out


def port_table(sim) -> str:
    pp = sim.port_plan
    ids = sim.formation.ids
    rows = [f"{'k':>3} {'agent':>5} {'sysid':>5} {'offboard bind':>13} {'-> client':>9} "
            f"{'gcs bind':>8} {'-> gcs':>6} {'camera ->':>9} {'truth ->':>8}"]
    for k in range(sim.n):
        rows.append(f"{k:>3} {ids[k]:>5} {k + 1:>5} {pp.vehicle_offboard(k):>13} {pp.client_offboard(k):>9} "
                    f"{pp.vehicle_gcs(k):>8} {pp.gcs():>6} {pp.camera(k):>9} "
                    f"{pp.truth(k) if sim.want_truth_link else '-':>8}")
    return "\n".join(rows)


async def _main(args, load_world=None) -> int:
    from offboard.core.ports import PortPlan
    from offboard.formation_file import load_formation
    from sim_bridge.server import SimBridge
    from sim_bridge.world_config import WorldConfig
    if load_world is None:
        from sim_bridge.world_loader import load_world

    formation = load_formation(args.formation)
    if args.scenario:
        world = load_world(args.scenario, formation)
    else:
        world = WorldConfig.default(formation, formation.n)
    if args.homes:
        import dataclasses
        world = dataclasses.replace(world, spawn=tuple(parse_homes(args.homes, formation.n)),
                                    airborne=(False,) * formation.n)
    key = None
    if getattr(args, "signing_key", None):
        from offboard.signing import load_key
        key = load_key(args.signing_key)
    sim = SimBridge(formation, world, PortPlan(args.port_offset), speed=args.speed,
                    estimate_error=not args.no_estimate_error, delay=not args.no_delay,
                    camera=not args.no_camera, physics_hz=args.physics_hz, seed=args.seed,
                    truth_link=not args.no_truth_link, signing_key=key,
                    signing_link_id=getattr(args, "signing_link_id", 0))
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    async with sim:
        print(f"sim_bridge: {sim.n} vehicles, formation {formation.name}, speed {args.speed}, "
              f"physics {args.physics_hz:g} Hz", flush=True)
        print(port_table(sim), flush=True)
        print("sim_bridge: running", flush=True)
        waiters = [asyncio.create_task(stop.wait())]
        if args.duration is not None:
            waiters.append(asyncio.create_task(sim.wait_sim(args.duration)))
        done, pending = await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
        for w in pending:
            w.cancel()
        for w in done:
            w.result()
        print(f"sim_bridge: stopped at t={sim.t:.3f} s sim", flush=True)
        if key is not None:
            tot = {r: sum(c[f"sig_{r}"] for c in sim.counters) for r in signing.REASONS}
            print("sim_bridge: signing rejected " + ", ".join(f"{r} {n}" for r, n in tot.items()), flush=True)
    return 0


def run(args, load_world=None) -> int:
    """``load_world(path, formation) -> WorldConfig`` reads ``--world`` (default: world files only)."""
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if not (args.speed > 0):
        print(f"offboard sim: --speed must be > 0, got {args.speed}", file=sys.stderr)
        return 2
    try:
        return asyncio.run(_main(args, load_world))
    except (OSError, ValueError) as exc:
        print(f"offboard sim: {exc}", file=sys.stderr)
        return 1
