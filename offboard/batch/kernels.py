"""Compiled (numba) closed-loop step over runs x agents x edges: a second implementation of the
numpy path (offboard/offline/simulator.py + offboard/control/), validated against it to 1e-9
(tests/test_batch.py). Every formula below mirrors one in the numpy code, in the same order:

- bearings and ``EdgeSet.sanitize`` (edges.py), bearing noise (inputs.py, hashed or a table);
- ``ndo_backstepping`` (backstepping.py): b, alpha (saturated), Tustin alpha-dot with per-agent
  restart, s, u (eq. 21, saturated), the Butterworth SOS recursion (filters.py) and the sinh
  observer (observer.py: sub-step bound, predicted or held v, limited sinh, protected repair);
- ``bearing_pd`` (pd.py): per-edge Tustin g-dot with per-edge restart, u (eq. 30);
- plants (core/plants.py): a = b(u) + f(t, p, v) + d(t), fixed-step RK4 with the input held;
- leaders on v0(t) in closed form (core/motion.py); peak |u| and minimum distance per group.

Two differences by design. The observer's sub-step count is chosen per run (the numpy path takes
the maximum over the whole batch, so one stiff run refines every other run's observer); a run
alone, or a batch whose runs need the same count, agrees. Arithmetic is compiled with fastmath
flags that allow FMA contraction, reciprocals and reordered sums (not nnan/ninf): results differ
from numpy in the last bits, amplified only where the closed loop itself is unstable.
The minimum distance is exact over all pairs but found by a sweep along x (``_min_distance``).

Layout: ``advance`` runs control steps ``k0 .. k1-1`` (and logs) for every run, runs in parallel
(``prange``) when compiled with ``parallel=True``; each run's state lives in the arrays passed in,
so the Python side calls it chunk by chunk (progress) without copying. Allocation happens once per
run and chunk; the per-step work is loops over edges and agents only.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

LAW_NDO, LAW_PD = 0, 1
NOISE_NONE, NOISE_TABLE, NOISE_HASH = 0, 1, 2
F_NONE, F_PAPER, F_PERTURB = 0, 1, 2

# ndo_backstepping gains vector
K1, K2, KCROSS, ADTAU, VMAX, AMAX, ARGLIM, HMAX, R, M1, M2, M3, M4, FILTERED, PREDICTED, PROTECTED = range(16)
# bearing_pd gains vector (AMAX shared)
KP, KD, GDTAU = 0, 1, 2
N_GAINS = 16
# LLVM may contract a*b+c into one FMA, use reciprocals and reorder sums (last-ulp changes, well
# inside the 1e-9 of the test); no 'nnan'/'ninf': the NaN and inf checks below must stay.
FAST = {"contract", "arcp", "reassoc", "nsz"}

ARG_MARGIN = 0.5
MAX_SUBSTEPS = 2000

_GAMMA = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_TWO_PI = 2.0 * np.pi


@njit(cache=True, inline="always", fastmath=FAST)
def _splitmix(z):
    z = (z ^ (z >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    return z ^ (z >> np.uint64(31))


@njit(cache=True, inline="always", fastmath=FAST)
def _uniform(key, counter):
    h = _splitmix(key + (counter + np.uint64(1)) * _GAMMA)
    return (np.float64(h >> np.uint64(11)) + 0.5) * (1.0 / 9007199254740992.0)


@njit(cache=True, fastmath=FAST)
def _hashed_normals(key, run, step, m_total, m, d):
    """Standard normals (z0, z1, z2) of edge m (inputs.hashed_normals' twin; z2 = 0 in 2D).
    Scalars in and out: an array argument costs two atomic reference counts per call."""
    base = ((np.uint64(run) * np.uint64(1 << 32) + np.uint64(step)) * np.uint64(m_total) + np.uint64(m)) * np.uint64(4)
    u1 = _uniform(key, base)
    u2 = _uniform(key, base + np.uint64(1))
    rad = math.sqrt(-2.0 * math.log(u1))
    z0, z1, z2 = rad * math.cos(_TWO_PI * u2), rad * math.sin(_TWO_PI * u2), 0.0
    if d > 2:
        u1 = _uniform(key, base + np.uint64(2))
        u2 = _uniform(key, base + np.uint64(3))
        z2 = math.sqrt(-2.0 * math.log(u1)) * math.cos(_TWO_PI * u2)
    return z0, z1, z2


@njit(cache=True, inline="always", fastmath=FAST)
def _sinh(x):
    """sinh to within a few ulp, about twice as fast as libm's: a Taylor polynomial below 0.1
    (truncation x^11 / 11! < 1e-18 relative), (e^x - e^-x) / 2 above (relative error <= 10 eps)."""
    if abs(x) < 0.1:
        x2 = x * x
        return x * (1.0 + x2 / 6.0 * (1.0 + x2 / 20.0 * (1.0 + x2 / 42.0 * (1.0 + x2 / 72.0))))
    e = math.exp(x)
    return 0.5 * (e - 1.0 / e)


@njit(cache=True, inline="always", fastmath=FAST)
def _sinh_limited(x, c):
    if c <= 0.0:
        return _sinh(x)
    xc = min(max(x, -c), c)
    return _sinh(xc) + math.cosh(c) * (x - xc)


@njit(cache=True, fastmath=FAST)
def _saturation(sumsq, finite, limit):
    """saturate_norm of one row from its squared norm and finiteness: the factor to multiply the
    row by, and whether to zero it instead (non-finite rows). limit <= 0: no limit."""
    if limit <= 0.0:
        return 1.0, False
    norm = math.sqrt(sumsq)
    if not (finite and np.isfinite(norm)):
        return 1.0, True
    if norm > limit:
        return limit / norm, False
    return 1.0, False


@njit(cache=True, inline="always", fastmath=FAST)
def _saturate_row(row, d, limit):
    """saturate_norm of ``row[:d]`` in place (a non-finite row becomes zero)."""
    s = 0.0
    fin = True
    for a in range(d):
        s += row[a] * row[a]
        fin = fin and np.isfinite(row[a])
    scale, zero = _saturation(s, fin, limit)
    for a in range(d):
        row[a] = 0.0 if zero else row[a] * scale


@njit(cache=True, fastmath=FAST)
def _observer(vh, E, v, uo, gains):
    """One control interval of the sinh NDO for all elements of one run (rows (nf, d)), in place."""
    r, m1, m2, m3, m4 = gains[R], gains[M1], gains[M2], gains[M3], gains[M4]
    lim = gains[ARGLIM]
    nf, d = vh.shape
    a_v = 0.0
    a_E = 0.0
    nan_v = False
    nan_E = False
    for q in range(nf):
        for a in range(d):
            x = abs(m2 * (vh[q, a] - v[q, a]))
            if x != x:
                nan_v = True
            elif x > a_v:
                a_v = x
            y = abs(m4 * E[q, a] / r)
            if y != y:
                nan_E = True
            elif y > a_E:
                a_E = y
    if nan_v:
        a_v = np.nan
    if nan_E:
        a_E = np.nan
    cap = math.inf if lim <= 0.0 else lim
    xv = a_v + ARG_MARGIN          # Python's min(x, cap): x unless cap < x (NaN stays NaN)
    if cap < xv:
        xv = cap
    xE = a_E + ARG_MARGIN
    if cap < xE:
        xE = cap
    c_v = math.cosh(xv) if xv < 710.0 or xv != xv else math.inf
    c_E = math.cosh(xE) if xE < 710.0 or xE != xE else math.inf
    rho = r * m3 * m4 * c_E        # Python's max(A, B, 1e-12): a later NaN never wins
    B = r * math.sqrt(m1 * m2 * c_v)
    if B > rho:
        rho = B
    if 1e-12 > rho:
        rho = 1e-12
    if not np.isfinite(rho):
        bound = 0.0
    else:
        bound = min(gains[HMAX], 2.0 / rho)
    dt = gains[N_GAINS]            # the control interval, stored after the gains
    if not bound > 0.0:
        n = MAX_SUBSTEPS
    else:
        n = min(MAX_SUBSTEPS, max(1, int(math.ceil(dt / bound - 1e-9))))
    h = dt / n
    r2 = r * r
    ca, cb, cm = -r2 * m1, r2 * m3, m4 / r
    pred = gains[PREDICTED] > 0.0
    for q in range(nf):
        for a in range(d):
            x, e = vh[q, a], E[q, a]
            u_ = uo[q, a]
            sl = e + u_ if pred else 0.0
            vv = v[q, a]
            for k in range(n):
                v0 = vv + (k * h) * sl
                vm = v0 + (0.5 * h) * sl
                v1 = v0 + h * sl
                a1 = e + u_
                b1 = ca * _sinh_limited(m2 * (x - v0), lim) - cb * _sinh_limited(cm * e, lim)
                x2, e2 = x + 0.5 * h * a1, e + 0.5 * h * b1
                a2 = e2 + u_
                b2 = ca * _sinh_limited(m2 * (x2 - vm), lim) - cb * _sinh_limited(cm * e2, lim)
                x3, e3 = x + 0.5 * h * a2, e + 0.5 * h * b2
                a3 = e3 + u_
                b3 = ca * _sinh_limited(m2 * (x3 - vm), lim) - cb * _sinh_limited(cm * e3, lim)
                x4, e4 = x + h * a3, e + h * b3
                a4 = e4 + u_
                b4 = ca * _sinh_limited(m2 * (x4 - v1), lim) - cb * _sinh_limited(cm * e4, lim)
                x = x + (h / 6.0) * (a1 + 2.0 * (a2 + a3) + a4)
                e = e + (h / 6.0) * (b1 + 2.0 * (b2 + b3) + b4)
            vh[q, a], E[q, a] = x, e
            if gains[PROTECTED] > 0.0 and not (np.isfinite(vh[q, a]) and np.isfinite(E[q, a])):
                vh[q, a] = vv if np.isfinite(vv) else 0.0
                E[q, a] = 0.0


@njit(cache=True, fastmath=FAST)
def _min_distance(p, labels, order, cur, G, bad, best, xs, ls):
    """Per-group min over agent pairs of |p_i - p_j| (``cur`` (G,) updated, NaN runs keep theirs).

    Sweep along axis 0 in the persistent ``order`` (insertion-sorted: nearly sorted from the last
    step), stopping at the largest current group minimum: a pair further apart along the axis
    cannot lower it, so the result equals the all-pairs minimum."""
    n, d = p.shape
    bad[:] = False
    for i in range(n):
        for a in range(d):
            if not np.isfinite(p[i, a]):
                bad[labels[i]] = True
    for i in range(1, n):             # insertion sort of order by p[:, 0] (non-finite keys last)
        j = i
        oi = order[i]
        xi = p[oi, 0] if np.isfinite(p[oi, 0]) else math.inf
        while j > 0:
            oj = order[j - 1]
            xj = p[oj, 0] if np.isfinite(p[oj, 0]) else math.inf
            if xj <= xi:
                break
            order[j] = oj
            j -= 1
        order[j] = oi
    cutoff = 0.0
    for g in range(G):
        if not bad[g] and cur[g] > cutoff:
            cutoff = cur[g]
    for ii in range(n):               # coordinates in sorted order: the sweep reads them in sequence
        i = order[ii]
        ls[ii] = labels[i]
        for a in range(d):
            xs[a, ii] = p[i, a]
    best[:] = math.inf                # squared distances: sqrt is monotone, so min(sqrt) = sqrt(min)
    for ii in range(n):
        li = ls[ii]
        if bad[li]:
            continue
        bi = best[li]
        for jj in range(ii + 1, n):
            if not (xs[0, jj] - xs[0, ii] < cutoff):
                break
            if ls[jj] != li:
                continue
            s = 0.0                   # branch-free body: a mispredicted test cost more than the sum
            for a in range(d):
                e = xs[a, ii] - xs[a, jj]
                s += e * e
            bi = min(bi, s)
        best[li] = bi
    for g in range(G):
        best[g] = math.sqrt(best[g])
    for g in range(G):
        if not bad[g] and best[g] < cur[g]:
            cur[g] = best[g]


@njit(cache=True, fastmath=FAST)
def _run(b, k0, k1, n_ctrl, n_sub, Tc, dt, log_every,
         lidx, fidx, obs, ei, nb, gs, labels, flabels, G,
         pl0, lv, lw,
         b_cos, f_kind, fpar, d_t0, d_bias, d_amp, d_omg, d_phs,
         noise_kind, noise_tab, noise_key, noise_sigma,
         law, gains, sos,
         pf, vf, u, vh, E, zi, dx, dy, dinit, last, has_last, order,
         peak, mind, P, V, U):
    n, d = pl0.shape[1] + pf.shape[1], pf.shape[2]
    nl, nf, M = lidx.shape[0], fidx.shape[0], obs.shape[0]
    p = np.empty((n, d))
    v = np.empty((n, d))
    g = np.empty((M, d))
    ok = np.empty(M, np.bool_)
    bt = np.empty((nf, d))
    alpha = np.empty((nf, d))
    row_u = np.empty(d)
    gbad = np.empty(G, np.bool_)
    gbest = np.empty(G)
    xsort = np.empty((d, n))
    lsort = np.empty(n, np.int64)
    order_b, mind_b, vh_b, E_b, vf_b = order[b], mind[b], vh[b], E[b], vf[b]
    nz = np.zeros(d)
    changed = np.empty(nf, np.bool_)
    uo = np.empty((nf, d))
    v0 = np.empty(d)
    v0d = np.empty(d)
    ts3 = np.empty(3)
    coef = np.empty((3, d))
    pg3 = np.empty(3)
    dd3 = np.empty(3)
    n_terms = d_amp.shape[3]
    nsec = sos.shape[0]
    tau = gains[ADTAU] if law == LAW_NDO else gains[GDTAU]
    da = 2.0 / (2.0 * tau + Tc)
    db = (2.0 * tau - Tc) / (2.0 * tau + Tc)
    amax = gains[AMAX]
    for k in range(k0, k1):
        t = k * Tc
        for a in range(d):
            c, am = lv[0, a], lv[1, a]
            disp = c * t + am / lw * (1.0 - math.cos(lw * t))
            v0[a] = c + am * math.sin(lw * t)
            v0d[a] = am * lw * math.cos(lw * t)
            for q in range(nl):
                p[lidx[q], a] = pl0[b, q, a] + disp
                v[lidx[q], a] = v0[a]
            for q in range(nf):
                p[fidx[q], a] = pf[b, q, a]
                v[fidx[q], a] = vf[b, q, a]
        _min_distance(p, labels, order_b, mind_b, G, gbad, gbest, xsort, lsort)
        if k < n_ctrl:
            # measured bearings (+ noise), sanitised
            for m in range(M):
                i, j = ei[m], nb[m]
                s = 0.0
                for a in range(d):
                    e = p[j, a] - p[i, a]
                    g[m, a] = e
                    s += e * e
                dist = math.sqrt(s)
                fin = True
                for a in range(d):
                    g[m, a] = g[m, a] / dist
                    if not np.isfinite(g[m, a]):
                        fin = False
                valid = dist > 1e-9 and fin
                if noise_kind == NOISE_HASH:
                    z0, z1, z2 = _hashed_normals(noise_key, b, k, M, m, d)
                    nz[0], nz[1] = noise_sigma * z0, noise_sigma * z1
                    if d > 2:
                        nz[2] = noise_sigma * z2
                elif noise_kind == NOISE_TABLE:
                    for a in range(d):
                        nz[a] = noise_tab[k, b, m, a]
                s = 0.0
                for a in range(d):
                    x = (g[m, a] if valid else 0.0) + nz[a]
                    g[m, a] = x
                    s += x * x
                norm = math.sqrt(s)
                okm = valid and np.isfinite(norm) and norm > 0.5 and norm < 1.5
                ok[m] = okm
                for a in range(d):
                    g[m, a] = g[m, a] / norm if okm else 0.0
            if law == LAW_NDO:
                bt[:, :] = 0.0
                for m in range(M):
                    if ok[m]:
                        dot = 0.0
                        for a in range(d):
                            dot += g[m, a] * gs[m, a]
                        for a in range(d):
                            bt[obs[m], a] += -(gs[m, a] - g[m, a] * dot)
                changed[:] = False
                if has_last[b]:
                    for m in range(M):
                        if ok[m] != last[b, m]:
                            changed[obs[m]] = True
                for m in range(M):
                    last[b, m] = ok[m]
                for q in range(nf):
                    for a in range(d):
                        alpha[q, a] = gains[K1] * bt[q, a]
                    _saturate_row(alpha[q], d, gains[VMAX])
                for q in range(nf):
                    for a in range(d):
                        if not dinit[b]:
                            ad = 0.0
                        else:
                            ad = da * (alpha[q, a] - dx[b, q, a]) + db * dy[b, q, a]
                            if has_last[b] and changed[q]:
                                ad = 0.0
                        dx[b, q, a] = alpha[q, a]
                        dy[b, q, a] = ad
                        sq = (vf[b, q, a] - v0[a]) - alpha[q, a]
                        row_u[a] = (((-gains[K2] * sq + ad) + gains[KCROSS] * bt[q, a]) - E[b, q, a]) + v0d[a]
                    _saturate_row(row_u, d, amax)
                    for a in range(d):
                        u[b, q, a] = row_u[a]
                        y = row_u[a]        # Butterworth, transposed direct form II per section
                        for sc in range(nsec):
                            out = sos[sc, 0] * y + zi[b, sc, 0, q, a]
                            zi[b, sc, 0, q, a] = sos[sc, 1] * y - sos[sc, 4] * out + zi[b, sc, 1, q, a]
                            zi[b, sc, 1, q, a] = sos[sc, 2] * y - sos[sc, 5] * out
                            y = out
                        uo[q, a] = y if gains[FILTERED] > 0.0 else row_u[a]
                dinit[b] = True
                has_last[b] = True
                _observer(vh_b, E_b, vf_b, uo, gains)
            else:
                bt[:, :] = 0.0      # kp sum (g - g*)
                alpha[:, :] = 0.0   # kd sum g-dot
                for m in range(M):
                    for a in range(d):
                        if not dinit[b]:
                            gd = 0.0
                        else:
                            gd = da * (g[m, a] - dx[b, m, a]) + db * dy[b, m, a]
                            if has_last[b] and ok[m] != last[b, m]:
                                gd = 0.0
                        dx[b, m, a] = g[m, a]
                        dy[b, m, a] = gd
                        if ok[m]:
                            bt[obs[m], a] += g[m, a] - gs[m, a]
                            alpha[obs[m], a] += gd
                    last[b, m] = ok[m]
                dinit[b] = True
                has_last[b] = True
                for q in range(nf):
                    for a in range(d):
                        row_u[a] = (gains[KP] * bt[q, a] + gains[KD] * alpha[q, a]) + v0d[a]
                    _saturate_row(row_u, d, amax)
                    for a in range(d):
                        u[b, q, a] = row_u[a]
            for gi in range(G):      # peak |u| per group: a NaN or inf row makes it inf
                best = 0.0
                bad_u = False
                for q in range(nf):
                    if flabels[q] != gi:
                        continue
                    s = 0.0
                    for a in range(d):
                        s += u[b, q, a] * u[b, q, a]
                    un = math.sqrt(s)
                    if not np.isfinite(un):
                        bad_u = True
                    elif un > best:
                        best = un
                if bad_u:
                    peak[b, gi] = math.inf
                elif best > peak[b, gi]:
                    peak[b, gi] = best
        if k % log_every == 0 or k == n_ctrl:
            row = k // log_every if k % log_every == 0 else n_ctrl // log_every + 1
            for i in range(n):
                for a in range(d):
                    P[row, b, i, a] = p[i, a]
                    V[row, b, i, a] = v[i, a]
            for q in range(nf):
                for a in range(d):
                    U[row, b, q, a] = u[b, q, a]
        if k == n_ctrl:
            break
        # plant: fixed-step RK4, u held, elementwise (every plant here acts per agent and axis)
        for s_ in range(n_sub):
            ts = t + s_ * dt
            ts3[0], ts3[1], ts3[2] = ts, ts + 0.5 * dt, ts + dt
            for z in range(3):
                tz = ts3[z]
                sn, cs = math.sin(tz), math.cos(tz)
                for a in range(d):
                    coef[z, a] = sn if a == 0 else (cs if a == 1 else sn ** 2)
                if f_kind == F_PERTURB:
                    pg3[z] = fpar[1] if tz <= fpar[0] else fpar[2]
                else:
                    pg3[z] = fpar[0]
            vg = fpar[3]
            h = dt
            for q in range(nf):
                for a in range(d):
                    uq = u[b, q, a]
                    bu = math.cos(uq) + uq if b_cos else uq
                    x0, w0 = pf[b, q, a], vf[b, q, a]
                    for z in range(3):   # d(t) at the stage times (inputs.RandomDisturbance's sum)
                        dz = 0.0
                        if ts3[z] > d_t0:
                            dz = d_bias[b, q, a]
                            for kk in range(n_terms):
                                dz = dz + d_amp[b, q, a, kk] * math.sin(d_omg[b, q, a, kk] * ts3[z] + d_phs[b, q, a, kk])
                        dd3[z] = dz
                    dd0, dd1, dd2 = dd3[0], dd3[1], dd3[2]
                    a1 = bu
                    if f_kind != F_NONE:
                        a1 = a1 + (pg3[0] * x0 + vg * w0 * coef[0, a])
                    a1 = a1 + dd0
                    x2, w2 = x0 + 0.5 * h * w0, w0 + 0.5 * h * a1
                    a2 = bu
                    if f_kind != F_NONE:
                        a2 = a2 + (pg3[1] * x2 + vg * w2 * coef[1, a])
                    a2 = a2 + dd1
                    x3, w3 = x0 + 0.5 * h * w2, w0 + 0.5 * h * a2
                    a3 = bu
                    if f_kind != F_NONE:
                        a3 = a3 + (pg3[1] * x3 + vg * w3 * coef[1, a])
                    a3 = a3 + dd1
                    x4, w4 = x0 + h * w3, w0 + h * a3
                    a4 = bu
                    if f_kind != F_NONE:
                        a4 = a4 + (pg3[2] * x4 + vg * w4 * coef[2, a])
                    a4 = a4 + dd2
                    pf[b, q, a] = x0 + h / 6.0 * (w0 + 2 * w2 + 2 * w3 + w4)
                    vf[b, q, a] = w0 + h / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)


def _advance_py(k0, k1, n_ctrl, n_sub, Tc, dt, log_every,
                lidx, fidx, obs, ei, nb, gs, labels, flabels, G,
                pl0, lv, lw,
                b_cos, f_kind, fpar, d_t0, d_bias, d_amp, d_omg, d_phs,
                noise_kind, noise_tab, noise_key, noise_sigma,
                law, gains, sos,
                pf, vf, u, vh, E, zi, dx, dy, dinit, last, has_last, order,
                peak, mind, P, V, U):
    for b in prange(pf.shape[0]):
        _run(b, k0, k1, n_ctrl, n_sub, Tc, dt, log_every,
             lidx, fidx, obs, ei, nb, gs, labels, flabels, G,
             pl0, lv, lw,
             b_cos, f_kind, fpar, d_t0, d_bias, d_amp, d_omg, d_phs,
             noise_kind, noise_tab, noise_key, noise_sigma,
             law, gains, sos,
             pf, vf, u, vh, E, zi, dx, dy, dinit, last, has_last, order,
             peak, mind, P, V, U)


advance_serial = njit(cache=True, fastmath=FAST)(_advance_py)
advance_parallel = njit(cache=True, parallel=True, fastmath=FAST)(_advance_py)
