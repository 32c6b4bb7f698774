"""The per-sample arithmetic of :class:`~compliance.identification.wrench.OnlineWrenchEstimator`,
compiled: one call per 1 kHz sample instead of about twenty numpy calls; and the observer's filters
over a recording whose samples have their own periods (a real arm's missed cycles), which no
constant-coefficient filter expresses.

At these sizes (7 joints, a 6x6 solve) numpy's per-call overhead, not the arithmetic, sets the cost;
pinocchio's calls stay outside. The compiled code is cached on disk next to this file (numba's
``cache=True``), so only the first process on a machine pays the compilation (a few seconds).
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: Rows of the state array ``st`` (N_ST, 7): the five torque columns the solve maps to wrenches
#: (payload stage, observer residual r, filtered friction torque, and the fast observer's residual
#: and filtered friction torque), then the previous sample's observer input u, momentum p,
#: friction torque and joint velocity (for the friction's lead).
ST_B0, ST_B1, ST_B2, ST_B3, ST_B4, ST_U_PREV, ST_P_PREV, ST_TF_PREV, ST_DQ_PREV = range(9)
N_ST = 9
#: Entries of the scalar array ``par``: observer factor a = 1 - K dt, K, K dt, dt (clipped), first
#: sample (1.0 or 0.0), mu^2 of the damped pseudo-inverse, 1 / v_smooth of the friction's tanh,
#: stage switches (dynamics, friction, transient; 1.0 or 0.0), the fast observer's factor
#: b = 1 - exp(-K_f h), the period h (s, unclipped), the transient switch-over's running-mean
#: factor 1 - exp(-h / window), c^2, whether the running mean is on (1.0 or 0.0) and the clip of
#: its input in squared scales, and the friction's Coulomb lead T (s).
P_A, P_K, P_KDT, P_STEP, P_FIRST, P_MU2, P_INV_VS, P_DYN, P_FRIC, P_TRN, P_BF, P_H, P_BV, P_C2, P_WIN, P_CLIP, P_LEAD = range(17)
N_PAR = 17
#: Rows of the transient stage's state ``tst`` (2, 6): the running mean of the fast-slow
#: difference squared, and the previous sample's squared difference.
TS_V, TS_PREV = range(2)


@njit(cache=True, nogil=True, fastmath=False)
def online_step(Jt, C, p, tau_J, g, dq, st, par, fric, mix, tscale, tst, bias, out):  # pragma: no cover - compiled
    """One sample: update the observer and friction filters in ``st`` and write the final wrench
    (before RFF) into ``out[0]`` and the payload stage into ``out[1]`` ((2, 6) N, N m).

    ``Jt`` (6, 7) TCP Jacobian (local world aligned), ``C`` (7, 7) Coriolis matrix, ``p`` (7,) the
    momentum M dq, ``tau_J`` (7,) measured torque, ``g`` (7,) gravity and payload torque, ``dq``
    (7,) rad/s; ``fric`` (2, 7) viscous and Coulomb coefficients; ``mix`` (6, 3) the weight of each
    torque column in each wrench axis; ``tscale`` (6,) the transient stage's switch-over scale per
    wrench axis (0: off there), ``tst`` (2, 6) its running state; ``bias`` (6,) the session bias.
    """
    n = 7
    dyn = par[P_DYN] != 0.0
    frc = par[P_FRIC] != 0.0
    trn = dyn and par[P_TRN] != 0.0
    first = par[P_FIRST] != 0.0
    a, k, k_dt, step = par[P_A], par[P_K], par[P_KDT], par[P_STEP]
    bf, h = par[P_BF], par[P_H]
    for j in range(n):
        st[ST_B0, j] = tau_J[j] - g[j]
    ncol = 1
    if dyn:
        ncol = 2
        for j in range(n):
            s = 0.0
            for i in range(n):
                s += dq[i] * C[i, j]  # (C^T dq)_j
            u = s + st[ST_B0, j]
            if first:
                st[ST_B1, j] = u  # at rest: r_0 = u_0
                st[ST_B3, j] = u
            else:  # r = a r + K (dt u_prev - (p - p_prev))
                st[ST_B1, j] = a * st[ST_B1, j] + k * ((st[ST_P_PREV, j] - p[j]) + step * st[ST_U_PREV, j])
                if trn:  # r_f += b (u_prev - (p - p_prev) / h - r_f)
                    rho = st[ST_U_PREV, j] - (p[j] - st[ST_P_PREV, j]) / h
                    st[ST_B3, j] += bf * (rho - st[ST_B3, j])
            st[ST_U_PREV, j] = u
            st[ST_P_PREV, j] = p[j]
        if frc:
            ncol = 3
            inv_vs = par[P_INV_VS]
            lead = par[P_LEAD]
            for j in range(n):
                v = dq[j]
                if lead != 0.0 and not first:  # the velocity T ahead, from the backward difference
                    v = dq[j] + lead * ((dq[j] - st[ST_DQ_PREV, j]) / h)
                st[ST_DQ_PREV, j] = dq[j]
                tf = fric[0, j] * dq[j] + fric[1, j] * np.tanh(v * inv_vs)
                if first:
                    st[ST_B2, j] = tf
                    st[ST_B4, j] = tf
                else:
                    st[ST_B2, j] = a * st[ST_B2, j] + k_dt * st[ST_TF_PREV, j]
                    st[ST_B4, j] += bf * (st[ST_TF_PREV, j] - st[ST_B4, j])
                st[ST_TF_PREV, j] = tf
    # W = (J J^T + mu^2 I)^-1 J B: Cholesky of the SPD 6x6, then two triangular solves per column
    L = np.empty((6, 6))
    for r in range(6):
        for c in range(r + 1):
            s = 0.0
            for j in range(n):
                s += Jt[r, j] * Jt[c, j]
            if r == c:
                s += par[P_MU2]
            L[r, c] = s
    for c in range(6):
        s = L[c, c]
        for m in range(c):
            s -= L[c, m] * L[c, m]
        d = np.sqrt(s)
        L[c, c] = d
        for r in range(c + 1, 6):
            s = L[r, c]
            for m in range(c):
                s -= L[r, m] * L[c, m]
            L[r, c] = s / d
    if trn:
        ncol = 5  # without friction its two columns stay zero
    W = np.empty((6, 5))
    for col in range(ncol):
        y = np.empty(6)
        for r in range(6):
            s = 0.0
            for j in range(n):
                s += Jt[r, j] * st[col, j]
            for m in range(r):
                s -= L[r, m] * y[m]
            y[r] = s / L[r, r]
        for r in range(5, -1, -1):
            s = y[r]
            for m in range(r + 1, 6):
                s -= L[m, r] * W[m, col]
            W[r, col] = s / L[r, r]
    for r in range(6):
        out[1, r] = W[r, 0]
        if dyn:
            s = 0.0
            for col in range(min(ncol, 3)):
                s += W[r, col] * mix[r, col]
            if trn and tscale[r] > 0.0:  # the fast observer where it parts from the slow one
                d = mix[r, 1] * (W[r, 3] - W[r, 1]) + mix[r, 2] * (W[r, 4] - W[r, 2])
                s2 = tscale[r] * tscale[r]
                if par[P_WIN] != 0.0:  # the switch-over rises while the difference stays large
                    d2 = min(d * d, par[P_CLIP] * s2)
                    if first:
                        tst[TS_V, r] = d2
                    else:
                        tst[TS_V, r] += par[P_BV] * (tst[TS_PREV, r] - tst[TS_V, r])
                    tst[TS_PREV, r] = d2
                    if abs(s + d) >= abs(s):  # only where the fast one reads more force (s: before the bias)
                        s2 += par[P_C2] * tst[TS_V, r]
                s += -np.expm1(-0.5 * d * d / s2) * d
            out[0, r] = s - bias[r]
        else:
            out[0, r] = W[r, 0] - bias[r]


@njit(cache=True, nogil=True)
def varstep_lowpass(x, h, k, exact, out):  # pragma: no cover - compiled
    """The observers' low-pass over samples with their own periods: ``y_0 = x_0``,
    ``y_i = y_{i-1} + b_i (x_{i-1} - y_{i-1})``, ``b_i = k h_i`` (the slow observer's Euler step) or
    ``1 - exp(-k h_i)`` with ``exact`` (the fast one's); ``x`` (N, d), ``h`` (N,) s (``h_0`` unused),
    ``k`` 1/s; writes ``out`` (N, d)."""
    n, d = x.shape
    if n == 0:
        return
    for j in range(d):
        out[0, j] = x[0, j]
    for i in range(1, n):
        b = -np.expm1(-k * h[i]) if exact else k * h[i]
        for j in range(d):
            out[i, j] = (1.0 - b) * out[i - 1, j] + b * x[i - 1, j]


@njit(cache=True, nogil=True)
def varstep_observer(u, p, h, k, exact, out):  # pragma: no cover - compiled
    """Momentum-observer residual over samples with their own periods, as the online update:
    ``r_0 = u_0``; the slow observer's ``r_i = (1 - k h_i) r_{i-1} + k (h_i u_{i-1} - (p_i - p_{i-1}))``,
    or with ``exact`` the fast one's ``r_i = r_{i-1} + b_i (u_{i-1} - (p_i - p_{i-1}) / h_i - r_{i-1})``,
    ``b_i = 1 - exp(-k h_i)``; ``u`` (N, 7) the observer input, ``p`` (N, 7) the momentum, ``h`` (N,) s;
    writes ``out`` (N, 7)."""
    n, d = u.shape
    if n == 0:
        return
    for j in range(d):
        out[0, j] = u[0, j]
    for i in range(1, n):
        if exact:
            b = -np.expm1(-k * h[i])
            for j in range(d):
                rho = u[i - 1, j] - (p[i, j] - p[i - 1, j]) / h[i]
                out[i, j] = out[i - 1, j] + b * (rho - out[i - 1, j])
        else:
            a = 1.0 - k * h[i]
            for j in range(d):
                out[i, j] = a * out[i - 1, j] + k * (h[i] * u[i - 1, j] - (p[i, j] - p[i - 1, j]))
