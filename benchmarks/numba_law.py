"""The follower's compiled step written for numba instead of Cython — measured and dropped
(benchmarks/README.md "Compiled kernels: the choice"; benchmarks/compute.py --choice times
it beside the Cython build when numba is installed).  The same formulas, in the same
order, as zflock/core/_kernels.pyx ``_law_one`` and with the same buffer layouts
(zflock/core/kernels.py), so it gives the same floats; it is not used by zflock.
"""
import math
import os

os.environ.setdefault("NUMBA_DISABLE_INTEL_SVML", "1")

import numpy as np  # noqa: E402
from numba import njit  # noqa: E402

MODEL_LVLH, MODEL_DOUBLE_INTEGRATOR, MODEL_DAMPED, MODEL_ARM = 1, 2, 3, 4
POTENTIAL_PAPER, POTENTIAL_SMOOTH = 1, 2
LAW_A, LAW_B, LAW_C = 0, 1, 2
SIGN_SGN, SIGN_TANH = 0, 1
I_LAW, I_SIGN, I_MODEL, I_POT, I_P, I_NPAR, I_N = range(7)
F_DT, F_GAMMA, F_ALPHA, F_TANH, F_DEADZONE, F_GAMMA1, F_GAMMA2 = range(7)
F_MODEL, F_POT, F_GAMMA_MAT = 7, 11, 16
MODEL_PARAMS, POTENTIAL_PARAMS = 4, 5

_JIT = dict(cache=True, nogil=True, error_model="numpy", boundscheck=False)

def state_size(n: int, p: int, n_params: int) -> int:
    """Floats of one follower's state buffer."""
    return p + n_params + 2 * (n + 1) + 1


def output_size(n: int, p: int, n_params: int) -> int:
    """Floats of one follower's output (ctrl) buffer."""
    return 4 * p + n_params + n + 2


# ----------------------------------------------------------------------------- potentials


@njit(**_JIT)
def _slope(code, pp, d, initially_connected):
    """dV/dd at distance d (potentials.*.slope)."""
    db = pp[0]
    R = pp[1]
    kf = pp[2]
    if code == POTENTIAL_SMOOTH and not initially_connected:
        if d >= R:
            return 0.0
        if d == 0.0:
            return -math.inf
        r = R - d
        r0 = R - db
        return kf * (d - db) * (r * r) / (d * (r0 * r0))
    e = d - db
    if e <= 0.0:
        return kf * e / d if d != 0.0 else -math.inf
    y = d - R
    if initially_connected:
        return pp[3] * e / (y * y) if y < 0.0 else math.inf
    return kf * math.cos(pp[4] * e) if y <= 0.0 else 0.0


# ----------------------------------------------------------------------------- models


@njit(**_JIT)
def _g0_lvlh(mp, x, y, z, g):
    """models.LVLHSpacecraft._g0_point into g (3,)."""
    r0 = mp[0]
    n0sq = mp[1]
    xr = x / r0
    rho2 = (x * x + y * y + z * z) / (r0 * r0)
    L = math.log1p(2.0 * xr + rho2)
    em = math.expm1(-1.5 * L)
    g[0] = (r0 * math.expm1(math.log1p(xr) - 1.5 * L) - x) * n0sq
    g[1] = y * em * n0sq
    g[2] = (z * em + z) * n0sq


@njit(**_JIT)
def _regressor(code, mp, q, qd, x, y, Y):
    """Y(q, q̇, x, y) into Y (p, pθ) (models.<Model>.regressor_point)."""
    p = q.shape[0]
    if code == MODEL_LVLH:
        g = np.empty(3)
        _g0_lvlh(mp, q[0], q[1], q[2], g)
        n2 = 2.0 * mp[2]
        Y[0, 0] = x[0] + -n2 * y[1] + g[0]
        Y[1, 0] = x[1] + n2 * y[0] + g[1]
        Y[2, 0] = x[2] + 0.0 * y[2] + g[2]
    elif code == MODEL_DOUBLE_INTEGRATOR:
        for c in range(p):
            Y[c, 0] = x[c]
    elif code == MODEL_DAMPED:
        for c in range(p):
            Y[c, 0] = x[c]
            Y[c, 1] = y[c]
    else:  # MODEL_ARM
        q1 = q[0]
        q2 = q[1]
        qd1 = qd[0]
        qd2 = qd[1]
        x1 = x[0]
        x2 = x[1]
        y1 = y[0]
        y2 = y[1]
        c2 = math.cos(q2)
        s2 = math.sin(q2)
        c12 = math.cos(q1 + q2)
        Y[0, 0] = x1
        Y[0, 1] = x2
        Y[0, 2] = c2 * (2.0 * x1 + x2) - s2 * (qd2 * y1 + (qd1 + qd2) * y2)
        Y[0, 3] = math.cos(q1)
        Y[0, 4] = c12
        Y[1, 0] = 0.0
        Y[1, 1] = x1 + x2
        Y[1, 2] = c2 * x1 + s2 * qd1 * y1
        Y[1, 3] = 0.0
        Y[1, 4] = c12


# ----------------------------------------------------------------------------- the law


@njit(**_JIT)
def _sg(sign, k, x):
    if sign == SIGN_TANH:
        return math.tanh(k * x)
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


@njit(**_JIT)
def _law_step_one(icfg, fcfg, k, q, qd, ids, rel_q, rel_qd, state, new_state, out):
    """One follower's round (agent/law.py ``_rates`` and ``agent_step``): u_i(t_k) and
    the telemetry into ``out``, the state at t_{k+1} into ``new_state``."""
    law = icfg[I_LAW]
    sign = icfg[I_SIGN]
    p = icfg[I_P]
    npar = icfg[I_NPAR]
    n1 = icfg[I_N] + 1
    o_th = p
    o_al = p + npar
    o_be = o_al + n1
    o_in = o_be + 1
    if k == 0:  # round 0 fixes each pair's potential family
        for j in range(n1):
            new_state[o_in + j] = 0.0
        for r in range(ids.shape[0]):
            new_state[o_in + ids[r]] = 1.0
    else:
        for j in range(n1):
            new_state[o_in + j] = state[o_in + j]
    pcode = icfg[I_POT]
    pp = fcfg[F_POT:F_POT + POTENTIAL_PARAMS]
    # P_i = Σ_j (q_i − q_j) V'_ij(d_ij) / d_ij
    P = np.zeros(p)
    for r in range(ids.shape[0]):
        ss = 0.0
        for c in range(p):
            ss += rel_q[r, c] * rel_q[r, c]
        d = math.sqrt(ss)
        w = _slope(pcode, pp, d, new_state[o_in + ids[r]] != 0.0) / d
        for c in range(p):
            P[c] += rel_q[r, c] * w
    # out = u ‖ v ‖ v̇ ‖ s ‖ θ̂ ‖ α ‖ β
    o_vd = 2 * p
    o_s = 3 * p
    for c in range(p):
        out[p + c] = state[c]
        out[o_s + c] = qd[c] - state[c]
    beta = state[o_be]
    beta_dot = 0.0
    for j in range(n1):
        new_state[o_al + j] = 0.0  # α̇ until the update below
    u_hat = np.empty(p)
    S = np.zeros(p)
    if law == LAW_A:
        for r in range(rel_qd.shape[0]):
            for c in range(p):
                S[c] += rel_qd[r, c]
        g = fcfg[F_GAMMA]
        for c in range(p):
            vd = -P[c] - g * S[c]
            out[o_vd + c] = vd
            u_hat[c] = vd
    else:
        kt = fcfg[F_TANH]
        if law == LAW_B:
            a = fcfg[F_ALPHA]
            for r in range(rel_qd.shape[0]):
                for c in range(p):
                    S[c] += _sg(sign, kt, rel_qd[r, c])
            for c in range(p):
                vd = -P[c] - a * S[c]
                out[o_vd + c] = vd
                u_hat[c] = vd - a * _sg(sign, kt, out[o_s + c])
        else:  # LAW_C
            dz = fcfg[F_DEADZONE]
            g1 = fcfg[F_GAMMA1]
            for r in range(ids.shape[0]):
                j = ids[r]
                a = state[o_al + j]
                l1 = 0.0
                for c in range(p):
                    x = rel_qd[r, c]
                    S[c] += a * _sg(sign, kt, x)
                    l1 += abs(x)
                new_state[o_al + j] = g1 * (0.0 if (dz > 0.0 and l1 < dz) else l1)
            s_l1 = 0.0
            for c in range(p):
                vd = -P[c] - S[c]
                out[o_vd + c] = vd
                u_hat[c] = vd - beta * _sg(sign, kt, out[o_s + c])
            for c in range(p):
                s_l1 += abs(out[o_s + c])
            beta_dot = 0.0 if s_l1 < dz else fcfg[F_GAMMA2] * s_l1
    Y = np.empty((p, npar))
    _regressor(icfg[I_MODEL], fcfg[F_MODEL:F_MODEL + MODEL_PARAMS], q, qd, out[o_vd:o_vd + p], state[0:p], Y)
    for c in range(p):
        acc = u_hat[c]
        for m in range(npar):
            acc += Y[c, m] * state[o_th + m]
        out[c] = acc
    Yts = np.zeros(npar)
    for c in range(p):
        sc = out[o_s + c]
        for m in range(npar):
            Yts[m] += Y[c, m] * sc
    dt = fcfg[F_DT]
    o_out_th = 4 * p
    o_out_al = 4 * p + npar
    for m in range(npar):
        acc = 0.0
        for l in range(npar):
            acc += fcfg[F_GAMMA_MAT + m * npar + l] * Yts[l]
        th = state[o_th + m]
        out[o_out_th + m] = th
        new_state[o_th + m] = th + dt * -acc
    for c in range(p):
        new_state[c] = state[c] + dt * out[o_vd + c]
    for j in range(n1):
        a = state[o_al + j]
        out[o_out_al + j] = a
        new_state[o_al + j] = a + dt * new_state[o_al + j]
    out[o_out_al + n1] = beta
    new_state[o_be] = beta + dt * beta_dot


@njit(**_JIT)
def law_step(icfg, fcfg, k, follower_id, ids, meas, state, new_state, out):
    """One follower's round on its flat buffers (layouts in the module docstring)."""
    p = icfg[I_P]
    nk = ids.shape[0]
    lo = 2 * p
    mid = lo + nk * p
    _law_step_one(icfg, fcfg, k, meas[0:p], meas[p:lo], ids, meas[lo:mid].reshape((nk, p)),
                  meas[mid:mid + nk * p].reshape((nk, p)), state, new_state, out)


