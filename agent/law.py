"""Follower i's controller: the paper's three distributed adaptive flocking laws.

Symbols (paper §III, the three control laws):

    s_i   = q̇_i − v_i                                        (equ2)
    P_i   = Σ_j ∂V_ij/∂q_i  over current neighbours j = 0..n  (potential term)
    u_i   = û_i + Y_i(q_i, q̇_i, v̇_i, v_i) θ̂_i                (input-cons-vel, input-varying-vel, equ28)
    θ̂̇_i  = −Γ_i Y_iᵀ(q_i, q̇_i, v̇_i, v_i) s_i               (par-estm-*, equ34)

  Law A (constant-velocity leader, Theorem 1):
    v̇_i = û_i = −P_i − γ Σ_j a_ij (q̇_i − q̇_j)               (u-hat-cons-vel, v-hat-cons-vel)
  Law B (varying-velocity leader, Theorem 2):
    v̇_i = −P_i − α Σ_j a_ij sgn(q̇_i − q̇_j),  û_i = v̇_i − α sgn(s_i)   (u-hat-, v-dot-varying-vel)
  Law C (fully distributed, Theorem 3):
    v̇_i = −P_i − Σ_j α_ij a_ij sgn(q̇_i − q̇_j),  û_i = v̇_i − β_i sgn(s_i)   (equ29, equ30)
    α̇_ij = γ_1i a_ij ||q̇_i − q̇_j||_1      (equ32 corrected, docs/reproduction.md: the relative
                                            velocity to neighbour j, not to the leader)
    β̇_i  = γ_2i ||s_i||_1                  (equ33)

sgn is componentwise; ``law.sign = "tanh"`` replaces it by tanh(k ·) (the paper's
simulations, k = 1000).  ``law.deadzone`` > 0 stops gain growth while the 1-norm on the
right-hand side of α̇_ij (resp. β̇_i) is below it (the paper's Remark after equ33).

What the follower uses (the paper's information constraint): only its ``Measurement`` —
its own q_i, q̇_i and the relative states of its current neighbours — and its own record
of its round-0 neighbours (which fixes each pair's potential family).

Sampled-data discretisation (the paper is silent; our choice, docs/reproduction.md): u_i(t_k)
is held over [t_k, t_k + dt] and the controller states advance by forward Euler,
x_{k+1} = x_k + dt · ẋ(t_k) for x ∈ {v_i, θ̂_i, α_ij, β_i}: first order in dt
(tests/test_convergence.py measures the order).

The law is a seam (``FollowerLaw``: an initial state, and a step from the ``Measurement``
alone).  The built-in laws have two forms of it, equal bit for bit (tests/test_kernels.py):
``PythonLaw`` (the formulas above on plain floats: the oracle, the fallback, and the shape
of a plugged-in law, docs/api.md) and ``CompiledLaw`` (one compiled call on flat buffers,
zflock/core/kernels.py: the hot path).  ``follower_law(params)`` picks one;
``FollowerGroup`` steps every follower of the in-process run at once.
More: docs/design.md, 'The law seam'.
"""
from __future__ import annotations

import abc
import math
import struct
from dataclasses import dataclass, field, replace
from functools import cached_property
from itertools import chain
from typing import NamedTuple, Sequence

import numpy as np

from zflock.core import kernels
from zflock.core.models import LagrangeModel
from zflock.core.scenario import LawSpec, Scenario
from zflock.core.types import AgentOutput, Controls, Measurement, Measurements, output_floats
from zflock.errors import ProtocolError


class AgentError(ProtocolError):
    """A measurement that this follower must not act on (wrong id or round)."""


@dataclass(frozen=True)
class AgentParams:
    """What follower ``follower_id`` is configured with.  No true θ in here."""

    follower_id: int
    n_followers: int
    model: LagrangeModel  # the structure Y_i is known; θ_i is not
    potential: object  # PaperPotential | SmoothPotential
    law: LawSpec
    Gamma: np.ndarray  # (pθ, pθ)
    gamma1: float
    gamma2: float
    dt_s: float
    v0: np.ndarray  # (p,)
    theta_hat0: np.ndarray  # (pθ,)
    alpha0: float
    beta0: float
    gamma_rows: tuple = field(init=False, repr=False, compare=False)  # Γ_i as tuples of floats

    def __post_init__(self) -> None:
        object.__setattr__(self, "gamma_rows", tuple(tuple(float(x) for x in row) for row in np.asarray(self.Gamma)))

    @cached_property
    def implementation(self) -> "FollowerLaw":
        """The implementation of the built-in law this follower runs (``follower_law``),
        made once.  (It holds a copy of these parameters, not this object: a law that
        pointed back at the parameters holding it would be a reference cycle, and the
        round loops run with the cyclic collector held off.)"""
        return follower_law(replace(self))


class AgentState(NamedTuple):
    """Follower i's controller state before round ``round`` in ``PythonLaw`` (immutable;
    a named tuple because a follower builds one every round)."""

    round: int
    v: tuple  # p floats          v_i
    theta_hat: tuple  # pθ floats θ̂_i
    alpha: tuple  # n+1 floats    α_ij, j = 0..n
    beta: float  # β_i
    initial_neighbours: tuple | None  # n+1 bools, set from the round-0 measurement


class FlatAgentState(NamedTuple):
    """Follower i's controller state before round ``round`` in ``CompiledLaw``: one bytes
    value of float64 (zflock/core/kernels.py: v ‖ θ̂ ‖ α ‖ β ‖ initial), with the fields
    of ``AgentState`` as read-only views of it."""

    round: int
    buf: bytes
    p: int
    n_params: int
    n1: int  # n + 1

    @property
    def array(self) -> np.ndarray:
        return np.frombuffer(self.buf, dtype=np.float64)

    @property
    def v(self) -> np.ndarray:
        return self.array[:self.p]

    @property
    def theta_hat(self) -> np.ndarray:
        return self.array[self.p:self.p + self.n_params]

    @property
    def alpha(self) -> np.ndarray:
        lo = self.p + self.n_params
        return self.array[lo:lo + self.n1]

    @property
    def beta(self) -> float:
        return float(self.array[self.p + self.n_params + self.n1])

    @property
    def initial_neighbours(self) -> tuple | None:
        if self.round == 0:
            return None
        return tuple(bool(x) for x in self.array[self.p + self.n_params + self.n1 + 1:])


@dataclass(frozen=True)
class AgentRates:
    """Continuous-time right-hand sides at one instant, and the resulting control
    (lists of floats)."""

    u: list
    v_dot: list
    s: list
    theta_hat_dot: list
    alpha_dot: list
    beta_dot: float


def agent_params_from_scenario(sc: Scenario, follower_id: int) -> AgentParams:
    if not 1 <= follower_id <= sc.n_followers:
        raise AgentError(f"follower id {follower_id!r} is not in 1..{sc.n_followers}")
    f = sc.follower(follower_id)
    return AgentParams(
        follower_id=follower_id,
        n_followers=sc.n_followers,
        model=sc.model,
        potential=sc.potential,
        law=sc.law,
        Gamma=f.Gamma,
        gamma1=f.gamma1,
        gamma2=f.gamma2,
        dt_s=sc.dt_s,
        v0=f.v0_m_s,
        theta_hat0=f.theta_hat0,
        alpha0=f.alpha0,
        beta0=f.beta0,
    )


# ----------------------------------------------------------------------------- the seam


class FollowerLaw(abc.ABC):
    """A follower's control law as the process loop and the in-process run use it:
    an initial state from the follower's parameters, and one step from the follower's
    ``Measurement`` alone (its own q_i, q̇_i and the relative states of its current
    neighbours — the paper's information constraint is this signature).  The state
    is the law's own value (opaque to the loop); the step returns the next one and the
    ``AgentOutput`` the plant receives.

    ``step_flat`` is the same step on the wire's flat float64 blocks (the measurement
    block q ‖ q̇ ‖ rel_q ‖ rel_q̇ and the neighbour ids in, the ctrl block
    ``types.output_floats`` out); a law written in Python gets it for free from
    ``step``, the compiled built-in law implements it directly."""

    def __init__(self, params: AgentParams):
        self.params = params

    @abc.abstractmethod
    def initial_state(self):
        """The state before round 0."""

    @abc.abstractmethod
    def step(self, state, meas: Measurement) -> tuple[object, AgentOutput]:
        """u_i(t_k) and the state at t_{k+1} from the state at t_k and the measurement."""

    def step_flat(self, state, k: int, ids, meas_block) -> tuple[object, bytes]:
        """``step`` on flat buffers: (the next state, the ctrl block as bytes of
        little-endian float64) from the measurement block (little-endian bytes, as it
        comes off the wire, or a float64 array) and the ids."""
        p = self.params.model.dof
        nk = len(ids)
        f = np.frombuffer(meas_block, dtype="<f8").tolist() if isinstance(meas_block, bytes) \
            else np.asarray(meas_block, dtype=float).tolist()
        lo, mid = 2 * p, 2 * p + nk * p
        meas = Measurement(round=k, follower_id=self.params.follower_id, q=tuple(f[:p]), qd=tuple(f[p:lo]),
                           neighbour_ids=tuple(int(j) for j in ids),
                           rel_q=tuple(tuple(f[a:a + p]) for a in range(lo, mid, p)),
                           rel_qd=tuple(tuple(f[a:a + p]) for a in range(mid, mid + nk * p, p)))
        new, o = self.step(state, meas)
        vals = output_floats(o)
        return new, struct.pack(f"<{len(vals)}d", *vals)

    def _check(self, state_round: int, meas: Measurement) -> None:
        fid = self.params.follower_id
        if meas.follower_id != fid:
            raise AgentError(f"measurement for follower {meas.follower_id} reached follower {fid}")
        if meas.round != state_round:
            raise AgentError(f"follower {fid} expects round {state_round}, got {meas.round}")


class PythonLaw(FollowerLaw):
    """Laws A, B, C on plain Python floats (``_rates``; the state is an ``AgentState`` of
    tuples): the oracle of ``CompiledLaw`` and the fallback where the kernels are not
    built."""

    def initial_state(self) -> AgentState:
        params = self.params
        return AgentState(
            round=0,
            v=tuple(np.asarray(params.v0, dtype=float).tolist()),
            theta_hat=tuple(np.asarray(params.theta_hat0, dtype=float).tolist()),
            alpha=(float(params.alpha0),) * (params.n_followers + 1),
            beta=float(params.beta0),
            initial_neighbours=None,
        )

    def step(self, state: AgentState, meas: Measurement) -> tuple[AgentState, AgentOutput]:
        """One sampled-data control round: u_i(t_k) and the controller state at t_{k+1}."""
        params = self.params
        self._check(state.round, meas)
        initial = initial_neighbour_mask(state, meas, params.n_followers)
        u, v_dot, s, th_dot, al_dot, beta_dot = _rates_at(state, meas, params, initial)
        v, th, al, beta = _plain(state.v), _plain(state.theta_hat), _plain(state.alpha), float(state.beta)
        dt = params.dt_s
        out = AgentOutput(round=meas.round, follower_id=params.follower_id, u=tuple(u), v=state.v,
                          v_dot=tuple(v_dot), s=tuple(s), theta_hat=state.theta_hat, alpha=state.alpha, beta=beta)
        new = AgentState(round=state.round + 1,
                         v=tuple([x + dt * xd for x, xd in zip(v, v_dot)]),
                         theta_hat=tuple([x + dt * xd for x, xd in zip(th, th_dot)]),
                         alpha=tuple([x + dt * xd for x, xd in zip(al, al_dot)]),
                         beta=beta + dt * beta_dot,
                         initial_neighbours=initial)
        return new, out


_wire_round = None
"""The network shell's compiled follower round (zflock/net/codec.py ``follower_round``),
found on the first ``CompiledLaw.step_wire``: this module imports nothing of the shell
(tests/test_layout.py), and only a follower process, which holds the wire, steps on it."""


def _load_wire_round():
    global _wire_round
    from zflock.net import codec

    if not codec.AVAILABLE:
        raise ValueError(f"the compiled wire codec is not in use ({codec.STATUS})")
    _wire_round = codec.follower_round
    return _wire_round


class CompiledLaw(FollowerLaw):
    """Laws A, B, C as one compiled call per round (zflock/core/kernels.py
    ``FollowerKernel``) on flat float64 buffers; the state is a ``FlatAgentState``.
    Equal to ``PythonLaw`` bit for bit."""

    def __init__(self, params: AgentParams):
        super().__init__(params)
        cfg = kernels.law_config(params) if kernels.AVAILABLE else None
        if cfg is None:
            raise ValueError(f"follower {params.follower_id}'s law has no compiled form ({kernels.STATUS})")
        self.icfg, self.fcfg = cfg
        self.kernel = kernels.FollowerKernel(self.icfg, self.fcfg)
        self.p, self.n_params, self.n1 = int(params.model.dof), int(params.model.n_params), params.n_followers + 1
        self.state_size, self.output_size = self.kernel.state_size, self.kernel.output_size
        self._unpack = struct.Struct(f"={self.output_size}d").unpack

    def __reduce__(self):  # the kernel holds C memory: rebuild it from the parameters
        return (CompiledLaw, (self.params,))

    def initial_state(self) -> FlatAgentState:
        params, p, npar, n1 = self.params, self.p, self.n_params, self.n1
        buf = np.zeros(self.state_size)
        buf[:p] = np.asarray(params.v0, dtype=float)
        buf[p:p + npar] = np.asarray(params.theta_hat0, dtype=float)
        buf[p + npar:p + npar + n1] = float(params.alpha0)
        buf[p + npar + n1] = float(params.beta0)
        return FlatAgentState(0, buf.tobytes(), p, npar, n1)

    def step_flat(self, state: FlatAgentState, k: int, ids, meas_block) -> tuple[FlatAgentState, bytes]:
        if k != state.round:
            raise AgentError(f"follower {self.params.follower_id} expects round {state.round}, got {k}")
        new, out = self.kernel.step(k, self.params.follower_id, ids, meas_block, state.buf)
        return FlatAgentState(k + 1, new, self.p, self.n_params, self.n1), out

    def step_wire(self, state: FlatAgentState, k: int, payload: bytes, meas_head: bytes, ctrl_head: bytes,
                  limit: int) -> tuple[FlatAgentState, bytes] | None:
        """``step_flat`` with the wire's decode and encode around it in one compiled call
        (the network shell's ``follower_round``, zflock/net/codec.py, which steps this law's
        kernel; the messages' header bytes from zflock/net/wire/rounds.py
        ``FollowerCodec.heads``): (the next state, the ctrl message) from the meas message,
        or None when the compiled codec does not take it (the general path decides)."""
        if k != state.round:
            raise AgentError(f"follower {self.params.follower_id} expects round {state.round}, got {k}")
        got = (_wire_round or _load_wire_round())(self.kernel, payload, meas_head, ctrl_head, k,
                                                  self.params.follower_id, state.buf, limit)
        if got is None:
            return None
        return FlatAgentState(k + 1, got[0], self.p, self.n_params, self.n1), got[1]

    def step(self, state: FlatAgentState, meas: Measurement) -> tuple[FlatAgentState, AgentOutput]:
        self._check(state.round, meas)
        k, fid = meas.round, self.params.follower_id
        q = meas.q
        if type(q) is np.ndarray and type(meas.rel_q) is np.ndarray:  # the plant's arrays: one block
            rq, rv = meas.rel_q, meas.rel_qd
            new, out = self.kernel.step(k, fid, meas.neighbour_ids,
                                        np.concatenate((q, meas.qd, rq.reshape(-1), rv.reshape(-1))), state.buf)
        else:  # the wire's tuples, read as they are
            new, out = self.kernel.step_fields(k, fid, meas.neighbour_ids, q, meas.qd, meas.rel_q, meas.rel_qd,
                                               state.buf)
        f = self._unpack(out)
        p, a = self.p, 4 * self.p + self.n_params
        o = AgentOutput(round=k, follower_id=fid, u=f[:p], v=f[p:2 * p], v_dot=f[2 * p:3 * p], s=f[3 * p:4 * p],
                        theta_hat=f[4 * p:a], alpha=f[a:-1], beta=f[-1])
        return FlatAgentState(k + 1, new, p, self.n_params, self.n1), o


def flat_measurement(meas: Measurement) -> tuple[np.ndarray, np.ndarray]:
    """(ids int64 (k,), block float64 (2p + 2kp,)) of a measurement whose fields are numpy
    arrays (the plant's) or sequences (decoded from the wire): the kernel's layout."""
    q, qd, ids, rq, rv = meas.q, meas.qd, meas.neighbour_ids, meas.rel_q, meas.rel_qd
    if type(q) is np.ndarray and type(rq) is np.ndarray and type(rv) is np.ndarray and type(ids) is np.ndarray:
        block = np.concatenate((q, qd, rq.reshape(-1), rv.reshape(-1)))
        return (ids if ids.dtype == np.int64 else ids.astype(np.int64)), block
    block = np.fromiter(chain(q, qd, chain.from_iterable(rq), chain.from_iterable(rv)), dtype=float)
    return np.array(ids, dtype=np.int64), block


def output_from_flat(out, k: int, follower_id: int, p: int, n_params: int) -> AgentOutput:
    """The ``AgentOutput`` of a ctrl block (bytes or float64 array, ``types.output_floats``
    order), as tuples of floats."""
    f = np.frombuffer(out, dtype=np.float64).tolist() if isinstance(out, bytes) else np.asarray(out).tolist()
    a = 4 * p + n_params
    return AgentOutput(round=k, follower_id=follower_id, u=tuple(f[:p]), v=tuple(f[p:2 * p]),
                       v_dot=tuple(f[2 * p:3 * p]), s=tuple(f[3 * p:4 * p]), theta_hat=tuple(f[4 * p:a]),
                       alpha=tuple(f[a:-1]), beta=f[-1])


def follower_law(params: AgentParams) -> FollowerLaw:
    """The law of ``params``: a plugged-in law's class (``law.kind`` "module:Name" or an
    entry point, zflock/core/lawplugin.py) made from the parameters; a built-in law
    compiled where the kernels are built and the law, model and potential have compiled
    forms, else on Python floats."""
    if not params.law.builtin:
        from zflock.core.lawplugin import resolve_law

        law = resolve_law(params.law.kind).cls(params)
        if not isinstance(law, FollowerLaw):
            raise AgentError(f"law {params.law.kind}: {type(law).__name__} is not an agent.law.FollowerLaw")
        return law
    if kernels.AVAILABLE and kernels.law_config(params) is not None:
        return CompiledLaw(params)
    return PythonLaw(params)


def agent_init(params: AgentParams):
    """Follower i's state before round 0."""
    return params.implementation.initial_state()


def agent_step(state, meas: Measurement, params: AgentParams) -> tuple[object, AgentOutput]:
    """One sampled-data control round: u_i(t_k) and the controller state at t_{k+1}."""
    return params.implementation.step(state, meas)


def agent_step_flat(state, k: int, ids, meas_block, params: AgentParams) -> tuple[object, bytes]:
    """``agent_step`` on the wire's flat blocks (``FollowerLaw.step_flat``): the
    follower process's step — the measurement block in, the ctrl block out, no object
    per element.  The same numbers as ``agent_step`` (tests/test_kernels.py)."""
    return params.implementation.step_flat(state, k, ids, meas_block)


# ----------------------------------------------------------------------------- every follower


class GroupState(NamedTuple):
    """Every follower's state of a compiled ``FollowerGroup``: row i−1 is follower i's
    ``FlatAgentState`` buffer."""

    round: int
    bufs: np.ndarray  # (n, state size)


class FollowerGroup:
    """The followers of an in-process run, stepped round by round.  With compiled laws
    all of them are one call (kernels ``law_step_all``: the same kernel as each
    follower process's ``agent_step``, in a loop over the plant's stacked measurement),
    which gives the same numbers as stepping them one by one; otherwise law by law."""

    def __init__(self, params: Sequence[AgentParams], laws: Sequence[FollowerLaw] | None = None):
        self.params = list(params)
        self.laws = list(laws) if laws is not None else [p.implementation for p in self.params]
        self.batched = bool(self.laws) and all(type(law) is CompiledLaw for law in self.laws)
        if self.batched:
            self._icfg = np.stack([law.icfg for law in self.laws])
            self._fcfg = np.stack([law.fcfg for law in self.laws])
            first = self.laws[0]
            self._p, self._npar = first.p, first.n_params

    def initial_states(self):
        states = [law.initial_state() for law in self.laws]
        if self.batched:
            return GroupState(0, np.stack([s.array for s in states]))
        return states

    def states(self, states) -> list:
        """Each follower's own state (a ``GroupState``'s rows as ``FlatAgentState``s)."""
        if isinstance(states, GroupState):
            return [FlatAgentState(states.round, buf.tobytes(), law.p, law.n_params, law.n1)
                    for buf, law in zip(states.bufs, self.laws)]
        return list(states)

    def step(self, states, meas: Sequence[Measurement]) -> tuple[object, Controls]:
        """Every follower's round: (the next states, the stacked answers)."""
        if not self.batched:
            outs = []
            new = []
            for law, st, m in zip(self.laws, states, meas):
                st, out = law.step(st, m)
                new.append(st)
                outs.append(out)
            return new, Controls.from_outputs(outs)
        if not isinstance(meas, Measurements):
            meas = Measurements.from_list(meas)
        k = states.round
        if meas.round != k:
            raise AgentError(f"the followers expect round {k}, got {meas.round}")
        n = len(self.laws)
        if len(meas) != n:
            raise AgentError(f"{len(meas)} measurements for {n} followers")
        new = np.empty_like(states.bufs)
        out = np.empty((n, self.laws[0].output_size))
        kernels.law_step_all(self._icfg, self._fcfg, k, meas.q, meas.qd, meas.offsets, meas.cols, meas.rel_q,
                             meas.rel_qd, states.bufs, new, out)
        new.flags.writeable = False
        out.flags.writeable = False
        return GroupState(k + 1, new), Controls(out, self._p, self._npar)


# ----------------------------------------------------------------------------- the law on floats


def _sgn(x: float) -> float:
    """Componentwise sign, 0 at 0 (as numpy's)."""
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


def initial_neighbour_mask(state: AgentState, meas: Measurement, n_followers: int) -> tuple[bool, ...]:
    """Which agents were follower i's neighbours at t = 0 (index = agent id): recorded
    from the round-0 measurement, then carried in the state."""
    if state.initial_neighbours is not None:
        return state.initial_neighbours
    mask = [False] * (n_followers + 1)
    for j in _plain(meas.neighbour_ids):
        mask[j] = True
    return tuple(mask)


def _rates(params: AgentParams, v: Sequence[float], theta_hat: Sequence[float],
           alpha: Sequence[float], beta: float, q: Sequence[float], qd: Sequence[float], ids: Sequence[int],
           rel_q: Sequence[Sequence[float]], rel_qd: Sequence[Sequence[float]], initial: Sequence[bool]) -> tuple:
    """The law on plain floats (one follower, one instant; see the module docstring):
    (u, v̇, s, θ̂̇, α̇, β̇) as lists of floats (β̇ a float).

    Written with Python floats rather than numpy: at these sizes (p = 3, a handful of
    neighbours) every numpy call costs more than the arithmetic it does, and a follower
    process pays that once per round with cold caches (benchmarks/README.md)."""
    p = len(q)
    cs = range(p)
    slope = params.potential.slope
    # P_i = Σ_j ∂V_ij/∂q_i = Σ_j (q_i − q_j) V'_ij(d_ij) / d_ij
    P = [0.0] * p
    for j, rq in zip(ids, rel_q):
        ss = 0.0
        for x in rq:
            ss += x * x
        d = math.sqrt(ss)  # the kernel's d, summed in the same order
        w = slope(d, initial[j]) / d
        for c in cs:
            P[c] += rq[c] * w
    s = [qd[c] - v[c] for c in cs]
    alpha_dot = [0.0] * len(alpha)
    beta_dot = 0.0
    law = params.law
    kind = law.kind
    if kind == "A":
        R = [0.0] * p  # Σ_j (q̇_i − q̇_j)
        for r in rel_qd:
            for c in cs:
                R[c] += r[c]
        g = law.gamma
        v_dot = [-P[c] - g * R[c] for c in cs]
        u_hat = v_dot
    else:
        if law.sign == "tanh":
            k = law.tanh_gain
            tanh = math.tanh
            sg = lambda x: tanh(k * x)  # noqa: E731
        else:
            sg = _sgn
        S = [0.0] * p  # Σ_j a_j sgn(q̇_i − q̇_j), a_j = α (law B) or α_ij (law C)
        if kind == "B":
            a = law.alpha
            for r in rel_qd:
                for c in cs:
                    S[c] += sg(r[c])
            v_dot = [-P[c] - a * S[c] for c in cs]
            u_hat = [v_dot[c] - a * sg(s[c]) for c in cs]
        else:  # "C"
            dz = law.deadzone
            g1 = params.gamma1
            for j, r in zip(ids, rel_qd):
                a = alpha[j]
                l1 = 0.0
                for c in cs:
                    x = r[c]
                    S[c] += a * sg(x)
                    l1 += abs(x)
                alpha_dot[j] = g1 * (0.0 if (dz > 0.0 and l1 < dz) else l1)
            v_dot = [-P[c] - S[c] for c in cs]
            u_hat = [v_dot[c] - beta * sg(s[c]) for c in cs]
            s_l1 = 0.0
            for x in s:
                s_l1 += abs(x)
            beta_dot = 0.0 if s_l1 < dz else params.gamma2 * s_l1
    Y = params.model.regressor_point(q, qd, v_dot, v)  # p rows of pθ
    ms = range(len(theta_hat))
    u = []
    for c in cs:
        acc = u_hat[c]
        row = Y[c]
        for m in ms:
            acc += row[m] * theta_hat[m]
        u.append(acc)
    Yts = [0.0] * len(theta_hat)  # Yᵀ s
    for c in cs:
        row, sc = Y[c], s[c]
        for m in ms:
            Yts[m] += row[m] * sc
    G = params.gamma_rows
    theta_hat_dot = []
    for m in ms:
        acc = 0.0
        row = G[m]
        for l in ms:
            acc += row[l] * Yts[l]
        theta_hat_dot.append(-acc)
    return u, v_dot, s, theta_hat_dot, alpha_dot, beta_dot


def _plain(x):
    """A field as plain Python values: numpy arrays via ``tolist``, sequences (the wire's
    tuples, the state's) as they are (both hold the same floats)."""
    return x.tolist() if isinstance(x, np.ndarray) else x


def _rates_at(state: AgentState, meas: Measurement, params: AgentParams, initial) -> tuple:
    """``_rates`` of a state and a measurement whose fields are numpy arrays or sequences."""
    return _rates(params, _plain(state.v), _plain(state.theta_hat), _plain(state.alpha), float(state.beta),
                  _plain(meas.q), _plain(meas.qd), _plain(meas.neighbour_ids), _plain(meas.rel_q),
                  _plain(meas.rel_qd), _plain(initial))


def agent_rates(state: AgentState, meas: Measurement, params: AgentParams, initial) -> AgentRates:
    """The law's continuous-time right-hand sides at the measurement's instant (state,
    measurement and ``initial`` as numpy arrays or sequences)."""
    u, v_dot, s, theta_hat_dot, alpha_dot, beta_dot = _rates_at(state, meas, params, initial)
    return AgentRates(u=u, v_dot=v_dot, s=s, theta_hat_dot=theta_hat_dot, alpha_dot=alpha_dot, beta_dot=beta_dot)


