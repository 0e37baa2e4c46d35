"""The daemon's controllers compiled: one agent set, no batch axes, the numpy classes' interface
(``step``, ``reset``, ``rate_problems`` and the attributes the daemon reads) and their outputs to
1e-9 (tests/test_control_fast.py), at a small fraction of their per-tick cost
(benchmarks/control_step.py). The numpy classes stay the reference and the offline path.

``make_fast_controller(law, edges, gains)`` is ``make_controller``'s twin; construction compiles the
law's kernel (or loads it from numba's cache) and runs one dummy step, so a flying daemon never
compiles. The daemon builds it through ``offboard.daemon.compile_cache`` (one compile among daemons
started together; ``warm()`` for a parent before it spawns daemons).
"""

from __future__ import annotations


import numpy as np

from ..batch import kernels as K
from . import fast_kernels as FK
from .backstepping import NDOBacksteppingController, _Base
from .edges import EdgeSet
from .filters import ButterworthFilter
from .gains import BacksteppingGains, PDGains, PlainGains, PX4LawGains, gains_from_dict
from .pd import BearingOnlyPD
from .plain import BearingPlain
from .px4_law import PX4NDOController


def _limit(x) -> float:
    return -1.0 if x is None else float(x)


def _observer_gains(gn, hold: str, protected: bool) -> np.ndarray:
    """The sinh observer's parameters in offboard.batch.kernels' layout (dt goes in at each step)."""
    og = np.zeros(K.N_GAINS + 1)
    og[[K.R, K.M1, K.M2, K.M3, K.M4]] = gn.r, gn.m1, gn.m2, gn.m3, gn.m4
    og[K.ARGLIM], og[K.HMAX] = _limit(gn.observer_arg_limit), gn.observer_max_substep
    og[K.PREDICTED], og[K.PROTECTED] = hold == "predicted", protected
    return og


class _Fast(_Base):
    """Input normalisation shared by the compiled laws: every array reaches a kernel as a writeable
    C-contiguous float64 / bool array of a fixed shape, so one compiled signature serves all calls."""

    reference: type = object

    def __init__(self, edges: EdgeSet, gains, batch_shape: tuple = ()):
        if tuple(batch_shape):
            raise ValueError(f"{type(self).__name__}: no batch axes (got batch_shape {tuple(batch_shape)}); "
                             f"use {self.reference.__name__}")
        super().__init__(edges, gains, ())
        self._obs = np.array(edges.observer, np.int64)
        self._gs = np.array(edges.g_star, float)
        self._eshape = (edges.m, edges.dim)
        self._no_valid = np.ones(edges.m, bool)
        self._rows = np.zeros(self.shape)

    def _bearing_inputs(self, dt, g, valid):
        if not dt > 0:
            raise ValueError(f"dt: must be > 0, got {dt!r}")
        if not (type(g) is np.ndarray and g.shape == self._eshape and g.dtype == np.float64
                and g.flags.c_contiguous and g.flags.writeable):
            g = np.array(np.broadcast_to(np.asarray(g, float), self._eshape))
        if valid is None:
            return float(dt), g, self._no_valid, False
        if not (type(valid) is np.ndarray and valid.shape == self._no_valid.shape and valid.dtype == np.bool_
                and valid.flags.c_contiguous and valid.flags.writeable):
            valid = np.array(np.broadcast_to(np.asarray(valid, bool), self._no_valid.shape))
        return float(dt), g, valid, True

    def _rows_of(self, x, name: str) -> np.ndarray:
        """x as a (na, d) float64 array the kernel may read (the numpy classes' broadcast and errors)."""
        if (type(x) is np.ndarray and x.shape == self.shape and x.dtype == np.float64
                and x.flags.c_contiguous and x.flags.writeable):
            return x
        return np.array(self._agent_array(x, name))


class FastPX4NDO(_Fast):
    """PX4NDOController compiled. After ``step``: ``velocity_command``, ``u``, ``v_des``, ``vdes_dot``,
    ``E_hat``, ``d_hat``, ``w_hat`` (na, d); ``g_dot`` (M, d); ``n_valid``, ``saturated`` (na,)."""

    reference = PX4NDOController

    def __init__(self, edges: EdgeSet, gains: PX4LawGains = PX4LawGains(), batch_shape: tuple = ()):
        super().__init__(edges, gains, batch_shape)
        gn = gains
        p = np.zeros(FK.N_P)
        p[[FK.P_K1, FK.P_KI, FK.P_IBELOW, FK.P_DMAX, FK.P_K2, FK.P_TAU]] = (gn.k1, gn.ki, gn.integrate_below,
                                                                          gn.d_max, gn.k2, gn.tau_loop)
        p[[FK.P_VDTAU, FK.P_KW, FK.P_RTAU, FK.P_AHEAD]] = gn.vdes_tau, gn.kw, gn.rate_tau, gn.predict_ahead_s
        p[[FK.P_USEOBS, FK.P_VMAX, FK.P_AMAX]] = gn.use_observer, _limit(gn.max_speed), _limit(gn.max_accel)
        p[FK.P_VELMODE] = gn.mode == "velocity"
        self._gn = p
        self._og = _observer_gains(gn, "zoh", False)
        self._inv_range = 1.0 / (np.array(edges.range_star, float) if edges.range_star is not None
                                 else np.ones(edges.m))
        self._observe = np.array(edges.to_leader if edges.to_leader is not None else np.ones(edges.m, bool))
        self._no_age = np.zeros(edges.m)
        self._es = np.zeros((3,) + self._eshape)
        self._ag = np.zeros((8,) + self.shape)
        self._lv = np.zeros(edges.m, bool)
        self._fl = np.zeros(FK.N_FLAGS, np.int64)
        self.reset()

    rate_problems = PX4NDOController.rate_problems

    def reset(self, v: np.ndarray | None = None) -> None:
        """Observer from v (or the first measured v), d_hat kept: the drift outlives a hold."""
        self._ag[FK.PA_VHAT] = 0.0 if v is None else self._agent_array(v, "v")
        self._ag[FK.PA_E] = 0.0
        self._ag[FK.PA_WHAT] = 0.0
        self._es[FK.PE_GDOT] = 0.0
        self._fl[:] = 0
        self._fl[FK.F_OBS] = v is not None
        self._out = np.zeros((5,) + self.shape)
        self._iout = np.zeros((2, self.edges.na), np.int64)

    def step(self, dt: float, g, valid, v, v0, v0_dot=None, age=None) -> np.ndarray:
        """PX4NDOController.step: bearings and the reported velocity at t -> u; ``velocity_command``
        is the velocity-mode setpoint; ``age`` (M,) s predicts each bearing to now."""
        dt, g, valid, has_valid = self._bearing_inputs(dt, g, valid)
        if age is None:
            age, has_age = self._no_age, False
        else:
            if not (type(age) is np.ndarray and age.shape == self._no_age.shape and age.dtype == np.float64
                    and age.flags.c_contiguous and age.flags.writeable):
                age = np.array(np.broadcast_to(np.asarray(age, float), self._no_age.shape))
            has_age = True
        out = np.empty((5,) + self.shape)
        iout = np.empty((2, self.edges.na), np.int64)
        FK.px4_step(dt, g, valid, has_valid, self._rows_of(v, "v"), self._rows_of(v0, "v0"), age, has_age,
                    self._obs, self._gs, self._inv_range, self._observe, self._gn, self._og,
                    self._es, self._ag, self._lv, self._fl, out, iout)
        self._out, self._iout = out, iout
        return out[FK.PO_U]

    u = property(lambda self: self._out[FK.PO_U])
    velocity_command = property(lambda self: self._out[FK.PO_VC])
    v_des = property(lambda self: self._out[FK.PO_VDES])
    vdes_dot = property(lambda self: self._out[FK.PO_VDDOT])
    E_hat = property(lambda self: self._out[FK.PO_EHAT])
    d_hat = property(lambda self: self._ag[FK.PA_DHAT].copy())
    w_hat = property(lambda self: self._ag[FK.PA_WHAT].copy())
    g_dot = property(lambda self: self._es[FK.PE_GDOT].copy())
    n_valid = property(lambda self: self._iout[0].copy())
    saturated = property(lambda self: self._iout[1] != 0)


class FastNDOBackstepping(_Fast):
    """NDOBacksteppingController compiled. After ``step``: ``alpha``, ``alphadot``, ``s``, ``u_law``,
    ``u``, ``u_filtered``, ``velocity_command``, ``E_hat``, ``v_hat`` (na, d); ``n_valid``,
    ``saturated``, ``alpha_saturated`` (na,)."""

    reference = NDOBacksteppingController

    def __init__(self, edges: EdgeSet, gains: BacksteppingGains = BacksteppingGains(), batch_shape: tuple = ()):
        super().__init__(edges, gains, batch_shape)
        gn = gains
        p = np.zeros(FK.N_B)
        p[[FK.B_K1, FK.B_K2, FK.B_KC, FK.B_ADTAU]] = gn.k1, gn.k2, gn.k_cross, gn.alphadot_tau
        p[[FK.B_VMAX, FK.B_AMAX, FK.B_FILTERED]] = (_limit(gn.max_speed), _limit(gn.max_accel),
                                                   gn.observer_input == "filtered")
        self._gn = p
        self._og = _observer_gains(gn, gn.observer_hold, gn.protected)
        self.filter = ButterworthFilter(gn.filter_order, gn.filter_cutoff_hz, self.shape)  # its cut-off clamp
        nsec = (gn.filter_order + 1) // 2
        self._sos, self._zr = np.zeros((nsec, 6)), np.zeros((nsec, 2))
        self._zi = np.zeros((nsec, 2, self.edges.na * self.edges.dim))
        self._ag = np.zeros((4,) + self.shape)
        self._lv = np.zeros(edges.m, bool)
        self._fl = np.zeros(FK.N_FLAGS, np.int64)
        self._no_exact = np.zeros(self.shape)
        self.reset()

    rate_problems = NDOBacksteppingController.rate_problems

    def reset(self, v: np.ndarray | None = None) -> None:
        """Initial state: vhat := v (or the first measured v), Ehat := 0, filters at rest."""
        self._ag[FK.BA_VHAT] = 0.0 if v is None else self._agent_array(v, "v")
        self._ag[FK.BA_E] = 0.0
        self._fl[:] = 0
        self._fl[FK.F_OBS] = v is not None
        self._fy = np.zeros(self.shape).reshape(-1)
        self.filter.reset(0.0)  # its sample interval
        self._out = np.zeros((9,) + self.shape)
        self._out[FK.BO_EHAT], self._out[FK.BO_VHAT] = self._ag[FK.BA_E], self._ag[FK.BA_VHAT]
        self._iout = np.zeros((3, self.edges.na), np.int64)

    def virtual_velocity(self, g, valid=None) -> np.ndarray:
        return NDOBacksteppingController.virtual_velocity(self, g, valid)

    def step(self, dt: float, g, valid, v, v0, v0_dot, alphadot_exact=None, age=None) -> np.ndarray:
        """NDOBacksteppingController.step; ``age`` is accepted and unused."""
        dt, g, valid, has_valid = self._bearing_inputs(dt, g, valid)
        v, v0, v0_dot = self._rows_of(v, "v"), self._rows_of(v0, "v0"), self._rows_of(v0_dot, "v0_dot")
        exact = self._no_exact if alphadot_exact is None else self._rows_of(alphadot_exact, "alphadot_exact")
        design_dt, restart = self.filter.design_interval(dt)  # ButterworthFilter.step's design and restart
        filt = np.array([self.filter.order, self.filter.effective_cutoff_hz(design_dt), design_dt])
        out = np.empty((9,) + self.shape)
        iout = np.empty((3, self.edges.na), np.int64)
        FK.backstepping_step(dt, g, valid, has_valid, v, v0, v0_dot, exact, alphadot_exact is not None,
                             self._obs, self._gs, self._gn, self._og, filt, self._sos, self._zi, restart, self._zr,
                             self._fy,
                             self._ag, self._lv, self._fl, out, iout)
        self._out, self._iout = out, iout
        return out[FK.BO_U]

    alpha = property(lambda self: self._out[FK.BO_ALPHA])
    alphadot = property(lambda self: self._out[FK.BO_ALPHADOT])
    s = property(lambda self: self._out[FK.BO_S])
    u_law = property(lambda self: self._out[FK.BO_ULAW])
    u = property(lambda self: self._out[FK.BO_U])
    u_filtered = property(lambda self: self._out[FK.BO_UF])
    velocity_command = property(lambda self: self._out[FK.BO_VC])
    E_hat = property(lambda self: self._out[FK.BO_EHAT])
    v_hat = property(lambda self: self._out[FK.BO_VHAT])
    n_valid = property(lambda self: self._iout[0].copy())
    saturated = property(lambda self: self._iout[1] != 0)
    alpha_saturated = property(lambda self: self._iout[2] != 0)


class FastBearingPD(_Fast):
    """BearingOnlyPD compiled. After ``step``: ``g_dot`` (M, d), ``u_law``, ``u`` (na, d),
    ``saturated``, ``n_valid`` (na,)."""

    reference = BearingOnlyPD

    def __init__(self, edges: EdgeSet, gains: PDGains = PDGains(), batch_shape: tuple = ()):
        super().__init__(edges, gains, batch_shape)
        self._gn = np.array([gains.kp, gains.kd, gains.gdot_tau, _limit(gains.max_accel)])
        self._es = np.zeros((2,) + self._eshape)
        self._lv = np.zeros(edges.m, bool)
        self._fl = np.zeros(FK.N_FLAGS, np.int64)
        self.reset()

    rate_problems = BearingOnlyPD.rate_problems

    def reset(self, v: np.ndarray | None = None) -> None:
        """Forget the bearing history (``v`` is accepted for a uniform interface and unused)."""
        self._fl[:] = 0
        self._es[1] = 0.0
        self._out = np.zeros((2,) + self.shape)
        self._iout = np.zeros((2, self.edges.na), np.int64)

    def step(self, dt: float, g, valid, v=None, v0=None, v0_dot=None, age=None) -> np.ndarray:
        """BearingOnlyPD.step: bearings at time t -> u (na, d); ``v``, ``v0``, ``age`` are unused."""
        dt, g, valid, has_valid = self._bearing_inputs(dt, g, valid)
        v0d = self._rows if v0_dot is None else self._rows_of(v0_dot, "v0_dot")
        out = np.empty((2,) + self.shape)
        iout = np.empty((2, self.edges.na), np.int64)
        FK.pd_step(dt, g, valid, has_valid, v0d, v0_dot is not None, self._obs, self._gs, self._gn,
                   self._es, self._lv, self._fl, out, iout)
        self._out, self._iout = out, iout
        return out[0]

    u = property(lambda self: self._out[0])
    u_law = property(lambda self: self._out[1])
    g_dot = property(lambda self: self._es[1].copy())
    n_valid = property(lambda self: self._iout[0].copy())
    saturated = property(lambda self: self._iout[1] != 0)


class FastBearingPlain(_Fast):
    """BearingPlain compiled. After ``step``: ``velocity_command``, ``u`` (na, d), ``n_valid``,
    ``saturated`` (na,)."""

    reference = BearingPlain

    def __init__(self, edges: EdgeSet, gains: PlainGains = PlainGains(), batch_shape: tuple = ()):
        super().__init__(edges, gains, batch_shape)
        self._gn = np.array([gains.k, gains.kv, _limit(gains.max_speed), _limit(gains.max_accel)])
        self._lv = np.zeros(edges.m, bool)
        self.reset()

    rate_problems = BearingPlain.rate_problems

    def reset(self, v: np.ndarray | None = None) -> None:
        """Stateless law: nothing to forget (``v`` accepted for a uniform interface)."""
        self._out = np.zeros((2,) + self.shape)
        self._iout = np.zeros((2, self.edges.na), np.int64)

    def step(self, dt: float, g, valid, v=None, v0=None, v0_dot=None, age=None) -> np.ndarray:
        """BearingPlain.step: bearings at time t -> u (na, d) and ``velocity_command``."""
        dt, g, valid, has_valid = self._bearing_inputs(dt, g, valid)
        vv = self._rows if v is None else self._rows_of(v, "v")
        v0_ = self._rows if v0 is None else self._rows_of(v0, "v0")
        v0d = self._rows if v0_dot is None else self._rows_of(v0_dot, "v0_dot")
        out = np.empty((2,) + self.shape)
        iout = np.empty((2, self.edges.na), np.int64)
        FK.plain_step(dt, g, valid, has_valid, vv, v is not None, v0_, v0d, v0_dot is not None, self._obs,
                      self._gs, self._gn, self._lv, out, iout)
        self._out, self._iout = out, iout
        return out[0]

    u = property(lambda self: self._out[0])
    velocity_command = property(lambda self: self._out[1])
    n_valid = property(lambda self: self._iout[0].copy())
    saturated = property(lambda self: self._iout[1] != 0)


FAST_LAWS = {
    "ndo_px4": (FastPX4NDO, PX4LawGains),
    "ndo_backstepping": (FastNDOBackstepping, BacksteppingGains),
    "bearing_pd": (FastBearingPD, PDGains),
    "bearing_plain": (FastBearingPlain, PlainGains),
}
KERNELS = {"ndo_px4": FK.px4_step, "ndo_backstepping": FK.backstepping_step, "bearing_pd": FK.pd_step,
           "bearing_plain": FK.plain_step}


def kernel_cached(law: str) -> bool:
    """Whether numba's cache holds ``law``'s kernel for its current source (numba internals; False
    when unsure)."""
    try:
        return bool(KERNELS[law]._cache._cache_file._load_index())
    except Exception:
        return False


def _exercise(ctrl) -> None:
    """One dummy step: compiles or loads the kernel for the daemon's argument types."""
    m, d = ctrl.edges.m, ctrl.edges.dim
    g = np.zeros((m, d))
    g[:, 0] = 1.0
    z = np.zeros(ctrl.shape)
    ctrl.step(0.02, g, np.ones(m, bool), z, z, z, age=np.zeros(m))


def make_fast_controller(law: str, edges: EdgeSet, gains_dict: dict | None = None, batch_shape: tuple = ()):
    """``make_controller``'s compiled twin for one agent set (no batch axes), ready to step (its
    kernel compiled or loaded from cache). A law without a compiled twin, or batch axes, gets the
    numpy class."""
    from . import make_controller

    if law not in FAST_LAWS or tuple(batch_shape):
        return make_controller(law, edges, gains_dict, batch_shape)
    cls, gains_cls = FAST_LAWS[law]
    gains = gains_from_dict(gains_cls, dict(gains_dict or {}), law)
    _exercise(cls(edges, gains))  # a twin: state a reset keeps (d_hat) must not see the dummy step
    return cls(edges, gains)
