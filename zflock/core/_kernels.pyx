# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""Compiled kernels of the per-round path: the physics (typed Cython; built by ``pip
install -e .``, see setup.py; zflock/core/kernels.py is the Python face and says what each
one is) — the models, the potentials, the follower's law, the plant's RK4, the neighbour
search, and α by rows.  No message framing: that is the network shell's extension
(zflock/net/_codec.pyx), which reaches the follower's kernel through _kernels.pxd.

Each kernel is the same formula as the Python/numpy form it stands in for, written
operation for operation in the same order, with the C library's sqrt, tanh, cos, sin,
log1p and expm1 (the functions CPython's ``math`` calls): the follower's step gives the
float implementation's results bit for bit.  No fast-math, no FMA contraction
(``-ffp-contract=off``), IEEE division (``cdivision``: x/0 is ±inf, as numpy).
"""
from libc.math cimport sqrt, tanh, cos, sin, log1p, expm1, fabs, floor, INFINITY, isfinite
from libc.stdint cimport int64_t, uint64_t
from libc.stdlib cimport calloc, malloc, realloc, free, qsort
from libc.string cimport memcpy
from cpython.buffer cimport PyObject_GetBuffer, PyBuffer_Release, PyBUF_SIMPLE, PyBUF_C_CONTIGUOUS, PyBUF_FORMAT
from cpython.bytes cimport PyBytes_FromStringAndSize, PyBytes_AS_STRING
from cpython.float cimport PyFloat_AsDouble

import numpy as np

cdef extern from *:
    """
    #ifndef ZFLOCK_KERNELS_SHA256
    #define ZFLOCK_KERNELS_SHA256 ""
    #endif
    """
    const char* ZFLOCK_KERNELS_SHA256

SOURCE_SHA256 = ZFLOCK_KERNELS_SHA256.decode()
"""SHA-256 of the sources this module was built from (this .pyx and _kernels.pxd; setup.py
passes it in): the Python face refuses a build older than its sources."""

# the codes and slots are the enum of _kernels.pxd; zflock/core/kernels.py holds the same numbers (and checks them)
CONSTANTS = dict(MAX_P=MAX_P, MAX_NPAR=MAX_NPAR, MODEL_LVLH=MODEL_LVLH, MODEL_DOUBLE_INTEGRATOR=MODEL_DOUBLE_INTEGRATOR,
                 MODEL_DAMPED=MODEL_DAMPED, MODEL_ARM=MODEL_ARM, POTENTIAL_PAPER=POTENTIAL_PAPER,
                 POTENTIAL_SMOOTH=POTENTIAL_SMOOTH, LAW_A=LAW_A, LAW_B=LAW_B, LAW_C=LAW_C, SIGN_SGN=SIGN_SGN,
                 SIGN_TANH=SIGN_TANH, ICFG_SIZE=ICFG_SIZE, F_DT=F_DT, F_GAMMA=F_GAMMA, F_ALPHA=F_ALPHA, F_TANH=F_TANH,
                 F_DEADZONE=F_DEADZONE, F_GAMMA1=F_GAMMA1, F_GAMMA2=F_GAMMA2, F_MODEL=F_MODEL, F_POT=F_POT,
                 F_GAMMA_MAT=F_GAMMA_MAT)


# ----------------------------------------------------------------------------- potentials

cdef inline double _slope(int code, const double* pp, double d, bint initially_connected) noexcept nogil:
    """dV/dd at distance d (potentials.PaperPotential.slope, SmoothPotential.slope)."""
    cdef double db = pp[0], R = pp[1], kf = pp[2], e, y, r, r0
    if code == POTENTIAL_SMOOTH and not initially_connected:
        if d >= R:
            return 0.0
        if d == 0.0:
            return -INFINITY
        r = R - d
        r0 = R - db
        return kf * (d - db) * (r * r) / (d * (r0 * r0))
    e = d - db
    if e <= 0.0:
        return kf * e / d if d != 0.0 else -INFINITY
    y = d - R
    if initially_connected:
        return pp[3] * e / (y * y) if y < 0.0 else INFINITY
    return kf * cos(pp[4] * e) if y <= 0.0 else 0.0


# ----------------------------------------------------------------------------- models

cdef inline void _g0_lvlh(const double* mp, double x, double y, double z, double* g) noexcept nogil:
    """models.LVLHSpacecraft._g0_point / _g0."""
    cdef double r0 = mp[0], n0sq = mp[1]
    cdef double xr = x / r0
    cdef double rho2 = (x * x + y * y + z * z) / (r0 * r0)
    cdef double L = log1p(2.0 * xr + rho2)
    cdef double em = expm1(-1.5 * L)
    g[0] = (r0 * expm1(log1p(xr) - 1.5 * L) - x) * n0sq
    g[1] = y * em * n0sq
    g[2] = (z * em + z) * n0sq


cdef inline void _regressor(int code, const double* mp, int p, int npar, const double* q, const double* qd,
                            const double* x, const double* y, double* Y) noexcept nogil:
    """Y(q, q̇, x, y) into Y (p × pθ, row-major) (models.<Model>.regressor_point)."""
    cdef double g[3]
    cdef double n2, c2, s2, c12
    cdef int c
    if code == MODEL_LVLH:
        _g0_lvlh(mp, q[0], q[1], q[2], g)
        n2 = 2.0 * mp[2]
        Y[0] = x[0] + -n2 * y[1] + g[0]
        Y[1] = x[1] + n2 * y[0] + g[1]
        Y[2] = x[2] + 0.0 * y[2] + g[2]
    elif code == MODEL_DOUBLE_INTEGRATOR:
        for c in range(p):
            Y[c] = x[c]
    elif code == MODEL_DAMPED:
        for c in range(p):
            Y[2 * c] = x[c]
            Y[2 * c + 1] = y[c]
    else:  # MODEL_ARM
        c2 = cos(q[1])
        s2 = sin(q[1])
        c12 = cos(q[0] + q[1])
        Y[0] = x[0]
        Y[1] = x[1]
        Y[2] = c2 * (2.0 * x[0] + x[1]) - s2 * (qd[1] * y[0] + (qd[0] + qd[1]) * y[1])
        Y[3] = cos(q[0])
        Y[4] = c12
        Y[5] = 0.0
        Y[6] = x[0] + x[1]
        Y[7] = c2 * x[0] + s2 * qd[0] * y[0]
        Y[8] = 0.0
        Y[9] = c12


cdef inline void _accel(int code, const double* mp, int p, const double* q, const double* qd, const double* u,
                        const double* th, double* out) noexcept nogil:
    """q̈ solving (EL-dyn) for one follower (models.<Model>.acceleration)."""
    cdef double g[3]
    cdef double m, cd, t1, t2, t3, t4, t5, q1, q2, qd1, qd2, c2, s2, c12, h, b1, b2, m11, m12, det
    cdef int c
    if code == MODEL_LVLH:
        _g0_lvlh(mp, q[0], q[1], q[2], g)
        m = th[0]
        out[0] = u[0] / m - qd[1] * (-2.0 * mp[2]) - g[0]
        out[1] = u[1] / m - qd[0] * (2.0 * mp[2]) - g[1]
        out[2] = u[2] / m - qd[2] * 0.0 - g[2]
    elif code == MODEL_DOUBLE_INTEGRATOR:
        m = th[0]
        for c in range(p):
            out[c] = u[c] / m
    elif code == MODEL_DAMPED:
        m = th[0]
        cd = th[1]
        for c in range(p):
            out[c] = (u[c] - cd * qd[c]) / m
    else:  # MODEL_ARM
        t1 = th[0]
        t2 = th[1]
        t3 = th[2]
        t4 = th[3]
        t5 = th[4]
        q1 = q[0]
        q2 = q[1]
        qd1 = qd[0]
        qd2 = qd[1]
        c2 = cos(q2)
        s2 = sin(q2)
        c12 = cos(q1 + q2)
        h = t3 * s2
        b1 = u[0] + h * (qd2 * qd1 + (qd1 + qd2) * qd2) - t4 * cos(q1) - t5 * c12
        b2 = u[1] - h * qd1 * qd1 - t5 * c12
        m11 = t1 + 2.0 * t3 * c2
        m12 = t2 + t3 * c2
        det = m11 * t2 - m12 * m12
        out[0] = (t2 * b1 - m12 * b2) / det
        out[1] = (m11 * b2 - m12 * b1) / det


# ----------------------------------------------------------------------------- the law

cdef inline double _sg(int sign, double k, double x) noexcept nogil:
    if sign == SIGN_TANH:
        return tanh(k * x)
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


cdef void _law_one(const int64_t* icfg, const double* fcfg, int64_t k, const double* q, const double* qd,
                   int nk, const int64_t* ids, const double* rel_q, const double* rel_qd,
                   const double* state, double* new_state, double* out) noexcept nogil:
    """One follower's round (agent/law.py ``_rates`` and the forward-Euler update): u_i(t_k)
    and the telemetry into ``out``, the state at t_{k+1} into ``new_state``.  Reads only
    ``state`` and the measurement; ids are checked by the callers."""
    cdef int law = <int>icfg[I_LAW], sign = <int>icfg[I_SIGN], p = <int>icfg[I_P], npar = <int>icfg[I_NPAR]
    cdef int n1 = <int>icfg[I_N] + 1
    cdef int o_th = p, o_al = p + npar, o_be = p + npar + n1, o_in = p + npar + n1 + 1
    cdef int o_vd = 2 * p, o_s = 3 * p, o_out_th = 4 * p, o_out_al = 4 * p + npar
    cdef int pcode = <int>icfg[I_POT]
    cdef const double* pp = fcfg + F_POT
    cdef double P[MAX_P]
    cdef double S[MAX_P]
    cdef double u_hat[MAX_P]
    cdef double Y[MAX_P * MAX_NPAR]
    cdef double Yts[MAX_NPAR]
    cdef double ss, d, w, a, l1, x, vd, beta, beta_dot = 0.0, s_l1, kt, dz, g1, acc, dt, th, gam
    cdef int r, c, j, m, l
    # which pairs were neighbours at round 0 (fixes each pair's potential family)
    if k == 0:
        for j in range(n1):
            new_state[o_in + j] = 0.0
        for r in range(nk):
            new_state[o_in + ids[r]] = 1.0
    else:
        for j in range(n1):
            new_state[o_in + j] = state[o_in + j]
    # P_i = Σ_j (q_i − q_j) V'_ij(d_ij) / d_ij
    for c in range(p):
        P[c] = 0.0
        S[c] = 0.0
    for r in range(nk):
        ss = 0.0
        for c in range(p):
            ss = ss + rel_q[r * p + c] * rel_q[r * p + c]
        d = sqrt(ss)
        w = _slope(pcode, pp, d, new_state[o_in + ids[r]] != 0.0) / d
        for c in range(p):
            P[c] = P[c] + rel_q[r * p + c] * w
    # out = u ‖ v ‖ v̇ ‖ s ‖ θ̂ ‖ α ‖ β
    for c in range(p):
        out[p + c] = state[c]
        out[o_s + c] = qd[c] - state[c]
    beta = state[o_be]
    for j in range(n1):
        new_state[o_al + j] = 0.0  # holds α̇ until the update below
    if law == LAW_A:
        for r in range(nk):
            for c in range(p):
                S[c] = S[c] + rel_qd[r * p + c]
        gam = fcfg[F_GAMMA]
        for c in range(p):
            vd = -P[c] - gam * S[c]
            out[o_vd + c] = vd
            u_hat[c] = vd
    else:
        kt = fcfg[F_TANH]
        if law == LAW_B:
            a = fcfg[F_ALPHA]
            for r in range(nk):
                for c in range(p):
                    S[c] = S[c] + _sg(sign, kt, rel_qd[r * p + c])
            for c in range(p):
                vd = -P[c] - a * S[c]
                out[o_vd + c] = vd
                u_hat[c] = vd - a * _sg(sign, kt, out[o_s + c])
        else:  # LAW_C
            dz = fcfg[F_DEADZONE]
            g1 = fcfg[F_GAMMA1]
            for r in range(nk):
                j = <int>ids[r]
                a = state[o_al + j]
                l1 = 0.0
                for c in range(p):
                    x = rel_qd[r * p + c]
                    S[c] = S[c] + a * _sg(sign, kt, x)
                    l1 = l1 + fabs(x)
                new_state[o_al + j] = g1 * (0.0 if (dz > 0.0 and l1 < dz) else l1)
            for c in range(p):
                vd = -P[c] - S[c]
                out[o_vd + c] = vd
                u_hat[c] = vd - beta * _sg(sign, kt, out[o_s + c])
            s_l1 = 0.0
            for c in range(p):
                s_l1 = s_l1 + fabs(out[o_s + c])
            beta_dot = 0.0 if s_l1 < dz else fcfg[F_GAMMA2] * s_l1
    # u = û + Y θ̂,  θ̂̇ = −Γ Yᵀ s,  Y = Y(q, q̇, v̇, v)
    _regressor(<int>icfg[I_MODEL], fcfg + F_MODEL, p, npar, q, qd, out + o_vd, state, Y)
    for c in range(p):
        acc = u_hat[c]
        for m in range(npar):
            acc = acc + Y[c * npar + m] * state[o_th + m]
        out[c] = acc
    for m in range(npar):
        Yts[m] = 0.0
    for c in range(p):
        x = out[o_s + c]
        for m in range(npar):
            Yts[m] = Yts[m] + Y[c * npar + m] * x
    dt = fcfg[F_DT]
    for m in range(npar):
        acc = 0.0
        for l in range(npar):
            acc = acc + fcfg[F_GAMMA_MAT + m * npar + l] * Yts[l]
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


cdef int _check_cfg(const int64_t[::1] icfg, Py_ssize_t fcfg_len) except -1:
    if icfg.shape[0] != ICFG_SIZE:
        raise ValueError(f"icfg has {icfg.shape[0]} entries, expected {ICFG_SIZE}")
    cdef int64_t p = icfg[I_P], npar = icfg[I_NPAR]
    if not (1 <= p <= MAX_P and 1 <= npar <= MAX_NPAR and icfg[I_N] >= 1):
        raise ValueError(f"p = {p}, pθ = {npar}, n = {icfg[I_N]} outside what the kernel holds")
    if fcfg_len != F_GAMMA_MAT + npar * npar:
        raise ValueError(f"fcfg has {fcfg_len} entries, expected {F_GAMMA_MAT + npar * npar}")
    if icfg[I_MODEL] == MODEL_LVLH and p != 3 or icfg[I_MODEL] == MODEL_ARM and (p != 2 or npar != 5) \
            or icfg[I_MODEL] == MODEL_DAMPED and npar != 2 or icfg[I_MODEL] == MODEL_DOUBLE_INTEGRATOR and npar != 1 \
            or not (MODEL_LVLH <= icfg[I_MODEL] <= MODEL_ARM):
        raise ValueError(f"model code {icfg[I_MODEL]} does not fit p = {p}, pθ = {npar}")
    return 0


cdef int _check_ids(const int64_t* ids, Py_ssize_t nk, int64_t n, int64_t self_id) except -1:
    cdef Py_ssize_t r
    for r in range(nk):
        if ids[r] < 0 or ids[r] > n or ids[r] == self_id:
            raise ValueError(f"neighbour id {ids[r]} outside 0..{n} or the follower itself")
    return 0


cdef int _read_f8(object obj, double* dst, Py_ssize_t n, str name) except -1:
    """Copy n float64 from ``obj`` (bytes, or a C-contiguous float64 buffer such as a numpy
    array) into dst; anything else, or another length, is a ValueError."""
    cdef Py_buffer view
    cdef int flags = PyBUF_SIMPLE if type(obj) is bytes else PyBUF_C_CONTIGUOUS | PyBUF_FORMAT
    PyObject_GetBuffer(obj, &view, flags)
    try:
        if type(obj) is not bytes:
            fmt = (<bytes>view.format).decode() if view.format != NULL else "B"
            if view.itemsize != 8 or fmt not in ("d", "<d", "=d"):
                raise ValueError(f"{name} must hold float64, got format {fmt!r}")
        if view.len != 8 * n:
            raise ValueError(f"{name} has {view.len // 8} floats, expected {n}")
        if n:
            memcpy(dst, view.buf, 8 * n)
    finally:
        PyBuffer_Release(&view)
    return 0


cdef Py_ssize_t _read_ids(object ids, int64_t* dst, Py_ssize_t cap) except -1:
    """Neighbour ids from a list/tuple of ints or an int64 buffer; returns how many."""
    cdef Py_buffer view
    cdef Py_ssize_t nk, r
    if isinstance(ids, (list, tuple)):
        nk = len(ids)
        if nk > cap:
            raise ValueError(f"{nk} neighbour ids, at most {cap}")
        for r in range(nk):
            dst[r] = <int64_t>(<object>ids[r]).__index__()
        return nk
    PyObject_GetBuffer(ids, &view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT)
    try:
        fmt = (<bytes>view.format).decode() if view.format != NULL else "B"
        if view.itemsize != 8 or fmt not in ("l", "q", "<l", "<q", "=l", "=q"):
            raise ValueError(f"neighbour ids must be int64, got format {fmt!r}")
        nk = view.len // 8
        if nk > cap:
            raise ValueError(f"{nk} neighbour ids, at most {cap}")
        if nk:
            memcpy(dst, view.buf, 8 * nk)
    finally:
        PyBuffer_Release(&view)
    return nk


cdef void _read_rows(object rows, double* dst, Py_ssize_t nk, Py_ssize_t p) except *:
    cdef Py_ssize_t r, c
    if len(rows) != nk:
        raise ValueError(f"{len(rows)} rows of relative states for {nk} neighbours")
    for r in range(nk):
        row = rows[r]
        if len(row) != p:
            raise ValueError(f"a relative state of {len(row)} components, expected {p}")
        for c in range(p):
            dst[r * p + c] = PyFloat_AsDouble(row[c])


cdef class FollowerKernel:
    """One follower's compiled law (``law_step`` of zflock/core/kernels.py): built once
    from its (icfg, fcfg), then one call per round.  The state and the answer are bytes
    (native float64, the layouts of kernels.py): immutable values, and on a
    little-endian host the answer is the wire's ctrl block itself.  Its attributes and
    ``_run`` are declared in _kernels.pxd (the network shell's fused round uses them)."""

    def __cinit__(self, const int64_t[::1] icfg not None, const double[::1] fcfg not None):
        self.fcfg = NULL
        self.ids = NULL
        self.meas = NULL
        self.state = NULL
        _check_cfg(icfg, fcfg.shape[0])
        cdef Py_ssize_t i
        for i in range(ICFG_SIZE):
            self.icfg[i] = icfg[i]
        self.p, self.n_params, self.n = icfg[I_P], icfg[I_NPAR], icfg[I_N]
        self.state_size = self.p + self.n_params + 2 * (self.n + 1) + 1
        self.output_size = 4 * self.p + self.n_params + self.n + 2
        self.fcfg = <double*>malloc(fcfg.shape[0] * sizeof(double))
        self.ids = <int64_t*>malloc((self.n + 1) * sizeof(int64_t))
        self.meas = <double*>malloc((2 + 2 * (self.n + 1)) * self.p * sizeof(double))
        self.state = <double*>malloc(self.state_size * sizeof(double))
        if self.fcfg == NULL or self.ids == NULL or self.meas == NULL or self.state == NULL:
            raise MemoryError()
        for i in range(fcfg.shape[0]):
            self.fcfg[i] = fcfg[i]

    def __dealloc__(self):
        free(self.fcfg)
        free(self.ids)
        free(self.meas)
        free(self.state)

    cdef tuple _run(self, int64_t k, int64_t follower_id, Py_ssize_t nk, object state):
        _check_ids(self.ids, nk, self.n, follower_id)
        _read_f8(state, self.state, self.state_size, "state")
        new = PyBytes_FromStringAndSize(NULL, self.state_size * 8)
        out = PyBytes_FromStringAndSize(NULL, self.output_size * 8)
        cdef double* newp = <double*>PyBytes_AS_STRING(new)
        cdef double* outp = <double*>PyBytes_AS_STRING(out)
        cdef Py_ssize_t p = self.p
        with nogil:
            _law_one(self.icfg, self.fcfg, k, self.meas, self.meas + p, <int>nk, self.ids, self.meas + 2 * p,
                     self.meas + 2 * p + nk * p, self.state, newp, outp)
        return new, out

    def step(self, int64_t k, int64_t follower_id, ids, meas, state):
        """(state at t_{k+1}, answer) from the state at t_k and the measurement as its flat
        block q ‖ q̇ ‖ rel_q ‖ rel_q̇ (bytes or a float64 array) and its neighbour ids."""
        cdef Py_ssize_t nk = _read_ids(ids, self.ids, self.n)
        _read_f8(meas, self.meas, 2 * self.p + 2 * nk * self.p, "measurement block")
        return self._run(k, follower_id, nk, state)

    def step_fields(self, int64_t k, int64_t follower_id, ids, q, qd, rel_q, rel_qd, state):
        """``step`` from the measurement's fields as sequences of floats (the wire's tuples)."""
        cdef Py_ssize_t nk = _read_ids(ids, self.ids, self.n), c, p = self.p
        if len(q) != p or len(qd) != p:
            raise ValueError(f"q and qd must have {p} components")
        for c in range(p):
            self.meas[c] = PyFloat_AsDouble(q[c])
            self.meas[p + c] = PyFloat_AsDouble(qd[c])
        _read_rows(rel_q, self.meas + 2 * p, nk, p)
        _read_rows(rel_qd, self.meas + 2 * p + nk * p, nk, p)
        return self._run(k, follower_id, nk, state)


def law_step_all(const int64_t[:, ::1] icfg, const double[:, ::1] fcfg, int64_t k, const double[:, ::1] q,
                 const double[:, ::1] qd, const int64_t[::1] offsets, const int64_t[::1] cols,
                 const double[:, ::1] rel_q, const double[:, ::1] rel_qd, const double[:, ::1] states,
                 double[:, ::1] new_states, double[:, ::1] out):
    """Every follower's round, follower i on row i−1 (the in-process run): the same
    ``_law_one`` as ``law_step``, on the plant's stacked measurement (follower i's
    neighbours are cols[offsets[i−1]:offsets[i]], its relative states the same rows of
    rel_q, rel_qd)."""
    cdef Py_ssize_t n = q.shape[0], i
    if n == 0:
        return
    _check_cfg(icfg[0], fcfg.shape[1])
    cdef int64_t p = icfg[0, I_P], npar = icfg[0, I_NPAR], nn = icfg[0, I_N]
    cdef Py_ssize_t E = cols.shape[0]
    if (icfg.shape[0] != n or fcfg.shape[0] != n or qd.shape[0] != n or q.shape[1] != p or qd.shape[1] != p
            or offsets.shape[0] != n + 1 or offsets[0] != 0 or offsets[n] != E or rel_q.shape[0] != E
            or rel_qd.shape[0] != E or (E and (rel_q.shape[1] != p or rel_qd.shape[1] != p))
            or states.shape[0] != n or new_states.shape[0] != n or out.shape[0] != n
            or states.shape[1] != p + npar + 2 * (nn + 1) + 1 or new_states.shape[1] != states.shape[1]
            or out.shape[1] != 4 * p + npar + nn + 2):
        raise ValueError("law_step_all: buffers of inconsistent shapes")
    for i in range(n):
        if icfg[i, I_LAW] != icfg[0, I_LAW] or icfg[i, I_P] != p or icfg[i, I_NPAR] != npar or icfg[i, I_N] != nn:
            raise ValueError("law_step_all: followers of different shapes")
        if offsets[i + 1] < offsets[i]:
            raise ValueError("law_step_all: offsets decrease")
    cdef const int64_t* cp = &cols[0] if E else NULL
    for i in range(n):
        _check_ids(cp + offsets[i] if E else NULL, offsets[i + 1] - offsets[i], nn, i + 1)
    cdef const double* rq = &rel_q[0, 0] if E else NULL
    cdef const double* rv = &rel_qd[0, 0] if E else NULL
    cdef int64_t lo
    with nogil:
        for i in range(n):
            lo = offsets[i]
            _law_one(&icfg[i, 0], &fcfg[i, 0], k, &q[i, 0], &qd[i, 0], <int>(offsets[i + 1] - lo),
                     cp + lo if E else NULL, rq + lo * p if E else NULL, rv + lo * p if E else NULL,
                     &states[i, 0], &new_states[i, 0], &out[i, 0])


# ----------------------------------------------------------------------------- the plant

cdef void _rk4_rows(int code, const double* mpp, const double[:, :] q, const double[:, :] qd,
                    const double[:, :] u, const double[:, :] theta, double h, int substeps,
                    double[:, ::1] q_out, double[:, ::1] qd_out) noexcept nogil:
    """The loop of ``plant_rk4`` on buffers whose shapes are checked."""
    cdef Py_ssize_t n = q.shape[0], p = q.shape[1], i, c
    cdef int s
    cdef double ui[MAX_P]
    cdef double th[MAX_NPAR]
    cdef double k1v[MAX_P]
    cdef double k2q[MAX_P]
    cdef double k2v[MAX_P]
    cdef double k3q[MAX_P]
    cdef double k3v[MAX_P]
    cdef double k4q[MAX_P]
    cdef double k4v[MAX_P]
    cdef double xq[MAX_P]
    cdef double cq[MAX_P]
    cdef double cv[MAX_P]
    cdef double hh = 0.5 * h
    cdef double h6 = h / 6.0
    for i in range(n):
        for c in range(p):
            ui[c] = u[i, c]
            cq[c] = q[i, c]
            cv[c] = qd[i, c]
        for c in range(theta.shape[1]):
            th[c] = theta[i, c]
        for s in range(substeps):
            # k1 = (q̇, f(q, q̇)); the stage's position rate is the velocity it is evaluated at
            _accel(code, mpp, <int>p, cq, cv, ui, th, k1v)
            for c in range(p):
                xq[c] = cq[c] + hh * cv[c]
                k2q[c] = cv[c] + hh * k1v[c]
            _accel(code, mpp, <int>p, xq, k2q, ui, th, k2v)
            for c in range(p):
                xq[c] = cq[c] + hh * k2q[c]
                k3q[c] = cv[c] + hh * k2v[c]
            _accel(code, mpp, <int>p, xq, k3q, ui, th, k3v)
            for c in range(p):
                xq[c] = cq[c] + h * k3q[c]
                k4q[c] = cv[c] + h * k3v[c]
            _accel(code, mpp, <int>p, xq, k4q, ui, th, k4v)
            for c in range(p):
                cq[c] = cq[c] + h6 * (cv[c] + 2.0 * k2q[c] + 2.0 * k3q[c] + k4q[c])
                cv[c] = cv[c] + h6 * (k1v[c] + 2.0 * k2v[c] + 2.0 * k3v[c] + k4v[c])
        for c in range(p):
            q_out[i, c] = cq[c]
            qd_out[i, c] = cv[c]


cdef int _check_model(int code, Py_ssize_t p, Py_ssize_t npar, str who) except -1:
    """A model code that fits p and pθ (the RK4's callers check it before any loop)."""
    if (code == MODEL_LVLH and (p != 3 or npar != 1) or code == MODEL_ARM and (p != 2 or npar != 5)
            or code == MODEL_DAMPED and npar != 2 or code == MODEL_DOUBLE_INTEGRATOR and npar != 1
            or not (MODEL_LVLH <= code <= MODEL_ARM)):
        raise ValueError(f"{who}: model code {code} does not fit p = {p}, pθ = {npar}")
    return 0


cdef int _check_step(int code, const double[:, :] q, const double[:, :] qd, const double[:, :] u,
                     const double[:, :] theta, str who) except -1:
    """The RK4's inputs: q, q̇, u of one shape (n, p), θ with a row per follower, p and
    pθ within the kernels' bounds, a model code that fits them."""
    cdef Py_ssize_t n = q.shape[0], p = q.shape[1]
    if (qd.shape[0] != n or u.shape[0] != n or theta.shape[0] != n or qd.shape[1] != p or u.shape[1] != p
            or p > MAX_P or theta.shape[1] > MAX_NPAR):
        raise ValueError(f"{who}: buffers of inconsistent shapes")
    _check_model(code, p, theta.shape[1], who)
    return 0


cdef bint _finite_2d(const double[:, :] a) noexcept:
    cdef Py_ssize_t i, c
    for i in range(a.shape[0]):
        for c in range(a.shape[1]):
            if not isfinite(a[i, c]):
                return False
    return True


def plant_rk4(int code, const double[::1] mp, const double[:, ::1] q, const double[:, ::1] qd,
              const double[:, :] u, const double[:, :] theta, double h, int substeps,
              double[:, ::1] q_out, double[:, ::1] qd_out):
    """``substeps`` classical RK4 steps of size h for every follower under held u
    (plant/dynamics.py ``_rk4``; the followers' dynamics are independent given u, so
    row by row)."""
    _check_step(code, q, qd, u, theta, "plant_rk4")
    if q_out.shape[0] != q.shape[0] or qd_out.shape[0] != q.shape[0] or q_out.shape[1] != q.shape[1] \
            or qd_out.shape[1] != q.shape[1]:
        raise ValueError("plant_rk4: buffers of inconsistent shapes")
    cdef const double* mpp = &mp[0] if mp.shape[0] else NULL
    with nogil:
        _rk4_rows(code, mpp, q, qd, u, theta, h, substeps, q_out, qd_out)


def plant_step_rk4(int code, const double[::1] mp, const double[:, :] q, const double[:, :] qd,
                   const double[:, :] u, const double[:, :] theta, double h, int substeps):
    """``plant_rk4`` into new arrays, with u's finiteness checked first: (q_next, q̇_next),
    or None when u holds a NaN or an infinity (plant/dynamics.py ``plant_step`` then says
    where).  One call for the plant's whole step (its Python form made five)."""
    cdef Py_ssize_t n = q.shape[0], p = q.shape[1]
    _check_step(code, q, qd, u, theta, "plant_step_rk4")
    if not _finite_2d(u):
        return None
    q_next = np.empty((n, p))
    qd_next = np.empty((n, p))
    cdef double[:, ::1] qo = q_next
    cdef double[:, ::1] qdo = qd_next
    cdef const double* mpp = &mp[0] if mp.shape[0] else NULL
    with nogil:
        _rk4_rows(code, mpp, q, qd, u, theta, h, substeps, qo, qdo)
    return q_next, qd_next


# ----------------------------------------------------------------------------- the graph

cdef inline bint _in_range(const double* pts, Py_ssize_t p, Py_ssize_t a, Py_ssize_t b, double R) noexcept nogil:
    """||q_a − q_b|| < R, decided as sqrt(Σ_c (q_a,c − q_b,c)²) < R (as numpy's distances);
    the square root is taken only near R: far from it, the squared sum against R² with a
    margin of 1 % gives the same answer."""
    cdef double ss = 0.0, x, R2 = R * R
    cdef Py_ssize_t c
    for c in range(p):
        x = pts[a * p + c] - pts[b * p + c]
        ss = ss + x * x
    if ss > 1.01 * R2:
        return False
    if ss < 0.99 * R2:
        return True
    return sqrt(ss) < R


cdef struct _Edges:
    int64_t* cols
    Py_ssize_t size
    Py_ssize_t cap


cdef int _push(_Edges* e, int64_t j) except -1 nogil:
    cdef int64_t* grown
    if e.size == e.cap:
        e.cap = 2 * e.cap + 64
        grown = <int64_t*>realloc(e.cols, e.cap * sizeof(int64_t))
        if grown == NULL:
            with gil:
                raise MemoryError()
        e.cols = grown
    e.cols[e.size] = j
    e.size += 1
    return 0


cdef void _sort_tail(int64_t* cols, Py_ssize_t lo, Py_ssize_t hi) noexcept nogil:
    """Insertion sort of cols[lo:hi] (one follower's few neighbours)."""
    cdef Py_ssize_t a, b
    cdef int64_t x
    for a in range(lo + 1, hi):
        x = cols[a]
        b = a - 1
        while b >= lo and cols[b] > x:
            cols[b + 1] = cols[b]
            b -= 1
        cols[b + 1] = x


cdef struct _Cell:
    int64_t key
    int64_t agent


cdef int _cmp_cell(const void* x, const void* y) noexcept nogil:
    cdef const _Cell* a = <const _Cell*>x
    cdef const _Cell* b = <const _Cell*>y
    if a.key != b.key:
        return -1 if a.key < b.key else 1
    return -1 if a.agent < b.agent else (1 if a.agent > b.agent else 0)


cdef int _dense(const double* pts, Py_ssize_t m, Py_ssize_t p, double R, int64_t* offsets, _Edges* e) except -1 nogil:
    """Every pair: follower a's neighbours are the b ≠ a with ||q_a − q_b|| < R."""
    cdef Py_ssize_t a, b
    for a in range(1, m):
        for b in range(m):
            if b != a and _in_range(pts, p, a, b, R):
                _push(e, b)
        offsets[a] = e.size
    return 0


cdef bint _grid_fits(const double* pts, Py_ssize_t m, Py_ssize_t p, double R, double* lo, int64_t* span) noexcept nogil:
    """Cells of side R apply: finite positions, p ≤ 3, cell keys that fit an int64."""
    cdef Py_ssize_t a, c
    cdef double x, hi, total = 1.0
    if p > 3 or not (R > 0.0) or not isfinite(R):
        return False
    for c in range(p):
        lo[c] = INFINITY
        hi = -INFINITY
        for a in range(m):
            x = pts[a * p + c]
            if not isfinite(x):
                return False
            if x < lo[c]:
                lo[c] = x
            if x > hi:
                hi = x
        total *= floor((hi - lo[c]) / R) + 1.0
        if total >= 4503599627370496.0:  # 2^52
            return False
        span[c] = <int64_t>(floor((hi - lo[c]) / R)) + 1
    return True


cdef int _grid(const double* pts, Py_ssize_t m, Py_ssize_t p, double R, const double* lo, const int64_t* span,
               int64_t* offsets, _Edges* e) except -1 nogil:
    """Cells of side R: a pair in range lies in the same or adjacent cells, so only the
    3^p cells around a follower's are searched.  The agents are sorted by cell — by
    counting when there are few cells (O(N + cells)), else by qsort (O(N log N)) with a
    binary search per row of cells — and then the work is the pairs within 2R, not N²."""
    cdef _Cell* cells = <_Cell*>malloc(m * sizeof(_Cell))
    cdef int64_t* cell = <int64_t*>malloc(m * 3 * sizeof(int64_t))
    cdef int64_t* start = NULL  # start[key]: first entry of cell ``key`` in cells (counting sort)
    cdef Py_ssize_t a, c, s, t, tt, lo_i, hi_i, mid, n_off = 1, s_end
    cdef int64_t x, kk, k_hi, mult, b, total = 1
    cdef bint ok
    if cells == NULL or cell == NULL:
        free(cells)
        free(cell)
        with gil:
            raise MemoryError()
    try:
        for c in range(p):
            total *= span[c]
        for a in range(m):
            kk = 0
            for c in range(p):
                x = <int64_t>floor((pts[a * p + c] - lo[c]) / R)
                if x >= span[c]:
                    x = span[c] - 1
                cell[a * 3 + c] = x
                kk = kk * span[c] + x
            cells[a].key = kk
            cells[a].agent = a
        if total <= 4 * m + 64:
            start = <int64_t*>calloc(total + 2, sizeof(int64_t))
            if start == NULL:
                with gil:
                    raise MemoryError()
            for a in range(m):
                start[cells[a].key + 2] += 1
            for kk in range(2, total + 2):
                start[kk] += start[kk - 1]
            # start[key + 1] is now the first entry of cell key: place agents in id order
            _place(cells, cell, span, p, m, start)
        else:
            qsort(cells, m, sizeof(_Cell), _cmp_cell)
        for c in range(p - 1):
            n_off *= 3
        for a in range(1, m):
            # the 3^(p−1) rows of cells around a's along the last axis: each row's cells
            # (last coordinate x−1, x, x+1) have consecutive keys, so one range per row
            for t in range(n_off):
                tt = t
                kk = 0
                mult = span[p - 1]
                ok = True
                for c in range(p - 2, -1, -1):  # key = Σ_c x_c Π_{c' > c} span_c'
                    x = cell[a * 3 + c] + (tt % 3) - 1
                    tt = tt // 3
                    if x < 0 or x >= span[c]:
                        ok = False
                        break
                    kk += x * mult
                    mult *= span[c]
                if not ok:
                    continue
                x = cell[a * 3 + p - 1]
                k_hi = kk + (x + 1 if x + 1 < span[p - 1] else x)
                kk += x - 1 if x > 0 else x
                if start != NULL:
                    s = start[kk]
                    s_end = start[k_hi + 1]
                else:
                    lo_i = 0  # first entry with key ≥ kk
                    hi_i = m
                    while lo_i < hi_i:
                        mid = (lo_i + hi_i) // 2
                        if cells[mid].key < kk:
                            lo_i = mid + 1
                        else:
                            hi_i = mid
                    s = lo_i
                    s_end = m
                while s < s_end and cells[s].key <= k_hi:
                    b = cells[s].agent
                    if b != a and _in_range(pts, p, a, b, R):
                        _push(e, b)
                    s += 1
            _sort_tail(e.cols, offsets[a - 1], e.size)
            offsets[a] = e.size
    finally:
        free(cells)
        free(cell)
        free(start)
    return 0


cdef void _place(_Cell* cells, const int64_t* cell, const int64_t* span, Py_ssize_t p, Py_ssize_t m,
                 int64_t* start) noexcept nogil:
    """Counting sort's last pass: with start[key + 1] = the first entry of cell ``key``,
    write every agent (ascending id) to its cell's next entry; afterwards start[key] is
    the first entry of cell ``key`` and start[key + 1] its end."""
    cdef Py_ssize_t a, c
    cdef int64_t kk
    for a in range(m):
        kk = 0
        for c in range(p):
            kk = kk * span[c] + cell[a * 3 + c]
        cells[start[kk + 1]].key = kk
        cells[start[kk + 1]].agent = a
        start[kk + 1] += 1


def neighbour_csr(const double[:, ::1] q, const double[:, ::1] qd, const double[::1] q0, const double[::1] qd0,
                  double R, bint use_grid):
    """The proximity graph Ḡ(t_k) and the relative states over its edges: (offsets
    (n+1,), cols (E,), rel_q (E, p), rel_qd (E, p)).  Follower i's neighbours are
    cols[offsets[i−1]:offsets[i]] (agent ids ascending, 0 = leader) and edge e = (i, j)
    has rel_q[e] = q_i − q_j, rel_qd[e] = q̇_i − q̇_j.  ``use_grid``: search cells of
    side R where that applies (p ≤ 3), else check every pair."""
    cdef Py_ssize_t n = q.shape[0], p = q.shape[1], m = n + 1, a, c
    if qd.shape[0] != n or qd.shape[1] != p or q0.shape[0] != p or qd0.shape[0] != p:
        raise ValueError("neighbour_csr: buffers of inconsistent shapes")
    pts_a = np.empty((m, p))
    vel_a = np.empty((m, p))
    cdef double[:, ::1] pts = pts_a
    cdef double[:, ::1] vel = vel_a
    for c in range(p):
        pts[0, c] = q0[c]
        vel[0, c] = qd0[c]
    for a in range(n):
        for c in range(p):
            pts[a + 1, c] = q[a, c]
            vel[a + 1, c] = qd[a, c]
    return _search(pts, vel, R, use_grid)


cdef tuple _search(double[:, ::1] pts, double[:, ::1] vel, double R, bint use_grid):
    """``neighbour_csr`` on the agents' points and velocities, row = agent id (0 = leader)."""
    cdef Py_ssize_t m = pts.shape[0], p = pts.shape[1], n = m - 1
    offsets_a = np.zeros(m, dtype=np.int64)
    cdef int64_t[::1] offsets = offsets_a
    cdef double lo[3]
    cdef int64_t span[3]
    cdef _Edges e
    e.size = 0
    e.cap = 8 * m + 64
    e.cols = <int64_t*>malloc(e.cap * sizeof(int64_t))
    if e.cols == NULL:
        raise MemoryError()
    try:
        with nogil:
            if use_grid and _grid_fits(&pts[0, 0], m, p, R, lo, span):
                _grid(&pts[0, 0], m, p, R, lo, span, &offsets[0], &e)
            else:
                _dense(&pts[0, 0], m, p, R, &offsets[0], &e)
        E = e.size
        cols_a = np.empty(E, dtype=np.int64)
        rel_q_a = np.empty((E, p))
        rel_qd_a = np.empty((E, p))
        if E:
            _fill(e.cols, E, n, p, &pts[0, 0], &vel[0, 0], &offsets[0], cols_a, rel_q_a, rel_qd_a)
    finally:
        free(e.cols)
    return offsets_a, cols_a, rel_q_a, rel_qd_a


def plant_step_sense(int code, const double[::1] mp, const double[:, :] q, const double[:, :] qd,
                     const double[:, :] u, const double[:, :] theta, double h, int substeps,
                     const double[::1] q0, const double[::1] qd0, double R, bint use_grid):
    """``plant_step_rk4`` and then ``neighbour_csr`` on the state it gives with the leader
    at (q0, q̇0) — the same floats, edges and order as the two calls — in one call:
    (q_next, q̇_next, offsets, cols, rel_q, rel_qd), or None when u holds a NaN or an
    infinity.  q_next and q̇_next are rows 1.. of the search's own point buffers (the RK4
    writes there), so the plant's step and its next measurement cost one call."""
    cdef Py_ssize_t n = q.shape[0], p = q.shape[1], m = n + 1, c
    _check_step(code, q, qd, u, theta, "plant_step_sense")
    if q0.shape[0] != p or qd0.shape[0] != p:
        raise ValueError("plant_step_sense: buffers of inconsistent shapes")
    if not _finite_2d(u):
        return None
    pts_a = np.empty((m, p))
    vel_a = np.empty((m, p))
    cdef double[:, ::1] pts = pts_a
    cdef double[:, ::1] vel = vel_a
    cdef const double* mpp = &mp[0] if mp.shape[0] else NULL
    for c in range(p):
        pts[0, c] = q0[c]
        vel[0, c] = qd0[c]
    with nogil:
        _rk4_rows(code, mpp, q, qd, u, theta, h, substeps, pts[1:, :], vel[1:, :])
    return (pts_a[1:], vel_a[1:]) + _search(pts, vel, R, use_grid)


cdef void _fill(const int64_t* src, Py_ssize_t E, Py_ssize_t n, Py_ssize_t p, const double* pts, const double* vel,
                const int64_t* offsets, int64_t[::1] cols, double[:, ::1] rel_q, double[:, ::1] rel_qd):
    cdef Py_ssize_t i, ee, c
    cdef int64_t j
    with nogil:
        for i in range(n):
            for ee in range(offsets[i], offsets[i + 1]):
                j = src[ee]
                cols[ee] = j
                for c in range(p):
                    rel_q[ee, c] = pts[(i + 1) * p + c] - pts[j * p + c]
                    rel_qd[ee, c] = vel[(i + 1) * p + c] - vel[j * p + c]


# ----------------------------------------------------------------------------- α by rows
#
# A record's α (n, n+1) against each row's own entry (zflock/core/record.py ``alpha_sparse``):
# numbers in and out, no framing (the network shell packs the four parts).

cdef extern from *:
    """
    #include <string.h>
    static inline uint64_t zf_bits(double x) { uint64_t u; memcpy(&u, &x, 8); return u; }
    """
    uint64_t zf_bits(double x) nogil


def alpha_sparse(const double[:, :] alpha):
    """A round's α (n, n+1) by rows, each against its own entry α_i,i (column i of row
    i−1, which no round changes): (fill (n,) float64, offsets (n+1,) int64, cols (E,)
    int64, vals (E,) float64) — row i−1 lists, ascending, the columns whose bits differ
    from its fill, with their values (zflock/core/record.py ``alpha_sparse``)."""
    cdef Py_ssize_t n = alpha.shape[0], i, j, e = 0, E = 0
    if alpha.shape[1] != n + 1:
        raise ValueError(f"alpha has shape ({n}, {alpha.shape[1]}), expected ({n}, {n + 1})")
    fill_a = np.empty(n)
    offsets_a = np.empty(n + 1, dtype=np.int64)
    cdef double[::1] fill = fill_a
    cdef int64_t[::1] offsets = offsets_a
    cdef uint64_t fb
    with nogil:
        for i in range(n):
            fb = zf_bits(alpha[i, i + 1])
            for j in range(n + 1):
                if zf_bits(alpha[i, j]) != fb:
                    E += 1
    cols_a = np.empty(E, dtype=np.int64)
    vals_a = np.empty(E)
    cdef int64_t[::1] cols = cols_a
    cdef double[::1] vals = vals_a
    with nogil:
        for i in range(n):
            offsets[i] = e
            fill[i] = alpha[i, i + 1]
            fb = zf_bits(fill[i])
            for j in range(n + 1):
                if zf_bits(alpha[i, j]) != fb:
                    cols[e] = j
                    vals[e] = alpha[i, j]
                    e += 1
        offsets[n] = e
    return fill_a, offsets_a, cols_a, vals_a


def alpha_dense(const double[::1] fill, const int64_t[::1] offsets, const int64_t[::1] cols,
                const double[::1] vals, Py_ssize_t n):
    """The dense (n, n+1) α of ``alpha_sparse``'s four arrays, each checked on the way
    (lengths; offsets from 0 non-decreasing to E; each row's columns ascending in 0..n
    without the row's own; every value finite): a ValueError names what is wrong."""
    cdef Py_ssize_t E = cols.shape[0], i, j, e
    cdef int64_t prev, c
    if fill.shape[0] != n or offsets.shape[0] != n + 1 or vals.shape[0] != E:
        raise ValueError("parts of inconsistent lengths")
    if offsets[0] != 0 or offsets[n] != E:
        raise ValueError("offsets not rising from 0 to the entries")
    for i in range(n):
        if offsets[i + 1] < offsets[i]:
            raise ValueError("offsets not rising from 0 to the entries")
        prev = -1
        for e in range(offsets[i], offsets[i + 1]):
            c = cols[e]
            if c <= prev or c > n or c == i + 1:
                raise ValueError("a row's columns are not ascending agent ids without its own")
            prev = c
    for i in range(n):
        if not isfinite(fill[i]):
            raise ValueError("non-finite")
    for e in range(E):
        if not isfinite(vals[e]):
            raise ValueError("non-finite")
    out_a = np.empty((n, n + 1))
    cdef double[:, ::1] out = out_a
    with nogil:
        for i in range(n):
            for j in range(n + 1):
                out[i, j] = fill[i]
            for e in range(offsets[i], offsets[i + 1]):
                out[i, cols[e]] = vals[e]
    return out_a
