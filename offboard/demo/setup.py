"""``offboard demo`` setup: the formation, the ports, the simulator world and the swarm's drone configs.

The world: the formation's target shape lifted to its flight altitude (``offboard.core.layout.lift``,
the one lift of the project), leaders spawned under their place, followers a seeded random
2-4 m away. The drone configs: one per agent (``swarm_documents``), also used by the flight tests
and the PX4 SITL harness.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from ..configfile import ConfigError
from ..core.layout import lift
from ..safety import Geofence
from ..config import DroneConfig, config_from_dict
from ..formation import Formation
from ..formation_file import load_formation
from offboard.core.ports import PortPlan
from offboard.ports import busy_ports, find_free_offset
from ..reference import Reference

ROOT = Path(__file__).resolve().parents[2]
FORMATIONS_DIR = ROOT / "configs" / "formations"
FORMATIONS = ("cube_braced", "cube", "pentagon", "lattice27")  # cube_braced: the paper's cube + diagonals (demo default)
PROFILES = ("static", "constant", "time-varying", "disturbance")  # leader motion (``--profile``)
LAWS = ("ndo_px4", "ndo_backstepping", "bearing_plain", "bearing_pd")
DEFAULT_EDGE_BOUND = 0.3  # |g_ij - g*_ij| per edge: about 17 degrees (see docs/demo.md: the estimate floor)

# Leader reference per motion profile, local NED, m/s (the paper's Cases 1a-1c and 2, scaled to what a
# quadrotor in a 4 m formation can follow: |v0| <= 1 m/s).
PROFILE_REFERENCE = {
    "static": Reference("static"),
    "constant": Reference("constant", (0.5, 0.0, 0.0)),
    "time-varying": Reference("sinusoid", (0.3, 0.0, 0.0), (0.0, 0.6, 0.0), 20.0),
    "disturbance": Reference("constant", (0.5, 0.0, 0.0)),
}
DISTURBANCE_WIND_NED = (0.0, 2.0, 0.0)  # m/s steady wind for the disturbance scenario
START_ALTITUDE_M = 5.0     # every daemon climbs here first (drone config start.altitude)
LOWEST_ALTITUDE_M = 7.0    # a 3D formation flies with its lowest vehicle this high
FLOOR_ALTITUDE_M = 1.5     # geofence floor of every daemon (its envelope slows descent from 1 m above)
FOLLOWER_OFFSET_M = (2.0, 4.0)  # followers start this far (horizontally) from their target
SPAWN_SPACING_M = 2.0
LAUNCH_STAGGER_S = 0.4  # s between daemon launches (see default_lead)
BEARING_MAX_AGE_S = 1.0  # drone-config default 0.5 s; see config_extra
LINK_LOSS_S = 5.0        # drone-config default 3 s; see config_extra
LOG_RATE_HZ = 10.0       # flight-log rows/s (default: every 50 Hz tick); the demo records truth itself


class DemoError(Exception):
    """A problem the user can fix; the message is printed as one line."""


def resolve_formation(name: str) -> Path:
    p = Path(name)
    if name in FORMATIONS:
        p = FORMATIONS_DIR / f"{name}.yaml"
    if not p.is_file():
        raise DemoError(f"--formation: {name!r} is neither one of {', '.join(FORMATIONS)} nor a formation file")
    return p


def choose_port_offset(forced: int | None, n: int) -> int:
    if forced is None:
        return find_free_offset(n)
    if forced < 0 or max(PortPlan(forced).all_ports(n)) > 65535:
        raise DemoError(f"--port-offset {forced}: ports out of range for {n} vehicles")
    busy = busy_ports(PortPlan(forced), n)
    if busy:
        more = f" (and {len(busy) - 1} more: {', '.join(map(str, busy[1:6]))})" if len(busy) > 1 else ""
        raise DemoError(f"--port-offset {forced}: UDP port {busy[0]} on 127.0.0.1 is busy{more}; "
                        f"another program (PX4 SITL, QGroundControl, another demo?) uses it. "
                        f"Stop it, pick another offset, or leave --port-offset out to choose free ports")
    return forced


def default_out_dir() -> Path:
    return Path("demo-out") / time.strftime("%Y%m%d-%H%M%S", time.gmtime())


def load_formation_file(path: Path) -> Formation:
    try:
        return load_formation(path)
    except ConfigError as exc:
        raise DemoError(str(exc)) from None


def reference_document(ref: Reference) -> dict:
    """The drone-config ``reference`` section for a NED Reference."""
    return {"profile": ref.profile, "velocity": list(ref.velocity), "amplitude": list(ref.amplitude),
            "period_s": ref.period_s, "frame": "ned"}


def formation_targets(f_ned: Formation) -> np.ndarray:
    """World NED target shape (n, 3) for the leaders' stored positions: a 3D shape lifted so its
    lowest vehicle is LOWEST_ALTITUDE_M up; a planar one flown at START_ALTITUDE_M."""
    shape = f_ned.target()
    planar = np.ptp(shape[:, 2]) < 1e-9
    return lift(shape, START_ALTITUDE_M if planar else LOWEST_ALTITUDE_M)


def spawn_positions(f_ned: Formation, targets: np.ndarray, seed: int) -> np.ndarray:
    """Ground spawn (n, 3) world NED: leaders under their targets; each follower under its
    target displaced by a seeded random horizontal offset of FOLLOWER_OFFSET_M (min .. max) m,
    at least SPAWN_SPACING_M from every other vehicle. After the climb to START_ALTITUDE_M the
    followers are off their place in every axis (3D shapes: in height too)."""
    rng = np.random.default_rng(seed)
    spawn = targets.copy()
    spawn[:, 2] = 0.0
    placed = [spawn[k, :2] for k in f_ned.leader_idx]
    lo, hi = FOLLOWER_OFFSET_M
    for k in f_ned.follower_idx:
        for _ in range(10000):
            r, phi = rng.uniform(lo, hi), rng.uniform(0.0, 2.0 * math.pi)
            xy = targets[k, :2] + r * np.array([math.cos(phi), math.sin(phi)])
            if all(np.linalg.norm(xy - q) >= SPAWN_SPACING_M for q in placed):
                break
        placed.append(xy)
        spawn[k, :2] = xy
    return spawn


def build_world(formation: Formation, f_ned: Formation, args):
    """The simulator world of the demo (sim_bridge.world_config.WorldConfig)."""
    from dataclasses import replace as dc_replace

    from sim_bridge.camera import CameraParams
    from sim_bridge.estimator import EstimateParams
    from sim_bridge.world_config import WindParams, WorldConfig

    targets = formation_targets(f_ned)
    spawn = spawn_positions(f_ned, targets, args.seed)
    wind = WindParams(DISTURBANCE_WIND_NED, gust_sigma=0.5) if args.profile == "disturbance" else WindParams()
    base = WorldConfig(ids=tuple(f_ned.ids), spawn=tuple(map(tuple, spawn.tolist())), airborne=(False,) * f_ned.n,
                       seed=args.seed, source=f"demo {f_ned.name}")
    extra = {"estimate": EstimateParams.off()} if getattr(args, "no_estimate_error", False) else {}
    return dc_replace(base, camera=CameraParams(noise_deg=args.noise_deg), wind=wind, **extra), targets


def leader_start_positions(f_ned: Formation, world, targets: np.ndarray) -> dict[int, list[float]]:
    """Each leader's reference start point in ITS OWN local NED frame (origin: its home)."""
    out = {}
    for k in f_ned.leader_idx:
        out[int(f_ned.ids[k])] = world.to_local(targets)[k].tolist()
    return out


def default_lead(n: int) -> float:
    """Seconds from launching the daemons to the formation start: Python start-up (about 0.5 CPU-s since the closed-form Butterworth; was 1.5
    per daemon, shared by the cores), handshake and proof of life (~2 s), spool-up (3 s), climb
    to START_ALTITUDE_M at 1 m/s, leaders' transfer to their start point, and a margin."""
    return 16.0 + (1.0 + LAUNCH_STAGGER_S) * n


def config_extra(args) -> dict:
    """Config sections the demo sets on top of the generator's defaults. The built-in simulator
    runs its telemetry and camera on its own clock, which slows down when the machine is
    overloaded (it re-bases rather than bursts); so bearings may be up to 1 s old (daemon default
    0.5 s) and HEARTBEAT may pause up to 5 s (default 3 s) before a daemon calls the link lost.
    The geofence gets a floor FLOOR_ALTITUDE_M above each vehicle's home (default: the ground): a
    formation mode that sinks (docs/results/demo_altitude.md) is stopped by the envelope, not the ground."""
    return {"start": {"altitude": START_ALTITUDE_M}, "bearings": {"max_age_s": BEARING_MAX_AGE_S},
            "timeouts": {"link_loss_s": LINK_LOSS_S}, "log": {"rate_hz": LOG_RATE_HZ},
            "geofence": {"max": [*Geofence().max[:2], -FLOOR_ALTITUDE_M]}}


# ------------------------------------------------------------------------- the swarm's drone configs


def swarm_documents(formation_path: str | Path, *, port_offset: int = 0, law: str = "ndo_backstepping",
                    setpoint: str = "velocity", rate_hz: float = 50.0, gains: dict | None = None,
                    reference: dict | None = None, on_stop: str = "hold", log_dir: str = "logs",
                    start_positions: dict | None = None, homes=None, altitude: float = 5.0, scale: float = 1.0,
                    extra: dict | None = None, host: str = "127.0.0.1",
                    formation_ref: str | None = None) -> list[dict]:
    """Config documents for every agent of a formation flown by the built-in simulator or PX4
    SITL (instance k = agent ids[k]: sysid k+1, link udpin 14540+k+o, bearings 15540+k+o).

    ``start_positions``: {agent id: local NED point} for leaders; or ``homes`` (n, 3): the world
    NED origin of each vehicle's LOCAL_NED frame (the simulator's ``world.home_ned``), from which
    each leader's start position is computed as its place in the formation's target shape lifted
    so that the lowest agent flies at ``altitude``, after scaling it by ``scale`` (bearings are
    scale-free: the leaders' separation sets the formation's size). ``extra``: sections merged into every
    document (e.g. {"limits": {...}}). ``formation_ref``: the path written into the documents
    (default: the absolute formation path).
    """
    plan = PortPlan(port_offset)
    f = load_formation(formation_path)
    if homes is not None and start_positions is None:
        shape = lift(scale * f.embed_3d().to_frame("ned").target(), altitude)
        homes = np.asarray(homes, float).reshape(f.n, 3)
        start_positions = {a: (shape[k] - homes[k]).round(6).tolist() for k, a in enumerate(f.ids) if f.is_leader(a)}
    docs = []
    for k, a in enumerate(f.ids):
        doc: dict = {
            "vehicle": {"id": a, "sysid": k + 1, "url": f"udpin://{host}:{plan.client_offboard(k)}"},
            "formation": formation_ref or str(Path(formation_path).resolve()),
            "role": "leader" if f.is_leader(a) else "follower",
            "control": {"law": law, "setpoint": setpoint, "rate_hz": rate_hz, "gains": dict(gains or {})},
            "bearings": {"source": "udp", "host": host, "port": plan.camera(k)},
            "start": {"altitude": float(altitude)},
            "reference": dict(reference or {"profile": "static"}),
            "on_stop": on_stop,
            "log": {"dir": str(log_dir)},
        }
        if start_positions and a in start_positions and f.is_leader(a):
            doc["reference"]["start_position"] = [float(x) for x in start_positions[a]]
        for key, val in (extra or {}).items():
            doc[key] = {**doc.get(key, {}), **val} if isinstance(val, dict) else val
        docs.append(doc)
    return docs


def swarm_configs(formation_path: str | Path, **kwargs) -> list[DroneConfig]:
    """Validated DroneConfigs for every agent (see ``swarm_documents`` for the keywords)."""
    return [config_from_dict(d, ".", f"<swarm {Path(formation_path).name} agent {d['vehicle']['id']}>")
            for d in swarm_documents(formation_path, **kwargs)]


def write_swarm_configs(out_dir: str | Path, formation_path: str | Path, **kwargs) -> list[Path]:
    """Write ``drone<ID>.yaml`` per agent into ``out_dir`` (validated first); returns the paths."""
    import yaml

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for d in swarm_documents(formation_path, **kwargs):
        config_from_dict(d, ".")
        p = out / f"drone{d['vehicle']['id']}.yaml"
        p.write_text(yaml.safe_dump(d, sort_keys=False))
        paths.append(p)
    return paths
