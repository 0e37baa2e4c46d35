"""The simulated world as a frozen config: where vehicles spawn, their homes (lat/lon/alt),
estimate/delay/camera parameters, wind, per-vehicle plants and PX4 parameters at start; and the
numeric parts built from it (fleet, delay line, camera). ``WorldConfig.default(formation)`` or a
world file (sim_bridge/world_loader.py; format and examples there and in configs/worlds/).

Frames: one world NED frame whose origin is (``origin_lat_deg``, ``origin_lon_deg``,
``origin_alt_m``) on the ground; the ground is z = 0. Vehicle k's home (its LOCAL_NED origin) is
the ground point under its spawn position, ``home_ned[k]``; LOCAL_NED_k = world NED - home_ned[k].
Geodetic conversion is flat-earth (equirectangular about the origin; offboard/core/geodesy.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from offboard.core.layout import min_spacing, shape_ned, spawn_layout
from offboard.formation import Formation
from offboard.core.geodesy import GeoReference
from sim_bridge.camera import CameraParams
from sim_bridge.estimator import DelayParams, EstimateParams
from sim_bridge.position_control import VehicleLimits

PX4_HOME = (47.397742, 8.545594, 488.0)  # PX4 SITL default PX4_HOME_LAT / LON / ALT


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
        if ground.sum() > 1 and min_spacing(xy[ground]) < 0.5:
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
        spawn = spawn_layout(shape_ned(formation), bool(airborne), altitude_m, spacing_m)
        return cls(ids=tuple(formation.ids), spawn=_tuple3(spawn), airborne=(bool(airborne),) * n,
                   source=formation.source, **overrides)
