"""The two per-round messages (wire schema v3): the plant's measurement ``meas`` and a
follower's answer ``ctrl`` (α sparse), their general encoders and decoders, and the
per-round codecs ``MeasEncoder``, ``CtrlDecoder`` and ``FollowerCodec`` that write and
parse them through the compiled codec first."""
from __future__ import annotations

import struct
from typing import Sequence

import msgpack
import numpy as np

from zflock.core.record import CONTROL_KEYS
from zflock.core.types import AgentOutput, Measurement, Measurements, output_floats
from zflock.net.wire.fields import _F8, _I8, _block, _checked_block, _codec, _first_nonfinite, _int, _nonfinite
from zflock.net.wire.header import (MAX_MESSAGE_BYTES, Dims, WireError, _as_msg, _check, _check_round, _header,
                                    _pack, header_prefix)


# ----------------------------------------------------------------------------- measurement


def encode_measurement(m: Measurement, run: str, digest: str | None = None) -> bytes:
    msg = _header("meas", run, m.round, "plant", {"sc": digest} if digest and m.round == 0 else None)
    msg["id"] = int(m.follower_id)
    ids = m.neighbour_ids
    msg["ids"] = ids.tolist() if isinstance(ids, np.ndarray) else [int(j) for j in ids]
    msg["dims"] = [len(m.q), len(msg["ids"])]
    msg["f"] = _block((m.q, m.qd, m.rel_q, m.rel_qd))
    return _pack(msg)


def decode_measurement_flat(data: "bytes | dict", *, run: str, follower_id: int, dims: Dims,
                            round: int | None = None, digest: str | None = None) -> tuple[int, tuple, bytes]:
    """Follower ``follower_id``'s measurement (it arrived on ``meas/<follower_id>``) as
    (round, neighbour ids as a tuple of ints, the float block ``f`` as it came:
    q ‖ q̇ ‖ rel_q ‖ rel_q̇, little-endian float64) — what a follower's step takes
    (agent/law.py ``FollowerLaw.step_flat``), validated as every message is."""
    msg = _as_msg(data)
    _check(msg, "meas", run, "plant", None, digest)
    fid = _int(msg.get("id"), "id", 1, dims.n)
    if fid != follower_id:
        raise WireError(f"measurement for follower {fid} on follower {follower_id}'s key")
    _check_round(msg, round)
    ids_raw = msg.get("ids")
    if type(ids_raw) is not list or not all(type(j) is int for j in ids_raw):
        raise WireError("field 'ids' is not a list of integers")
    if ids_raw != sorted(set(ids_raw)):
        raise WireError("field 'ids' is not sorted and unique")
    if ids_raw and (ids_raw[0] < 0 or ids_raw[-1] > dims.n or follower_id in ids_raw):
        raise WireError(f"field 'ids' = {ids_raw} names an agent outside 0..{dims.n} or itself")
    nk, p = len(ids_raw), dims.p
    sizes = (p, p, nk * p, nk * p)
    f = _checked_block(msg, [p, nk], sum(sizes))
    bad = _first_nonfinite(f)
    if bad is not None:
        raise _nonfinite(_MEAS_NAMES, sizes, bad, struct.unpack_from("<d", f, 8 * bad)[0])
    return msg["k"], tuple(ids_raw), f


def decode_measurement(data: bytes, *, run: str, follower_id: int, dims: Dims,
                       round: int | None = None, digest: str | None = None) -> Measurement:
    """Follower ``follower_id``'s measurement as a ``Measurement`` of tuples of floats (rows
    of tuples for rel_q, rel_qd) and a tuple of ids (``decode_measurement_flat``'s checks)."""
    k, ids, f = decode_measurement_flat(data, run=run, follower_id=follower_id, dims=dims, round=round,
                                        digest=digest)
    nk, p = len(ids), dims.p
    v = struct.unpack(f"<{len(f) // 8}d", f)
    rel_q = tuple(tuple(v[lo:lo + p]) for lo in range(2 * p, 2 * p + nk * p, p))
    rel_qd = tuple(tuple(v[lo:lo + p]) for lo in range(2 * p + nk * p, 2 * p + 2 * nk * p, p))
    return Measurement(round=k, follower_id=follower_id, q=tuple(v[:p]), qd=tuple(v[p:2 * p]),
                       neighbour_ids=ids, rel_q=rel_q, rel_qd=rel_qd)


_MEAS_NAMES = ("q", "qd", "rel_q", "rel_qd")


# ----------------------------------------------------------------------------- agent output


def _encode_ctrl(k: int, follower_id: int, p: int, n_params: int, floats: Sequence[float] | np.ndarray, run: str,
                 digest: str | None) -> bytes:
    """A ctrl message from follower ``follower_id``'s answer as ``types.output_floats``
    (u, v, v̇, s, θ̂, α (n+1), β), α made sparse: follower i's own α_ii, which no round
    changes, stands for every α_ij with the same bits, and ``aj`` lists the others."""
    i = int(follower_id)
    a0 = 4 * p + n_params
    n = len(floats) - a0 - 2
    if not 1 <= i <= n:
        raise WireError(f"follower {i}'s answer holds α for agents 0..{n}: it has no α_ii")
    dense = np.ascontiguousarray(floats, dtype=_F8)
    alpha = dense[a0:a0 + n + 1]
    aj = np.flatnonzero(alpha.view(_I8) != alpha.view(_I8)[i])
    msg = _header("ctrl", run, k, f"agent-{i}", {"sc": digest} if digest and k == 0 else None)
    msg["id"] = i
    msg["dims"] = [p, n_params, n, len(aj)]
    msg["aj"] = aj.tolist()
    msg["f"] = _block((dense[:a0], dense[-1:], alpha[i:i + 1], alpha[aj]))
    return _pack(msg)


def encode_output(o: AgentOutput, run: str, digest: str | None = None) -> bytes:
    return _encode_ctrl(o.round, o.follower_id, len(o.u), len(o.theta_hat), output_floats(o), run, digest)


def encode_output_block(k: int, follower_id: int, block, dims: Dims, run: str, digest: str | None = None) -> bytes:
    """A ctrl message from the answer as one float block (``types.output_floats`` order,
    little-endian float64 bytes or an array): what ``FollowerLaw.step_flat`` returns."""
    floats = np.frombuffer(block, dtype=_F8) if isinstance(block, (bytes, bytearray, memoryview)) else block
    return _encode_ctrl(k, follower_id, dims.p, dims.n_params, floats, run, digest)


_OUTPUT_NAMES = CONTROL_KEYS  # an AgentOutput's fields, in its block order


def _output_sizes(dims: Dims) -> tuple[int, ...]:
    p = dims.p
    return (p, p, p, p, dims.n_params, dims.n + 1, 1)


def _output_msg(data: "bytes | dict", run: str, follower_id: int, dims: Dims, round: int | None,
                digest: str | None) -> dict:
    msg = _as_msg(data)
    _check(msg, "ctrl", run, f"agent-{follower_id}", None, digest)
    fid = _int(msg.get("id"), "id", 1, dims.n)
    if fid != follower_id:
        raise WireError(f"output of follower {fid} on follower {follower_id}'s key")
    _check_round(msg, round)
    return msg


def decode_output_block(data: bytes | dict, *, run: str, follower_id: int, dims: Dims,
                        round: int | None = None, digest: str | None = None) -> bytes:
    """Follower ``follower_id``'s answer (it arrived on ``ctrl/<follower_id>``) as one dense
    float block (``types.output_floats`` order, α over all n + 1 agents, little-endian
    float64 bytes) for ``types.Controls.from_blocks``: the plant stacks the blocks of all
    followers instead of building N objects."""
    msg = _output_msg(data, run, follower_id, dims, round, digest)
    p, npar, n = dims.p, dims.n_params, dims.n
    got = msg.get("dims")
    if not (type(got) is list and len(got) == 4 and got[:3] == [p, npar, n] and type(got[3]) is int
            and 0 <= got[3] <= n):
        raise WireError(f"field 'dims' = {got!r}, expected [{p}, {npar}, {n}, m] (0 <= m <= {n})")
    m = got[3]
    aj = msg.get("aj")
    if type(aj) is not list or len(aj) != m or not all(type(j) is int for j in aj):
        raise WireError(f"field 'aj' is not a list of {m} integers")
    if aj != sorted(set(aj)) or (aj and (aj[0] < 0 or aj[-1] > n)) or follower_id in aj:
        raise WireError(f"field 'aj' = {aj[:16]} is not ascending agent ids in 0..{n} without {follower_id}")
    a0 = 4 * p + npar
    f = _checked_block(msg, got, a0 + 2 + m)
    bad = _first_nonfinite(f)
    if bad is not None:
        value = struct.unpack_from("<d", f, 8 * bad)[0]
        if bad < a0:
            raise _nonfinite(_OUTPUT_NAMES[:5], (p, p, p, p, npar), bad, value)
        if bad == a0:
            raise WireError(f"'beta' holds a non-finite number ({value!r} at element 0)")
        j = follower_id if bad == a0 + 1 else aj[bad - a0 - 2]
        raise WireError(f"'alpha' holds a non-finite number ({value!r} at element {j})")
    vals = np.frombuffer(f, dtype=_F8)
    out = np.empty(a0 + n + 2, dtype=_F8)
    out[:a0] = vals[:a0]
    out[a0:a0 + n + 1] = vals[a0 + 1]
    out[a0 + np.asarray(aj, dtype=np.int64)] = vals[a0 + 2:]
    out[-1] = vals[a0]
    return out.tobytes()


def decode_output(data: bytes, *, run: str, follower_id: int, dims: Dims,
                  round: int | None = None, digest: str | None = None) -> AgentOutput:
    """Follower ``follower_id``'s answer (it arrived on ``ctrl/<follower_id>``), its
    vectors as tuples of floats, as the follower's step built them."""
    msg = _output_msg(data, run, follower_id, dims, round, digest)
    f = decode_output_block(msg, run=run, follower_id=follower_id, dims=dims, round=round, digest=digest)
    vals = struct.unpack(f"<{len(f) // 8}d", f)
    cut = []
    lo = 0
    for size in _output_sizes(dims):
        cut.append(tuple(vals[lo:lo + size]))
        lo += size
    u, v, v_dot, s, theta_hat, alpha, beta = cut
    return AgentOutput(round=msg["k"], follower_id=follower_id, u=u, v=v, v_dot=v_dot, s=s, theta_hat=theta_hat,
                       alpha=alpha, beta=beta[0])


# ----------------------------------------------------------------------------- the per-round codecs


class _Head:
    """The bytes every message of one type, run and sender starts with, as ``_header`` and
    msgpack pack them (map byte, v, type, run, k, from and, in round 0, sc): the compiled
    codec writes and checks the rest (zflock/net/_codec.pyx, "the wire codec")."""

    def __init__(self, type_: str, run: str, sender: str | None, digest: str | None, fields: int):
        self._base = header_prefix(type_, run) + b"\xa1k"
        self.sender = b"" if sender is None else msgpack.packb("from") + msgpack.packb(sender)
        self.sc = msgpack.packb("sc") + msgpack.packb(digest) if digest else b""
        self._entries = 5 + fields
        self.opening = bytes((0x80 | self._entries,)) + self._base
        """The map byte, v, type, run and "k" of a message without ``sc`` (every round but 0):
        ``common(k)`` is this and k packed (``FollowerCodec.heads`` packs k once for two)."""
        self._k = -1
        self._common = b""

    def common(self, k: int) -> bytes:
        """Map byte, v, type, run, k (the sender's part is ``sender`` and, in round 0, ``sc``)."""
        if k != self._k:
            opening = bytes((0x80 | (self._entries + 1),)) + self._base if k == 0 and self.sc else self.opening
            self._common = opening + msgpack.packb(int(k))
            self._k = k
        return self._common

    def of(self, k: int) -> bytes:
        return self.common(k) + self.sender + (self.sc if k == 0 else b"")


class MeasEncoder:
    """The plant's ``meas`` messages of a round, all at once: from the stacked
    ``types.Measurements`` in one compiled call (the same bytes as ``encode_measurement``
    of each follower's ``Measurement``, tests/test_wire.py), else one by one."""

    def __init__(self, run: str, digest: str | None = None):
        self.run, self.digest = run, digest
        self._head = _Head("meas", run, "plant", digest, 4)
        self._ext = _codec()

    def encode_all(self, meas) -> list[bytes]:
        if self._ext is not None and isinstance(meas, Measurements):
            try:
                return self._ext.encode_meas_all(self._head.of(meas.round), meas.q, meas.qd, meas.offsets, meas.cols,
                                                 meas.rel_q, meas.rel_qd, MAX_MESSAGE_BYTES)
            except ValueError as exc:
                raise WireError(str(exc)) from None
        return [encode_measurement(m, self.run, self.digest) for m in meas]


class CtrlDecoder:
    """The plant's decoder of the followers' answers: ``decode_block(payload, i, k)`` is
    ``decode_output_block`` — the same checks, the same block — with the compiled codec's
    parse first; anything it does not take (another layout, a message to reject) goes
    through ``decode_output_block``, which accepts it or names the reason."""

    def __init__(self, run: str, digest: str | None, dims: Dims):
        self.run, self.digest, self.dims = run, digest, dims
        self._head = _Head("ctrl", run, None, digest, 4)
        self._senders = [b""] + [msgpack.packb("from") + msgpack.packb(f"agent-{i}") for i in range(1, dims.n + 1)]
        self._ext = _codec()

    def parse_block(self, payload: bytes, follower_id: int, k: int) -> bytes | None:
        """The block of agent-``follower_id``'s answer for round k if it is in exactly the
        compiled codec's layout (the whole header of round k from that sender) and passes
        every check; else None (``decode_block`` then accepts it or says why)."""
        if self._ext is None or type(payload) is not bytes:
            return None
        d = self.dims
        sender = self._senders[follower_id] + (self._head.sc if k == 0 else b"")
        return self._ext.parse_ctrl(payload, self._head.common(k), sender, follower_id, d.n, d.p, d.n_params)

    def decode_block(self, payload: bytes, follower_id: int, k: int) -> bytes:
        block = self.parse_block(payload, follower_id, k)
        if block is not None:
            return block
        return decode_output_block(payload, run=self.run, follower_id=follower_id, dims=self.dims, round=k,
                                   digest=self.digest)


class FollowerCodec:
    """Follower i's two per-round messages: ``decode(payload, k)`` is
    ``decode_measurement_flat`` (compiled parse first, the general decoder for anything it
    does not take) and ``encode(k, block)`` is ``encode_output_block`` (compiled)."""

    def __init__(self, run: str, digest: str | None, dims: Dims, follower_id: int):
        self.run, self.digest, self.dims, self.follower_id = run, digest, dims, int(follower_id)
        self._meas = _Head("meas", run, "plant", digest, 4)
        self._ctrl = _Head("ctrl", run, f"agent-{self.follower_id}", digest, 4)
        self._opened = (self._meas.opening, self._meas.sender, self._ctrl.opening, self._ctrl.sender)
        self._ext = _codec()

    @property
    def compiled(self) -> bool:
        return self._ext is not None

    def heads(self, k: int) -> tuple[bytes, bytes]:
        """(the meas header expected for round k, the ctrl header of the answer): what the
        compiled follower round (agent/law.py ``CompiledLaw.step_wire``) parses and writes
        after.  ``_Head.of`` of both, with k packed once: every round of a follower calls it."""
        if k == 0:
            return self._meas.of(0), self._ctrl.of(0)
        kb = msgpack.packb(int(k))
        meas_open, meas_sender, ctrl_open, ctrl_sender = self._opened
        return meas_open + kb + meas_sender, ctrl_open + kb + ctrl_sender

    def parse(self, payload: bytes | dict, k: int) -> tuple[tuple, bytes] | None:
        """(ids, f) of a measurement for round k in exactly the compiled codec's layout
        that passes every check, else None (``decode`` then accepts it or says why not)."""
        if self._ext is None or type(payload) is not bytes:
            return None
        d = self.dims
        return self._ext.parse_meas(payload, self._meas.of(k), self.follower_id, d.n, d.p)

    def decode(self, data: "bytes | dict", k: int) -> tuple[tuple, bytes]:
        got = self.parse(data, k)
        if got is not None:
            return got
        _, ids, f = decode_measurement_flat(data, run=self.run, follower_id=self.follower_id, dims=self.dims,
                                            round=k, digest=self.digest)
        return ids, f

    def encode(self, k: int, block) -> bytes:
        if self._ext is not None:
            d = self.dims
            try:
                return self._ext.encode_ctrl(self._ctrl.of(k), self.follower_id, d.n, d.p, d.n_params, block,
                                             MAX_MESSAGE_BYTES)
            except ValueError as exc:
                raise WireError(str(exc)) from None
        return encode_output_block(k, self.follower_id, block, self.dims, self.run, self.digest)
