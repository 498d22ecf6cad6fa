"""Values that cross between roles: what the plant tells a follower, what a follower
answers, what the leader supplies, and the plant's own state.

These are immutable records (``typing.NamedTuple``: built several times a round by every
process, and a named tuple is built in half the time of a frozen dataclass; fields are
read by name): what the plant builds holds numpy float64 arrays;
what a follower builds (``AgentOutput``) holds tuples of Python floats, because a
follower's step runs on plain floats (agent/law.py says why).  They carry no transport:
``zflock.net.wire`` turns them into versioned msgpack and back, and the in-process run
passes them around directly, so both runs hand the step functions identical values.

Symbols (paper, SPEC.md):
    q_i, q̇_i        follower i's generalised coordinates and velocity   [m], [m/s]
    q_0, q̇_0, q̈_0   leader position, velocity, acceleration            [m], [m/s], [m/s²]
    u_i             follower i's control input (EL-dyn)                 [N] for LVLH
    a_ij            proximity adjacency: 1 iff ||q_i − q_j|| < R
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

LEADER_ID = 0
"""The leader is agent 0; followers are 1..n."""


class Measurement(NamedTuple):
    """Everything follower ``follower_id`` may know at round ``round`` (SPEC.md,
    "A follower may use only"): its own absolute state and, for each current
    neighbour j (0 = leader), the relative state.

    ``neighbour_ids`` is sorted ascending; row r of ``rel_q``/``rel_qd`` belongs to
    ``neighbour_ids[r]``.  rel_q = q_i − q_j [m], rel_qd = q̇_i − q̇_j [m/s].
    The plant builds it with (read-only) numpy arrays; decoded from the wire in a
    follower's process it holds tuples of the same floats (zflock/net/wire.py).
    """

    round: int
    follower_id: int
    q: np.ndarray  # (p,)
    qd: np.ndarray  # (p,)
    neighbour_ids: np.ndarray  # (k,) int64, sorted, values in 0..n, never follower_id
    rel_q: np.ndarray  # (k, p)
    rel_qd: np.ndarray  # (k, p)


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
