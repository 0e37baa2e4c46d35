"""Scenario files (configs/scenarios/*.yaml) -> ``Scenario``; errors are ``file:line: field: what``.

Format (every field is checked; unknown fields are errors):

```yaml
name: case3_comparison            # default: the file's stem
description: free text
figure: 8                         # the paper's figure this scenario reproduces (optional)
formation: ../formations/pentagon.yaml   # relative to this file
leaders:
  positions: {1: [1, 1], 2: [3, 1]}      # default: the formation's leader_positions
  velocity: static | {constant: [1, 1], amplitude: [3, 0], period: 20}   # v0 = c + a sin(2 pi t / T)
followers:
  positions: {3: [2, -1], ...}           # or {random: {seed: 1, low: [..], high: [..], min_separation: 1}}
  velocities: zero | {3: [0, 0], ...}
plant: {model: double_integrator, disturbance: {kind: step, t0: 10, value: [1, 1]}}   # see plants.build_plant
laws:                                    # law name -> gains (offboard.control.make_controller)
  ndo_backstepping: {k1: 90, k2: 10, r: 100, m1: 5, m2: 2, m3: 2, m4: 2}
  bearing_pd: {kp: 98.7, kd: 87.4}
sim: {dt: 1.0e-3, control_period: 1.0e-3, duration: 20, log_interval: 0.01, integrator: rk4,
      alphadot: differentiated}          # or exact: the analytic alpha-dot from true states
metrics: {windows: [[0, 10], [10, 20]], threshold: 0.01}
paper: {...}                             # the paper's published numbers for this scenario (free form)
```
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..formation import Formation, FormationError
from ..formation_file import load_formation
from offboard.configfile import ConfigError, LocatedYaml
from ..core.motion import LeaderVelocity
from ..core.plants import Plant, build_plant

LAWS = ("ndo_backstepping", "bearing_pd")
TOP_KEYS = {"name", "description", "figure", "formation", "leaders", "followers", "plant", "laws",
            "sim", "metrics", "paper", "interpretation"}
SIM_KEYS = {"dt", "control_period", "duration", "log_interval", "integrator", "alphadot"}
ALPHADOTS = ("differentiated", "exact")
INTEGRATORS = ("rk4", "solve_ivp")


@dataclass(frozen=True)
class Scenario:
    name: str
    formation: Formation
    plant: Plant
    plant_spec: dict
    leader_velocity: LeaderVelocity
    positions0: np.ndarray               # (n, d) or (B, n, d): all agents, formation order
    follower_velocities0: np.ndarray     # (nf, d) in formation.follower_idx order
    laws: dict                           # law -> gains dict
    dt: float
    control_period: float
    duration: float
    windows: tuple[tuple[float, float], ...]
    log_interval: float = 0.01
    integrator: str = "rk4"
    threshold: float = 0.01
    alphadot: str = "differentiated"
    figure: int | None = None
    description: str = ""
    paper: dict = field(default_factory=dict)
    source: str = "<memory>"

    def replace(self, **changes) -> "Scenario":
        from dataclasses import replace
        return replace(self, **changes)


def _num(y: LocatedYaml, fld: str, x, *, positive=False) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not np.isfinite(x):
        raise y.error(fld, f"must be a finite number, got {x!r}")
    if positive and not x > 0:
        raise y.error(fld, f"must be > 0, got {x!r}")
    return float(x)


def _vec(y: LocatedYaml, fld: str, x, d: int) -> np.ndarray:
    if not (isinstance(x, list) and len(x) == d):
        raise y.error(fld, f"must be a list of {d} numbers, got {x!r}")
    return np.array([_num(y, f"{fld}[{k}]", v) for k, v in enumerate(x)])


def _mapping(y: LocatedYaml, fld: str, x, known: set | None = None) -> dict:
    if not isinstance(x, dict):
        raise y.error(fld, f"must be a mapping, got {x!r}")
    if known is not None:
        unknown = set(x) - known
        if unknown:
            k = sorted(map(str, unknown))[0]
            raise y.error(f"{fld}.{k}", f"unknown field (known: {', '.join(sorted(known))})")
    return x


def _agent_positions(y, fld, raw, ids, d) -> np.ndarray:
    raw = _mapping(y, fld, raw)
    extra = set(raw) - set(ids)
    if extra:
        raise y.error(f"{fld}.{sorted(map(str, extra))[0]}", f"not one of the agents {list(ids)}")
    for a in ids:
        if a not in raw:
            raise y.error(fld, f"missing agent {a}")
    return np.array([_vec(y, f"{fld}.{a}", raw[a], d) for a in ids])


def random_positions(rng: np.random.Generator, count: int, low, high, min_separation: float,
                     avoid: np.ndarray, tries: int = 10000) -> np.ndarray:
    """``count`` uniform points in the box [low, high], pairwise and from ``avoid`` at least
    ``min_separation`` apart (rejection sampling)."""
    low, high = np.asarray(low, float), np.asarray(high, float)
    pts = [np.asarray(a, float) for a in avoid]
    out = []
    for _ in range(tries):
        x = rng.uniform(low, high)
        if all(np.linalg.norm(x - q) >= min_separation for q in pts):
            pts.append(x)
            out.append(x)
            if len(out) == count:
                return np.array(out)
    raise ValueError(f"cannot place {count} points {min_separation} apart in the box {low.tolist()}..{high.tolist()}")


def _leader_velocity(y, fld, raw, d) -> LeaderVelocity:
    if raw in (None, "static"):
        return LeaderVelocity(tuple([0.0] * d))
    raw = _mapping(y, fld, raw, {"constant", "amplitude", "period"})
    c = _vec(y, f"{fld}.constant", raw.get("constant", [0.0] * d), d)
    a = _vec(y, f"{fld}.amplitude", raw["amplitude"], d) if "amplitude" in raw else None
    period = _num(y, f"{fld}.period", raw.get("period", 1.0), positive=True)
    if a is not None and "period" not in raw:
        raise y.error(fld, "an amplitude needs a period")
    return LeaderVelocity(tuple(c.tolist()), None if a is None else tuple(a.tolist()), period)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; raises ConfigError naming file:line: field."""
    y = LocatedYaml(path)
    data = y.data
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: must be a YAML mapping (see offboard/offline/scenario.py for the format)")
    unknown = set(data) - TOP_KEYS
    if unknown:
        k = sorted(map(str, unknown))[0]
        raise y.error(k, f"unknown field (known: {', '.join(sorted(TOP_KEYS))})")
    for key in ("formation", "followers", "plant", "laws", "sim"):
        if key not in data:
            raise y.error(key, "missing (every scenario file states it)")
    fpath = data["formation"]
    if not isinstance(fpath, str):
        raise y.error("formation", f"must be a path to a formation file, got {fpath!r}")
    full = (Path(path).parent / fpath).resolve()
    try:
        formation = load_formation(full)
    except FormationError as exc:
        raise y.error("formation", f"{exc}") from None
    d = formation.dim
    leader_ids = formation.leaders
    follower_ids = formation.followers

    leaders = _mapping(y, "leaders", data.get("leaders", {}), {"positions", "velocity"})
    if "positions" in leaders:
        pl = _agent_positions(y, "leaders.positions", leaders["positions"], leader_ids, d)
    elif formation.leader_positions is not None:
        pl = formation.leader_positions
    else:
        raise y.error("leaders.positions", f"missing, and {formation.source} gives no leader_positions")
    v0 = _leader_velocity(y, "leaders.velocity", leaders.get("velocity"), d)

    fol = _mapping(y, "followers", data["followers"], {"positions", "velocities"})
    if "positions" not in fol:
        raise y.error("followers.positions", "missing")
    raw = fol["positions"]
    if isinstance(raw, dict) and "random" in raw:
        spec = _mapping(y, "followers.positions.random", raw["random"], {"seed", "low", "high", "min_separation"})
        _mapping(y, "followers.positions", raw, {"random"})
        for key in ("seed", "low", "high"):
            if key not in spec:
                raise y.error(f"followers.positions.random.{key}", "missing")
        seed = spec["seed"]
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise y.error("followers.positions.random.seed", f"must be an integer, got {seed!r}")
        low = _vec(y, "followers.positions.random.low", spec["low"], d)
        high = _vec(y, "followers.positions.random.high", spec["high"], d)
        if np.any(high <= low):
            raise y.error("followers.positions.random.high", "must exceed low on every axis")
        sep = _num(y, "followers.positions.random.min_separation", spec.get("min_separation", 1.0), positive=True)
        try:
            pf = random_positions(np.random.default_rng(seed), len(follower_ids), low, high, sep, pl)
        except ValueError as exc:
            raise y.error("followers.positions.random", str(exc)) from None
    else:
        pf = _agent_positions(y, "followers.positions", raw, follower_ids, d)
    p0 = np.zeros((formation.n, d))
    p0[formation.leader_idx] = pl
    p0[formation.follower_idx] = pf
    vel = fol.get("velocities", "zero")
    vf = np.zeros((len(follower_ids), d)) if vel == "zero" else \
        _agent_positions(y, "followers.velocities", vel, follower_ids, d)

    try:
        plant = build_plant(data["plant"], lambda fld: y.where(fld))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None

    laws = _mapping(y, "laws", data["laws"])
    if not laws:
        raise y.error("laws", "no control law given")
    for law, gains in laws.items():
        if law not in LAWS:
            raise y.error(f"laws.{law}", f"unknown law (known: {', '.join(LAWS)})")
        _mapping(y, f"laws.{law}", gains if gains is not None else {})
        for key, val in (gains or {}).items():
            if not isinstance(val, (int, float, str)) and val is not None:
                raise y.error(f"laws.{law}.{key}", f"must be a number, a name or null, got {val!r}")
        try:
            _check_gains(law, gains or {})
        except ValueError as exc:
            raise y.error(f"laws.{law}", str(exc)) from None
    laws = {law: dict(gains or {}) for law, gains in laws.items()}

    sim = _mapping(y, "sim", data["sim"], SIM_KEYS)
    for key in ("dt", "duration"):
        if key not in sim:
            raise y.error(f"sim.{key}", "missing")
    dt = _num(y, "sim.dt", sim["dt"], positive=True)
    duration = _num(y, "sim.duration", sim["duration"], positive=True)
    tc = _num(y, "sim.control_period", sim.get("control_period", dt), positive=True)
    k = round(tc / dt)
    if k < 1 or abs(k * dt - tc) > 1e-9 * tc:
        raise y.error("sim.control_period", f"must be a whole multiple of dt = {dt}, got {tc}")
    k = round(duration / tc)
    if abs(k * tc - duration) > 1e-9 * duration:
        raise y.error("sim.duration", f"must be a whole multiple of the control period {tc}, got {duration}")
    log_interval = _num(y, "sim.log_interval", sim.get("log_interval", 0.01), positive=True)
    integrator = sim.get("integrator", "rk4")
    if integrator not in INTEGRATORS:
        raise y.error("sim.integrator", f"must be one of {', '.join(INTEGRATORS)}, got {integrator!r}")

    alphadot = sim.get("alphadot", "differentiated")
    if alphadot not in ALPHADOTS:
        raise y.error("sim.alphadot", f"must be one of {', '.join(ALPHADOTS)}, got {alphadot!r}")

    met = _mapping(y, "metrics", data.get("metrics", {}), {"windows", "threshold"})
    raw_w = met.get("windows", [[0, duration]])
    if not isinstance(raw_w, list) or not raw_w:
        raise y.error("metrics.windows", f"must be a list of [start, end] pairs, got {raw_w!r}")
    windows = []
    for i, w in enumerate(raw_w):
        a, b = _vec(y, f"metrics.windows[{i}]", w, 2)
        if not (0 <= a < b <= duration + 1e-9):
            raise y.error(f"metrics.windows[{i}]", f"need 0 <= start < end <= duration ({duration}), got {w}")
        windows.append((float(a), float(b)))
    threshold = _num(y, "metrics.threshold", met.get("threshold", 0.01), positive=True)

    figure = data.get("figure")
    if figure is not None and (isinstance(figure, bool) or not isinstance(figure, int)):
        raise y.error("figure", f"must be an integer, got {figure!r}")
    paper = data.get("paper", {}) or {}
    _mapping(y, "paper", paper)
    name = data.get("name", Path(path).stem)
    if not isinstance(name, str):
        raise y.error("name", f"must be a string, got {name!r}")
    return Scenario(name, formation, plant, data["plant"], v0, p0, vf, laws, dt, tc, duration,
                    tuple(windows), log_interval, integrator, threshold, alphadot, figure,
                    str(data.get("description", "")).strip(), paper, str(path))


def _check_gains(law: str, gains: dict) -> None:
    """Validate gains against the control package's dataclasses (if it is importable)."""
    from ..control import BacksteppingGains, PDGains
    from ..control.gains import gains_from_dict

    gains_from_dict(BacksteppingGains if law == "ndo_backstepping" else PDGains, gains, law)


def scenario_dir() -> Path:
    return Path(__file__).resolve().parents[2] / "configs" / "scenarios"


def scenario_paths() -> dict[str, Path]:
    return {p.stem: p for p in sorted(scenario_dir().glob("*.yaml"))}
