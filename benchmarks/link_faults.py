"""The formation through a faulty MAVLink link: steady bearing error and failsafe count versus
loss rate and latency, and the 1 s / 5 s blackouts.

Setup: the square formation (2 leaders, 2 followers) on the built-in simulator in this process
(real MAVLink over UDP on free ports, estimate-error and delay models on), one Daemon per vehicle
(asyncio tasks, 25 Hz), every vehicle's link through its own ``offboard.faultrelay.FaultRelay``
(the simulator's offboard link <-> the daemon's udpin port; the same faults both ways, its own
seed). The camera's bearings go straight to the daemons (they are not on the MAVLink link). The
followers start off their places; once every daemon is FLYING the swarm flies ``--duration`` s.

Per case: the formation's truth bearing error (median over the last 8 s of flight), the
simulator's offboard-loss failsafes (COM_OF_LOSS_T), the daemons' LINK_LOST declarations
(timeouts.link_loss_s), their re-handshakes, exit codes, whether every daemon ended FLYING, and
what the relays dropped.

    python benchmarks/link_faults.py [--duration 30] [--png docs/results/faults/link_faults.png] [--json out.json]
    python benchmarks/link_faults.py --cases loss30,blackout5 --json F   (a subset, merged into F)
    python benchmarks/link_faults.py --plot-only --json F          (table and figure from F)
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import socket
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from offboard.config import config_from_dict  # noqa: E402
from offboard.demo.setup import swarm_documents  # noqa: E402
from offboard.daemon import Daemon  # noqa: E402
from offboard.faultrelay import FaultRelay, FaultSpec  # noqa: E402
from offboard.formation import bearing_error, bearings  # noqa: E402
from offboard.formation_file import load_formation  # noqa: E402
from offboard.core.ports import PortPlan
from offboard.ports import find_free_offset
from offboard.safety import Mode  # noqa: E402

SQUARE = ROOT / "configs" / "drones" / "px4-sitl" / "square.yaml"
PHYSICS_HZ = 125.0
RATE_HZ = 25.0
LINK_LOSS_S = 3.0  # the drone config's default timeouts.link_loss_s
EXTRA = {"bearings": {"max_age_s": 1.5}, "timeouts": {"link_loss_s": LINK_LOSS_S, "bearing_loss_s": 1.0}}
SHIFT = [[0, 0, 0], [0, 0, 0], [0.8, -0.6, 0], [-0.7, 0.9, 0]]  # followers start off their places
BLACKOUT_VEHICLE = 3  # index k of the follower whose link goes dark in the blackout cases
PNG = ROOT / "docs" / "results" / "faults" / "link_faults.png"


@dataclass(frozen=True)
class Case:
    name: str
    loss: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    blackout_s: float = 0.0  # one blackout of the follower BLACKOUT_VEHICLE's link
    blackout_at: float = 5.0  # s after every daemon was FLYING

    def spec(self) -> FaultSpec:
        return FaultSpec(loss=self.loss, latency_s=self.latency_s, jitter_s=self.jitter_s,
                         duplicate=self.duplicate, reorder=self.reorder)


CASES = [
    Case("clean"),
    Case("loss10", loss=0.1),
    Case("loss20", loss=0.2),
    Case("loss30", loss=0.3),
    Case("lat50", latency_s=0.05, jitter_s=0.01),
    Case("lat100", latency_s=0.1, jitter_s=0.02),
    Case("worst", loss=0.3, latency_s=0.1, jitter_s=0.02, duplicate=0.05, reorder=0.05),
    Case("blackout1", blackout_s=1.0),
    Case("blackout2", blackout_s=2.0),
    Case("blackout5", blackout_s=5.0),
]


def truth_error(sim, fn) -> float:
    g, _ = bearings(sim.fleet.pos, fn.edges)
    return float(bearing_error(g, fn.bearings))


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def fly_case(case: Case, plan: PortPlan, log_dir: Path, duration: float = 30.0,
                   handshake_s: float = 16.0, seed: int = 0, rate_hz: float = RATE_HZ) -> dict:
    """Fly the square through faulty links; returns the case's figures (see the module doc).
    ``duration``: seconds flown after every daemon was FLYING (then all stop: HOLD)."""
    from sim_bridge.server import SimBridge
    from sim_bridge.world_config import WorldConfig

    if case.blackout_s > 0:  # time to rejoin (re-handshake ~10 s on a loaded machine) and settle again
        duration = max(duration, case.blackout_at + case.blackout_s + 25.0)
    f = load_formation(SQUARE)
    w = WorldConfig.default(f)
    world = dataclasses.replace(w, spawn=tuple(map(tuple, w.spawn_ned + np.asarray(SHIFT, float))))
    docs = swarm_documents(SQUARE, port_offset=plan.offset, homes=world.home_ned, altitude=5.0,
                           log_dir=str(log_dir), extra=EXTRA, rate_hz=rate_hz)
    relays = []
    for k in range(f.n):
        port = _free_port()
        relays.append(FaultRelay(("127.0.0.1", plan.client_offboard(k)), ("127.0.0.1", port),
                                 forward=case.spec(), backward=case.spec(), seed=seed + 2 * k))
        docs[k]["vehicle"]["url"] = f"udpin://127.0.0.1:{port}"
    cfgs = [config_from_dict(d) for d in docs]
    fn = f.embed_3d().to_frame("ned")
    for r in relays:
        await r.start()
    samples: list[tuple[float, float]] = []  # (s since all were FLYING, truth bearing error)
    blackout_done = case.blackout_s <= 0
    modes_flying: list = []
    stop = asyncio.Event()
    try:
        async with SimBridge(f, world, plan, physics_hz=PHYSICS_HZ) as sim:
            ds = [Daemon(c, start_at=time.time() + handshake_s, stop=stop) for c in cfgs]
            tasks = [asyncio.create_task(d.run()) for d in ds]
            t0 = time.time()
            t_all = None  # when every daemon was FLYING: the flight's clock starts
            while not all(t.done() for t in tasks):
                await asyncio.sleep(0.2)
                now = time.time()
                if t_all is None:
                    if all(d.sup.mode == Mode.FLYING for d in ds):
                        t_all = now
                    elif now > t0 + 120:
                        stop.set()  # never all flying: recorded as such
                    continue
                tf = now - t_all
                if not blackout_done and tf >= case.blackout_at:
                    relays[BLACKOUT_VEHICLE].blackout(case.blackout_s)
                    blackout_done = True
                if not stop.is_set():
                    samples.append((tf, truth_error(sim, fn)))
                    modes_flying = [sim.mode(k) for k in range(f.n)]  # the vehicles' modes before the stop
                    if tf >= duration:
                        stop.set()
                if now > t0 + duration + 240:
                    raise RuntimeError(f"{case.name}: daemons did not finish")
            results = [t.result() for t in tasks]
            failsafes = [int(sim.vehicles[k].offboard_losses) for k in range(f.n)]
            modes = [sim.mode(k) for k in range(f.n)]
    finally:
        for r in relays:
            r.close()
    t = np.array([s[0] for s in samples])
    e = np.array([s[1] for s in samples])
    last = e[t >= t[-1] - 8.0] if t.size else e
    transitions = [[tr.new for tr in d.sup.transitions] for d in ds]

    def before_stop(states):
        flown = [s for s in states if s not in (Mode.STOPPING, Mode.STOPPED)]
        return flown[-1].value if flown else None

    return {
        "case": case.name, "loss": case.loss, "latency_ms": 1e3 * case.latency_s, "jitter_ms": 1e3 * case.jitter_s,
        "duplicate": case.duplicate, "reorder": case.reorder, "blackout_s": case.blackout_s,
        "steady_error": float(np.median(last)) if last.size else None,
        "error_at_start": float(e[0]) if e.size else None,
        "failsafes": int(sum(failsafes)), "failsafes_per_vehicle": failsafes,
        "link_lost": int(sum(s.count(Mode.LINK_LOST) for s in transitions)),
        "rehandshakes": int(sum(max(0, s.count(Mode.HANDSHAKE) - 1) for s in transitions)),
        "exit_codes": [r["exit_code"] for r in results],
        "reasons": [r["reason"] for r in results],
        "state_before_stop": [before_stop(s) for s in transitions],
        "modes_before_stop": modes_flying,
        "final_modes": modes,
        "overruns": [r["overruns"] for r in results],
        "ticks": [r["ticks"] for r in results],
        "max_tick_ms": [r["max_tick_ms"] for r in results],
        "longest_stream_gap_s": max(r.stats["backward"].max_gap_s for r in relays),  # daemon -> simulator
        "relay": [r.counts() for r in relays],
        "transitions": [r["transitions"] for r in results],
    }


def table(rows: list[dict]) -> str:
    head = (f"{'case':10s} {'loss':>5s} {'lat ms':>6s} {'jit ms':>6s} {'dark s':>6s} {'error':>6s} "
            f"{'failsafes':>9s} {'link_lost':>9s} {'rejoins':>7s} {'exit':>9s} {'ended':>s}")
    lines = [head]
    for r in rows:
        err = "  n/a" if r["steady_error"] is None else f"{r['steady_error']:6.3f}"
        ok = all(s == "flying" for s in r["state_before_stop"]) and all(
            m == "OFFBOARD" for m in r["modes_before_stop"]) and not any(r["exit_codes"])
        ended = "all flying in OFFBOARD" if ok else ",".join(
            f"{s}/{m}" for s, m in zip(r["state_before_stop"], r["modes_before_stop"]))
        lines.append(f"{r['case']:10s} {r['loss']:5.2f} {r['latency_ms']:6.0f} {r['jitter_ms']:6.0f} "
                     f"{r['blackout_s']:6.1f} {err} {r['failsafes']:9d} {r['link_lost']:9d} {r['rehandshakes']:7d} "
                     f"{','.join(map(str, r['exit_codes'])):>9s} {ended}")
    return "\n".join(lines)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by = {r["case"]: r for r in rows}
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, names, x_of, xlabel in (
            (axes[0], ["clean", "loss10", "loss20", "loss30"], lambda r: 100 * r["loss"], "datagram loss each way, %"),
            (axes[1], ["clean", "lat50", "lat100"], lambda r: r["latency_ms"], "one-way latency, ms (jitter sigma = latency / 5)")):
        got = [by[n] for n in names if n in by and by[n]["steady_error"] is not None]
        if not got:
            continue
        x = [x_of(r) for r in got]
        ax.plot(x, [r["steady_error"] for r in got], "o-", label="steady bearing error (median, last 8 s)")
        for xi, r in zip(x, got):
            ax.annotate(f"failsafes {r['failsafes']}", (xi, r["steady_error"]), textcoords="offset points",
                        xytext=(0, 8), ha="center", fontsize=8)
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    axes[0].set_ylim(0, 1.2 * max(r["steady_error"] for r in rows if r["steady_error"] is not None))
    axes[0].set_ylabel("truth bearing error, 6 edges (offboard.formation.bearing_error)")
    axes[0].legend(loc="upper left", fontsize=8)
    fig.suptitle("square formation, built-in simulator, every MAVLink link through offboard relay")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


async def main_async(args) -> list[dict]:
    chosen = [c for c in CASES if not args.cases or c.name in args.cases.split(",")]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, case in enumerate(chosen):
            plan = PortPlan(find_free_offset(8))
            row = await fly_case(case, plan, Path(tmp) / case.name, args.duration, seed=args.seed + 100 * i)
            rows.append(row)
            print(table([row]).splitlines()[1], flush=True)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=30.0, help="seconds flown per case once all are FLYING")
    p.add_argument("--cases", default="", help="comma-separated case names (default: all)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--png", type=Path, default=PNG)
    p.add_argument("--json", type=Path, default=None, help="write the rows here (merged by case name if it exists)")
    p.add_argument("--plot-only", action="store_true", help="no flights: table and figure from --json")
    args = p.parse_args(argv)
    old = json.loads(args.json.read_text()) if args.json and args.json.exists() else []
    rows = [] if args.plot_only else asyncio.run(main_async(args))
    new = {r["case"] for r in rows}
    order = [c.name for c in CASES]
    rows = sorted([r for r in old if r["case"] not in new] + rows, key=lambda r: order.index(r["case"]))
    print()
    print(table(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, default=str))
    if args.png and any(r["case"].startswith(("loss", "lat", "clean")) for r in rows):
        plot(rows, args.png)
        print(f"figure: {args.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
