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

from dataclasses import dataclass, replace

import numpy as np

from zflock.models import LagrangeModel
from zflock.scenario import LawSpec, Scenario
from zflock.types import AgentOutput, Measurement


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


@dataclass(frozen=True)
class AgentState:
    """Follower i's controller state before round ``round``."""

    round: int
    v: np.ndarray  # (p,)        v_i
    theta_hat: np.ndarray  # (pθ,)  θ̂_i
    alpha: np.ndarray  # (n+1,)   α_ij, j = 0..n
    beta: float  # β_i
    initial_neighbours: np.ndarray | None  # (n+1,) bool, set from the round-0 measurement


@dataclass(frozen=True)
class AgentRates:
    """Continuous-time right-hand sides at one instant, and the resulting control."""

    u: np.ndarray
    v_dot: np.ndarray
    s: np.ndarray
    theta_hat_dot: np.ndarray
    alpha_dot: np.ndarray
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


def agent_init(params: AgentParams) -> AgentState:
    return AgentState(
        round=0,
        v=np.array(params.v0, dtype=float),
        theta_hat=np.array(params.theta_hat0, dtype=float),
        alpha=np.full(params.n_followers + 1, params.alpha0, dtype=float),
        beta=float(params.beta0),
        initial_neighbours=None,
    )


def _sign(x: np.ndarray, law: LawSpec) -> np.ndarray:
    if law.sign == "tanh":
        return np.tanh(law.tanh_gain * x)
    return np.sign(x)


def initial_neighbour_mask(state: AgentState, meas: Measurement, n_followers: int) -> np.ndarray:
    if state.initial_neighbours is not None:
        return state.initial_neighbours
    mask = np.zeros(n_followers + 1, dtype=bool)
    mask[meas.neighbour_ids] = True
    return mask


def agent_rates(state: AgentState, meas: Measurement, params: AgentParams, initial: np.ndarray) -> AgentRates:
    """The law's continuous-time right-hand sides at the measurement's instant."""
    law = params.law
    ids = meas.neighbour_ids
    p = meas.q.shape[0]
    if ids.size:
        P = params.potential.gradient(meas.rel_q, initial[ids]).sum(axis=0)
    else:
        P = np.zeros(p)
    s = meas.qd - state.v
    alpha_dot = np.zeros_like(state.alpha)
    beta_dot = 0.0
    if law.kind == "A":
        v_dot = -P - law.gamma * meas.rel_qd.sum(axis=0)
        u_hat = v_dot
    elif law.kind == "B":
        v_dot = -P - law.alpha * _sign(meas.rel_qd, law).sum(axis=0)
        u_hat = v_dot - law.alpha * _sign(s, law)
    else:  # "C"
        a = state.alpha[ids]
        v_dot = -P - (a[:, None] * _sign(meas.rel_qd, law)).sum(axis=0)
        u_hat = v_dot - state.beta * _sign(s, law)
        rel_l1 = np.abs(meas.rel_qd).sum(axis=1)
        if law.deadzone > 0:
            rel_l1 = np.where(rel_l1 < law.deadzone, 0.0, rel_l1)
        alpha_dot[ids] = params.gamma1 * rel_l1
        s_l1 = float(np.abs(s).sum())
        beta_dot = 0.0 if s_l1 < law.deadzone else params.gamma2 * s_l1
    Y = params.model.regressor(meas.q, meas.qd, v_dot, state.v)  # (p, pθ)
    u = u_hat + Y @ state.theta_hat
    theta_hat_dot = -params.Gamma @ (Y.T @ s)
    return AgentRates(u=u, v_dot=v_dot, s=s, theta_hat_dot=theta_hat_dot, alpha_dot=alpha_dot, beta_dot=beta_dot)


def agent_step(state: AgentState, meas: Measurement, params: AgentParams) -> tuple[AgentState, AgentOutput]:
    """One sampled-data control round: u_i(t_k) and the controller state at t_{k+1}."""
    if meas.follower_id != params.follower_id:
        raise AgentError(f"measurement for follower {meas.follower_id} reached follower {params.follower_id}")
    if meas.round != state.round:
        raise AgentError(f"follower {params.follower_id} expects round {state.round}, got {meas.round}")
    initial = initial_neighbour_mask(state, meas, params.n_followers)
    r = agent_rates(state, meas, params, initial)
    dt = params.dt_s
    out = AgentOutput(
        round=meas.round,
        follower_id=params.follower_id,
        u=r.u,
        v=state.v,
        v_dot=r.v_dot,
        s=r.s,
        theta_hat=state.theta_hat,
        alpha=state.alpha,
        beta=state.beta,
    )
    new = replace(
        state,
        round=state.round + 1,
        v=state.v + dt * r.v_dot,
        theta_hat=state.theta_hat + dt * r.theta_hat_dot,
        alpha=state.alpha + dt * r.alpha_dot,
        beta=state.beta + dt * r.beta_dot,
        initial_neighbours=initial,
    )
    return new, out
