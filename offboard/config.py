"""Per-drone field configuration: one YAML file per drone -> a frozen ``DroneConfig``.

Validated twice: by the JSON Schema ``offboard/schemas/drone-config.schema.json`` (types, ranges,
unknown keys; editors can use it too) and by semantic checks (the formation loads, the vehicle is
in it, its role agrees, the URL parses, the fence contains the climb, the gains are valid for the
law ...). Every error is one line ``file:line: field: what``. The format is in docs/daemon.md.

Vectors are local NED. ``DroneConfig.formation`` is the formation converted to NED and 3D
(``to_frame("ned")``, ``embed_3d()``); ``DroneConfig.reference`` is in NED too.
"""

from __future__ import annotations

import copy
import json
import math
from dataclasses import dataclass, field, fields, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from .formation import Formation, FormationError
from .formation_file import load_formation
from .reference import ENU_TO_NED, Reference
from .safety import Geofence, Limits
from .yamlfile import ConfigError, LocatedYaml

SCHEMA_PATH = Path(__file__).with_name("schemas") / "drone-config.schema.json"

# The daemon's gains (docs/daemon.md explains and measures them). The paper's k1 = 90, k2 = 10,
# r = 100 assume an ideal double integrator; PX4's velocity loop lags ~0.5 s, which these respect.
DAEMON_GAINS: dict[str, dict[str, Any]] = {
    "ndo_backstepping": {"k1": 2.0, "k2": 1.5, "r": 4.0, "m1": 1.0, "m2": 1.0, "m3": 1.0, "m4": 1.0,
                         "k_cross": 0.5, "alphadot_tau": 0.3, "filter_cutoff_hz": 2.0,
                         "observer_arg_limit": 3.0, "observer_max_substep": 0.02},
    "bearing_pd": {"kp": 1.0, "kd": 1.5, "gdot_tau": 0.3},
    "bearing_plain": {"k": 3.0, "kv": 2.0},
    "ndo_px4": {},
}


@dataclass(frozen=True)
class VehicleConfig:
    id: int
    sysid: int
    url: str
    companion_sysid: int | None = None  # None: same as the autopilot (a companion computer)
    companion_compid: int = 191
    backend: str = "pymavlink"  # or "mavsdk": velocity setpoints through MAVSDK (docs/daemon.md)

    @property
    def source_system(self) -> int:
        return self.sysid if self.companion_sysid is None else self.companion_sysid


@dataclass(frozen=True)
class ControlConfig:
    law: str = "ndo_px4"
    rate_hz: float = 50.0
    setpoint: str = "velocity"
    gains: dict = field(default_factory=dict)  # user overrides only
    leader_kp: float = 1.0
    leader_setpoint: str = "position"  # position: PX4's position hold on p_ref(t) (+ v0 feed-forward); velocity: v0 + kp (p_ref - p)
    min_neighbours: int = 2  # one bearing (or parallel ones) does not fix a position

    def controller_gains(self, limits: Limits) -> dict:
        """Daemon defaults, overridden by the config, plus the protection limits from ``limits``."""
        out = dict(DAEMON_GAINS[self.law])
        if self.law in ("ndo_backstepping", "bearing_plain", "ndo_px4"):
            out.update(max_speed=limits.max_speed, max_accel=limits.max_accel)
        if self.law == "ndo_px4":
            out["mode"] = self.setpoint
        else:
            out.update(max_accel=limits.max_accel)
        out.update(self.gains)
        return out


@dataclass(frozen=True)
class TimeoutsConfig:
    bearing_loss_s: float = 1.0
    link_loss_s: float = 3.0
    handshake_s: float = 60.0
    mode_confirm_s: float = 5.0


@dataclass(frozen=True)
class StartConfig:
    altitude: float = 5.0
    time: float | None = None


@dataclass(frozen=True)
class BearingsConfig:
    source: str = "udp"
    host: str = "0.0.0.0"
    port: int = 15540
    max_age_s: float = 0.5
    max_future_s: float = 0.2
    gcs_url: str = "udpin://0.0.0.0:14550"
    share: bool = False  # sitl_camera: also send every other vehicle its bearings (one camera per machine)


@dataclass(frozen=True)
class ReferenceConfig:
    """As written in the file (``frame`` may be ENU); ``DroneConfig.reference`` is the NED one."""

    profile: str = "static"
    velocity: tuple = (0.0, 0.0, 0.0)
    amplitude: tuple = (0.0, 0.0, 0.0)
    period_s: float = 20.0
    frame: str | None = None
    start_position: tuple | None = None


@dataclass(frozen=True)
class LogConfig:
    dir: str = "logs"
    flush_s: float = 1.0
    rate_hz: float | None = None


# YAML section -> dataclass (the schema test checks these agree field by field)
SECTIONS = {"vehicle": VehicleConfig, "control": ControlConfig, "limits": Limits, "geofence": Geofence,
            "timeouts": TimeoutsConfig, "start": StartConfig, "bearings": BearingsConfig,
            "reference": ReferenceConfig, "log": LogConfig}


@dataclass(frozen=True)
class DroneConfig:
    vehicle: VehicleConfig
    formation: Formation  # NED, 3D
    role: str  # "leader" | "follower" (derived from the formation)
    control: ControlConfig
    limits: Limits
    geofence: Geofence
    timeouts: TimeoutsConfig
    start: StartConfig
    bearings: BearingsConfig
    reference_config: ReferenceConfig
    reference: Reference  # NED
    on_stop: str = "hold"
    log: LogConfig = field(default_factory=LogConfig)
    path: str = "<memory>"
    formation_path: str = ""
    raw: dict = field(default_factory=dict, repr=False, compare=False)  # the validated document

    @property
    def is_leader(self) -> bool:
        return self.role == "leader"

    @property
    def neighbours(self) -> tuple[int, ...]:
        return self.formation.neighbours(self.vehicle.id)

    @property
    def log_dir(self) -> Path:
        p = Path(self.log.dir)
        return p if p.is_absolute() else Path(self.path).resolve().parent / p if self.path != "<memory>" else p

    def with_port_offset(self, offset: int) -> "DroneConfig":
        """The same config with the MAVLink URL port and the bearing port shifted by ``offset``."""
        if not offset:
            return self
        return replace(self, vehicle=replace(self.vehicle, url=shift_url_port(self.vehicle.url, offset)),
                       bearings=replace(self.bearings, port=self.bearings.port + offset,
                                        gcs_url=shift_url_port(self.bearings.gcs_url, offset)))

    def summary(self) -> dict:
        """JSON-able description for the flight log header."""
        return {"path": self.path, "document": self.raw, "role": self.role,
                "gains": self.control.controller_gains(self.limits)}


def shift_url_port(url: str, offset: int) -> str:
    from .mavlink.url import parse_url

    ep = parse_url(url)
    if ep.scheme == "serial":
        return url
    return str(replace(ep, port=ep.port + offset))


# ---------------------------------------------------------------- loading


@lru_cache(maxsize=1)
def schema() -> dict:
    return json.loads(SCHEMA_PATH.read_text())


class _Doc:
    """A config document with line numbers (a file) or without (built in memory)."""

    def __init__(self, data, path="<memory>", where=None):
        self.data, self.path = data, str(path)
        self._where = where

    def where(self, fld: str) -> str:
        return self._where(fld) if self._where else f"{self.path}: {fld}"

    def error(self, fld: str, message: str) -> ConfigError:
        return ConfigError(f"{self.where(fld)}: {message}")


def _path_str(parts) -> str:
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out


def _schema_errors(doc: _Doc) -> None:
    import jsonschema

    validator = jsonschema.Draft202012Validator(schema())
    errors = sorted(validator.iter_errors(doc.data), key=lambda e: (list(map(str, e.absolute_path)), e.validator))
    if not errors:
        return
    e = errors[0]
    path = list(e.absolute_path)
    if e.validator == "additionalProperties":
        extra = sorted(set(e.instance) - set(e.schema.get("properties", {})))
        known = ", ".join(e.schema.get("properties", {}))
        fld = _path_str(path + [extra[0]]) if extra else _path_str(path)
        raise doc.error(fld, f"unknown field (known: {known})")
    if e.validator == "required":
        missing = [k for k in e.validator_value if k not in e.instance]
        raise doc.error(_path_str(path + missing[:1]), "missing (required)")
    fld = _path_str(path) or "<document>"
    if e.validator == "enum":
        raise doc.error(fld, f"must be one of {', '.join(json.dumps(x) for x in e.validator_value)}, got {e.instance!r}")
    raise doc.error(fld, f"{e.message}")


def _defaults(sec_schema: dict) -> dict:
    return {k: copy.deepcopy(v["default"]) for k, v in sec_schema["properties"].items() if "default" in v}


def _section(doc: _Doc, name: str) -> dict:
    sec_schema = schema()["properties"][name]
    out = _defaults(sec_schema)
    out.update(doc.data.get(name) or {})
    return out


def _tuple(x):
    return None if x is None else tuple(float(v) for v in x)


def _check_gains(doc: _Doc, law: str, gains: dict) -> None:
    from .control import LAWS
    from .control.gains import gains_from_dict

    gains_cls = LAWS[law][1]
    base = dict(DAEMON_GAINS[law])
    for key, val in gains.items():
        try:
            gains_from_dict(gains_cls, {**base, key: val}, law)
        except (ValueError, TypeError) as exc:
            raise doc.error(f"control.gains.{key}", str(exc)) from None


def build_config(doc: _Doc, base_dir: Path) -> DroneConfig:
    """Validate a document (schema, then semantics) and build the DroneConfig."""
    if not isinstance(doc.data, dict):
        raise ConfigError(f"{doc.path}: must be a YAML mapping with vehicle, formation, ...")
    _schema_errors(doc)
    d = doc.data
    vehicle = VehicleConfig(**_section(doc, "vehicle"))
    try:
        from .mavlink.url import parse_url

        parse_url(vehicle.url)
    except ValueError as exc:
        raise doc.error("vehicle.url", str(exc)) from None

    fpath = Path(d["formation"])
    if not fpath.is_absolute():
        fpath = base_dir / fpath
    try:
        f_file = load_formation(fpath)
    except FormationError as exc:
        raise doc.error("formation", f"cannot use {d['formation']}: {exc}") from None
    formation = f_file.embed_3d().to_frame("ned")
    if vehicle.id not in formation.ids:
        raise doc.error("vehicle.id", f"agent {vehicle.id} is not in formation {formation.name} "
                                      f"(agents: {list(formation.ids)})")
    role = "leader" if formation.is_leader(vehicle.id) else "follower"
    if d.get("role") is not None and d["role"] != role:
        raise doc.error("role", f"{d['role']} contradicts formation {formation.name}, where agent "
                                f"{vehicle.id} is a {role} (leaders: {list(formation.leaders)})")

    csec = _section(doc, "control")
    control = ControlConfig(**csec)
    _check_gains(doc, control.law, control.gains)
    if vehicle.backend == "mavsdk" and control.setpoint != "velocity":
        # MAVSDK's acceleration setpoint has no yaw/yaw rate and the backend streams velocity only
        raise doc.error("control.setpoint", f"{control.setpoint} needs vehicle.backend pymavlink; the mavsdk "
                                            f"backend sends velocity setpoints only")
    n_nb = len(formation.neighbours(vehicle.id))
    if role == "follower" and control.min_neighbours > n_nb:
        raise doc.error("control.min_neighbours", f"{control.min_neighbours} exceeds agent {vehicle.id}'s "
                                                  f"{n_nb} neighbours in formation {formation.name}")
    limits = Limits(**_section(doc, "limits"))
    gsec = _section(doc, "geofence")
    geofence = Geofence(**{**gsec, "min": _tuple(gsec["min"]), "max": _tuple(gsec["max"])})
    lo, hi = geofence.lo(), geofence.hi()
    bad = np.flatnonzero(~(lo < hi))
    if bad.size:
        raise doc.error("geofence.max", f"must exceed geofence.min on every axis; axis {'NED'[bad[0]]}: "
                                        f"min {lo[bad[0]]:g} >= max {hi[bad[0]]:g}")
    if np.any(hi - lo <= 2 * geofence.margin):
        raise doc.error("geofence.margin", f"{geofence.margin:g} m leaves no room inside the box")
    timeouts = TimeoutsConfig(**_section(doc, "timeouts"))
    start = StartConfig(**_section(doc, "start"))
    if not (lo[2] < -start.altitude < hi[2]):
        raise doc.error("start.altitude", f"climb to {start.altitude:g} m (z = {-start.altitude:g} NED) is outside "
                                          f"the geofence z range [{lo[2]:g}, {hi[2]:g}]")
    bearings = BearingsConfig(**_section(doc, "bearings"))
    if bearings.source == "sitl_camera":
        try:
            from .mavlink.url import parse_url

            parse_url(bearings.gcs_url)
        except ValueError as exc:
            raise doc.error("bearings.gcs_url", str(exc)) from None
    rsec = _section(doc, "reference")
    ref_cfg = ReferenceConfig(**{**rsec, "velocity": _tuple(rsec["velocity"]), "amplitude": _tuple(rsec["amplitude"]),
                                 "start_position": _tuple(rsec["start_position"])})
    frame = ref_cfg.frame or f_file.frame
    ref = Reference(ref_cfg.profile, ref_cfg.velocity, ref_cfg.amplitude, ref_cfg.period_s)
    if frame == "enu":
        ref = ref.transformed(ENU_TO_NED)
    if ref.max_speed() > limits.max_speed:
        raise doc.error("reference", f"reference speed up to {ref.max_speed():.3g} m/s exceeds limits.max_speed "
                                     f"{limits.max_speed:g} m/s")
    if ref_cfg.start_position is not None and not geofence.contains(ref_cfg.start_position):
        raise doc.error("reference.start_position", f"{list(ref_cfg.start_position)} is outside the geofence")
    log = LogConfig(**_section(doc, "log"))
    if log.rate_hz is not None and log.rate_hz > control.rate_hz:
        raise doc.error("log.rate_hz", f"{log.rate_hz:g} exceeds control.rate_hz {control.rate_hz:g}")
    if not math.isfinite(control.rate_hz):
        raise doc.error("control.rate_hz", "must be finite")
    return DroneConfig(vehicle, formation, role, control, limits, geofence, timeouts, start, bearings,
                       ref_cfg, ref, d.get("on_stop", "hold"), log, doc.path, str(fpath), copy.deepcopy(d))


def load_config(path: str | Path) -> DroneConfig:
    """Read, validate and build a drone config; raises ConfigError ``file:line: field: what``."""
    y = LocatedYaml(path)
    return build_config(_Doc(y.data, y.path, y.where), Path(path).resolve().parent)


def config_from_dict(data: dict, base_dir: str | Path = ".", source: str = "<memory>") -> DroneConfig:
    """The same validation for a document built in memory (relative paths against ``base_dir``)."""
    return build_config(_Doc(copy.deepcopy(data), source), Path(base_dir))


# ---------------------------------------------------------------- swarm generator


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
    from .ports import PortPlan

    plan = PortPlan(port_offset)
    f = load_formation(formation_path)
    if homes is not None and start_positions is None:
        shape = scale * f.embed_3d().to_frame("ned").target()
        shape[:, 2] += -altitude - shape[:, 2].max()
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


def dataclass_field_names(cls) -> list[str]:
    return [f.name for f in fields(cls)]
