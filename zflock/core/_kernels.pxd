# The core extension's C interface (zflock/core/_kernels.pyx), for the network shell's
# compiled codec (zflock/net/_codec.pyx), which cimports it: the follower's kernel, whose
# buffers the codec's fused round parses into and whose step it calls through the class's
# vtable — C calls, no Python in between — and the float reader the encoders share.  The
# codes and slots are here so that both modules see one set.
from libc.stdint cimport int64_t

# codes and slots: zflock/core/kernels.py holds the same numbers (and checks them)
cdef enum:
    MAX_P = 16
    MAX_NPAR = 16
    MODEL_LVLH = 1
    MODEL_DOUBLE_INTEGRATOR = 2
    MODEL_DAMPED = 3
    MODEL_ARM = 4
    POTENTIAL_PAPER = 1
    POTENTIAL_SMOOTH = 2
    LAW_A = 0
    LAW_B = 1
    LAW_C = 2
    SIGN_SGN = 0
    SIGN_TANH = 1
    I_LAW = 0
    I_SIGN = 1
    I_MODEL = 2
    I_POT = 3
    I_P = 4
    I_NPAR = 5
    I_N = 6
    ICFG_SIZE = 7
    F_DT = 0
    F_GAMMA = 1
    F_ALPHA = 2
    F_TANH = 3
    F_DEADZONE = 4
    F_GAMMA1 = 5
    F_GAMMA2 = 6
    F_MODEL = 7
    F_POT = 11
    F_GAMMA_MAT = 16


cdef class FollowerKernel:
    cdef int64_t icfg[ICFG_SIZE]
    cdef double* fcfg
    cdef int64_t* ids  # the round's neighbour ids (n + 1 slots)
    cdef double* meas  # the round's measurement block q ‖ q̇ ‖ rel_q ‖ rel_q̇ ((2 + 2(n + 1)) p floats)
    cdef double* state
    cdef readonly Py_ssize_t p, n_params, n, state_size, output_size

    cdef tuple _run(self, int64_t k, int64_t follower_id, Py_ssize_t nk, object state)


cdef int _read_f8(object obj, double* dst, Py_ssize_t n, str name) except -1
