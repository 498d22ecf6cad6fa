"""Values that cross between roles: what the plant tells a follower, what a follower
answers, what the leader supplies, and the plant's own state.

These are immutable records (``typing.NamedTuple``: built several times a round by every
process, and a named tuple is built in half the time of a frozen dataclass; fields are
read by name): what the plant builds holds numpy float64 arrays;
what a follower builds (``AgentOutput``) holds tuples of Python floats, because a
follower's step runs on plain floats (agent/law.py says why).  They carry no transport:
``zflock.net.wire`` turns them into versioned msgpack and back, and the in-process run
passes them around directly, so both runs hand the step functions identical values.

Symbols (the paper's):
    q_i, q̇_i        follower i's generalised coordinates and velocity   [m], [m/s]
    q_0, q̇_0, q̈_0   leader position, velocity, acceleration            [m], [m/s], [m/s²]
    u_i             follower i's control input (EL-dyn)                 [N] for LVLH
    a_ij            proximity adjacency: 1 iff ||q_i − q_j|| < R
"""
from __future__ import annotations

from dataclasses import dataclass
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

LEADER_ID = 0
"""The leader is agent 0; followers are 1..n."""


class Measurement(NamedTuple):
    """Everything follower ``follower_id`` may know at round ``round`` (the paper's
    information constraint): its own absolute state and, for each current
    neighbour j (0 = leader), the relative state.

    ``neighbour_ids`` is sorted ascending; row r of ``rel_q``/``rel_qd`` belongs to
    ``neighbour_ids[r]``.  rel_q = q_i − q_j [m], rel_qd = q̇_i − q̇_j [m/s].
    The plant builds it with (read-only) numpy arrays; decoded from the wire in a
    follower's process it holds tuples of the same floats (zflock/net/wire/rounds.py).
    """

    round: int
    follower_id: int
    q: np.ndarray | tuple[float, ...]  # (p,)
    qd: np.ndarray | tuple[float, ...]  # (p,)
    neighbour_ids: np.ndarray | tuple[int, ...]  # (k,) int64, sorted, values in 0..n, never follower_id
    rel_q: np.ndarray | tuple[tuple[float, ...], ...]  # (k, p)
    rel_qd: np.ndarray | tuple[tuple[float, ...], ...]  # (k, p)


class Measurements(Sequence):
    """Every follower's ``Measurement`` of one round, stacked: the plant's sensing step
    builds them at once (CSR over the edges of the graph the followers use).

    Follower i's neighbours are ``cols[offsets[i−1]:offsets[i]]`` (ascending, 0 =
    leader) and its relative states the same rows of ``rel_q``, ``rel_qd``; ``q``,
    ``qd`` (n, p) hold every follower's own state.  All arrays are read-only and
    C-contiguous, ready for the compiled kernels (zflock/core/kernels.py).  As a
    sequence, element i−1 is follower i's ``Measurement``, whose arrays are views of
    these (``measure`` returned a list of the same values before)."""

    __slots__ = ("round", "q", "qd", "offsets", "cols", "rel_q", "rel_qd")

    def __init__(self, round: int, q, qd, offsets, cols, rel_q, rel_qd):
        self.round = int(round)
        arrays = []
        for a, dtype in ((q, np.float64), (qd, np.float64), (offsets, np.int64), (cols, np.int64),
                         (rel_q, np.float64), (rel_qd, np.float64)):
            a = np.ascontiguousarray(a, dtype=dtype)
            a.flags.writeable = False
            arrays.append(a)
        self.q, self.qd, self.offsets, self.cols, self.rel_q, self.rel_qd = arrays

    @classmethod
    def of_fresh(cls, round: int, q: np.ndarray, qd: np.ndarray, offsets: np.ndarray, cols: np.ndarray,
                 rel_q: np.ndarray, rel_qd: np.ndarray) -> "Measurements":
        """The same object from arrays already C-contiguous of the right dtypes (float64;
        int64 for offsets and cols) and owned by no one else — what the compiled sensing
        returns (plant/dynamics.py ``measure``): made read-only, not converted."""
        self = cls.__new__(cls)
        self.round = round
        for a in (q, qd, offsets, cols, rel_q, rel_qd):
            a.setflags(write=False)
        self.q, self.qd, self.offsets, self.cols, self.rel_q, self.rel_qd = q, qd, offsets, cols, rel_q, rel_qd
        return self

    @classmethod
    def from_list(cls, measurements: "Sequence[Measurement]") -> "Measurements":
        """Stack follower 1..n's measurements (element i−1 is follower i's)."""
        ms = list(measurements)
        for i0, m in enumerate(ms):
            if m.follower_id != i0 + 1:
                raise ValueError(f"element {i0} is follower {m.follower_id}'s measurement, expected {i0 + 1}'s")
        p = len(ms[0].q)
        ids = [np.asarray(m.neighbour_ids, dtype=np.int64).reshape(-1) for m in ms]
        offsets = np.concatenate([[0], np.cumsum([len(x) for x in ids])])
        rel = lambda name: np.concatenate([np.asarray(getattr(m, name), dtype=float).reshape(-1, p)  # noqa: E731
                                           for m in ms])
        return cls(ms[0].round, np.array([m.q for m in ms], dtype=float), np.array([m.qd for m in ms], dtype=float),
                   offsets, np.concatenate(ids), rel("rel_q"), rel("rel_qd"))

    def __len__(self) -> int:
        return self.q.shape[0]

    def __getitem__(self, i0):
        if isinstance(i0, slice):
            return [self[i] for i in range(*i0.indices(len(self)))]
        n = len(self)
        if i0 < 0:
            i0 += n
        if not 0 <= i0 < n:
            raise IndexError(f"follower index {i0} out of range for {n} followers")
        lo, hi = int(self.offsets[i0]), int(self.offsets[i0 + 1])
        return Measurement(round=self.round, follower_id=i0 + 1, q=self.q[i0], qd=self.qd[i0],
                           neighbour_ids=self.cols[lo:hi], rel_q=self.rel_q[lo:hi], rel_qd=self.rel_qd[lo:hi])

    def __iter__(self):
        offs = self.offsets.tolist()
        k, q, qd, cols, rq, rv = self.round, self.q, self.qd, self.cols, self.rel_q, self.rel_qd
        for i0 in range(len(self)):
            lo, hi = offs[i0], offs[i0 + 1]
            yield Measurement(round=k, follower_id=i0 + 1, q=q[i0], qd=qd[i0], neighbour_ids=cols[lo:hi],
                              rel_q=rq[lo:hi], rel_qd=rv[lo:hi])

    def neighbour_lists(self) -> list[list[int]]:
        """Every follower's neighbour ids as lists of ints (the log record's ``neighbours``)."""
        flat, offs = self.cols.tolist(), self.offsets.tolist()
        return [flat[a:b] for a, b in zip(offs, offs[1:])]

    def __repr__(self) -> str:
        return f"Measurements(round={self.round}, n={len(self)}, edges={self.cols.shape[0]})"


class AgentOutput(NamedTuple):
    """Follower i's answer for round ``round``: the control u_i(t_k) the plant holds
    over [t_k, t_k + dt], and telemetry of its internal states (for the log and the
    monitor; never read by another follower).

    The internal states are the values *used* at t_k (before the controller's own
    update to t_{k+1}): v_i(t_k), θ̂_i(t_k), α_i·(t_k), β_i(t_k).
    """

    round: int
    follower_id: int
    u: tuple  # p floats             control input u_i
    v: tuple  # p floats             leader-velocity estimate v_i
    v_dot: tuple  # p floats         v̇_i
    s: tuple  # p floats             s_i = q̇_i − v_i
    theta_hat: tuple  # pθ floats    θ̂_i
    alpha: tuple  # n+1 floats       α_ij, j = 0..n (law C; zeros otherwise)
    beta: float  # β_i (law C; 0 otherwise)
    # (any sequence of floats is accepted, e.g. numpy arrays in tests)


def output_floats(o: AgentOutput) -> list[float]:
    """A follower's answer as one list of floats in the one order used everywhere (the
    wire's float block, the plant's stacked ``Controls``):
    u, v, v_dot, s (p each), theta_hat (pθ), alpha (n+1), beta (1)."""
    return [*o.u, *o.v, *o.v_dot, *o.s, *o.theta_hat, *o.alpha, o.beta]


@dataclass(frozen=True)
class Controls:
    """Every follower's answer of one round, stacked: row i−1 of ``flat`` is follower i's
    ``output_floats``.  The named columns are views.  The in-process run builds it from
    the ``AgentOutput``s, the plant process from the messages' float blocks, which hold
    the same floats, so both give the same record and the same u."""

    flat: np.ndarray  # (n, 4p + pθ + n + 2), float64
    p: int
    n_params: int

    @classmethod
    def from_outputs(cls, outputs) -> "Controls":
        o = outputs[0]
        return cls(np.array([output_floats(x) for x in outputs], dtype=float), len(o.u), len(o.theta_hat))

    @classmethod
    def from_blocks(cls, blocks, p: int, n_params: int) -> "Controls":
        """From each follower's little-endian float64 block (row order = follower order)."""
        n = len(blocks)
        return cls(np.frombuffer(b"".join(blocks), dtype="<f8").reshape(n, -1), p, n_params)

    def _cols(self, lo: int, width: int) -> np.ndarray:
        return self.flat[:, lo:lo + width]

    @property
    def u(self) -> np.ndarray:  # (n, p) [N]
        return self._cols(0, self.p)

    @property
    def v(self) -> np.ndarray:
        return self._cols(self.p, self.p)

    @property
    def v_dot(self) -> np.ndarray:
        return self._cols(2 * self.p, self.p)

    @property
    def s(self) -> np.ndarray:
        return self._cols(3 * self.p, self.p)

    @property
    def theta_hat(self) -> np.ndarray:
        return self._cols(4 * self.p, self.n_params)

    @property
    def alpha(self) -> np.ndarray:  # (n, n+1)
        lo = 4 * self.p + self.n_params
        return self.flat[:, lo:-1]

    @property
    def beta(self) -> np.ndarray:  # (n,)
        return self.flat[:, -1]


class LeaderState(NamedTuple):
    """The leader's state at t = round · dt (the leader process owns it)."""

    round: int
    t: float  # [s]
    q: np.ndarray  # (p,) [m]
    qd: np.ndarray  # (p,) [m/s]
    qdd: np.ndarray  # (p,) [m/s²]


@dataclass(frozen=True)
class PlantState:
    """True state of all followers at t_k = round · dt.  Row i−1 is follower i."""

    round: int
    t: float  # [s]
    q: np.ndarray  # (n, p) [m]
    qd: np.ndarray  # (n, p) [m/s]

    @property
    def n_followers(self) -> int:
        return int(self.q.shape[0])
