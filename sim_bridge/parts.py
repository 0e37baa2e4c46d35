"""The numeric parts of a simulation built from a WorldConfig: the Fleet with its EstimateModel,
the setpoint DelayLine, the Camera, per-vehicle homes, and the camera's clock epoch. No I/O."""

from __future__ import annotations

import dataclasses

import numpy as np

from offboard.core import clock
from sim_bridge.estimator import DelayParams, EstimateParams


class Parts:
    """The numeric parts built from a WorldConfig: Fleet (with the EstimateModel attached),
    DelayLine, Camera, and per-vehicle homes (physics NED and lat/lon/alt)."""

    def __init__(self, world, formation, n: int, *, estimate_error: bool, delay: bool, camera: bool, seed: int):
        if world.n != n:
            raise ValueError(f"{world.source}: world has {world.n} vehicles, formation {n}")
        if not estimate_error:
            world = dataclasses.replace(world, estimate=EstimateParams.off())
        if not delay:
            world = dataclasses.replace(world, delay=DelayParams.off())
        self.world = world
        rng = world.rng() if world.seed is not None else np.random.default_rng(seed)
        self.fleet, self.estimator = world.make_fleet(np.random.default_rng(rng.integers(2**63)))
        self.delay = world.make_delay_line()
        self.airborne = world.airborne_mask
        self.home_ned = world.home_ned
        self.home_lla = np.column_stack(world.home_geodetic())
        self.epoch0 = clock.now()  # sim time 0 on the step-free clock; frames are stamped on the system's
        self.camera = None
        if camera and world.camera.enabled:
            self.camera = world.make_camera(formation, np.random.default_rng(rng.integers(2**63)))

    def set_limits(self, **fields) -> None:
        self.fleet.limits = dataclasses.replace(self.fleet.limits, **fields)
        self.fleet._set_gains()

    def camera_due(self, t: float, t_wall: float) -> list[tuple[int, bytes]]:
        cam = self.camera
        if cam is None:
            return []
        if cam._next_t is None or t_wall >= cam._next_t - 1e-9:  # rate-gated inside; skip the attitude otherwise
            q, _ = self.fleet.attitude()
            cam.capture(t_wall, self.fleet.pos, q, clock.system_step())
        return cam.due(t_wall)
