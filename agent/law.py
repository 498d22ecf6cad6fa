"""Follower i's controller: the paper's three distributed adaptive flocking laws.

Symbols (paper §III, SPEC.md "The three control laws"):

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
    α̇_ij = γ_1i a_ij ||q̇_i − q̇_j||_1      (equ32 with SPEC.md's correction: the relative
                                            velocity to neighbour j, not to the leader)
    β̇_i  = γ_2i ||s_i||_1                  (equ33)

sgn is componentwise; ``law.sign = "tanh"`` replaces it by tanh(k ·) (the paper's
simulations, k = 1000).  ``law.deadzone`` > 0 stops gain growth while the 1-norm on the
right-hand side of α̇_ij (resp. β̇_i) is below it (the paper's Remark after equ33).

What the follower uses (SPEC.md): only its ``Measurement`` — its own q_i, q̇_i and the
relative q_i − q_j, q̇_i − q̇_j of current neighbours.  The pair family of V_ij (within R
at t = 0 or not) is the follower's own record of its round-0 neighbours.  It never sees
θ_i, another follower's state, or the leader's state except relatively and in range.

Sampled-data discretisation (paper silent; SPEC.md: a documented choice): the plant holds
u_i(t_k) over [t_k, t_k + dt] (zero-order hold) and the controller states advance by
forward Euler on their own continuous-time right-hand sides evaluated at t_k:

    x_{k+1} = x_k + dt · ẋ(t_k),  x ∈ {v_i, θ̂_i, α_ij, β_i}

This is first order in dt, and the sampled closed loop converges to the continuous one
as dt → 0 (tests/test_convergence.py measures the order).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple, Sequence

import numpy as np

from zflock.core.models import LagrangeModel
from zflock.core.scenario import LawSpec, Scenario
from zflock.core.types import AgentOutput, Measurement


class AgentError(ValueError):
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


class AgentState(NamedTuple):
    """Follower i's controller state before round ``round`` (immutable; a named tuple
    because a follower builds one every round)."""

    round: int
    v: tuple  # p floats          v_i
    theta_hat: tuple  # pθ floats θ̂_i
    alpha: tuple  # n+1 floats    α_ij, j = 0..n
    beta: float  # β_i
    initial_neighbours: tuple | None  # n+1 bools, set from the round-0 measurement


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
    if not sc.law.builtin:  # until the follower's law is a seam a plugged-in law fits
        raise AgentError(f"law {sc.law.kind}: plugged-in laws cannot run in this build yet")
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


def agent_init(params: AgentParams) -> AgentState:
    return AgentState(
        round=0,
        v=tuple(np.asarray(params.v0, dtype=float).tolist()),
        theta_hat=tuple(np.asarray(params.theta_hat0, dtype=float).tolist()),
        alpha=(float(params.alpha0),) * (params.n_followers + 1),
        beta=float(params.beta0),
        initial_neighbours=None,
    )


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
        d = math.hypot(*rq)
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


def agent_step(state: AgentState, meas: Measurement, params: AgentParams) -> tuple[AgentState, AgentOutput]:
    """One sampled-data control round: u_i(t_k) and the controller state at t_{k+1}."""
    if meas.follower_id != params.follower_id:
        raise AgentError(f"measurement for follower {meas.follower_id} reached follower {params.follower_id}")
    if meas.round != state.round:
        raise AgentError(f"follower {params.follower_id} expects round {state.round}, got {meas.round}")
    initial = initial_neighbour_mask(state, meas, params.n_followers)
    u, v_dot, s, th_dot, al_dot, beta_dot = _rates_at(state, meas, params, initial)
    v, th, al, beta = _plain(state.v), _plain(state.theta_hat), _plain(state.alpha), float(state.beta)
    dt = params.dt_s
    out = AgentOutput(round=meas.round, follower_id=params.follower_id, u=tuple(u), v=state.v, v_dot=tuple(v_dot),
                      s=tuple(s), theta_hat=state.theta_hat, alpha=state.alpha, beta=beta)
    new = AgentState(round=state.round + 1,
                     v=tuple([x + dt * xd for x, xd in zip(v, v_dot)]),
                     theta_hat=tuple([x + dt * xd for x, xd in zip(th, th_dot)]),
                     alpha=tuple([x + dt * xd for x, xd in zip(al, al_dot)]),
                     beta=beta + dt * beta_dot,
                     initial_neighbours=initial)
    return new, out
