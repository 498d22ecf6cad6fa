# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""The compiled msgpack framing of the network shell (typed Cython; built beside
zflock/core/_kernels.pyx by setup.py; zflock/net/codec.py is the Python face and says
what runs): the per-round messages' codec (``encode_meas_all``, ``parse_meas``,
``encode_ctrl``, ``parse_ctrl``), a follower's whole round in one call (``follower_round``:
parse, the core's law kernel, encode), the plant's record packer (``pack_round_record``)
and the orchestrator's batch decoder (``decode_records``).

The physics stays in the core: ``follower_round`` reaches the law's kernel through
zflock/core/_kernels.pxd (``FollowerKernel``'s buffers and its ``_run``, called through
the class's vtable: a C call across the two modules, as it was within one).  The framing
writes and reads the bytes the wire package's general encoders and decoders write and
read, tested byte for byte (tests/test_wire.py, tests/test_record_batch_decode.py).
"""
from libc.math cimport isfinite
from libc.stdint cimport int64_t, uint64_t, uint8_t, uint32_t
from libc.stdlib cimport calloc, malloc, realloc, free
from libc.string cimport memcpy, memcmp
from cpython.bytes cimport PyBytes_FromStringAndSize, PyBytes_AS_STRING

import numpy as np

from zflock.core._kernels cimport FollowerKernel, _read_f8

cdef extern from *:
    """
    #ifndef ZFLOCK_CODEC_SHA256
    #define ZFLOCK_CODEC_SHA256 ""
    #endif
    #include <string.h>
    static inline uint64_t zf_bits(double x) { uint64_t u; memcpy(&u, &x, 8); return u; }
    """
    const char* ZFLOCK_CODEC_SHA256
    uint64_t zf_bits(double x) nogil

SOURCE_SHA256 = ZFLOCK_CODEC_SHA256.decode()
"""SHA-256 of the sources this module was built from (this .pyx and
zflock/core/_kernels.pxd; setup.py passes it in): the Python face refuses a build older
than its sources."""


# ----------------------------------------------------------------------------- the wire codec
#
# The compiled half of zflock/net/wire/rounds.py for the two per-round messages, ``meas``
# and ``ctrl`` (the wire package owns their layout and docs/design.md says it; this part
# knows msgpack's framing only as far as those layouts use it).  rounds.py hands in the
# header bytes it packs itself (map byte, v, type, run, k, from and, in round 0, sc); the
# codec writes, and parses back, the rest:
#
#   meas   id <uint>, ids [<uint> ...], dims [p, k], f <bin: 2p + 2kp float64>
#   ctrl   id <uint>, dims [p, pθ, n, m], aj [<uint> ...] (m), f <bin: 4p + pθ + 2 + m float64>
#
# A parser accepts exactly these layouts with every check of the wire's decoders passed,
# and returns None for anything else — another layout (a newer sender's extra field,
# another integer width than this packer's) or a message to reject — so that the wire's
# general decoder, which names the reason, decides.  It never accepts what that decoder
# rejects.

cdef inline Py_ssize_t _put_uint(uint8_t* b, uint64_t x) noexcept nogil:
    """x as msgpack packs a non-negative int (the shortest form); bytes written."""
    if x < 128:
        b[0] = <uint8_t>x
        return 1
    if x < 256:
        b[0] = 0xcc
        b[1] = <uint8_t>x
        return 2
    if x < 65536:
        b[0] = 0xcd
        b[1] = <uint8_t>(x >> 8)
        b[2] = <uint8_t>x
        return 3
    b[0] = 0xce
    b[1] = <uint8_t>(x >> 24)
    b[2] = <uint8_t>(x >> 16)
    b[3] = <uint8_t>(x >> 8)
    b[4] = <uint8_t>x
    return 5


cdef inline Py_ssize_t _put_array(uint8_t* b, Py_ssize_t n) noexcept nogil:
    if n < 16:
        b[0] = <uint8_t>(0x90 | n)
        return 1
    b[0] = 0xdc
    b[1] = <uint8_t>(n >> 8)
    b[2] = <uint8_t>n
    return 3


cdef inline Py_ssize_t _put_bin(uint8_t* b, Py_ssize_t n) noexcept nogil:
    if n < 256:
        b[0] = 0xc4
        b[1] = <uint8_t>n
        return 2
    if n < 65536:
        b[0] = 0xc5
        b[1] = <uint8_t>(n >> 8)
        b[2] = <uint8_t>n
        return 3
    b[0] = 0xc6
    b[1] = <uint8_t>(n >> 24)
    b[2] = <uint8_t>(n >> 16)
    b[3] = <uint8_t>(n >> 8)
    b[4] = <uint8_t>n
    return 5


cdef inline Py_ssize_t _put(uint8_t* b, const char* src, Py_ssize_t n) noexcept nogil:
    memcpy(b, src, n)
    return n


cdef inline int _get_uint(const uint8_t* b, Py_ssize_t end, Py_ssize_t* pos, int64_t* out) noexcept nogil:
    """A non-negative msgpack int at b[pos] (fixint, uint 8/16/32); 0 if not one."""
    cdef Py_ssize_t i = pos[0]
    cdef uint8_t t
    if i >= end:
        return 0
    t = b[i]
    if t < 0x80:
        out[0] = t
        pos[0] = i + 1
        return 1
    if t == 0xcc and i + 2 <= end:
        out[0] = b[i + 1]
        pos[0] = i + 2
        return 1
    if t == 0xcd and i + 3 <= end:
        out[0] = (<int64_t>b[i + 1] << 8) | b[i + 2]
        pos[0] = i + 3
        return 1
    if t == 0xce and i + 5 <= end:
        out[0] = (<int64_t>b[i + 1] << 24) | (<int64_t>b[i + 2] << 16) | (<int64_t>b[i + 3] << 8) | b[i + 4]
        pos[0] = i + 5
        return 1
    return 0


cdef inline int _get_len(const uint8_t* b, Py_ssize_t end, Py_ssize_t* pos, int64_t* out, uint8_t fix,
                         uint8_t tag16) noexcept nogil:
    """A msgpack container's length, in its fix form (``fix`` | n < 16) or its 16-bit one."""
    cdef Py_ssize_t i = pos[0]
    if i >= end:
        return 0
    if (b[i] & 0xf0) == fix:
        out[0] = b[i] & 0x0f
        pos[0] = i + 1
        return 1
    if b[i] == tag16 and i + 3 <= end:
        out[0] = (<int64_t>b[i + 1] << 8) | b[i + 2]
        pos[0] = i + 3
        return 1
    return 0


cdef inline int _get_array(const uint8_t* b, Py_ssize_t end, Py_ssize_t* pos, int64_t* out) noexcept nogil:
    return _get_len(b, end, pos, out, 0x90, 0xdc)


cdef inline int _get_bin(const uint8_t* b, Py_ssize_t end, Py_ssize_t* pos, int64_t* out) noexcept nogil:
    cdef Py_ssize_t i = pos[0]
    if i >= end:
        return 0
    if b[i] == 0xc4 and i + 2 <= end:
        out[0] = b[i + 1]
        pos[0] = i + 2
        return 1
    if b[i] == 0xc5 and i + 3 <= end:
        out[0] = (<int64_t>b[i + 1] << 8) | b[i + 2]
        pos[0] = i + 3
        return 1
    if b[i] == 0xc6 and i + 5 <= end:
        out[0] = (<int64_t>b[i + 1] << 24) | (<int64_t>b[i + 2] << 16) | (<int64_t>b[i + 3] << 8) | b[i + 4]
        pos[0] = i + 5
        return 1
    return 0


cdef inline int _expect(const uint8_t* b, Py_ssize_t end, Py_ssize_t* pos, const char* s, Py_ssize_t n) noexcept nogil:
    if pos[0] + n > end or memcmp(b + pos[0], s, n) != 0:
        return 0
    pos[0] += n
    return 1


cdef inline bint _all_finite(const uint8_t* src, Py_ssize_t n) noexcept nogil:
    cdef Py_ssize_t i
    cdef double x
    for i in range(n):
        memcpy(&x, src + 8 * i, 8)
        if not isfinite(x):
            return False
    return True


cdef class _Buf:
    """A growing scratch buffer for the encoders (one per call)."""
    cdef uint8_t* b
    cdef Py_ssize_t cap

    def __cinit__(self, Py_ssize_t cap):
        self.cap = max(cap, 64)
        self.b = <uint8_t*>malloc(self.cap)
        if self.b == NULL:
            raise MemoryError()

    def __dealloc__(self):
        free(self.b)

    cdef int need(self, Py_ssize_t cap) except -1:
        cdef uint8_t* nb
        if cap > self.cap:
            nb = <uint8_t*>realloc(self.b, cap)
            if nb == NULL:
                raise MemoryError()
            self.b, self.cap = nb, cap
        return 0


def encode_meas_all(bytes head, const double[:, ::1] q, const double[:, ::1] qd, const int64_t[::1] offsets,
                    const int64_t[::1] cols, const double[:, ::1] rel_q, const double[:, ::1] rel_qd,
                    Py_ssize_t limit):
    """Follower 1..n's ``meas`` messages of one round (zflock/net/wire/rounds.py's layout)
    after the common ``head``, from the plant's stacked measurement
    (``types.Measurements``): a list of n bytes.  A message longer than ``limit`` bytes is a ValueError."""
    cdef Py_ssize_t n = q.shape[0], p = q.shape[1], i, r, lo, hi, nk, w, nf
    cdef Py_ssize_t E = cols.shape[0], hl = len(head)
    if (qd.shape[0] != n or qd.shape[1] != p or offsets.shape[0] != n + 1 or offsets[0] != 0 or offsets[n] != E
            or rel_q.shape[0] != E or rel_qd.shape[0] != E or (E and (rel_q.shape[1] != p or rel_qd.shape[1] != p))):
        raise ValueError("encode_meas_all: buffers of inconsistent shapes")
    for i in range(n):
        if offsets[i + 1] < offsets[i]:
            raise ValueError("encode_meas_all: offsets decrease")
    for r in range(E):
        if cols[r] < 0:
            raise ValueError("encode_meas_all: a negative neighbour id")
    cdef const char* hp = head
    cdef _Buf buf = _Buf(hl + 64 + (8 * (2 + 2 * n) * p + 9 * n) if n else 64)
    cdef uint8_t* b
    out = []
    for i in range(n):
        lo, hi = offsets[i], offsets[i + 1]
        nk = hi - lo
        nf = 2 * p + 2 * nk * p
        buf.need(hl + 48 + 5 * nk + 8 * nf)
        b = buf.b
        with nogil:
            w = _put(b, hp, hl)
            w += _put(b + w, b"\xa2id", 3)
            w += _put_uint(b + w, i + 1)
            w += _put(b + w, b"\xa3ids", 4)
            w += _put_array(b + w, nk)
            for r in range(lo, hi):
                w += _put_uint(b + w, <uint64_t>cols[r])
            w += _put(b + w, b"\xa4dims\x92", 6)
            w += _put_uint(b + w, p)
            w += _put_uint(b + w, nk)
            w += _put(b + w, b"\xa1f", 2)
            w += _put_bin(b + w, 8 * nf)
            memcpy(b + w, &q[i, 0], 8 * p)
            w += 8 * p
            memcpy(b + w, &qd[i, 0], 8 * p)
            w += 8 * p
            if nk:
                memcpy(b + w, &rel_q[lo, 0], 8 * nk * p)
                w += 8 * nk * p
                memcpy(b + w, &rel_qd[lo, 0], 8 * nk * p)
                w += 8 * nk * p
        if w > limit:
            raise ValueError(f"a 'meas' message of {w} bytes exceeds the {limit}-byte frame limit")
        out.append(PyBytes_FromStringAndSize(<char*>b, w))
    return out


cdef Py_ssize_t _parse_meas(const uint8_t* b, Py_ssize_t end, const char* head, Py_ssize_t hl, int64_t follower_id,
                            int64_t n, int64_t p, int64_t* ids, Py_ssize_t cap, Py_ssize_t* f_at) noexcept nogil:
    """``parse_meas`` on raw bytes: the number of neighbours (ids into ``ids``, the float
    block at b[f_at]) or −1 for anything not taken."""
    cdef Py_ssize_t pos = hl, r
    cdef int64_t v, nk, prev = -1, fid, dp, dk, flen
    if pos > end or memcmp(b, head, pos) != 0:
        return -1
    if not (_expect(b, end, &pos, b"\xa2id", 3) and _get_uint(b, end, &pos, &fid) and fid == follower_id):
        return -1
    if not (_expect(b, end, &pos, b"\xa3ids", 4) and _get_array(b, end, &pos, &nk)) or nk > n or nk > cap:
        return -1
    for r in range(nk):
        if not _get_uint(b, end, &pos, &v) or v <= prev or v > n or v == follower_id:
            return -1
        ids[r] = v
        prev = v
    if not (_expect(b, end, &pos, b"\xa4dims\x92", 6) and _get_uint(b, end, &pos, &dp) and dp == p
            and _get_uint(b, end, &pos, &dk) and dk == nk):
        return -1
    if not (_expect(b, end, &pos, b"\xa1f", 2) and _get_bin(b, end, &pos, &flen)) \
            or flen != 8 * (2 * p + 2 * nk * p) or pos + flen != end:
        return -1
    if not _all_finite(b + pos, flen // 8):
        return -1
    f_at[0] = pos
    return nk


def parse_meas(bytes data, bytes head, int64_t follower_id, int64_t n, int64_t p):
    """(ids tuple, f bytes) of follower ``follower_id``'s ``meas`` message if ``data`` is
    ``head`` followed by exactly this codec's layout and passes every check (id, ids sorted,
    unique, in 0..n, not the follower itself, dims, the block's length, finite floats);
    else None (the wire's general decoder then accepts it or names the reason)."""
    cdef int64_t ids[4097]
    cdef Py_ssize_t f_at = 0, r
    cdef Py_ssize_t nk = _parse_meas(<const uint8_t*><const char*>data, len(data), <const char*>head, len(head),
                                     follower_id, n, p, ids, 4096, &f_at)
    if nk < 0:
        return None
    return tuple([ids[r] for r in range(nk)]), data[f_at:]


cdef Py_ssize_t _ctrl_bound(Py_ssize_t hl, int64_t n, int64_t p, int64_t npar) noexcept nogil:
    return hl + 48 + 5 * (n + 1) + 8 * (4 * p + npar + 2 + n + 1)


cdef Py_ssize_t _write_ctrl(uint8_t* b, const char* head, Py_ssize_t hl, int64_t follower_id, int64_t n, int64_t p,
                            int64_t npar, const double* o) noexcept nogil:
    """``encode_ctrl``'s message into b (at least ``_ctrl_bound`` bytes); bytes written."""
    cdef Py_ssize_t a0 = 4 * p + npar, W = 4 * p + npar + n + 2, j, m = 0, w
    cdef uint64_t fill = zf_bits(o[a0 + follower_id])
    for j in range(n + 1):
        if zf_bits(o[a0 + j]) != fill:
            m += 1
    w = _put(b, head, hl)
    w += _put(b + w, b"\xa2id", 3)
    w += _put_uint(b + w, follower_id)
    w += _put(b + w, b"\xa4dims\x94", 6)
    w += _put_uint(b + w, p)
    w += _put_uint(b + w, npar)
    w += _put_uint(b + w, n)
    w += _put_uint(b + w, m)
    w += _put(b + w, b"\xa2aj", 3)
    w += _put_array(b + w, m)
    for j in range(n + 1):
        if zf_bits(o[a0 + j]) != fill:
            w += _put_uint(b + w, j)
    w += _put(b + w, b"\xa1f", 2)
    w += _put_bin(b + w, 8 * (a0 + 2 + m))
    memcpy(b + w, o, 8 * a0)
    w += 8 * a0
    memcpy(b + w, &o[W - 1], 8)
    w += 8
    memcpy(b + w, &o[a0 + follower_id], 8)
    w += 8
    for j in range(n + 1):
        if zf_bits(o[a0 + j]) != fill:
            memcpy(b + w, &o[a0 + j], 8)
            w += 8
    return w


def encode_ctrl(bytes head, int64_t follower_id, int64_t n, int64_t p, int64_t npar, out, Py_ssize_t limit):
    """Follower ``follower_id``'s ``ctrl`` message after ``head``, from its answer ``out``
    (``types.output_floats`` order: u, v, v̇, s, θ̂, α (n+1), β; bytes or a float64 buffer):
    α sparse — its own entry α_ii (which no round changes) stands for every α_ij with the
    same bits, the others are listed in ``aj`` with their values."""
    cdef Py_ssize_t W = 4 * p + npar + n + 2, w
    if not 1 <= follower_id <= n:
        raise ValueError(f"follower id {follower_id} outside 1..{n}")
    cdef double* o = <double*>malloc(W * sizeof(double))
    if o == NULL:
        raise MemoryError()
    cdef Py_ssize_t hl = len(head)
    cdef _Buf buf = _Buf(_ctrl_bound(hl, n, p, npar))
    try:
        _read_f8(out, o, W, "answer")
        w = _write_ctrl(buf.b, <const char*>head, hl, follower_id, n, p, npar, o)
        if w > limit:
            raise ValueError(f"a 'ctrl' message of {w} bytes exceeds the {limit}-byte frame limit")
        return PyBytes_FromStringAndSize(<char*>buf.b, w)
    finally:
        free(o)


def follower_round(FollowerKernel kernel, bytes data, bytes meas_head, bytes ctrl_head, int64_t k,
                   int64_t follower_id, state, Py_ssize_t limit):
    """A follower's whole round in one call — ``parse_meas``, ``FollowerKernel.step``,
    ``encode_ctrl`` — without a Python object per part: (state at t_{k+1}, the ctrl
    message), or None when ``data`` is not taken by ``parse_meas`` (the general path then
    decides).  The same bytes and state as the three calls one after another."""
    cdef Py_ssize_t nk, f_at = 0, w, p = kernel.p
    cdef const uint8_t* b = <const uint8_t*><const char*>data
    nk = _parse_meas(b, len(data), <const char*>meas_head, len(meas_head), follower_id, kernel.n, p,
                     kernel.ids, kernel.n, &f_at)
    if nk < 0:
        return None
    memcpy(kernel.meas, b + f_at, 8 * (2 * p + 2 * nk * p))
    new, out = kernel._run(k, follower_id, nk, state)
    cdef Py_ssize_t hl = len(ctrl_head)
    cdef _Buf buf = _Buf(_ctrl_bound(hl, kernel.n, p, kernel.n_params))
    w = _write_ctrl(buf.b, <const char*>ctrl_head, hl, follower_id, kernel.n, p, kernel.n_params,
                    <const double*>PyBytes_AS_STRING(out))
    if w > limit:
        raise ValueError(f"a 'ctrl' message of {w} bytes exceeds the {limit}-byte frame limit")
    return new, PyBytes_FromStringAndSize(<char*>buf.b, w)


def parse_ctrl(bytes data, bytes head, bytes sender, int64_t follower_id, int64_t n, int64_t p, int64_t npar):
    """Follower ``follower_id``'s answer as its dense block (``types.output_floats``
    order, native float64 bytes) if ``data`` is ``head`` + ``sender`` (the header's
    from and, in round 0, sc) followed by exactly ``encode_ctrl``'s layout and passes
    every check (id, dims, aj ascending in 0..n without the follower itself, the block's
    length, finite floats); else None (the wire's general decoder decides)."""
    cdef const uint8_t* b = <const uint8_t*><const char*>data
    cdef Py_ssize_t end = len(data), pos = len(head), sl = len(sender), r, a0 = 4 * p + npar, W = 4 * p + npar + n + 2
    cdef int64_t v, fid, dp, dnp, dn, m, m2, prev = -1, flen, j
    cdef int64_t* aj
    cdef double fill
    cdef double* o
    if pos + sl > end or memcmp(b, <const char*>head, pos) != 0 or memcmp(b + pos, <const char*>sender, sl) != 0:
        return None
    pos += sl
    if not (_expect(b, end, &pos, b"\xa2id", 3) and _get_uint(b, end, &pos, &fid) and fid == follower_id):
        return None
    if not (_expect(b, end, &pos, b"\xa4dims\x94", 6) and _get_uint(b, end, &pos, &dp) and dp == p
            and _get_uint(b, end, &pos, &dnp) and dnp == npar and _get_uint(b, end, &pos, &dn) and dn == n
            and _get_uint(b, end, &pos, &m) and m <= n):
        return None
    if not (_expect(b, end, &pos, b"\xa2aj", 3) and _get_array(b, end, &pos, &m2) and m2 == m):
        return None
    aj = <int64_t*>malloc((m + 1) * sizeof(int64_t))
    if aj == NULL:
        raise MemoryError()
    try:
        for r in range(m):
            if not _get_uint(b, end, &pos, &v) or v <= prev or v > n or v == follower_id:
                return None
            aj[r] = v
            prev = v
        if not (_expect(b, end, &pos, b"\xa1f", 2) and _get_bin(b, end, &pos, &flen)) \
                or flen != 8 * (a0 + 2 + m) or pos + flen != end:
            return None
        if not _all_finite(b + pos, flen // 8):
            return None
        res = PyBytes_FromStringAndSize(NULL, W * 8)
        o = <double*>PyBytes_AS_STRING(res)
        with nogil:
            memcpy(o, b + pos, 8 * a0)
            memcpy(&o[W - 1], b + pos + 8 * a0, 8)
            memcpy(&fill, b + pos + 8 * (a0 + 1), 8)
            for j in range(n + 1):
                o[a0 + j] = fill
            for r in range(m):
                memcpy(&o[a0 + aj[r]], b + pos + 8 * (a0 + 2 + r), 8)
        return res
    finally:
        free(aj)


cdef inline Py_ssize_t _put_uint64(uint8_t* b, uint64_t x) noexcept nogil:
    cdef int s
    if x < <uint64_t>0xffffffffULL + <uint64_t>1:
        return _put_uint(b, x)
    b[0] = 0xcf
    for s in range(8):
        b[1 + s] = <uint8_t>(x >> (56 - 8 * s))
    return 9


cdef inline Py_ssize_t _put_str(uint8_t* b, const char* s, Py_ssize_t n) noexcept nogil:
    b[0] = <uint8_t>(0xa0 | n)
    memcpy(b + 1, s, n)
    return 1 + n


cdef inline Py_ssize_t _put_f64map_head(uint8_t* b, const char* key, Py_ssize_t kl, Py_ssize_t d0, Py_ssize_t d1,
                                        int nd, Py_ssize_t nbytes) noexcept nogil:
    """key, then {"nd": 1, "dtype": "<f8", "shape": [d0(, d1)], "data": <bin header>}."""
    cdef Py_ssize_t w = _put_str(b, key, kl)
    w += _put(b + w, b"\x84\xa2nd\x01\xa5dtype\xa3<f8\xa5shape", 21)
    w += _put_array(b + w, nd)
    w += _put_uint(b + w, d0)
    if nd == 2:
        w += _put_uint(b + w, d1)
    w += _put(b + w, b"\xa4data", 5)
    w += _put_bin(b + w, nbytes)
    return w


cdef inline Py_ssize_t _put_rows(uint8_t* b, const double[:, :] a, Py_ssize_t c0, Py_ssize_t width) noexcept nogil:
    """Columns c0 .. c0+width of every row of ``a``, C order."""
    cdef Py_ssize_t i, c, w = 0
    cdef double x
    for i in range(a.shape[0]):
        for c in range(width):
            x = a[i, c0 + c]
            memcpy(b + w, &x, 8)
            w += 8
    return w


def pack_round_record(int64_t k, double t, const double[:, :] q, const double[:, :] qd, const double[:] q0,
                      const double[:] qd0, const double[:] qdd0, const int64_t[::1] offsets, const int64_t[::1] cols,
                      const double[:, :] flat, Py_ssize_t p, Py_ssize_t npar, alpha_parts, bytes answered=None):
    """Round k's log record packed as zflock/net/wire/records.py
    ``pack_record(make_record(...))`` packs it — the same bytes — straight from the plant's
    arrays: q, q̇ (n, p), the leader's state, the graph (offsets, cols of ``types.Measurements``), the stacked
    answers ``flat`` (n, 4p + pθ + n + 2: ``types.Controls``) and α's sparse parts
    (``record.alpha_sparse``); ``answered``, if given (n bytes 0/1: a (n,) bool array's
    ``tobytes()``), is the optional last key of a drift/restart run's record
    (zflock/core/outages.py ``ANSWERED_KEY``)."""
    cdef Py_ssize_t n = q.shape[0], i, e, w = 0, a0 = 4 * p + npar, E = cols.shape[0]
    if (qd.shape[0] != n or q.shape[1] != p or qd.shape[1] != p or q0.shape[0] != p or qd0.shape[0] != p
            or qdd0.shape[0] != p or offsets.shape[0] != n + 1 or offsets[n] != E or flat.shape[0] != n
            or flat.shape[1] != a0 + n + 2 or k < 0):
        raise ValueError("pack_round_record: buffers of inconsistent shapes")
    cdef bint has_answered = answered is not None
    cdef const char* ab = NULL
    if has_answered:
        if len(answered) != n:
            raise ValueError("pack_round_record: buffers of inconsistent shapes")
        ab = answered
    fill_b, offs_b, cols_b, vals_b = alpha_parts
    cdef const char* fb = fill_b
    cdef const char* ob = offs_b
    cdef const char* cb = cols_b
    cdef const char* vb = vals_b
    cdef Py_ssize_t fl = len(fill_b), ol = len(offs_b), cl = len(cols_b), vl = len(vals_b)
    cdef Py_ssize_t size = 512 + 16 * (5 * n * p + n * npar + n + 3 * p) + 10 * (n + E) + fl + ol + cl + vl
    if has_answered:
        size += 64 + n
    cdef _Buf buf = _Buf(size)
    cdef uint8_t* b = buf.b
    cdef uint64_t tb
    cdef int s
    cdef double x
    with nogil:
        w += _put(b + w, b"\xde\x00\x10", 3)  # a map of 16 keys (17 with "answered")
        if has_answered:
            b[2] = 0x11
        w += _put_str(b + w, "k", 1)
        w += _put_uint64(b + w, <uint64_t>k)
        w += _put_str(b + w, "t", 1)
        b[w] = 0xcb
        tb = zf_bits(t)
        for s in range(8):
            b[w + 1 + s] = <uint8_t>(tb >> (56 - 8 * s))
        w += 9
        w += _put_str(b + w, "final", 5)
        b[w] = 0xc2
        w += 1
        w += _put_f64map_head(b + w, "q", 1, n, p, 2, 8 * n * p)
        w += _put_rows(b + w, q, 0, p)
        w += _put_f64map_head(b + w, "qd", 2, n, p, 2, 8 * n * p)
        w += _put_rows(b + w, qd, 0, p)
        w += _put_f64map_head(b + w, "q0", 2, p, 0, 1, 8 * p)
        for i in range(p):
            x = q0[i]
            memcpy(b + w, &x, 8)
            w += 8
        w += _put_f64map_head(b + w, "qd0", 3, p, 0, 1, 8 * p)
        for i in range(p):
            x = qd0[i]
            memcpy(b + w, &x, 8)
            w += 8
        w += _put_f64map_head(b + w, "qdd0", 4, p, 0, 1, 8 * p)
        for i in range(p):
            x = qdd0[i]
            memcpy(b + w, &x, 8)
            w += 8
        w += _put_str(b + w, "neighbours", 10)
        w += _put_array(b + w, n)
        for i in range(n):
            w += _put_array(b + w, offsets[i + 1] - offsets[i])
            for e in range(offsets[i], offsets[i + 1]):
                w += _put_uint(b + w, <uint64_t>cols[e])
        w += _put_f64map_head(b + w, "u", 1, n, p, 2, 8 * n * p)
        w += _put_rows(b + w, flat, 0, p)
        w += _put_f64map_head(b + w, "v", 1, n, p, 2, 8 * n * p)
        w += _put_rows(b + w, flat, p, p)
        w += _put_f64map_head(b + w, "v_dot", 5, n, p, 2, 8 * n * p)
        w += _put_rows(b + w, flat, 2 * p, p)
        w += _put_f64map_head(b + w, "s", 1, n, p, 2, 8 * n * p)
        w += _put_rows(b + w, flat, 3 * p, p)
        w += _put_f64map_head(b + w, "theta_hat", 9, n, npar, 2, 8 * n * npar)
        w += _put_rows(b + w, flat, 4 * p, npar)
        w += _put_str(b + w, "alpha", 5)
        w += _put(b + w, b"\x88\xa2nd\x01\xa5dtype\xa3<f8\xa5shape\x92", 22)
        w += _put_uint(b + w, n)
        w += _put_uint(b + w, n + 1)
        w += _put(b + w, b"\xa6sparse\xa9rows-fill\xa4fill", 22)
        w += _put_bin(b + w, fl)
        w += _put(b + w, fb, fl)
        w += _put_str(b + w, "offsets", 7)
        w += _put_bin(b + w, ol)
        w += _put(b + w, ob, ol)
        w += _put_str(b + w, "cols", 4)
        w += _put_bin(b + w, cl)
        w += _put(b + w, cb, cl)
        w += _put_str(b + w, "vals", 4)
        w += _put_bin(b + w, vl)
        w += _put(b + w, vb, vl)
        w += _put_f64map_head(b + w, "beta", 4, n, 0, 1, 8 * n)
        for i in range(n):
            x = flat[i, a0 + n + 1]
            memcpy(b + w, &x, 8)
            w += 8
        if has_answered:  # {"nd": 1, "dtype": "|b1", "shape": [n], "data": n bytes}, as _record_default packs it
            w += _put_str(b + w, "answered", 8)
            w += _put(b + w, b"\x84\xa2nd\x01\xa5dtype\xa3|b1\xa5shape", 21)
            w += _put_array(b + w, 1)
            w += _put_uint(b + w, n)
            w += _put(b + w, b"\xa4data", 5)
            w += _put_bin(b + w, n)
            w += _put(b + w, ab, n)
    if w > size:
        raise MemoryError("pack_round_record: buffer overrun")  # cannot happen: size bounds every part
    return PyBytes_FromStringAndSize(<char*>b, w)


# ============================================================================= record batch decoder
# (orch, phase D) — the compiled half of zflock/net/wire/records.py ``unpack_records``:
# the records of a telemetry batch, each parsed by hand in the canonical layout the plant's
# packer writes (``pack_round_record`` above, or the wire's ``pack_record`` of make_record's dict
# plus the optional fault keys), every check of the wire's ``unpack_record`` passed:
#
#   map(16 + optional | 9 when final) k <uint ≤ 2**62>, t <float64, finite>, final <bool>,
#   q, qd (n, p), q0, qd0, qdd0 (p,), neighbours [n × [<uint ≤ n> ...]],
#   (not final) u, v, v_dot, s (n, p), theta_hat (n, pθ),
#   alpha {nd, dtype <f8, shape [n, n+1], sparse rows-fill, fill, offsets, cols, vals},
#   beta (n,), then any of the optional keys (zflock/core/faults.py fault_key_shapes), once
#   each, every array map {"nd": 1, "dtype", "shape", "data"} of its fixed dtype and
#   shape, every float64 finite, α's parts consistent (the checks of the core's
#   ``alpha_dense``, zflock/core/_kernels.pyx)
#
# and nothing after.  Anything else — another layout, an extra key, a record to reject —
# is None in the answer, and the wire's ``unpack_record`` (the oracle) decides and names
# the reason.  The arrays of the accepted records of a batch are copied into one block
# per quantity (rows in batch order); each record's values are read-only row views of
# those blocks, α dense (n, n+1).  This section touches nothing above it but the msgpack
# read helpers (_get_uint, _get_array, _get_bin, _expect) and zf_bits.

cdef enum:
    RB_Q = 0
    RB_QD = 1
    RB_Q0 = 2
    RB_QD0 = 3
    RB_QDD0 = 4
    RB_U = 5
    RB_V = 6
    RB_VDOT = 7
    RB_S = 8
    RB_TH = 9
    RB_ALPHA = 10
    RB_BETA = 11
    RB_DELIVERED = 12
    RB_DROPPED = 13
    RB_DELAYED = 14
    RB_NOISY = 15
    RB_SATURATED = 16
    RB_UAPPLIED = 17
    RB_ANSWERED = 18
    RB_FIELDS = 19
    RB_FIRST_OPT = 12


cdef struct _RecPos:
    int64_t k
    double t
    int final
    int ok
    uint32_t has  # bit f: field f present
    Py_ssize_t off[RB_FIELDS]  # where field f's data starts (α: its 'fill')
    Py_ssize_t a_offs  # α's offsets, cols, vals and E
    Py_ssize_t a_cols
    Py_ssize_t a_vals
    int64_t a_E
    Py_ssize_t nb  # the neighbours' outer array header
    int64_t nb_total  # ids in all


_RB_NAMES = ("q", "qd", "q0", "qd0", "qdd0", "u", "v", "v_dot", "s", "theta_hat", "alpha", "beta",
             "delivered", "dropped", "delayed", "noisy", "saturated", "u_applied", "answered")
cdef tuple _RB_KEYS = tuple(_RB_NAMES)
cdef tuple _RB_WIRE = tuple(bytes([0xa0 | len(s)]) + s.encode() for s in _RB_NAMES)
cdef tuple _RB_DTYPE = (b"<f8",) * 12 + (b"|b1", b"|b1", b"<i8", b"|b1", b"|b1", b"<f8", b"|b1")


cdef inline int _rb_uint(const uint8_t* b, Py_ssize_t end, Py_ssize_t* pos, int64_t* out) noexcept nogil:
    """A non-negative msgpack int up to uint64 (≤ 2**62 for uint64: the oracle's bound)."""
    cdef Py_ssize_t i = pos[0]
    cdef uint64_t x = 0
    cdef int s
    if i < end and b[i] == 0xcf:
        if i + 9 > end:
            return 0
        for s in range(8):
            x = (x << 8) | b[i + 1 + s]
        if x > (<uint64_t>1 << 62):
            return 0
        out[0] = <int64_t>x
        pos[0] = i + 9
        return 1
    return _get_uint(b, end, pos, out)


cdef inline int _rb_map(const uint8_t* b, Py_ssize_t end, Py_ssize_t* pos, int64_t* out) noexcept nogil:
    return _get_len(b, end, pos, out, 0x80, 0xde)


cdef inline int _rb_array_map(const uint8_t* b, Py_ssize_t end, Py_ssize_t* pos, const char* dtype, int nd,
                              int64_t d0, int64_t d1, Py_ssize_t nbytes, Py_ssize_t* off) noexcept nogil:
    """{"nd": 1, "dtype": dtype (3 characters), "shape": [d0(, d1)], "data": <bin of nbytes>}
    at b[pos]; the data's start in ``off``."""
    cdef int64_t v, cnt
    if not (_expect(b, end, pos, b"\x84\xa2nd\x01\xa5dtype\xa3", 12) and _expect(b, end, pos, dtype, 3)
            and _expect(b, end, pos, b"\xa5shape", 6) and _get_array(b, end, pos, &cnt) and cnt == nd
            and _get_uint(b, end, pos, &v) and v == d0):
        return 0
    if nd == 2 and not (_get_uint(b, end, pos, &v) and v == d1):
        return 0
    if not (_expect(b, end, pos, b"\xa4data", 5) and _get_bin(b, end, pos, &v)) or v != nbytes or pos[0] + v > end:
        return 0
    off[0] = pos[0]
    pos[0] += v
    return 1


cdef inline bint _rb_finite(const uint8_t* b, Py_ssize_t off, Py_ssize_t count) noexcept nogil:
    return _all_finite(b + off, count)


cdef inline int64_t _rb_i8(const uint8_t* b, Py_ssize_t off, Py_ssize_t i) noexcept nogil:
    cdef int64_t x
    memcpy(&x, b + off + 8 * i, 8)
    return x


cdef int _rb_parse(const uint8_t* b, Py_ssize_t end, int64_t n, int64_t p, int64_t npar, const Py_ssize_t* nbytes,
                   const int* nds, const int64_t* d0s, const int64_t* d1s, const char** wire_keys,
                   const Py_ssize_t* wire_lens, const char** dtypes, _RecPos* r) noexcept nogil:
    """1 if b[0:end] is a canonical record that passes every check (positions in ``r``), else 0."""
    cdef Py_ssize_t pos = 0, rpos
    cdef int64_t count, v, rows, c, j, i, prev, e, lo, hi
    cdef int f, parsed
    cdef uint64_t tb = 0
    cdef int s
    r.has = 0
    if not _rb_map(b, end, &pos, &count):
        return 0
    if not (_expect(b, end, &pos, b"\xa1k", 2) and _rb_uint(b, end, &pos, &r.k)):
        return 0
    if not (_expect(b, end, &pos, b"\xa1t\xcb", 3) and pos + 8 <= end):
        return 0
    for s in range(8):
        tb = (tb << 8) | b[pos + s]
    memcpy(&r.t, &tb, 8)
    pos += 8
    if not isfinite(r.t):
        return 0
    if not (_expect(b, end, &pos, b"\xa5final", 6) and pos < end and (b[pos] == 0xc2 or b[pos] == 0xc3)):
        return 0
    r.final = b[pos] == 0xc3
    pos += 1
    if count != (9 if r.final else 16) and (r.final or count < 16 or count > 16 + RB_FIELDS - RB_FIRST_OPT):
        return 0
    for f in range(RB_QDD0 + 1):  # q, qd, q0, qd0, qdd0
        if not (_expect(b, end, &pos, wire_keys[f], wire_lens[f])
                and _rb_array_map(b, end, &pos, dtypes[f], nds[f], d0s[f], d1s[f], nbytes[f], &r.off[f])):
            return 0
        r.has |= (<uint32_t>1) << f
    if not _expect(b, end, &pos, b"\xaaneighbours", 11):
        return 0
    r.nb = pos  # the outer header, whatever its form
    if not (_get_array(b, end, &pos, &rows) and rows == n):
        return 0
    r.nb_total = 0
    for i in range(n):
        if not _get_array(b, end, &pos, &c):
            return 0
        for j in range(c):
            if not (_get_uint(b, end, &pos, &v) and v <= n):
                return 0
        r.nb_total += c
    parsed = 9
    if not r.final:
        for f in range(RB_U, RB_BETA + 1):
            if not _expect(b, end, &pos, wire_keys[f], wire_lens[f]):
                return 0
            if f == RB_ALPHA:
                if not (_expect(b, end, &pos, b"\x88\xa2nd\x01\xa5dtype\xa3<f8\xa5shape\x92", 22)
                        and _get_uint(b, end, &pos, &v) and v == n and _get_uint(b, end, &pos, &v) and v == n + 1
                        and _expect(b, end, &pos, b"\xa6sparse\xa9rows-fill\xa4fill", 22)
                        and _get_bin(b, end, &pos, &v) and v == 8 * n and pos + v <= end):
                    return 0
                r.off[f] = pos
                pos += v
                if not (_expect(b, end, &pos, b"\xa7offsets", 8) and _get_bin(b, end, &pos, &v)
                        and v == 8 * (n + 1) and pos + v <= end):
                    return 0
                r.a_offs = pos
                pos += v
                if not (_expect(b, end, &pos, b"\xa4cols", 5) and _get_bin(b, end, &pos, &v)
                        and v % 8 == 0 and pos + v <= end):
                    return 0
                r.a_cols = pos
                r.a_E = v // 8
                pos += v
                if not (_expect(b, end, &pos, b"\xa4vals", 5) and _get_bin(b, end, &pos, &v)
                        and v == 8 * r.a_E and pos + v <= end):
                    return 0
                r.a_vals = pos
                pos += v
            elif not _rb_array_map(b, end, &pos, dtypes[f], nds[f], d0s[f], d1s[f], nbytes[f], &r.off[f]):
                return 0
            r.has |= (<uint32_t>1) << f
        parsed = 16
        while parsed < count:  # the optional keys, any order, once each
            for f in range(RB_FIRST_OPT, RB_FIELDS):
                if not (r.has >> f) & 1 and _expect(b, end, &pos, wire_keys[f], wire_lens[f]):
                    break
            else:
                return 0
            if not _rb_array_map(b, end, &pos, dtypes[f], nds[f], d0s[f], d1s[f], nbytes[f], &r.off[f]):
                return 0
            r.has |= (<uint32_t>1) << f
            parsed += 1
    if parsed != count or pos != end:
        return 0
    # the values: every float64 finite, α's parts consistent (``alpha_dense``'s checks)
    for f in range(RB_FIELDS):
        if (r.has >> f) & 1 and f != RB_ALPHA and dtypes[f][0] == 60 and dtypes[f][1] == 102:  # "<f"
            if not _rb_finite(b, r.off[f], nbytes[f] // 8):
                return 0
    if not r.final:
        if _rb_i8(b, r.a_offs, 0) != 0 or _rb_i8(b, r.a_offs, n) != r.a_E:
            return 0
        for i in range(n):
            lo = _rb_i8(b, r.a_offs, i)
            hi = _rb_i8(b, r.a_offs, i + 1)
            if hi < lo:
                return 0
            prev = -1
            for e in range(lo, hi):
                c = _rb_i8(b, r.a_cols, e)
                if c <= prev or c > n or c == i + 1:
                    return 0
                prev = c
        if not (_rb_finite(b, r.off[RB_ALPHA], n) and _rb_finite(b, r.a_vals, r.a_E)):
            return 0
    return 1


def decode_records(list packed, int64_t n, int64_t p, int64_t npar, dict columns=None):
    """The records of a telemetry batch (``packed``: their msgpack bytes), each as the dict
    zflock/net/wire/records.py ``unpack_record`` gives — the same keys in the same order,
    arrays equal bit for bit (read-only row views of one block per quantity; α dense) — if it is
    in the canonical layout and passes every check (see above), else None: the wire's
    ``unpack_record`` decides it.  ``columns``, if given, gets those blocks: key → array
    whose rows are that key's values in the accepted records carrying it, in order."""
    cdef Py_ssize_t m = len(packed), j, f, i, e, cnt, nb_pos
    cdef Py_ssize_t nbytes[RB_FIELDS]
    cdef int nds[RB_FIELDS]
    cdef int64_t d0s[RB_FIELDS]
    cdef int64_t d1s[RB_FIELDS]
    cdef const char* wire_keys[RB_FIELDS]
    cdef Py_ssize_t wire_lens[RB_FIELDS]
    cdef const char* dtypes[RB_FIELDS]
    cdef Py_ssize_t rows[RB_FIELDS]
    cdef Py_ssize_t filled[RB_FIELDS]
    cdef uint8_t* dst[RB_FIELDS]
    cdef const uint8_t* b
    cdef _RecPos* rp
    cdef _RecPos* pos_all
    cdef int64_t c, v, lo, hi
    cdef double fill
    cdef double* arow
    cdef uint8_t[::1] mv
    if n < 0 or p < 0 or npar < 0:
        raise ValueError("decode_records: negative sizes")
    shapes = ((n, p), (n, p), (p,), (p,), (p,), (n, p), (n, p), (n, p), (n, p), (n, npar), (n, n + 1), (n,),
              (n, n + 1), (n, n + 1), (n,), (n,), (n,), (n, p), (n,))
    np_dtypes = (np.float64,) * 12 + (np.bool_, np.bool_, np.int64, np.bool_, np.bool_, np.float64, np.bool_)
    for f in range(RB_FIELDS):
        shp = shapes[f]
        nds[f] = len(shp)
        d0s[f] = shp[0]
        d1s[f] = shp[1] if len(shp) == 2 else 0
        nbytes[f] = (1 if _RB_DTYPE[f] == b"|b1" else 8) * d0s[f] * (d1s[f] if nds[f] == 2 else 1)
        wire_keys[f] = <const char*>_RB_WIRE[f]
        wire_lens[f] = len(_RB_WIRE[f])
        dtypes[f] = <const char*>_RB_DTYPE[f]
        rows[f] = 0
        filled[f] = 0
    out = [None] * m
    if m == 0:
        return out
    pos_all = <_RecPos*>calloc(m, sizeof(_RecPos))
    if pos_all == NULL:
        raise MemoryError()
    try:
        for j in range(m):
            data = packed[j]
            rp = &pos_all[j]
            if type(data) is not bytes:
                rp.ok = 0
                continue
            b = <const uint8_t*><const char*>data
            cnt = len(data)
            with nogil:
                rp.ok = _rb_parse(b, cnt, n, p, npar, nbytes, nds, d0s, d1s, wire_keys, wire_lens, dtypes, rp)
            if rp.ok:
                for f in range(RB_FIELDS):
                    if (rp.has >> f) & 1:
                        rows[f] += 1
        blocks = [None] * RB_FIELDS
        for f in range(RB_FIELDS):
            if rows[f] == 0:
                continue
            raw = np.empty(rows[f] * nbytes[f], dtype=np.uint8)
            blocks[f] = raw.view(np_dtypes[f]).reshape((rows[f],) + shapes[f])
            dst[f] = NULL
            if rows[f] * nbytes[f]:
                mv = raw
                dst[f] = &mv[0]
        for j in range(m):
            rp = &pos_all[j]
            if not rp.ok:
                continue
            data = packed[j]
            b = <const uint8_t*><const char*>data
            with nogil:
                for f in range(RB_FIELDS):
                    if not (rp.has >> f) & 1:
                        continue
                    if f == RB_ALPHA:  # dense: each row its fill, then its listed entries
                        arow = <double*>(dst[f] + filled[f] * nbytes[f])
                        for i in range(n):
                            memcpy(&fill, b + rp.off[f] + 8 * i, 8)
                            for e in range(n + 1):
                                arow[i * (n + 1) + e] = fill
                            lo = _rb_i8(b, rp.a_offs, i)
                            hi = _rb_i8(b, rp.a_offs, i + 1)
                            for e in range(lo, hi):
                                c = _rb_i8(b, rp.a_cols, e)
                                memcpy(&arow[i * (n + 1) + c], b + rp.a_vals + 8 * e, 8)
                    elif nbytes[f]:
                        memcpy(dst[f] + filled[f] * nbytes[f], b + rp.off[f], nbytes[f])
                    filled[f] += 1
        for f in range(RB_FIELDS):
            filled[f] = 0
            if blocks[f] is not None:
                blocks[f].flags.writeable = False
                if columns is not None:
                    columns[_RB_KEYS[f]] = blocks[f]
        for j in range(m):
            rp = &pos_all[j]
            if not rp.ok:
                continue
            data = packed[j]
            b = <const uint8_t*><const char*>data
            rec = {"k": rp.k, "t": rp.t, "final": bool(rp.final)}
            for f in range(RB_BETA + 1):
                if (rp.has >> f) & 1:
                    rec[_RB_KEYS[f]] = blocks[f][filled[f]]
                    filled[f] += 1
            nb = [None] * n
            nb_pos = rp.nb
            _get_array(b, len(data), &nb_pos, &c)
            for i in range(n):
                _get_array(b, len(data), &nb_pos, &c)
                row = [None] * c
                for e in range(c):
                    _get_uint(b, len(data), &nb_pos, &v)
                    row[e] = v
                nb[i] = row
            rec["neighbours"] = nb
            for f in range(RB_FIRST_OPT, RB_FIELDS):
                if (rp.has >> f) & 1:
                    rec[_RB_KEYS[f]] = blocks[f][filled[f]]
                    filled[f] += 1
            out[j] = rec
    finally:
        free(pos_all)
    return out
