"""World files (configs/worlds/) -> WorldConfig; every error names ``file:line: field``.

World YAML (every field optional; unknown fields are errors):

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
plant: {model: paper, f: paper, b: cos_plus_identity}  # followers (offboard.core.plants.build_plant)
plants: {3: {model: double_integrator}, 4: none}      # per-vehicle override (any agent)
params: {COM_OBL_RC_ACT: 5}               # PX4 parameters at start, every vehicle (sim_bridge.params)
```

Examples: configs/worlds/. Paper scenario files (configs/scenarios/) are adapted on the offline
side (offboard/offline/world_adapter.py, used by ``offboard sim``).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from offboard.configfile import ConfigError, LocatedYaml, build
from offboard.core.layout import shape_ned, spawn_layout
from offboard.core.plants import build_plant
from offboard.core.rotation import enu_to_ned
from offboard.formation import Formation, FormationError
from sim_bridge.camera import CameraParams
from sim_bridge.estimator import DelayParams, EstimateParams
from sim_bridge.params import PX4_PARAMS
from sim_bridge.position_control import VehicleLimits
from sim_bridge.world_config import PX4_HOME, WindParams, WorldConfig, _tuple3

PAPER_SCENARIO_KEYS = ("leaders", "followers", "laws")  # top-level keys only a paper scenario file has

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


def _params(y: LocatedYaml, fld: str, raw, cls):
    """A frozen params dataclass from a mapping of its fields (configfile.build: types from the
    annotations; ``none`` written for null where the field may be None); the dataclass's own
    checks (``__post_init__``) are reported at the field they name."""
    if isinstance(raw, dict):
        raw = {k: None if isinstance(v, str) and v.lower() == "none" else v for k, v in raw.items()}
    try:
        return build(cls, raw, y, fld)
    except (ValueError, TypeError) as exc:
        if isinstance(exc, ConfigError):
            raise
        msg = str(exc)
        name = next((k for k in (raw or {}) if k in msg), None)
        raise y.error(f"{fld}.{name}" if name else fld, msg.split(": ", 1)[-1]) from None


def _px4_params(y: LocatedYaml, raw) -> tuple:
    """``params: {NAME: value}`` checked against the simulator's PX4 table (name, range, writable)."""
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


def load_world(path: str | Path, formation: Formation) -> WorldConfig:
    """The world of a world file for ``formation``'s agents; ConfigError naming ``file:line: field``.
    A paper scenario file (configs/scenarios/) is not a world file: ``offboard sim`` adapts it
    (offboard/offline/world_adapter.py)."""
    y = LocatedYaml(path)
    data = y.data if y.data is not None else {}
    if not isinstance(data, dict):
        raise ConfigError(f"{y.path}: must be a YAML mapping")
    marker = next((k for k in PAPER_SCENARIO_KEYS if k in data), None)
    if marker is not None:
        raise y.error(marker, "a paper scenario file, not a world file: run it with `offboard sim --world`")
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
            spawn = enu_to_ned(spawn)
        spawn[~air, 2] = 0.0
    else:
        if "positions" in sp:
            raise y.error("spawn.positions", f"only with shape: positions (shape is {shape_kind})")
        try:
            shape = shape_ned(formation, shape_kind)
        except FormationError as exc:
            raise y.error("spawn.shape", str(exc)) from None
        spawn = spawn_layout(shape, air, sp.get("altitude_m", 5.0), sp.get("spacing_m", 2.0))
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
    limits = _params(y, "limits", data.get("limits"), VehicleLimits)
    estimate = _params(y, "estimate", data.get("estimate"), EstimateParams)
    delay = _params(y, "delay", data.get("delay"), DelayParams)
    camera = _params(y, "camera", data.get("camera"), CameraParams)
    wind = _params(y, "wind", data.get("wind"), WindParams)
    # plants: followers get `plant`, `plants` overrides per agent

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
