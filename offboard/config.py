"""Per-drone field configuration: one YAML file per drone -> a frozen ``DroneConfig``.

The document is the frozen dataclass ``ConfigFile`` (its sections are the dataclasses below, the
only place the defaults and ranges are written); ``offboard.configfile.build`` checks types,
ranges and unknown keys, then semantic checks follow (the formation loads, the vehicle is in it,
its role agrees, the URL parses, the fence contains the climb, the gains are valid for the law ...).
Every error is one ``ConfigError`` line ``file:line: field: what``. The JSON Schema
``offboard/schemas/drone-config.schema.json`` is generated from the dataclasses (for editors;
``python -m offboard.config --write-schema``). The format is in docs/daemon.md.

Vectors are local NED. ``DroneConfig.formation`` is the formation converted to NED and 3D
(``to_frame("ned")``, ``embed_3d()``); ``DroneConfig.reference`` is in NED too.
"""

from __future__ import annotations

import copy
import json
import sys
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from .configfile import ConfigError, LocatedYaml, Rule, build, json_schema, spec
from .core.rotation import ENU_TO_NED
from .formation import Formation
from .formation_file import load_formation
from .reference import Reference
from .safety import Geofence, Limits

if TYPE_CHECKING:
    from .bearings.sources import BearingFeedSecurity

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
class SigningConfig:
    """MAVLink 2 signing of the link to the autopilot (docs/mavlink.md, Signing); off without a key."""

    key_file: str | None = spec(None, doc="32-byte key (64 hex digits or 32 raw bytes), mode 0600, owned by the "
                                          "daemon's user; relative to this config file; null: no signing. New key: "
                                          "python -m offboard.mavlink.signing --new-key FILE")
    link_id: int = spec(0, ge=0, le=255, doc="our MAVLink signing link id")
    timestamp_file: str | None = spec(None, doc="where the signing timestamp persists across restarts (relative "
                                                "to this config file; null: KEY_FILE.timestamp)")


@dataclass(frozen=True)
class VehicleConfig:
    id: int = spec(doc="formation agent id this drone flies")
    sysid: int = spec(ge=1, le=255, doc="autopilot MAV_SYS_ID")
    url: str = spec(doc="MAVLink connection, e.g. udpin://0.0.0.0:14540, udpout://HOST:PORT, serial:///dev/ttyS1:921600")
    companion_sysid: int | None = spec(None, ge=1, le=255, doc="our source system id (null: the autopilot's sysid, as a companion computer)")
    companion_compid: int = spec(191, ge=1, le=255, doc="our source component id (191 = MAV_COMP_ID_ONBOARD_COMPUTER)")
    backend: Literal["pymavlink", "mavsdk"] = spec(
        "pymavlink", doc="pymavlink: our own MAVLink stack (every feature); mavsdk: MAVSDK 4 in-process, velocity "
                         "setpoints only, no signing, companion ids chosen by MAVSDK (docs/daemon.md, MAVSDK backend)")
    receive: Literal["batched", "per_datagram"] = spec(
        "batched", doc="in flight, batched: telemetry is read before each tick and each bearing frame (fewer "
                       "wake-ups; every message keeps its kernel arrival stamp); per_datagram: the event loop wakes "
                       "for each datagram (pymavlink backend; MAVSDK reads its own)")

    @property
    def source_system(self) -> int:
        return self.sysid if self.companion_sysid is None else self.companion_sysid


@dataclass(frozen=True)
class ControlConfig:
    law: Literal["ndo_backstepping", "bearing_pd", "bearing_plain", "ndo_px4"] = "ndo_px4"
    rate_hz: float = spec(50.0, gt=0, le=1000)
    setpoint: Literal["velocity", "acceleration"] = "velocity"
    gains: dict = spec(factory=dict, doc="overrides of the law's gains (offboard/control/gains.py); defaults: "
                                         "the daemon's gains, docs/daemon.md")
    leader_kp: float = spec(1.0, ge=0, doc="leader position feedback gain on its reference, 1/s")
    leader_ki: float = spec(0.0, ge=0, le=2.0, doc="leaders in PX4's position hold, reference at rest: integral "
                                                    "gain on the horizontal position error, added to the velocity "
                                                    "feed-forward (at most 0.6 m/s), 1/s^2; 0 = PX4's hold alone "
                                                    "(the default; 0.3 measured on PX4, docs/px4-sitl.md)")
    leader_setpoint: Literal["position", "velocity"] = spec(
        "position", doc="leaders: position = PX4's own position hold on the reference p_ref(t) with v0 feed-forward "
                        "(within 2 m of it; farther, the velocity law below); velocity = v0 + leader_kp (p_ref - p) "
                        "(always with vehicle.backend mavsdk, which streams velocity only)")
    min_neighbours: int = spec(2, ge=1, doc="fewer valid neighbour bearings than this for timeouts.bearing_loss_s "
                                            "-> hold (one bearing, or parallel ones, does not fix a position)")
    trigger: Literal["tick", "frame"] = spec(
        "frame", doc="tick: act on bearings at the next fixed-rate tick; frame: tick at once on a fresh camera frame "
                    "(at most one tick per 1/rate_hz slot, and one per slot at the latest)")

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
    bearing_loss_s: float = spec(1.0, gt=0)
    link_loss_s: float = spec(3.0, gt=0)
    handshake_s: float = spec(60.0, gt=0)
    mode_confirm_s: float = spec(5.0, gt=0)


@dataclass(frozen=True)
class StartConfig:
    altitude: float = spec(5.0, gt=0, doc="climb to this height above the take-off point, m")
    time: float | None = spec(None, doc="mission start, UNIX seconds (overridden by --start-at); null: when this "
                                        "drone is ready")


@dataclass(frozen=True)
class BearingsConfig:
    source: Literal["udp", "sitl_camera"] = "udp"
    host: str = spec("127.0.0.1", doc="address the bearing feed binds (loopback: only this machine can send; "
                                      "docs/bearings.md, Security)")
    port: int = spec(15540, ge=1, le=65535)
    allowed_senders: tuple[str, ...] = spec((), doc="source addresses or networks allowed to send bearings "
                                                    "(empty: any that reaches host)")
    key_file: str | None = spec(None, doc="HMAC-SHA256 key of this drone's bearing feed (mode 0600, relative to "
                                          "this config file); null: frames are not authenticated")
    require_auth: bool = spec(False, doc="reject bearing frames without a valid HMAC (needs key_file)")
    replay_window_s: float = spec(2.0, gt=0, doc="authenticated frames: max |t - arrival| and seq must increase")
    sender_rate_hz: float = spec(300.0, gt=0, doc="flood budget of a sender that has delivered a valid frame, "
                                                  "datagrams/s")
    unproven_rate_hz: float = spec(600.0, gt=0, doc="flood budget shared by all other senders, datagrams/s")
    max_age_s: float = spec(0.5, gt=0)
    max_future_s: float = spec(0.2, ge=0)
    gcs_url: str = spec("udpin://0.0.0.0:14550", doc="sitl_camera only: where the vehicles' GCS telemetry arrives")
    share: bool = spec(False, doc="sitl_camera only: also send every other vehicle its bearings (PortPlan camera "
                                  "ports), so one daemon hosts the camera of the machine")


@dataclass(frozen=True)
class ReferenceConfig:
    """As written in the file (``frame`` may be ENU); ``DroneConfig.reference`` is the NED one."""

    profile: Literal["static", "constant", "sinusoid"] = "static"
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    amplitude: tuple[float, float, float] = (0.0, 0.0, 0.0)
    period_s: float = spec(20.0, gt=0)
    frame: Literal["ned", "enu"] | None = spec(None, doc="frame of velocity/amplitude (null: the formation file's frame)")
    start_position: tuple[float, float, float] | None = spec(
        None, doc="leaders: local NED point to fly to before the start (null: where the climb ends)")


@dataclass(frozen=True)
class LogConfig:
    dir: str = spec("logs", doc="relative to this config file")
    flush_s: float = spec(1.0, gt=0)
    rate_hz: float | None = spec(None, gt=0, doc="log rows per second (null: every control tick)")


# Ranges of the safety dataclasses (offboard/safety.py keeps them free of config concerns)
RULES = {
    Limits: {name: Rule(gt=0) for name in ("max_speed", "max_accel", "max_vertical_speed", "max_vertical_accel")},
    Geofence: {"margin": Rule(ge=0), "return_speed": Rule(gt=0), "brake_gain": Rule(ge=0)},
}


@dataclass(frozen=True)
class ConfigFile:
    """The document as written: every default of a drone config is here (the schema is derived)."""

    vehicle: VehicleConfig
    formation: str = spec(doc="formation file, relative to this config file")
    role: Literal["leader", "follower"] | None = spec(None, doc="optional; must agree with the formation's leaders")
    control: ControlConfig = spec(factory=ControlConfig)
    limits: Limits = spec(factory=Limits)
    geofence: Geofence = spec(factory=Geofence)
    timeouts: TimeoutsConfig = spec(factory=TimeoutsConfig)
    start: StartConfig = spec(factory=StartConfig)
    bearings: BearingsConfig = spec(factory=BearingsConfig)
    reference: ReferenceConfig = spec(factory=ReferenceConfig)
    on_stop: Literal["hold", "land"] = "hold"
    log: LogConfig = spec(factory=LogConfig)
    signing: SigningConfig = spec(factory=SigningConfig)


# YAML section -> dataclass (the schema test checks these agree field by field)
SECTIONS = {"vehicle": VehicleConfig, "control": ControlConfig, "limits": Limits, "geofence": Geofence,
            "timeouts": TimeoutsConfig, "start": StartConfig, "bearings": BearingsConfig,
            "reference": ReferenceConfig, "log": LogConfig, "signing": SigningConfig}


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
    signing: SigningConfig = field(default_factory=SigningConfig)  # paths absolute
    bearing_security: BearingFeedSecurity | None = None  # the udp feed's (key path absolute; set by the loader)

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


def schema() -> dict:
    """The JSON Schema of a drone config, derived from ``ConfigFile`` (editors can use it)."""
    out = {"$schema": "https://json-schema.org/draft/2020-12/schema",
           "$id": "https://example.invalid/bearing-offboard/drone-config.schema.json",
           "title": "offboard per-drone daemon configuration",
           "description": "One file per drone, read by `offboard run CONFIG` and `offboard check CONFIG`. Vectors "
                          "are local NED unless stated. See docs/daemon.md. Generated from offboard/config.py "
                          "(python -m offboard.config --write-schema); do not edit."}
    out.update(json_schema(ConfigFile, RULES))
    return out


def _check_gains(doc: LocatedYaml, law: str, gains: dict) -> None:
    from .control import LAWS
    from .control.gains import gains_from_dict

    gains_cls = LAWS[law][1]
    base = dict(DAEMON_GAINS[law])
    for key, val in gains.items():
        try:
            gains_from_dict(gains_cls, {**base, key: val}, law)
        except (ValueError, TypeError) as exc:
            raise doc.error(f"control.gains.{key}", str(exc)) from None


def _check_url(doc: LocatedYaml, fld: str, url: str) -> None:
    from .mavlink.url import parse_url

    try:
        parse_url(url)
    except ValueError as exc:
        raise doc.error(fld, str(exc)) from None


def _bearing_security(doc: LocatedYaml, b: BearingsConfig, base_dir: Path):
    """The bearing feed's network settings, checked here so a bad address or key file is a config error."""
    from .bearings.sources import BearingFeedSecurity, KeyFileError

    key = b.key_file
    if key is not None and not Path(key).is_absolute():
        key = str(base_dir / key)
    try:
        sec = BearingFeedSecurity(**{**{k: getattr(b, k) for k in BearingFeedSecurity.KEYS}, "key_file": key})
        sec.load_key()
    except KeyFileError as exc:
        raise doc.error("bearings.key_file", str(exc)) from None
    except ValueError as exc:
        field_name, _, why = str(exc).partition(": ")
        field_name = field_name if field_name.startswith("bearings.") else "bearings"
        raise doc.error(field_name, why or str(exc)) from None
    return sec


def _check_signing(doc: LocatedYaml, sc: SigningConfig, vehicle: VehicleConfig, base_dir: Path) -> SigningConfig:
    """The signing section with its paths made absolute; the key file is loaded now (mode, owner, size)."""
    from .signing import KeyFileError, load_key

    if sc.key_file is None:
        return sc
    if vehicle.backend == "mavsdk":
        raise doc.error("signing.key_file", "the mavsdk backend (MAVSDK 4.x) has no MAVLink signing API; "
                                                    "use vehicle.backend pymavlink or remove the key")
    key_file = str(base_dir / sc.key_file)
    try:
        load_key(key_file)
    except KeyFileError as exc:
        raise doc.error("signing.key_file", str(exc)) from None
    ts = None if sc.timestamp_file is None else str(base_dir / sc.timestamp_file)
    return replace(sc, key_file=key_file, timestamp_file=ts)


def build_config(doc: LocatedYaml, base_dir: Path) -> DroneConfig:
    """Validate a document (fields, then semantics) and build the DroneConfig."""
    doc.mapping("vehicle, formation, ...")
    cf: ConfigFile = build(ConfigFile, doc.data, doc, "", RULES)
    vehicle, control, limits, geofence = cf.vehicle, cf.control, cf.limits, cf.geofence
    _check_url(doc, "vehicle.url", vehicle.url)
    signing = _check_signing(doc, cf.signing, vehicle, base_dir)

    fpath = Path(cf.formation)
    if not fpath.is_absolute():
        fpath = base_dir / fpath
    try:
        f_file = load_formation(fpath)
    except ConfigError as exc:
        raise doc.error("formation", f"cannot use {cf.formation}: {exc}") from None
    formation = f_file.embed_3d().to_frame("ned")
    if vehicle.id not in formation.ids:
        raise doc.error("vehicle.id", f"agent {vehicle.id} is not in formation {formation.name} "
                                      f"(agents: {list(formation.ids)})")
    role = "leader" if formation.is_leader(vehicle.id) else "follower"
    if cf.role is not None and cf.role != role:
        raise doc.error("role", f"{cf.role} contradicts formation {formation.name}, where agent "
                                f"{vehicle.id} is a {role} (leaders: {list(formation.leaders)})")

    _check_gains(doc, control.law, control.gains)
    if vehicle.backend == "mavsdk" and control.setpoint != "velocity":
        # MAVSDK's acceleration setpoint has no yaw/yaw rate and the backend streams velocity only
        raise doc.error("control.setpoint", f"{control.setpoint} needs vehicle.backend pymavlink; the mavsdk "
                                            f"backend sends velocity setpoints only")
    n_nb = len(formation.neighbours(vehicle.id))
    if role == "follower" and control.min_neighbours > n_nb:
        raise doc.error("control.min_neighbours", f"{control.min_neighbours} exceeds agent {vehicle.id}'s "
                                                  f"{n_nb} neighbours in formation {formation.name}")
    lo, hi = geofence.lo(), geofence.hi()
    bad = np.flatnonzero(~(lo < hi))
    if bad.size:
        raise doc.error("geofence.max", f"must exceed geofence.min on every axis; axis {'NED'[bad[0]]}: "
                                        f"min {lo[bad[0]]:g} >= max {hi[bad[0]]:g}")
    if np.any(hi - lo <= 2 * geofence.margin):
        raise doc.error("geofence.margin", f"{geofence.margin:g} m leaves no room inside the box")
    if not (lo[2] < -cf.start.altitude < hi[2]):
        raise doc.error("start.altitude", f"climb to {cf.start.altitude:g} m (z = {-cf.start.altitude:g} NED) is "
                                          f"outside the geofence z range [{lo[2]:g}, {hi[2]:g}]")
    if cf.bearings.source == "sitl_camera":
        _check_url(doc, "bearings.gcs_url", cf.bearings.gcs_url)
    security = _bearing_security(doc, cf.bearings, base_dir) if cf.bearings.source == "udp" else None
    ref_cfg = cf.reference
    frame = ref_cfg.frame or f_file.frame
    ref = Reference(ref_cfg.profile, ref_cfg.velocity, ref_cfg.amplitude, ref_cfg.period_s)
    if frame == "enu":
        ref = ref.transformed(ENU_TO_NED)
    if ref.max_speed() > limits.max_speed:
        raise doc.error("reference", f"reference speed up to {ref.max_speed():.3g} m/s exceeds limits.max_speed "
                                     f"{limits.max_speed:g} m/s")
    if ref_cfg.start_position is not None and not geofence.contains(ref_cfg.start_position):
        raise doc.error("reference.start_position", f"{list(ref_cfg.start_position)} is outside the geofence")
    if cf.log.rate_hz is not None and cf.log.rate_hz > control.rate_hz:
        raise doc.error("log.rate_hz", f"{cf.log.rate_hz:g} exceeds control.rate_hz {control.rate_hz:g}")
    return DroneConfig(vehicle, formation, role, control, limits, geofence, cf.timeouts, cf.start, cf.bearings,
                       ref_cfg, ref, cf.on_stop, cf.log, doc.path, str(fpath), copy.deepcopy(doc.data),
                       signing=signing, bearing_security=security)


def load_config(path: str | Path) -> DroneConfig:
    """Read, validate and build a drone config; raises ConfigError ``file:line: field: what``."""
    return build_config(LocatedYaml(path), Path(path).resolve().parent)


def config_from_dict(data: dict, base_dir: str | Path = ".", source: str = "<memory>") -> DroneConfig:
    """The same validation for a document built in memory (relative paths against ``base_dir``)."""
    return build_config(LocatedYaml.from_data(copy.deepcopy(data), source), Path(base_dir))


def dataclass_field_names(cls) -> list[str]:
    return [f.name for f in fields(cls)]


def main(argv: list[str] | None = None) -> int:
    """``python -m offboard.config --write-schema``: regenerate the JSON Schema from the dataclasses."""
    argv = sys.argv[1:] if argv is None else argv
    text = json.dumps(schema(), indent=2) + "\n"
    if argv == ["--write-schema"]:
        SCHEMA_PATH.write_text(text)
        print(f"wrote {SCHEMA_PATH}")
    else:
        print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
