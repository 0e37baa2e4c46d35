"""Compiled (numba) control steps of the daemon's four laws, one control period each, state passed
in and out as arrays: a second implementation of the numpy classes (px4_law.py, backstepping.py,
pd.py, plain.py), equal to them to 1e-9 (tests/test_control_fast.py). Every formula mirrors one in
the numpy code, in the same order; the sinh observer is offboard/batch/kernels.py's ``_observer``.

Shapes: bearings ``g`` (M, d) and masks (M,) over the controller's edges; agent rows (na, d), with
``obs`` (M,) the agent row of each edge (EdgeSet.observer). ``fl`` holds int flags (``F_*``), the
float gains are vectors indexed by the ``P_*`` / ``B_*`` / ``D_*`` / ``L_*`` constants below; a limit
<= 0 means "no limit" (None in the gains dataclasses).

No fastmath here (plain IEEE arithmetic, so results track numpy to the last bits); no allocation
in the per-edge loops; per-call scratch is a few (na, d) arrays.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..batch.kernels import N_GAINS, _observer

# flags (fl): validity seen before; differentiators armed; v_rep_f set; observer initialised; last setpoint set
F_HAS_LAST, F_RATE, F_VRF, F_VDES, F_OBS, F_SP, N_FLAGS = range(7)

# ndo_px4 gains
(P_K1, P_KI, P_IBELOW, P_DMAX, P_K2, P_TAU, P_VDTAU, P_KW, P_RTAU, P_AHEAD, P_USEOBS, P_VMAX, P_AMAX,
 P_VELMODE, N_P) = range(15)
# ndo_px4 edge state (3, M, d) and agent state (8, na, d)
PE_X, PE_Y, PE_GDOT = range(3)
PA_DHAT, PA_VRF, PA_VDX, PA_VDY, PA_VHAT, PA_E, PA_SP, PA_WHAT = range(8)
# ndo_px4 outputs (5, na, d)
PO_U, PO_VC, PO_VDES, PO_VDDOT, PO_EHAT = range(5)

# ndo_backstepping gains; agent state (4, na, d); outputs (9, na, d)
B_K1, B_K2, B_KC, B_ADTAU, B_VMAX, B_AMAX, B_FILTERED, N_B = range(8)
BA_X, BA_Y, BA_VHAT, BA_E = range(4)
BO_ALPHA, BO_ALPHADOT, BO_S, BO_ULAW, BO_U, BO_UF, BO_VC, BO_EHAT, BO_VHAT = range(9)

# bearing_pd gains; edge state (2, M, d) = differentiator x, y (y is g_dot)
D_KP, D_KD, D_TAU, D_AMAX, N_D = range(5)
# bearing_plain gains
L_K, L_KV, L_VMAX, L_AMAX, N_L = range(5)


@njit(cache=True)
def _saturate(x, limit):
    """saturate_norm of one row (d,) in place; returns ``saturated``. limit <= 0: unchanged, False."""
    if limit <= 0.0:
        return False
    s = 0.0
    finite = True
    for a in range(x.shape[0]):
        s += x[a] * x[a]
        if not np.isfinite(x[a]):
            finite = False
    norm = math.sqrt(s)
    if not (finite and np.isfinite(norm)):
        x[:] = 0.0
        return True
    if norm > limit:
        scale = limit / norm
        for a in range(x.shape[0]):
            x[a] = x[a] * scale
        return True
    return False


@njit(cache=True)
def _norm(x):
    s = 0.0
    for a in range(x.shape[0]):
        s += x[a] * x[a]
    return math.sqrt(s)


@njit(cache=True)
def _sanitize(g_in, valid_in, has_valid, g, ok):
    """EdgeSet.sanitize: rows not finite, far from unit length or flagged invalid become 0 and not ok."""
    M, d = g_in.shape
    for m in range(M):
        s = 0.0
        for a in range(d):
            s += g_in[m, a] * g_in[m, a]
        norm = math.sqrt(s)
        okm = np.isfinite(norm) and norm > 0.5 and norm < 1.5
        if has_valid:
            okm = okm and valid_in[m]
        ok[m] = okm
        for a in range(d):
            g[m, a] = g_in[m, a] / norm if okm else 0.0


@njit(cache=True)
def _bearing_term(g, ok, gs, obs, b):
    """b_i = sum over valid edges of -P_gij g*_ij (backstepping.bearing_term) into b (na, d)."""
    b[:, :] = 0.0
    M, d = g.shape
    for m in range(M):
        if ok[m]:
            dot = 0.0
            for a in range(d):
                dot += g[m, a] * gs[m, a]
            for a in range(d):
                b[obs[m], a] += -(gs[m, a] - g[m, a] * dot)


@njit(cache=True)
def _degree(ok, obs, n):
    n[:] = 0
    for m in range(ok.shape[0]):
        if ok[m]:
            n[obs[m]] += 1


@njit(cache=True)
def _dirty(x, xs, ys, armed, tau, dt):
    """DirtyDerivative.step without restart on rows (n, d), in place: xs, ys the state (ys = output)."""
    if not armed:
        xs[:, :] = x
        ys[:, :] = 0.0
        return
    ca = 2.0 / (2.0 * tau + dt)
    cb = (2.0 * tau - dt) / (2.0 * tau + dt)
    for q in range(x.shape[0]):
        for a in range(x.shape[1]):
            ys[q, a] = ca * (x[q, a] - xs[q, a]) + cb * ys[q, a]
            xs[q, a] = x[q, a]


@njit(cache=True)
def _solve(A, y):
    """A x = y for a small square A (d, d) by Gaussian elimination with partial pivoting (LAPACK
    gesv's method); A and y are overwritten, y holds x."""
    d = y.shape[0]
    for c in range(d):
        p = c
        for r in range(c + 1, d):
            if abs(A[r, c]) > abs(A[p, c]):
                p = r
        if p != c:
            for k in range(d):
                A[c, k], A[p, k] = A[p, k], A[c, k]
            y[c], y[p] = y[p], y[c]
        for r in range(c + 1, d):
            f = A[r, c] / A[c, c]
            for k in range(c, d):
                A[r, k] -= f * A[c, k]
            y[r] -= f * y[c]
    for c in range(d - 1, -1, -1):
        s = y[c]
        for k in range(c + 1, d):
            s -= A[c, k] * y[k]
        y[c] = s / A[c, c]


@njit(cache=True)
def px4_step(dt, g_in, valid_in, has_valid, v_in, v0, age, has_age, obs, gs, inv_range, observe_edge,
             gn, og, es, ag, lv, fl, out, iout):
    """One period of PX4NDOController.step; iout (2, na) = n_valid, saturated."""
    M, d = g_in.shape
    na = v_in.shape[0]
    g = np.empty((M, d))
    ok = np.empty(M, np.bool_)
    _sanitize(g_in, valid_in, has_valid, g, ok)
    has_last = fl[F_HAS_LAST] != 0
    # bearing rates (per-edge Tustin derivative, restart where validity changed), masked by ok
    tau = gn[P_RTAU]
    ca = 2.0 / (2.0 * tau + dt)
    cb = (2.0 * tau - dt) / (2.0 * tau + dt)
    for m in range(M):
        restart = has_last and ok[m] != lv[m]
        lv[m] = ok[m]
        for a in range(d):
            if fl[F_RATE] == 0:
                y = 0.0
            else:
                y = ca * (g[m, a] - es[PE_X, m, a]) + cb * es[PE_Y, m, a]
                if restart:
                    y = 0.0
            es[PE_X, m, a] = g[m, a]
            es[PE_Y, m, a] = y
            es[PE_GDOT, m, a] = y if ok[m] else 0.0
    fl[F_RATE] = 1
    fl[F_HAS_LAST] = 1
    # bearings predicted over their age (+ predict_ahead_s) with the measured rate
    any_h = False
    hz = np.empty(M)
    for m in range(M):
        h = gn[P_AHEAD]
        if has_age:
            x = age[m] if np.isfinite(age[m]) else 0.0
            h = h + min(max(x, 0.0), 0.5)
        hz[m] = h
        if h != 0.0:
            any_h = True
    if any_h:
        gp = np.empty(d)
        for m in range(M):
            for a in range(d):
                gp[a] = g[m, a] + es[PE_GDOT, m, a] * hz[m]
            norm = _norm(gp)
            if ok[m] and norm > 0.5:
                for a in range(d):
                    g[m, a] = gp[a] / norm
    v = np.empty((na, d))
    for q in range(na):
        for a in range(d):
            v[q, a] = v_in[q, a] if np.isfinite(v_in[q, a]) else 0.0
    b = np.empty((na, d))
    _bearing_term(g, ok, gs, obs, b)
    n_valid = iout[0]
    _degree(ok, obs, n_valid)
    vdes = out[PO_VDES]
    for q in range(na):
        near = n_valid[q] >= 2 and _norm(b[q]) < gn[P_IBELOW]
        if near:
            for a in range(d):
                ag[PA_DHAT, q, a] = ag[PA_DHAT, q, a] + dt * gn[P_KI] * b[q, a]
        _saturate(ag[PA_DHAT, q], gn[P_DMAX])
        for a in range(d):
            vdes[q, a] = v0[q, a] + gn[P_K1] * b[q, a] + ag[PA_DHAT, q, a]
        _saturate(vdes[q], gn[P_VMAX])
    _dirty(vdes, ag[PA_VDX], ag[PA_VDY], fl[F_VDES] != 0, gn[P_VDTAU], dt)
    fl[F_VDES] = 1
    out[PO_VDDOT, :, :] = ag[PA_VDY]
    if gn[P_KW] > 0.0:
        _drift(dt, g, ok, v, v0, obs, inv_range, observe_edge, gn, es[PE_GDOT], ag, fl)
        for q in range(na):
            weight = min(max(2.0 - _norm(b[q]) / gn[P_IBELOW], 0.0), 1.0)
            for a in range(d):
                vdes[q, a] = vdes[q, a] - gn[P_KW] * weight * ag[PA_WHAT, q, a]
    if fl[F_OBS] == 0:
        ag[PA_VHAT, :, :] = v
        ag[PA_E, :, :] = 0.0
        fl[F_OBS] = 1
    if fl[F_SP] != 0:
        model_u = np.empty((na, d))
        for q in range(na):
            for a in range(d):
                sp = ag[PA_SP, q, a]
                model_u[q, a] = (sp - v[q, a]) / gn[P_TAU] if gn[P_VELMODE] > 0.0 else sp
        og[N_GAINS] = dt
        _observer(ag[PA_VHAT], ag[PA_E], v, model_u, og)
    ehat = out[PO_EHAT]
    u = out[PO_U]
    vc = out[PO_VC]
    for q in range(na):
        for a in range(d):
            e = ag[PA_E, q, a] if gn[P_USEOBS] > 0.0 else 0.0
            ehat[q, a] = e if np.isfinite(e) else 0.0
            u[q, a] = gn[P_K2] * (vdes[q, a] - v[q, a]) + out[PO_VDDOT, q, a] - ehat[q, a]
        iout[1, q] = 1 if _saturate(u[q], gn[P_AMAX]) else 0
        for a in range(d):
            ag[PA_SP, q, a] = v[q, a] + gn[P_TAU] * u[q, a] if gn[P_VELMODE] > 0.0 else u[q, a]
        if gn[P_VELMODE] > 0.0:
            _saturate(ag[PA_SP, q], gn[P_VMAX])
            vc[q, :] = ag[PA_SP, q]
        else:
            vc[q, :] = vdes[q]
    fl[F_SP] = 1


@njit(cache=True)
def _drift(dt, g, ok, v, v0, obs, inv_range, observe_edge, gn, g_dot, ag, fl):
    """PX4NDOController._drift_from_bearing_rates into ag[PA_WHAT] (and the filtered v, ag[PA_VRF])."""
    M, d = g.shape
    na = v.shape[0]
    c = dt / (gn[P_RTAU] + dt)
    for q in range(na):
        for a in range(d):
            if fl[F_VRF] == 0:
                ag[PA_VRF, q, a] = v[q, a]
            else:
                ag[PA_VRF, q, a] = ag[PA_VRF, q, a] + c * (v[q, a] - ag[PA_VRF, q, a])
    fl[F_VRF] = 1
    A = np.zeros((na, d, d))
    rhs = np.zeros((na, d))
    n_use = np.zeros(na, np.int64)
    for m in range(M):
        use = ok[m] and observe_edge[m]
        w = inv_range[m] if use else 0.0
        q = obs[m]
        for i in range(d):
            for j in range(d):
                P = (1.0 if i == j else 0.0) - g[m, i] * g[m, j]
                A[q, i, j] += P * w
            if use:
                rhs[q, i] += g_dot[m, i]
        if use:
            n_use[q] += 1
    for q in range(na):
        for i in range(d):
            A[q, i, i] += 1e-3
        _solve(A[q], rhs[q])
        for a in range(d):
            ag[PA_WHAT, q, a] = (v0[q, a] - rhs[q, a]) - ag[PA_VRF, q, a] if n_use[q] >= 2 else 0.0
        _saturate(ag[PA_WHAT, q], gn[P_DMAX])


@njit(cache=True)
def butter_lowpass_sos(order, cutoff_hz, fs, sos):
    """filters.butter_lowpass_sos into sos (ceil(order / 2), 6): the same poles, section order,
    pairing and gain placement (scipy.signal.butter's), compiled."""
    n = order
    warped = 4.0 * math.tan(np.pi * (2.0 * cutoff_hz / fs) / 2.0)
    analog = np.empty(n, np.complex128)
    prod = 1.0 + 0.0j
    for i in range(n):
        analog[i] = warped * -np.exp(1j * np.pi * (-n + 1 + 2 * i) / (2 * n))
        prod = prod * (4.0 - analog[i])
    gain = warped ** n * (1.0 / prod).real
    nh = (n + 1) // 2  # m <= 0: one pole of each conjugate pair and the real pole of an odd order
    poles = np.empty(nh, np.complex128)
    real = np.empty(nh, np.bool_)
    dist = np.empty(nh)
    for i in range(nh):
        poles[i] = (4.0 + analog[i]) / (4.0 - analog[i])
        real[i] = -n + 1 + 2 * i == 0
        dist[i] = abs(1.0 - abs(poles[i]))
    worst_first = np.argsort(dist, kind="mergesort")
    origin_zero = n % 2 == 1
    for si in range(nh - 1, -1, -1):
        p = poles[worst_first[nh - 1 - si]]
        takes_origin = origin_zero and (abs(p) < abs(p + 1.0) or si == 0)
        origin_zero = origin_zero and not takes_origin
        sos[si, 0], sos[si, 1], sos[si, 2] = (1.0, 1.0, 0.0) if takes_origin else (1.0, 2.0, 1.0)
        sos[si, 3] = 1.0
        if real[worst_first[nh - 1 - si]]:
            sos[si, 4], sos[si, 5] = -p.real, 0.0
        else:
            sos[si, 4], sos[si, 5] = -2.0 * p.real, p.real * p.real + p.imag * p.imag
    for k in range(3):
        sos[0, k] *= gain


@njit(cache=True)
def sos_steady_state(sos, zi):
    """filters.sos_steady_state into zi (nsec, 2)."""
    scale = 1.0
    for k in range(sos.shape[0]):
        b0, b1, b2, a0, a1, a2 = sos[k, 0], sos[k, 1], sos[k, 2], sos[k, 3], sos[k, 4], sos[k, 5]
        y = (b0 + b1 + b2) / (a0 + a1 + a2)
        zi[k, 0] = scale * (y - b0)
        zi[k, 1] = scale * (b2 - a2 * y)
        scale *= y


@njit(cache=True)
def backstepping_step(dt, g_in, valid_in, has_valid, v, v0, v0_dot, ad_exact, has_exact, obs, gs,
                      gn, og, filt, sos, zi, restart_filter, zi_restart, fy, ag, lv, fl, out, iout):
    """One period of NDOBacksteppingController.step; iout (3, na) = n_valid, saturated,
    alpha_saturated. Butterworth (ButterworthFilter.step): if ``restart_filter`` (a new design), ``sos``
    (nsec, 6) is designed for ``filt`` = (order, effective cut-off Hz, design interval s) and ``zi`` (nsec, 2,
    na * d) restarts at the steady state (``zi_restart`` (nsec, 2)) of the last output ``fy`` (na * d)."""
    M, d = g_in.shape
    na = v.shape[0]
    g = np.empty((M, d))
    ok = np.empty(M, np.bool_)
    _sanitize(g_in, valid_in, has_valid, g, ok)
    b = np.empty((na, d))
    _bearing_term(g, ok, gs, obs, b)
    alpha = out[BO_ALPHA]
    for q in range(na):
        for a in range(d):
            alpha[q, a] = gn[B_K1] * b[q, a]
        iout[2, q] = 1 if _saturate(alpha[q], gn[B_VMAX]) else 0
    changed = np.zeros(na, np.bool_)
    for m in range(M):
        if fl[F_HAS_LAST] != 0 and ok[m] != lv[m]:
            changed[obs[m]] = True
        lv[m] = ok[m]
    fl[F_HAS_LAST] = 1
    tau = gn[B_ADTAU]
    ca = 2.0 / (2.0 * tau + dt)
    cb = (2.0 * tau - dt) / (2.0 * tau + dt)
    for q in range(na):
        for a in range(d):
            if fl[F_VDES] == 0:
                y = 0.0
            else:
                y = ca * (alpha[q, a] - ag[BA_X, q, a]) + cb * ag[BA_Y, q, a]
                if changed[q]:
                    y = 0.0
            ag[BA_X, q, a] = alpha[q, a]
            ag[BA_Y, q, a] = y
            out[BO_ALPHADOT, q, a] = ad_exact[q, a] if has_exact else y
    fl[F_VDES] = 1
    if fl[F_OBS] == 0:
        ag[BA_VHAT, :, :] = v
        ag[BA_E, :, :] = 0.0
        fl[F_OBS] = 1
    out[BO_EHAT, :, :] = ag[BA_E]
    out[BO_VHAT, :, :] = ag[BA_VHAT]
    for q in range(na):
        for a in range(d):
            s = (v[q, a] - v0[q, a]) - alpha[q, a]
            out[BO_S, q, a] = s
            out[BO_ULAW, q, a] = (-gn[B_K2] * s + out[BO_ALPHADOT, q, a] + gn[B_KC] * b[q, a]
                                  - ag[BA_E, q, a] + v0_dot[q, a])
            out[BO_U, q, a] = out[BO_ULAW, q, a]
        iout[1, q] = 1 if _saturate(out[BO_U, q], gn[B_AMAX]) else 0
        out[BO_VC, q, :] = v0[q] + alpha[q]
    nsec = sos.shape[0]
    if restart_filter:
        butter_lowpass_sos(int(filt[0]), filt[1], 1.0 / filt[2], sos)
        sos_steady_state(sos, zi_restart)
        for k in range(nsec):
            for e in range(na * d):
                zi[k, 0, e] = zi_restart[k, 0] * fy[e]
                zi[k, 1, e] = zi_restart[k, 1] * fy[e]
    for q in range(na):
        for a in range(d):
            e = q * d + a
            y = out[BO_U, q, a]
            for k in range(nsec):
                o = sos[k, 0] * y + zi[k, 0, e]
                zi[k, 0, e] = sos[k, 1] * y - sos[k, 4] * o + zi[k, 1, e]
                zi[k, 1, e] = sos[k, 2] * y - sos[k, 5] * o
                y = o
            out[BO_UF, q, a] = y
            fy[e] = y
    og[N_GAINS] = dt
    uo = out[BO_UF] if gn[B_FILTERED] > 0.0 else out[BO_U]
    _observer(ag[BA_VHAT], ag[BA_E], v, uo, og)
    _degree(ok, obs, iout[0])


@njit(cache=True)
def pd_step(dt, g_in, valid_in, has_valid, v0_dot, has_v0dot, obs, gs, gn, es, lv, fl, out, iout):
    """One period of BearingOnlyPD.step: out (2, na, d) = u, u_law; es (2, M, d) the per-edge
    differentiator (es[1] is g_dot); iout (2, na) = n_valid, saturated."""
    M, d = g_in.shape
    na = out.shape[1]
    g = np.empty((M, d))
    ok = np.empty(M, np.bool_)
    _sanitize(g_in, valid_in, has_valid, g, ok)
    tau = gn[D_TAU]
    ca = 2.0 / (2.0 * tau + dt)
    cb = (2.0 * tau - dt) / (2.0 * tau + dt)
    err = np.zeros((na, d))
    gd = np.zeros((na, d))
    for m in range(M):
        restart = fl[F_HAS_LAST] != 0 and ok[m] != lv[m]
        lv[m] = ok[m]
        q = obs[m]
        for a in range(d):
            if fl[F_RATE] == 0:
                y = 0.0
            else:
                y = ca * (g[m, a] - es[0, m, a]) + cb * es[1, m, a]
                if restart:
                    y = 0.0
            es[0, m, a] = g[m, a]
            es[1, m, a] = y
            if ok[m]:
                err[q, a] += g[m, a] - gs[m, a]
                gd[q, a] += y
    fl[F_RATE] = 1
    fl[F_HAS_LAST] = 1
    for q in range(na):
        for a in range(d):
            x = gn[D_KP] * err[q, a] + gn[D_KD] * gd[q, a]
            if has_v0dot:
                x = x + v0_dot[q, a]
            out[1, q, a] = x
            out[0, q, a] = x
        iout[1, q] = 1 if _saturate(out[0, q], gn[D_AMAX]) else 0
    _degree(ok, obs, iout[0])


@njit(cache=True)
def plain_step(dt, g_in, valid_in, has_valid, v, has_v, v0, v0_dot, has_v0dot, obs, gs, gn, lv, out, iout):
    """One period of BearingPlain.step: out (2, na, d) = u, velocity_command; iout (2, na) =
    n_valid, saturated. ``v0`` is zeros when the caller passed none."""
    M, d = g_in.shape
    na = out.shape[1]
    g = np.empty((M, d))
    _sanitize(g_in, valid_in, has_valid, g, lv)
    b = np.empty((na, d))
    _bearing_term(g, lv, gs, obs, b)
    vc = out[1]
    u = out[0]
    for q in range(na):
        for a in range(d):
            vc[q, a] = v0[q, a] + gn[L_K] * b[q, a]
        _saturate(vc[q], gn[L_VMAX])
        for a in range(d):
            x = gn[L_KV] * (vc[q, a] - v[q, a]) if has_v else 0.0
            if has_v0dot:
                x = x + v0_dot[q, a]
            u[q, a] = x
        iout[1, q] = 1 if _saturate(u[q], gn[L_AMAX]) else 0
    _degree(lv, obs, iout[0])
