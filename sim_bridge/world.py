"""The simulated world: where vehicles spawn, their homes (lat/lon/alt), estimate/delay/camera
parameters, wind and per-vehicle plants. Loaded from an optional scenario YAML (errors name
``file:line: field``), or ``WorldConfig.default(formation)``.

Frames: one world NED frame whose origin is (``origin_lat_deg``, ``origin_lon_deg``,
``origin_alt_m``) on the ground; the ground is z = 0. Vehicle k's home (its LOCAL_NED origin) is
the ground point under its spawn position, ``home_ned[k]``; LOCAL_NED_k = world NED - home_ned[k].
Geodetic conversion is flat-earth (equirectangular about the origin; docs/simulator.md).

Scenario YAML (every field optional; unknown fields are errors):

```yaml
seed: 1                                   # RNG seed for estimate errors, camera noise, gusts
origin: {lat: 47.397742, lon: 8.545594, alt: 488.0}   # PX4 SITL's default home
spawn:
  airborne: false                         # true: armed and holding at the spawn position; or {id: bool}
  shape: target                           # target | nominal | positions
  positions: {1: [0, 0, 0], 2: [0, 3, 0]} # shape: positions (in `frame`); or a list in formation
                                          # order, [[4, 0], [4, 4], ...]; [n, e] = on the ground
  frame: ned                              # frame of `positions`: ned | enu
  offset: [0, 0, 0]                       # NED, added to every spawn position
  spacing_m: 2.0                          # ground layout: minimum horizontal spacing
  altitude_m: 5.0                         # airborne: height of the lowest vehicle (shapes)
  yaw_deg: 0                              # or {id: deg}
limits: {mpc_xy_vel_max: 12.0, drag_per_s: 1.0, ...}  # sim_bridge.position_control.VehicleLimits fields
estimate: {enabled: true, pos_bias_sigma_m: 0.15, ...} # sim_bridge.estimator.EstimateParams
delay: {enabled: true, delay_s_xy: 0.15, delay_s_z: 0.03}
camera: {rate_hz: 30, noise_deg: 0.5, fov_half_angle_deg: none, range_m: none, dropout: 0,
         latency_s: 0.03, frame: frd}
wind: {velocity_ned: [0, 0, 0], gust_sigma: 0.0, gust_tau_s: 2.0}
plant: {model: paper, f: paper, b: cos_plus_identity}  # followers (offboard.sim.plants.build_plant)
plants: {3: {model: double_integrator}, 4: none}      # per-vehicle override (any agent)
params: {COM_OBL_RC_ACT: 5}               # PX4 parameters at start, every vehicle (sim_bridge.params)
```

``load_world(path, formation)`` also takes an offline paper scenario file (configs/scenarios/,
recognised by its ``leaders``/``followers``/``laws`` keys): airborne at its start positions (ENU
formations converted to NED), its ``plant`` on the followers (``WorldConfig.from_scenario``).
Examples: configs/worlds/.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from offboard.formation import Formation, FormationError
from offboard.core.geodesy import GeoReference
from offboard.yamlfile import ConfigError, LocatedYaml
from sim_bridge.camera import CameraParams
from sim_bridge.estimator import DelayParams, EstimateParams
from sim_bridge.position_control import VehicleLimits

PX4_HOME = (47.397742, 8.545594, 488.0)  # PX4 SITL default PX4_HOME_LAT / LON / ALT
SHEAR = np.array([0.5, 0.25])  # ground layout: stacked vehicles move by SHEAR * height


@dataclass(frozen=True)
class WindParams:
    velocity_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m/s, mean wind
    gust_sigma: float = 0.0    # m/s per axis, Gauss-Markov gusts
    gust_tau_s: float = 2.0

    def __post_init__(self) -> None:
        v = tuple(float(x) for x in self.velocity_ned)
        if len(v) != 3 or not all(math.isfinite(x) for x in v):
            raise ValueError(f"WindParams.velocity_ned: must be 3 finite numbers, got {self.velocity_ned!r}")
        object.__setattr__(self, "velocity_ned", v)
        if not (math.isfinite(self.gust_sigma) and self.gust_sigma >= 0):
            raise ValueError(f"WindParams.gust_sigma: must be >= 0, got {self.gust_sigma}")
        if not (math.isfinite(self.gust_tau_s) and self.gust_tau_s > 0):
            raise ValueError(f"WindParams.gust_tau_s: must be > 0, got {self.gust_tau_s}")


# ---------------------------------------------------------------------- geodetic (flat earth)

def ned_to_geodetic(ned, origin=PX4_HOME) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World NED (..., 3) metres -> (lat deg, lon deg, alt m AMSL), flat earth about ``origin``."""
    return GeoReference(*origin).to_geodetic(ned)


def geodetic_to_ned(lat, lon, alt, origin=PX4_HOME) -> np.ndarray:
    """Inverse of ``ned_to_geodetic``: (..., 3) world NED metres."""
    return GeoReference(*origin).to_ned(lat, lon, alt)


# ---------------------------------------------------------------------- spawn layouts

def shape_ned(formation: Formation, which: str = "target") -> np.ndarray:
    """The formation's target (or nominal) shape as 3D NED positions (n, 3). A 2D formation is
    embedded horizontally (third coordinate 0)."""
    f = formation.embed_3d().to_frame("ned")
    if which == "target":
        if f.leader_positions is not None:
            return f.target()
        which = "nominal"
    if which == "nominal" and f.nominal_positions is not None:
        return np.array(f.nominal_positions, dtype=float)
    raise FormationError(f"{formation.source}: no leader_positions or nominal_positions to spawn from")


def _min_spacing(xy: np.ndarray) -> float:
    if len(xy) < 2:
        return math.inf
    d = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=-1)
    d[np.diag_indices(len(xy))] = np.inf
    return float(d.min())


def ground_layout(shape: np.ndarray, spacing_m: float = 2.0) -> np.ndarray:
    """Horizontal ground positions (n, 3), z = 0, for a 3D NED shape: the shape's horizontal
    layout (vehicles stacked in height are sheared apart by SHEAR * height), scaled about its
    centroid so that no two vehicles are closer than ``spacing_m``; a grid if still degenerate."""
    shape = np.asarray(shape, dtype=float)
    n = len(shape)
    size = max(float(np.ptp(shape, axis=0).max()) if n else 0.0, 1e-9)
    xy = shape[:, :2].copy()
    if _min_spacing(xy) < 1e-3 * size:
        xy = xy + (-shape[:, 2:3]) * SHEAR  # height up = -z
    if _min_spacing(xy) < 1e-3 * size:
        cols = math.ceil(math.sqrt(n))
        xy = np.array([(k // cols, k % cols) for k in range(n)], dtype=float)
    gap = _min_spacing(xy)
    if gap < spacing_m:
        c = xy.mean(axis=0)
        xy = c + (xy - c) * (spacing_m / gap)
    return np.column_stack([xy, np.zeros(n)])


def airborne_layout(shape: np.ndarray, altitude_m: float = 5.0) -> np.ndarray:
    """The 3D NED shape lifted so that its lowest vehicle flies ``altitude_m`` above the ground."""
    shape = np.asarray(shape, dtype=float).copy()
    shape[:, 2] += -altitude_m - shape[:, 2].max()
    return shape


def _plant_spec_ned(spec, dim: int, frame: str):
    """A scenario's plant spec for the simulator's 3D NED state: a step disturbance's vector
    ``value`` (2D: [e, n] or [x, y]; 3D ENU: [e, n, u]) becomes the NED vector (the 2D vertical 0).
    Scalars and sinusoids (the same on every axis) and f, b are kept as they are."""
    d = spec.get("disturbance") if isinstance(spec, dict) else None
    if not (isinstance(d, dict) and d.get("kind") == "step" and isinstance(d.get("value"), list)):
        return spec
    v = [float(x) for x in d["value"]] + [0.0] * (3 - len(d["value"]))
    if frame == "enu":  # a 2D ENU formation embeds as (e, n, 0), like its positions
        v = [v[1], v[0], -v[2]]
    return {**spec, "disturbance": {**d, "value": v[:3]}}


# ---------------------------------------------------------------------- the config

def _tuple3(a) -> tuple[tuple[float, float, float], ...]:
    return tuple(tuple(float(x) for x in row) for row in np.asarray(a, dtype=float).reshape(-1, 3))


@dataclass(frozen=True)
class WorldConfig:
    ids: tuple[int, ...]                            # formation agent ids, vehicle k flies ids[k]
    spawn: tuple[tuple[float, float, float], ...]   # (n, 3) world NED
    airborne: tuple[bool, ...]
    yaw: tuple[float, ...] = ()                     # rad, default 0
    origin_lat_deg: float = PX4_HOME[0]
    origin_lon_deg: float = PX4_HOME[1]
    origin_alt_m: float = PX4_HOME[2]
    limits: VehicleLimits = field(default_factory=VehicleLimits)
    estimate: EstimateParams = field(default_factory=EstimateParams)
    delay: DelayParams = field(default_factory=DelayParams)
    camera: CameraParams = field(default_factory=CameraParams)
    wind: WindParams = field(default_factory=WindParams)
    plant_specs: tuple = ()                         # per vehicle: plant spec dict or None
    seed: int | None = None
    params: tuple = ()                              # ((PX4 parameter name, value), ...) at start
    source: str = "<default>"

    def __post_init__(self) -> None:
        n = len(self.ids)
        if len(self.spawn) != n or len(self.airborne) != n:
            raise ValueError(f"{self.source}: spawn and airborne need {n} entries")
        if not self.yaw:
            object.__setattr__(self, "yaw", (0.0,) * n)
        if not self.plant_specs:
            object.__setattr__(self, "plant_specs", (None,) * n)
        if len(self.yaw) != n or len(self.plant_specs) != n:
            raise ValueError(f"{self.source}: yaw and plant_specs need {n} entries")
        p = self.spawn_ned
        for k in range(n):
            if self.airborne[k] and not p[k, 2] < 0:
                raise ValueError(f"{self.source}: vehicle {self.ids[k]}: airborne spawn must be above the ground "
                                 f"(NED z < 0), got z = {p[k, 2]}")
        xy = np.where(np.asarray(self.airborne)[:, None], np.nan, p[:, :2])
        ground = ~np.asarray(self.airborne)
        if ground.sum() > 1 and _min_spacing(xy[ground]) < 0.5:
            raise ValueError(f"{self.source}: vehicles spawned on the ground less than 0.5 m apart")

    # ---- arrays
    @property
    def n(self) -> int:
        return len(self.ids)

    @property
    def origin(self) -> tuple[float, float, float]:
        return (self.origin_lat_deg, self.origin_lon_deg, self.origin_alt_m)

    @property
    def spawn_ned(self) -> np.ndarray:
        return np.array(self.spawn, dtype=float).reshape(-1, 3)

    @property
    def airborne_mask(self) -> np.ndarray:
        return np.array(self.airborne, dtype=bool)

    @property
    def home_ned(self) -> np.ndarray:
        """(n, 3) world NED of each vehicle's home: the ground point under its spawn."""
        h = self.spawn_ned.copy()
        h[:, 2] = 0.0
        return h

    def home_geodetic(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-vehicle home (lat deg, lon deg, alt m AMSL), each (n,)."""
        return ned_to_geodetic(self.home_ned, self.origin)

    def geodetic(self, world_ned) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World NED (..., 3) -> lat, lon, alt (for GLOBAL_POSITION_INT)."""
        return ned_to_geodetic(world_ned, self.origin)

    def to_local(self, world_ned: np.ndarray) -> np.ndarray:
        """(n, 3) world NED -> each vehicle's LOCAL_NED (relative to its own home)."""
        return np.asarray(world_ned, dtype=float) - self.home_ned

    def to_world(self, k: int, local_ned) -> np.ndarray:
        """Vehicle k's LOCAL_NED position (3,) -> world NED."""
        return np.asarray(local_ned, dtype=float) + self.home_ned[k]

    # ---- building the simulation parts
    def rng(self) -> np.random.Generator:
        return np.random.default_rng(self.seed)

    def plants(self) -> list:
        """Plant objects per vehicle (None = nominal); identical specs share one plant object, so
        the physics evaluates them in one vectorised call."""
        from offboard.core.plants import build_plant
        built: dict[str, object] = {}
        out = []
        for k, spec in enumerate(self.plant_specs):
            if spec is None:
                out.append(None)
                continue
            key = repr(spec)
            if key not in built:
                built[key] = build_plant(spec, f"{self.source}: vehicle {self.ids[k]}")
            out.append(built[key])
        return out

    def make_fleet(self, rng: np.random.Generator | None = None):
        """(Fleet, EstimateModel) wired together: the fleet flies the estimate and advances it."""
        from sim_bridge.estimator import EstimateModel
        from sim_bridge.dynamics import Fleet
        from sim_bridge.wind import Wind
        rng = rng or self.rng()
        est = EstimateModel(self.n, self.estimate, rng)
        w = self.wind
        wind = Wind(self.n, w.velocity_ned, w.gust_sigma, w.gust_tau_s, rng) \
            if (w.gust_sigma > 0 or any(w.velocity_ned)) else None
        fleet = Fleet(self.n, self.limits, self.spawn_ned, self.airborne_mask, np.array(self.yaw), self.plants(),
                      estimator=est, wind=wind)
        return fleet, est

    def make_delay_line(self):
        """DelayLine taking LOCAL_NED setpoints and releasing world-NED ones (homes added)."""
        from sim_bridge.estimator import DelayLine
        return DelayLine.from_params(self.n, self.delay, origin_ned=self.home_ned)

    def make_camera(self, formation: Formation, rng: np.random.Generator | None = None):
        from sim_bridge.camera import Camera
        return Camera(formation, self.camera, rng or self.rng())

    # ---- constructors
    @classmethod
    def default(cls, formation: Formation, n: int | None = None, *, airborne: bool = False,
                altitude_m: float = 5.0, spacing_m: float = 2.0, **overrides) -> "WorldConfig":
        """On the ground at the formation's target shape's horizontal layout (>= ``spacing_m``
        apart), or ``airborne`` in the target shape with its lowest vehicle at ``altitude_m``."""
        n = formation.n if n is None else int(n)
        if n != formation.n:
            raise ValueError(f"{formation.source}: formation has {formation.n} agents, asked for {n} vehicles")
        shape = shape_ned(formation)
        spawn = airborne_layout(shape, altitude_m) if airborne else ground_layout(shape, spacing_m)
        return cls(ids=tuple(formation.ids), spawn=_tuple3(spawn), airborne=(bool(airborne),) * n,
                   source=formation.source, **overrides)

    @classmethod
    def from_scenario(cls, scenario, *, min_altitude_m: float = 2.0, **overrides) -> "WorldConfig":
        """Airborne at an offline scenario's start positions (offboard.sim.scenario.Scenario),
        converted to NED when the scenario's formation is ENU (a 2D scenario flies in a horizontal
        plane). The positions are kept as they are; only if the lowest vehicle would fly below
        ``min_altitude_m`` is the whole set lifted (by the shortfall, the geometry is kept). A batched
        scenario (random starts per run) spawns its first run. Its plant acts on the followers."""
        f = scenario.formation
        p0 = np.asarray(scenario.positions0, dtype=float)
        p0 = p0[0] if p0.ndim == 3 else p0
        if p0.shape[1] == 2:
            p0 = np.column_stack([p0, np.zeros(len(p0))])
        if f.frame == "enu":
            p0 = p0[:, [1, 0, 2]] * np.array([1.0, 1.0, -1.0])
        lowest = float(-p0[:, 2].max())  # height of the lowest vehicle
        spawn = p0 - np.array([0.0, 0.0, max(0.0, min_altitude_m - lowest)])
        spec = _plant_spec_ned(scenario.plant_spec, f.dim, f.frame)
        specs = [None] * f.n
        for k in f.follower_idx:
            specs[int(k)] = spec
        return cls(ids=tuple(f.ids), spawn=_tuple3(spawn), airborne=(True,) * f.n, plant_specs=tuple(specs),
                   source=scenario.source, **overrides)

    @classmethod
    def from_yaml(cls, path: str | Path, formation: Formation) -> "WorldConfig":
        return _load(path, formation)


# ---------------------------------------------------------------------- YAML loading

SCENARIO_MARKERS = ("leaders", "followers", "laws")  # keys only an offline paper scenario file has


def is_paper_scenario(path: str | Path) -> bool:
    """True if ``path`` is an offline scenario file (configs/scenarios/, offboard.sim.scenario)
    rather than a simulator world file: it has one of SCENARIO_MARKERS at its top level."""
    data = LocatedYaml(path).data
    return isinstance(data, dict) and any(k in data for k in SCENARIO_MARKERS)


def load_world(path: str | Path, formation: Formation) -> WorldConfig:
    """A world from either file kind: a world YAML (this module's format) or a paper scenario file
    (airborne at its start positions, its plant on the followers: ``WorldConfig.from_scenario``).
    The scenario's formation must have the same agents as ``formation``; errors are ConfigError
    naming ``file:line: field``."""
    if not is_paper_scenario(path):
        return WorldConfig.from_yaml(path, formation)
    from offboard.sim.scenario import load_scenario
    scenario = load_scenario(path)
    if tuple(scenario.formation.ids) != tuple(formation.ids):
        raise LocatedYaml(path).error(
            "formation", f"agents {list(scenario.formation.ids)} differ from {formation.source}'s "
                         f"{list(formation.ids)}")
    try:
        return WorldConfig.from_scenario(scenario)
    except ValueError as exc:
        raise LocatedYaml(path).error("followers.positions", str(exc).split(": ", 1)[-1]) from None


TOP_KEYS = {"seed", "origin", "spawn", "limits", "estimate", "delay", "camera", "wind", "plant", "plants",
            "params", "description", "name"}
SPAWN_KEYS = {"airborne", "shape", "positions", "frame", "offset", "spacing_m", "altitude_m", "yaw_deg"}


def _is_num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _mapping(y: LocatedYaml, fld: str, raw, known=None) -> dict:
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise y.error(fld, f"must be a mapping, got {raw!r}")
    if known is not None:
        extra = sorted(set(raw) - set(known), key=str)
        if extra:
            raise y.error(f"{fld}.{extra[0]}", f"unknown field (known: {', '.join(sorted(known))})")
    return raw


def _vec3(y: LocatedYaml, fld: str, raw) -> np.ndarray:
    if not (isinstance(raw, list) and len(raw) == 3 and all(_is_num(x) for x in raw)):
        raise y.error(fld, f"must be a list of 3 finite numbers, got {raw!r}")
    return np.array(raw, dtype=float)


def _params(y: LocatedYaml, fld: str, raw, cls, base):
    """A frozen params dataclass from a mapping of its fields (``none`` allowed where the default is)."""
    raw = _mapping(y, fld, raw, {f.name for f in fields(cls)})
    values = {}
    for f in fields(cls):
        if f.name not in raw:
            continue
        x = raw[f.name]
        default = getattr(base, f.name)
        if isinstance(x, str) and x.lower() == "none":
            x = None
        if isinstance(default, bool):
            if not isinstance(x, bool):
                raise y.error(f"{fld}.{f.name}", f"must be true or false, got {x!r}")
        elif isinstance(default, str):
            if not isinstance(x, str):
                raise y.error(f"{fld}.{f.name}", f"must be a string, got {x!r}")
        elif isinstance(default, tuple):
            x = tuple(_vec3(y, f"{fld}.{f.name}", x))
        elif x is None:
            if default is not None and "None" not in str(f.type):
                raise y.error(f"{fld}.{f.name}", "must be a number, got none")
        elif not _is_num(x):
            raise y.error(f"{fld}.{f.name}", f"must be a finite number, got {x!r}")
        values[f.name] = x
    try:
        return replace(base, **values)
    except (ValueError, TypeError) as exc:
        msg = str(exc)
        name = next((k for k in values if k in msg), None)
        raise y.error(f"{fld}.{name}" if name else fld, msg.split(": ", 1)[-1]) from None


def _px4_params(y: LocatedYaml, raw) -> tuple:
    """``params: {NAME: value}`` checked against the simulator's PX4 table (name, range, writable)."""
    from sim_bridge.params import PX4_PARAMS
    specs = {p.name: p for p in PX4_PARAMS}
    out = []
    for name, v in _mapping(y, "params", raw, specs).items():
        p = specs[name]
        if not _is_num(v) or not (p.low <= v <= p.high) or p.read_only:
            why = "read-only" if p.read_only else f"must be a number in [{p.low:g}, {p.high:g}]"
            raise y.error(f"params.{name}", f"{why}, got {v!r}")
        out.append((name, float(v)))
    return tuple(out)


def _per_agent(y: LocatedYaml, fld: str, raw, ids) -> dict:
    raw = _mapping(y, fld, raw)
    for a in raw:
        if a not in ids:
            raise y.error(f"{fld}.{a}", f"unknown agent {a!r} (agents: {list(ids)})")
    return raw


def _load(path, formation: Formation) -> WorldConfig:
    y = LocatedYaml(path)
    data = y.data if y.data is not None else {}
    if not isinstance(data, dict):
        raise ConfigError(f"{y.path}: must be a YAML mapping")
    data = _mapping(y, "", data, TOP_KEYS) if data else {}
    ids = tuple(formation.ids)
    seed = data.get("seed")
    if seed is not None and not (isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0):
        raise y.error("seed", f"must be an integer >= 0, got {seed!r}")
    origin = _mapping(y, "origin", data.get("origin"), {"lat", "lon", "alt"})
    lat, lon, alt = (origin.get(k, d) for k, d in zip(("lat", "lon", "alt"), PX4_HOME))
    for k, v, lim in (("lat", lat, 90), ("lon", lon, 180), ("alt", alt, 1e5)):
        if not (_is_num(v) and abs(v) <= lim):
            raise y.error(f"origin.{k}", f"must be a number in [-{lim}, {lim}], got {v!r}")
    # spawn
    sp = _mapping(y, "spawn", data.get("spawn"), SPAWN_KEYS)
    air_raw = sp.get("airborne", False)
    if isinstance(air_raw, bool):
        air = np.full(len(ids), air_raw)
    else:
        am = _per_agent(y, "spawn.airborne", air_raw, ids)
        for a, v in am.items():
            if not isinstance(v, bool):
                raise y.error(f"spawn.airborne.{a}", f"must be true or false, got {v!r}")
        air = np.array([am.get(a, False) for a in ids])
    shape_kind = sp.get("shape", "positions" if "positions" in sp else "target")
    if shape_kind not in ("target", "nominal", "positions"):
        raise y.error("spawn.shape", f"must be target, nominal or positions, got {shape_kind!r}")
    for key in ("spacing_m", "altitude_m"):
        if key in sp and not (_is_num(sp[key]) and sp[key] > 0):
            raise y.error(f"spawn.{key}", f"must be a number > 0, got {sp[key]!r}")
    offset = _vec3(y, "spawn.offset", sp["offset"]) if "offset" in sp else np.zeros(3)
    if shape_kind == "positions":
        frame = sp.get("frame", "ned")
        if frame not in ("ned", "enu"):
            raise y.error("spawn.frame", f"must be ned or enu, got {frame!r}")
        raw_pos = sp.get("positions")
        if isinstance(raw_pos, list):  # one point per agent, in formation order
            if len(raw_pos) != len(ids):
                raise y.error("spawn.positions", f"{len(raw_pos)} points for {len(ids)} agents {list(ids)}")
            names = [f"spawn.positions[{i}]" for i in range(len(ids))]
            pos = dict(zip(ids, raw_pos))
        else:
            pos = _per_agent(y, "spawn.positions", raw_pos, ids)
            names = [f"spawn.positions.{a}" for a in ids]
            missing = [a for a in ids if a not in pos]
            if missing:
                raise y.error("spawn.positions", f"missing agents {missing}")
        rows = []
        for a, fld in zip(ids, names):
            v = pos[a]
            if isinstance(v, list) and len(v) == 2 and all(_is_num(x) for x in v):
                if air[ids.index(a)]:
                    raise y.error(fld, "an airborne vehicle needs 3 coordinates")
                v = [v[0], v[1], 0.0]  # ned (n, e) or enu (e, n): on the ground either way
            rows.append(_vec3(y, fld, v))
        spawn = np.array(rows)
        if frame == "enu":
            spawn = spawn[:, [1, 0, 2]] * np.array([1.0, 1.0, -1.0])
        spawn[~air, 2] = 0.0
    else:
        if "positions" in sp:
            raise y.error("spawn.positions", f"only with shape: positions (shape is {shape_kind})")
        try:
            shape = shape_ned(formation, shape_kind)
        except FormationError as exc:
            raise y.error("spawn.shape", str(exc)) from None
        spawn = np.where(air[:, None], airborne_layout(shape, sp.get("altitude_m", 5.0)),
                         ground_layout(shape, sp.get("spacing_m", 2.0)))
    spawn = spawn + offset
    yaw_raw = sp.get("yaw_deg", 0.0)
    if _is_num(yaw_raw):
        yaw = (math.radians(yaw_raw),) * len(ids)
    else:
        yd = _per_agent(y, "spawn.yaw_deg", yaw_raw, ids)
        for a, v in yd.items():
            if not _is_num(v):
                raise y.error(f"spawn.yaw_deg.{a}", f"must be a number, got {v!r}")
        yaw = tuple(math.radians(yd.get(a, 0.0)) for a in ids)
    # parameter blocks
    limits = _params(y, "limits", data.get("limits"), VehicleLimits, VehicleLimits())
    estimate = _params(y, "estimate", data.get("estimate"), EstimateParams, EstimateParams())
    delay = _params(y, "delay", data.get("delay"), DelayParams, DelayParams())
    camera = _params(y, "camera", data.get("camera"), CameraParams, CameraParams())
    wind = _params(y, "wind", data.get("wind"), WindParams, WindParams())
    # plants: followers get `plant`, `plants` overrides per agent
    from offboard.core.plants import build_plant

    def check_3d(plant, fld: str) -> None:
        # the simulator's state is 3D NED: a 2-vector step disturbance would fail mid-flight
        z = np.zeros((1, 3))
        t = float(getattr(getattr(plant, "disturbance", None), "t0", 0.0)) + 1.0
        try:
            plant.acceleration(t, z, z, z)
        except ValueError:
            raise y.error(f"{fld}.disturbance.value", "must be a number or 3 numbers (NED)") from None

    specs: list = [None] * len(ids)
    if data.get("plant") is not None:
        try:
            check_3d(build_plant(data["plant"], y.where), "plant")
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        for k in formation.follower_idx:
            specs[int(k)] = data["plant"]
    for a, spec in _per_agent(y, "plants", data.get("plants"), ids).items():
        if spec is None or spec == "none":
            specs[formation.index(a)] = None
            continue
        try:
            check_3d(build_plant(spec, lambda fld, a=a: y.where(f"plants.{a}.{fld.split('.', 1)[1]}"
                                                               if "." in fld else f"plants.{a}")), f"plants.{a}")
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        specs[formation.index(a)] = spec
    params = _px4_params(y, data.get("params"))
    try:
        return WorldConfig(ids=ids, spawn=_tuple3(spawn), airborne=tuple(bool(a) for a in air), yaw=yaw,
                           origin_lat_deg=float(lat), origin_lon_deg=float(lon), origin_alt_m=float(alt),
                           limits=limits, estimate=estimate, delay=delay, camera=camera, wind=wind,
                           plant_specs=tuple(specs), seed=seed, params=params, source=y.path)
    except ValueError as exc:
        raise y.error("spawn", str(exc).split(": ", 1)[-1]) from None
