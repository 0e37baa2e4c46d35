"""Sweep spec files (configs/sweeps/*.yaml) -> ``SweepSpec`` -> the list of runs, deterministically.

Format (every field is checked; errors name ``file:line: field``):

```yaml
name: robustness                  # default: the file's stem
seed: 2026                        # every run's seed derives from it (and the run's start index)
mode: grid                        # grid: every combination | random: `samples` random points
samples: 0                        # random mode: points drawn
starts: 4                         # seeded random starts per point (the same starts at every point)
engine: numpy                     # numpy (offboard/offline/simulator.py) | batch (offboard/batch, compiled)
batch_size: 32                    # runs per simulate() call (one task)
formations: [cube, pentagon]      # names in configs/formations/ or paths relative to this file
laws:                             # law -> gains; a gain may be a list (swept) or {low, high, log}
  ndo_backstepping: {k1: 90, k2: 10, r: 100, m1: 5, m2: 2, m3: 2, m4: 2}
  bearing_pd: {kp: [50, 98.7], kd: 87.4}
parameters:                       # each: a value (fixed), a list (swept) or {low, high, log} (random)
  noise_deg: [0, 0.5, 1, 2]
  dropout: 0
  fov_half_angle_deg: null
  disturbance: [none, {kind: step, t0: 5, value: 1}]
plant: {model: double_integrator}            # offboard/core/plants.py build_plant, without disturbance
start: {spread: 2.0, min_separation: 0.8}    # followers at target + U(-spread, spread) per axis
sim: {dt: 1.0e-3, control_period: null, duration: 15, log_interval: 0.01}
metrics: {threshold: 0.01, steady_window: 3, collision_distance: 0.1}
```
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..configfile import ConfigError, LocatedYaml, build
from ..configfile import spec as rule
from ..core.plants import build_plant
from ..formation import Formation
from ..offline.simulator import whole_steps

REPO = Path(__file__).resolve().parents[2]
FORMATIONS_DIR = REPO / "configs" / "formations"
# laws the offline simulator drives as an acceleration input (ndo_px4 and bearing_plain in their
# acceleration mode: the plant is the double integrator, no PX4 velocity loop to invert)
LAWS = ("ndo_backstepping", "bearing_pd", "bearing_plain", "ndo_px4")
LAW_DEFAULTS = {"ndo_px4": {"mode": "acceleration"}}
MODES = ("grid", "random")
ENGINES = ("numpy", "batch")
TOP_KEYS = ("name", "description", "seed", "mode", "samples", "starts", "engine", "batch_size", "formations",
            "laws", "parameters", "plant", "start", "sim", "metrics")


class _Bad(Exception):
    """A value that does not fit (message without the field)."""


def _number(x, what: str = "a number") -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        raise _Bad(f"must be {what}, got {x!r}")
    return float(x)


def _checked(ok, what: str, nullable: bool = False):
    """A value check: a finite number for which ``ok`` holds (or None when ``nullable``), else
    _Bad("must be <what>, got ...")."""
    def check(x):
        if nullable and x is None:
            return None
        v = _number(x)
        if not ok(v):
            raise _Bad(f"must be {what}, got {x!r}")
        return v
    return check


_nonneg = _checked(lambda v: v >= 0, ">= 0")
_positive = _checked(lambda v: v > 0, "> 0")
_positive_or_none = _checked(lambda v: v > 0, "> 0 or null", nullable=True)
_dropout = _checked(lambda v: 0 <= v < 1, "in [0, 1)")
_fov = _checked(lambda v: 0 < v <= 180, "in (0, 180] or null (no limit)", nullable=True)


def _disturbance(x):
    if x in (None, "none"):
        return "none"
    if not isinstance(x, dict):
        raise _Bad(f"must be none or a mapping {{kind: step | sinusoid, ...}}, got {x!r}")
    return dict(x)


@dataclass(frozen=True)
class Parameter:
    """A sweepable parameter: its default, its value check, and whether it can be a range."""

    default: Any
    check: Any
    numeric: bool
    doc: str


PARAMETERS = {
    "noise_deg": Parameter(0.0, _nonneg, True, "bearing noise, per tangent axis, deg (offboard/core/camera_model.py)"),
    "dropout": Parameter(0.0, _dropout, True, "probability that a bearing is missing from a frame"),
    "fov_half_angle_deg": Parameter(None, _fov, True, "camera cone half-angle about the agent's camera axis; null: none"),
    "range_m": Parameter(None, _positive_or_none, True, "camera range, m; null: unlimited"),
    "camera_rate_hz": Parameter(None, _positive_or_none, True, "frames per second; null: every control step"),
    "max_age_s": Parameter(0.5, _positive, True,
                           "a bearing is held until this old (the daemon's bearings.max_age_s)"),
    "leader_speed": Parameter(0.0, _nonneg, True, "leaders' speed, m/s, along (1, ..., 1) / sqrt(d)"),
    "disturbance": Parameter("none", _disturbance, False, "follower disturbance d(t) (plants.build_plant)"),
}
PER_RUN = ("noise_deg", "dropout", "fov_half_angle_deg", "range_m", "camera_rate_hz", "max_age_s")  # vary within a batch


@dataclass(frozen=True)
class SimSettings:
    dt: float = rule(1e-3, gt=0)
    control_period: float | None = rule(None, gt=0, doc="null: every integration step")
    duration: float = rule(15.0, gt=0)
    log_interval: float = rule(0.01, gt=0)

    @property
    def tc(self) -> float:
        return self.dt if self.control_period is None else self.control_period


@dataclass(frozen=True)
class MetricSettings:
    threshold: float = rule(0.01, gt=0, doc="convergence threshold on the summed bearing error (the project's CT)")
    steady_window: float = rule(3.0, gt=0, doc="steady errors: RMS over the last steady_window seconds")
    collision_distance: float = rule(0.1, ge=0, doc="a run whose two agents came closer than this collided")


@dataclass(frozen=True)
class StartSettings:
    spread: float = rule(2.0, ge=0, doc="followers start at their target + U(-spread, spread) per axis")
    min_separation: float = rule(0.8, ge=0)


@dataclass(frozen=True)
class Range:
    low: float
    high: float
    log: bool = False

    def draw(self, rng: np.random.Generator) -> float:
        if self.log:
            return float(np.exp(rng.uniform(np.log(self.low), np.log(self.high))))
        return float(rng.uniform(self.low, self.high))


@dataclass(frozen=True)
class Axis:
    """One parameter: ``values`` (a fixed value is a one-element list) or a ``range`` (random)."""

    name: str
    values: tuple = ()
    range: Range | None = None

    @property
    def swept(self) -> bool:
        return self.range is not None or len(self.values) > 1

    def choose(self, rng: np.random.Generator):
        if self.range is not None:
            return self.range.draw(rng)
        return self.values[int(rng.integers(len(self.values)))] if len(self.values) > 1 else self.values[0]


@dataclass(frozen=True)
class SweepSpec:
    name: str
    seed: int
    mode: str
    samples: int
    starts: int
    engine: str
    batch_size: int
    formations: tuple[Formation, ...]
    laws: dict                          # law -> tuple[Axis, ...] (its gains)
    parameters: tuple[Axis, ...]
    plant: dict
    start: StartSettings
    sim: SimSettings
    metrics: MetricSettings
    description: str = ""
    source: str = "<memory>"
    text: str = ""                      # the file as written (kept with the results)

    @property
    def swept_gains(self) -> list[str]:
        """Column names ``law.gain`` of every swept gain."""
        return [f"{law}.{a.name}" for law, axes in self.laws.items() for a in axes if a.swept]

    @property
    def swept_parameters(self) -> list[str]:
        return [a.name for a in self.parameters if a.swept]


@dataclass(frozen=True)
class RunPoint:
    """One run: its index in the table, the point of the sweep it belongs to, its start, its seed."""

    run: int
    point: int
    start: int
    seed: int
    formation: int                      # index into spec.formations
    law: str
    gains: dict
    params: dict = field(default_factory=dict)


# ---------------------------------------------------------------- reading

def _axis(y: LocatedYaml, fld: str, name: str, raw, check, numeric: bool, mode: str) -> Axis:
    def one(v, where):
        try:
            return check(v)
        except _Bad as exc:
            raise y.error(where, str(exc)) from None

    if isinstance(raw, dict) and ({"low", "high"} & set(raw)) and numeric:
        if mode != "random":
            raise y.error(fld, "a range {low, high} needs mode: random (a grid takes a list of values)")
        unknown = set(raw) - {"low", "high", "log"}
        if unknown:
            raise y.error(f"{fld}.{sorted(unknown)[0]}", "unknown field (known: low, high, log)")
        for k in ("low", "high"):
            if k not in raw:
                raise y.error(f"{fld}.{k}", "missing")
        low, high = one(raw["low"], f"{fld}.low"), one(raw["high"], f"{fld}.high")
        log = raw.get("log", False)
        if not isinstance(log, bool):
            raise y.error(f"{fld}.log", f"must be true or false, got {log!r}")
        if low is None or high is None or not high > low:
            raise y.error(f"{fld}.high", f"must exceed low ({raw['low']!r}), got {raw['high']!r}")
        if log and low <= 0:
            raise y.error(f"{fld}.low", f"a log range needs low > 0, got {raw['low']!r}")
        return Axis(name, (), Range(low, high, log))
    if isinstance(raw, list):
        if not raw:
            raise y.error(fld, "an empty list sweeps nothing")
        return Axis(name, tuple(one(v, f"{fld}[{k}]") for k, v in enumerate(raw)))
    return Axis(name, (one(raw, fld),))


def _gain_check(x):
    if isinstance(x, (str, bool)) or x is None:
        return x
    return _number(x)


def _int(y, data, key, default, low):
    v = data.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int) or v < low:
        raise y.error(key, f"must be an integer >= {low}, got {v!r}")
    return v


def _choice(y, data, key, default, allowed):
    v = data.get(key, default)
    if v not in allowed:
        raise y.error(key, f"must be one of {', '.join(allowed)}, got {v!r}")
    return v


def resolve_formation(name: str, base: Path) -> Path:
    """A formation named in configs/formations/ or a path relative to the spec's folder."""
    if "/" not in name and not name.endswith((".yaml", ".yml")):
        return FORMATIONS_DIR / f"{name}.yaml"
    p = Path(name)
    return p if p.is_absolute() else base / p


def load_spec(path: str | Path) -> SweepSpec:
    """Read and validate a sweep spec; raises ConfigError naming file:line: field."""
    from ..control import EdgeSet, make_controller
    from ..formation_file import load_formation

    y = LocatedYaml(path)
    data = y.mapping("formations, laws, parameters")
    for key in data:
        if key not in TOP_KEYS:
            raise y.error(str(key), f"unknown field (known: {', '.join(TOP_KEYS)})")
    for key in ("formations", "laws"):
        if key not in data:
            raise y.error(key, "missing (every sweep spec states it)")
    name = data.get("name", Path(path).stem)
    if not isinstance(name, str) or not name:
        raise y.error("name", f"must be a non-empty string, got {name!r}")
    seed = _int(y, data, "seed", 0, 0)
    mode = _choice(y, data, "mode", "grid", MODES)
    samples = _int(y, data, "samples", 0, 0)
    if mode == "random" and samples < 1:
        raise y.error("samples", f"mode: random needs samples >= 1, got {samples}")
    starts = _int(y, data, "starts", 1, 1)
    engine = _choice(y, data, "engine", "numpy", ENGINES)
    batch_size = _int(y, data, "batch_size", 32, 1)

    raw_f = data["formations"]
    if isinstance(raw_f, str):
        raw_f = [raw_f]
    if not isinstance(raw_f, list) or not raw_f:
        raise y.error("formations", f"must be a list of formation names or files, got {raw_f!r}")
    formations = []
    for k, fname in enumerate(raw_f):
        if not isinstance(fname, str):
            raise y.error(f"formations[{k}]", f"must be a formation name or a path, got {fname!r}")
        fpath = resolve_formation(fname, Path(path).parent)
        if not fpath.is_file():
            known = ", ".join(sorted(p.stem for p in FORMATIONS_DIR.glob("*.yaml")))
            raise y.error(f"formations[{k}]", f"no formation {fname!r} (known: {known}; or a path to a file)")
        try:
            formations.append(load_formation(fpath))
        except ConfigError as exc:
            raise y.error(f"formations[{k}]", str(exc)) from None
    names = [f.name for f in formations]
    if len(set(names)) != len(names):
        raise y.error("formations", f"a formation is listed twice ({names})")

    raw_laws = data["laws"]
    if isinstance(raw_laws, list):
        raw_laws = {law: None for law in raw_laws}
    if not isinstance(raw_laws, dict) or not raw_laws:
        raise y.error("laws", f"must map law -> gains (laws: {', '.join(LAWS)}), got {raw_laws!r}")
    laws = {}
    for law, gains in raw_laws.items():
        if law not in LAWS:
            raise y.error(f"laws.{law}", f"unknown law for the offline simulator (known: {', '.join(LAWS)})")
        gains = {} if gains is None else gains
        if not isinstance(gains, dict):
            raise y.error(f"laws.{law}", f"must map gain -> value, got {gains!r}")
        merged = {**LAW_DEFAULTS.get(law, {}), **gains}
        axes = tuple(_axis(y, f"laws.{law}.{g}", g, v, _gain_check, True, mode) for g, v in merged.items())
        for combo in _gain_examples(axes):
            try:
                make_controller(law, EdgeSet.for_agents(formations[0]), combo)
            except ValueError as exc:
                raise y.error(f"laws.{law}", str(exc)) from None
        laws[law] = axes

    raw_p = data.get("parameters", {}) or {}
    if not isinstance(raw_p, dict):
        raise y.error("parameters", f"must be a mapping (known: {', '.join(PARAMETERS)}), got {raw_p!r}")
    for key in raw_p:
        if key not in PARAMETERS:
            raise y.error(f"parameters.{key}", f"unknown parameter (known: {', '.join(PARAMETERS)})")
    params = tuple(_axis(y, f"parameters.{key}", key, raw_p.get(key, P.default), P.check, P.numeric, mode)
                   for key, P in PARAMETERS.items())

    plant = data.get("plant", {"model": "double_integrator"})
    if not isinstance(plant, dict) or "disturbance" in plant:
        raise y.error("plant", "must be a mapping {model: ...} without disturbance (sweep it in parameters)")
    dist_axis = next(a for a in params if a.name == "disturbance")
    for k, dist in enumerate(dist_axis.values):
        fld = "parameters.disturbance" + (f"[{k}]" if isinstance(raw_p.get("disturbance"), list) else "")
        try:
            build_plant({**plant, "disturbance": None if dist == "none" else dist},
                        lambda f, fld=fld: y.where(f.replace("plant.disturbance", fld)) if "disturbance" in f else y.where(f))
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        value = dist.get("value") if isinstance(dist, dict) else None
        if isinstance(value, list):
            for fm in formations:
                if len(value) not in (1, fm.dim):
                    raise y.error(f"{fld}.value", f"needs 1 or {fm.dim} numbers for {fm.name} ({fm.dim}D), got {value}")

    start = build(StartSettings, data.get("start"), y, "start")
    sim = build(SimSettings, data.get("sim"), y, "sim")
    metrics = build(MetricSettings, data.get("metrics"), y, "metrics")
    _check_steps(y, sim)
    if metrics.steady_window > sim.duration:
        raise y.error("metrics.steady_window", f"must not exceed sim.duration ({sim.duration:g}), got {metrics.steady_window:g}")
    if engine == "batch":
        _check_batch(y, raw_p, laws, params)
    desc = data.get("description", "")
    text = Path(path).read_text()
    return SweepSpec(name, seed, mode, samples, starts, engine, batch_size, tuple(formations), laws, params,
                     dict(plant), start, sim, metrics, str(desc).strip(), str(path), text)


def _check_batch(y: LocatedYaml, raw_p: dict, laws: dict, params: tuple) -> None:
    """engine: batch models noise only, for the two paper laws (offboard/sweep/engines.py)."""
    from .engines import BATCH_LAWS, BATCH_UNSUPPORTED, batch_available

    why = batch_available()
    if why is not None:
        raise y.error("engine", f"batch needs offboard.batch, which does not import ({why})")
    for law in laws:
        if law not in BATCH_LAWS:
            raise y.error(f"laws.{law}", f"not compiled in engine batch (it has {', '.join(BATCH_LAWS)}); "
                                         "use engine: numpy")
    for a in params:
        if a.name in BATCH_UNSUPPORTED and (a.range is not None or set(a.values) != {BATCH_UNSUPPORTED[a.name]}):
            raise y.error(f"parameters.{a.name}", f"engine batch models bearing noise only; {a.name} needs "
                                                   "engine: numpy")


def _gain_examples(axes):
    """The gain combinations that validation tries: every listed value, ranges at both ends."""
    lists = [a.values if a.range is None else (a.range.low, a.range.high) for a in axes]
    names = [a.name for a in axes]
    for combo in itertools.product(*lists):
        yield dict(zip(names, combo))


def _check_steps(y: LocatedYaml, sim: SimSettings) -> None:
    for what, total, step, fld in (("control_period", sim.tc, sim.dt, "sim.control_period"),
                                   ("duration", sim.duration, sim.tc, "sim.duration")):
        if whole_steps(total, step) is None:
            raise y.error(fld, f"must be a whole multiple of {step:g}, got {total:g}")


# ---------------------------------------------------------------- the runs

def run_seed(spec_seed: int, point_key: int, start: int) -> int:
    """A 63-bit seed from the spec's seed, the point (0 in a grid: every point shares its starts)
    and the start index."""
    state = np.random.SeedSequence([spec_seed, point_key, start]).generate_state(2, np.uint32)
    return int((int(state[0]) << 31) ^ int(state[1])) & ((1 << 63) - 1)


def expand(spec: SweepSpec) -> list[RunPoint]:
    """Every run, in table order: formation, law, point, start. Grid: the product of every listed
    value; random: ``samples`` points drawn from the spec's seed, each run under every formation
    and law (paired)."""
    runs: list[RunPoint] = []
    points: list[tuple[int, dict, dict]] = []  # random mode: (key, gains by law, params)
    if spec.mode == "random":
        for k in range(spec.samples):
            rng = np.random.default_rng([spec.seed, 1, k])
            params = {a.name: a.choose(rng) for a in spec.parameters}
            gains = {law: {a.name: a.choose(rng) for a in axes} for law, axes in spec.laws.items()}
            points.append((k + 1, gains, params))
    point = 0
    for fi in range(len(spec.formations)):
        for law, g_axes in spec.laws.items():
            if spec.mode == "grid":
                combos = [(0, dict(zip([a.name for a in g_axes], gv)), dict(zip([a.name for a in spec.parameters], pv)))
                          for gv in itertools.product(*[a.values for a in g_axes])
                          for pv in itertools.product(*[a.values for a in spec.parameters])]
            else:
                combos = [(key, gains[law], params) for key, gains, params in points]
            for key, gains, params in combos:
                for s in range(spec.starts):
                    runs.append(RunPoint(len(runs), point, s, run_seed(spec.seed, key, s), fi, law, gains, params))
                point += 1
    return runs


def group_key(r: RunPoint, engine: str = "numpy") -> str:
    """Runs with the same key can share one simulate() call (one controller, one plant; with the
    batch engine also one noise level)."""
    per_run = PER_RUN if engine == "numpy" else tuple(k for k in PER_RUN if k != "noise_deg")
    shared = {k: v for k, v in r.params.items() if k not in per_run}
    return json.dumps([r.formation, r.law, r.gains, shared], sort_keys=True)


def disturbance_label(d) -> str:
    return "none" if d in (None, "none") else json.dumps(d, sort_keys=True, separators=(",", ":"))
