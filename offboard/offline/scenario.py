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

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ..configfile import ConfigError, LocatedYaml, build, show, spec
from ..core.motion import LeaderVelocity
from ..core.plants import Plant, build_plant
from ..formation import Formation, FormationError
from ..formation_file import load_formation
from .simulator import whole_steps

Integrator = Literal["rk4", "solve_ivp"]
Alphadot = Literal["differentiated", "exact"]  # exact: the analytic alpha-dot from true states


# ---------------------------------------------------------------- the file, as written
# (offboard.configfile builds these: unknown and missing fields, types and ranges, file:line: field)

@dataclass(frozen=True)
class VelocityFile:
    """``leaders.velocity`` as a mapping: v0 = constant + amplitude sin(2 pi t / period). Vectors
    (here and below) have the formation's dimension: ``_vector`` checks them, element by element."""
    constant: Any = None  # default: zero
    amplitude: Any = None
    period: float | None = spec(None, gt=0, doc="s; needed with an amplitude")


@dataclass(frozen=True)
class LeadersFile:
    positions: Any = None  # {id: [x, ...]}; default: the formation's leader_positions
    velocity: Any = None   # static | VelocityFile


@dataclass(frozen=True)
class RandomStartsFile:
    seed: int
    low: Any = spec()
    high: Any = spec()
    min_separation: float = spec(1.0, gt=0)


@dataclass(frozen=True)
class RandomPositionsFile:
    random: RandomStartsFile


@dataclass(frozen=True)
class FollowersFile:
    positions: Any = spec(doc="{id: [x, ...]} or {random: RandomStartsFile}")
    velocities: Any = "zero"  # zero | {id: [vx, ...]}


@dataclass(frozen=True)
class LawsFile:
    """Law name -> gains (offboard.control.make_controller); file order is kept."""
    ndo_backstepping: dict | None = None
    bearing_pd: dict | None = None


@dataclass(frozen=True)
class SimFile:
    dt: float = spec(gt=0)
    duration: float = spec(gt=0)
    control_period: float | None = spec(None, gt=0, doc="default: dt")
    log_interval: float = spec(0.01, gt=0)
    integrator: Integrator = "rk4"
    alphadot: Alphadot = "differentiated"


@dataclass(frozen=True)
class MetricsFile:
    windows: Any = None  # [[start, end], ...]; default: [[0, duration]]
    threshold: float = spec(0.01, gt=0)


@dataclass(frozen=True)
class ScenarioFile:
    formation: str = spec(doc="path to a formation file, relative to this file")
    followers: FollowersFile = spec()
    plant: Any = spec(doc="offboard.core.plants.build_plant")
    laws: LawsFile = spec()
    sim: SimFile = spec()
    name: str | None = None  # default: the file's stem
    description: Any = ""
    figure: int | None = None
    leaders: LeadersFile = field(default_factory=LeadersFile)
    metrics: MetricsFile = field(default_factory=MetricsFile)
    paper: Any = None  # free form
    interpretation: Any = None  # free form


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


def _vector(y: LocatedYaml, fld: str, x, d: int) -> np.ndarray:
    """``x`` as ``d`` finite numbers (the formation's dimension); the error names ``fld`` or ``fld[k]``."""
    if not (isinstance(x, (list, tuple)) and len(x) == d):
        raise y.error(fld, f"must be a list of {d} numbers, got {show(x)}")
    for k, v in enumerate(x):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise y.error(f"{fld}[{k}]", f"must be a finite number, got {show(v)}")
    return np.array(x, float)


def _agent_positions(y: LocatedYaml, fld: str, raw, ids, d: int) -> np.ndarray:
    """``{id: [x, ...]}`` for exactly the agents ``ids`` -> (len(ids), d) in that order."""
    if not isinstance(raw, dict):
        raise y.error(fld, f"must be a mapping {{agent id: [{', '.join('x' * d)}]}}, got {show(raw)}")
    extra = set(raw) - set(ids)
    if extra:
        raise y.error(f"{fld}.{sorted(map(str, extra))[0]}", f"not one of the agents {list(ids)}")
    for a in ids:
        if a not in raw:
            raise y.error(fld, f"missing agent {a}")
    return np.array([_vector(y, f"{fld}.{a}", raw[a], d) for a in ids])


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


def _leader_velocity(y: LocatedYaml, fld: str, raw, d: int) -> LeaderVelocity:
    if raw in (None, "static"):
        return LeaderVelocity(tuple([0.0] * d))
    if not isinstance(raw, dict):
        raise y.error(fld, f"must be static or a mapping {{constant, amplitude, period}}, got {show(raw)}")
    v = build(VelocityFile, raw, y, fld)
    c = _vector(y, f"{fld}.constant", v.constant if v.constant is not None else [0.0] * d, d)
    a = None if v.amplitude is None else _vector(y, f"{fld}.amplitude", v.amplitude, d)
    if a is not None and v.period is None:
        raise y.error(fld, "an amplitude needs a period")
    period = 1.0 if v.period is None else v.period
    return LeaderVelocity(tuple(c.tolist()), None if a is None else tuple(a.tolist()), period)


def _follower_positions(y: LocatedYaml, raw, formation: Formation, pl: np.ndarray) -> np.ndarray:
    fld, d = "followers.positions", formation.dim
    if not (isinstance(raw, dict) and "random" in raw):
        return _agent_positions(y, fld, raw, formation.followers, d)
    r = build(RandomPositionsFile, raw, y, fld).random
    low = _vector(y, f"{fld}.random.low", r.low, d)
    high = _vector(y, f"{fld}.random.high", r.high, d)
    if np.any(high <= low):
        raise y.error(f"{fld}.random.high", "must exceed low on every axis")
    try:
        return random_positions(np.random.default_rng(r.seed), len(formation.followers), low, high,
                                r.min_separation, pl)
    except ValueError as exc:
        raise y.error(f"{fld}.random", str(exc)) from None


def _laws(y: LocatedYaml, raw: dict, laws: LawsFile) -> dict:
    """Law -> gains dict, in the file's order; each checked against the control package's gains."""
    out = {law: dict(getattr(laws, law) or {}) for law in raw}
    if not out:
        raise y.error("laws", "no control law given")
    for law, gains in out.items():
        try:
            _check_gains(law, gains)
        except ValueError as exc:
            raise y.error(f"laws.{law}", str(exc)) from None
    return out


def _windows(y: LocatedYaml, raw, duration: float) -> tuple[tuple[float, float], ...]:
    raw = [[0, duration]] if raw is None else raw
    if not isinstance(raw, list) or not raw:
        raise y.error("metrics.windows", f"must be a list of [start, end] pairs, got {show(raw)}")
    windows = []
    for i, w in enumerate(raw):
        a, b = _vector(y, f"metrics.windows[{i}]", w, 2)
        if not (0 <= a < b <= duration + 1e-9):
            raise y.error(f"metrics.windows[{i}]", f"need 0 <= start < end <= duration ({duration}), got {w}")
        windows.append((float(a), float(b)))
    return tuple(windows)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; raises ConfigError naming file:line: field."""
    y = LocatedYaml(path)
    data = y.mapping("formation, followers, plant, laws, sim (see offboard/offline/scenario.py)")
    f = build(ScenarioFile, data, y)
    full = (Path(path).parent / f.formation).resolve()
    try:
        formation = load_formation(full)
    except FormationError as exc:
        raise y.error("formation", f"{exc}") from None
    d = formation.dim

    if f.leaders.positions is not None:
        pl = _agent_positions(y, "leaders.positions", f.leaders.positions, formation.leaders, d)
    elif formation.leader_positions is not None:
        pl = formation.leader_positions
    else:
        raise y.error("leaders.positions", f"missing, and {formation.source} gives no leader_positions")
    v0 = _leader_velocity(y, "leaders.velocity", f.leaders.velocity, d)
    pf = _follower_positions(y, f.followers.positions, formation, pl)
    p0 = np.zeros((formation.n, d))
    p0[formation.leader_idx] = pl
    p0[formation.follower_idx] = pf
    vel = f.followers.velocities
    vf = np.zeros((len(formation.followers), d)) if vel == "zero" else \
        _agent_positions(y, "followers.velocities", vel, formation.followers, d)

    try:
        plant = build_plant(f.plant, lambda fld: y.where(fld))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    laws = _laws(y, data["laws"], f.laws)

    sim = f.sim
    dt, duration = sim.dt, sim.duration
    tc = dt if sim.control_period is None else sim.control_period
    if whole_steps(tc, dt) is None:
        raise y.error("sim.control_period", f"must be a whole multiple of dt = {dt}, got {tc}")
    if whole_steps(duration, tc) is None:
        raise y.error("sim.duration", f"must be a whole multiple of the control period {tc}, got {duration}")
    windows = _windows(y, f.metrics.windows, duration)

    paper = f.paper or {}
    if not isinstance(paper, dict):
        raise y.error("paper", f"must be a mapping, got {show(paper)}")
    name = Path(path).stem if f.name is None else f.name
    return Scenario(name, formation, plant, f.plant, v0, p0, vf, laws, dt, tc, duration, windows,
                    sim.log_interval, sim.integrator, f.metrics.threshold, sim.alphadot, f.figure,
                    str(f.description).strip(), paper, str(path))


def _check_gains(law: str, gains: dict) -> None:
    """Validate gains against the control package's dataclasses (if it is importable)."""
    from ..control import BacksteppingGains, PDGains
    from ..control.gains import gains_from_dict

    gains_from_dict(BacksteppingGains if law == "ndo_backstepping" else PDGains, gains, law)


def scenario_dir() -> Path:
    return Path(__file__).resolve().parents[2] / "configs" / "scenarios"


def scenario_paths() -> dict[str, Path]:
    return {p.stem: p for p in sorted(scenario_dir().glob("*.yaml"))}
