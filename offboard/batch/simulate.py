"""``simulate``: the numpy simulator's inputs and result (offboard.offline.simulator), run by the compiled
kernel (kernels.py). Same call, same ``SimResult``; equal to the numpy path to 1e-9 (tests/test_batch.py).

Supported: laws ``ndo_backstepping`` (NDOBacksteppingController, every gain and protection) and
``bearing_pd`` (BearingOnlyPD), optionally wrapped in ``NoisyBearings``; plants ``DoubleIntegrator``
and ``PaperPlant`` (f: none / paper / parameter perturbation; b: identity / cos + u) with no, step,
sinusoid or ``RandomDisturbance`` disturbances; ``LeaderVelocity`` leaders; fixed-step RK4;
``groups``. Anything else raises ValueError naming it (use offboard.offline.simulator there).
"""

from __future__ import annotations

import time

import numpy as np

from ..control import BearingOnlyPD, NDOBacksteppingController
from ..core.motion import LeaderVelocity
from ..core.plants import (DoubleIntegrator, PaperF, PaperPlant, ParameterPerturbationF, SinusoidDisturbance,
                           StepDisturbance, cos_plus_identity, identity, no_disturbance)
from ..formation import Formation, bearing_error, bearings
from ..offline.simulator import SimResult, _group_layout, run_layout
from . import kernels as K
from .inputs import NoisyBearings, RandomDisturbance


def _limit(x) -> float:
    return -1.0 if x is None else float(x)


def _law(controller, Tc: float):
    """(law id, gains vector, SOS (nsec, 6)) of a controller object."""
    gn = controller.gains
    gains = np.zeros(K.N_GAINS + 1)
    gains[K.N_GAINS] = Tc
    if isinstance(controller, NDOBacksteppingController):
        gains[[K.K1, K.K2, K.KCROSS, K.ADTAU]] = gn.k1, gn.k2, gn.k_cross, gn.alphadot_tau
        gains[[K.VMAX, K.AMAX, K.ARGLIM]] = _limit(gn.max_speed), _limit(gn.max_accel), _limit(gn.observer_arg_limit)
        gains[[K.HMAX, K.R, K.M1, K.M2, K.M3, K.M4]] = gn.observer_max_substep, gn.r, gn.m1, gn.m2, gn.m3, gn.m4
        gains[K.FILTERED] = gn.observer_input == "filtered"
        gains[K.PREDICTED] = gn.observer_hold == "predicted"
        gains[K.PROTECTED] = gn.protected
        return K.LAW_NDO, gains, np.ascontiguousarray(controller.filter.design(Tc), float)
    if isinstance(controller, BearingOnlyPD):
        gains[[K.KP, K.KD, K.GDTAU]] = gn.kp, gn.kd, gn.gdot_tau
        gains[K.AMAX] = _limit(gn.max_accel)
        return K.LAW_PD, gains, np.zeros((0, 6))
    raise ValueError(f"offboard.batch.simulate: law {type(controller).__name__} is not compiled "
                     "(ndo_backstepping and bearing_pd are); use offboard.offline.simulator.simulate")


def _plant(plant, B: int, nf: int, d: int):
    """(b_cos, f_kind, fpar (4,), t0, bias (B, nf, d), amp, omega, phase (B, nf, d, K))."""
    fpar = np.array([2.0, 0.0, 0.0, 2.0])
    if isinstance(plant, DoubleIntegrator):
        b_cos, f_kind = False, K.F_NONE
    elif isinstance(plant, PaperPlant):
        if plant.b is cos_plus_identity:
            b_cos = True
        elif plant.b is identity:
            b_cos = False
        else:
            raise ValueError(f"offboard.batch.simulate: plant.b {plant.b!r} is not compiled (cos_plus_identity, identity)")
        if plant.f is None:
            f_kind = K.F_NONE
        elif isinstance(plant.f, PaperF):
            f_kind, fpar[:] = K.F_PAPER, (plant.f.position_gain, 0.0, 0.0, plant.f.velocity_gain)
        elif isinstance(plant.f, ParameterPerturbationF):
            f_kind, fpar[:] = K.F_PERTURB, (plant.f.switch_time, plant.f.before, plant.f.after, 2.0)
        else:
            raise ValueError(f"offboard.batch.simulate: plant.f {plant.f!r} is not compiled")
    else:
        raise ValueError(f"offboard.batch.simulate: plant {type(plant).__name__} is not compiled "
                         "(DoubleIntegrator, PaperPlant)")
    dist = plant.disturbance
    zeros4 = np.zeros((B, nf, d, 0))
    if dist is None or dist is no_disturbance:
        return b_cos, f_kind, fpar, np.inf, np.zeros((B, nf, d)), zeros4, zeros4, zeros4
    if isinstance(dist, StepDisturbance):
        bias = np.broadcast_to(np.asarray(dist.value, float), (B, nf, d)).copy()
        return b_cos, f_kind, fpar, dist.t0, bias, zeros4, zeros4, zeros4
    if isinstance(dist, SinusoidDisturbance):
        full = lambda x: np.full((B, nf, d, 1), float(x))  # noqa: E731
        return b_cos, f_kind, fpar, dist.t0, np.zeros((B, nf, d)), full(dist.amplitude), full(dist.omega), full(0.0)
    if isinstance(dist, RandomDisturbance):
        if dist.bias.shape != (B, nf, d):
            raise ValueError(f"RandomDisturbance: shape {dist.bias.shape} does not match (runs, followers, d) = "
                             f"{(B, nf, d)}")
        return b_cos, f_kind, fpar, float(dist.t0), dist.bias, dist.amplitude, dist.omega, dist.phase
    raise ValueError(f"offboard.batch.simulate: disturbance {dist!r} is not compiled "
                     "(StepDisturbance, SinusoidDisturbance, RandomDisturbance)")


def simulate(formation: Formation, plant, controller, edges, leader_velocity: LeaderVelocity,
             positions0: np.ndarray, follower_velocities0: np.ndarray | None = None, *,
             dt: float, duration: float, control_period: float | None = None,
             log_interval: float = 0.01, integrator: str = "rk4", progress=None, groups=None,
             alphadot: str = "differentiated", parallel: bool | None = None, chunk_steps: int = 2000,
             **ivp_options) -> SimResult:
    """offboard.offline.simulator.simulate, compiled. Extra: ``parallel`` (None: threads over runs when
    B > 1), ``chunk_steps`` control steps per kernel call (``progress(done, total)`` between calls).
    ``controller`` gives the law and gains only: the kernel starts from the state ``reset(v)`` gives."""
    if integrator != "rk4" or ivp_options:
        raise ValueError("offboard.batch.simulate: only integrator='rk4' is compiled; use offboard.offline.simulator")
    if alphadot != "differentiated":
        raise ValueError("offboard.batch.simulate: only alphadot='differentiated' (bearing-only) is compiled")
    noise_kind, noise_tab, noise_key, noise_sigma = K.NOISE_NONE, np.zeros((1, 1, 1, 1)), np.uint64(0), 0.0
    if isinstance(controller, NoisyBearings):
        nz = controller.noise
        controller = controller.controller
        if nz.table is not None:
            noise_kind, noise_tab = K.NOISE_TABLE, nz.table
        elif nz.sigma > 0:
            noise_kind, noise_key, noise_sigma = K.NOISE_HASH, nz.key, float(nz.sigma)
    if not isinstance(leader_velocity, LeaderVelocity):
        raise ValueError(f"offboard.batch.simulate: leader_velocity must be a LeaderVelocity, got {leader_velocity!r}")
    Tc, n_ctrl, n_sub, log_every, p_all0, fidx, lidx = run_layout(positions0, edges, duration, dt, control_period,
                                                                  log_interval)
    B, n, d = p_all0.shape
    nf, M = fidx.size, edges.m
    pf = np.ascontiguousarray(p_all0[:, fidx])
    vf = np.zeros_like(pf) if follower_velocities0 is None else np.ascontiguousarray(
        np.broadcast_to(np.asarray(follower_velocities0, float), pf.shape))
    pl0 = np.ascontiguousarray(p_all0[:, lidx])
    if noise_kind == K.NOISE_TABLE and (noise_tab.shape[0] < n_ctrl or noise_tab.shape[1:] != (B, M, d)):
        raise ValueError(f"BearingNoise.table: shape {noise_tab.shape}, need ({n_ctrl}, {B}, {M}, {d})")

    _group_layout(groups, n, fidx)  # only for the numpy path's checks and error messages
    raw = np.zeros(n, int) if groups is None else np.asarray(groups, int)
    names = np.unique(raw)
    labels = np.searchsorted(names, raw).astype(np.int64)
    G = names.size
    flabels = labels[fidx]

    law, gains, sos = _law(controller, Tc)
    b_cos, f_kind, fpar, d_t0, d_bias, d_amp, d_omg, d_phs = _plant(plant, B, nf, d)
    lv = np.stack([np.asarray(leader_velocity.constant, float), leader_velocity._amp()])
    if lv.shape != (2, d):
        raise ValueError(f"leader_velocity: dimension {lv.shape[1]} != formation dimension {d}")

    q = nf if law == K.LAW_NDO else M
    u = np.zeros((B, nf, d))
    vh, E = vf.copy(), np.zeros((B, nf, d))
    zi = np.zeros((B, sos.shape[0], 2, nf, d))
    dx, dy = np.zeros((B, q, d)), np.zeros((B, q, d))
    dinit, has_last = np.zeros(B, np.bool_), np.zeros(B, np.bool_)
    last = np.zeros((B, M), np.bool_)
    order = np.tile(np.arange(n, dtype=np.int64), (B, 1))
    peak = np.zeros((B, G))
    mind = np.full((B, G), np.inf)
    rows = n_ctrl // log_every + 1 + (n_ctrl % log_every != 0)
    P = np.zeros((rows, B, n, d))
    V = np.zeros((rows, B, n, d))
    U = np.zeros((rows, B, nf, d))

    kernel = K.advance_parallel if (B > 1 if parallel is None else parallel) else K.advance_serial
    obs = np.asarray(edges.observer, np.int64)
    ei = fidx[obs]
    nb = np.asarray(edges.neighbour, np.int64)
    gs = np.ascontiguousarray(edges.g_star, float)
    start = time.perf_counter()
    step = max(1, int(chunk_steps)) if progress is not None else n_ctrl + 1
    for k0 in range(0, n_ctrl + 1, step):
        k1 = min(n_ctrl + 1, k0 + step)
        kernel(k0, k1, n_ctrl, n_sub, float(Tc), float(dt), log_every,
               lidx, fidx, obs, ei, nb, gs, labels, flabels, G,
               pl0, lv, float(leader_velocity.omega),
               b_cos, f_kind, fpar, float(d_t0), d_bias, d_amp, d_omg, d_phs,
               noise_kind, noise_tab, noise_key, noise_sigma,
               law, gains, sos,
               pf, vf, u, vh, E, zi, dx, dy, dinit, last, has_last, order,
               peak, mind, P, V, U)
        if progress is not None:
            progress(min(k1, n_ctrl), n_ctrl)
    wall = time.perf_counter() - start
    T = np.array([k * Tc for k in range(0, n_ctrl + 1, log_every)] + ([n_ctrl * Tc] if n_ctrl % log_every else []))
    V0 = np.array([leader_velocity.v0(t) for t in T]).reshape(T.size, d)
    with np.errstate(all="ignore"):
        g, _ = bearings(P, formation.edges)
        err = bearing_error(g, formation.bearings)
    if groups is None:
        peak, mind = peak[:, 0], mind[:, 0]
    return SimResult(T, P, V, U, V0, err, fidx, lidx, peak, mind, dt, Tc, wall, "rk4")
