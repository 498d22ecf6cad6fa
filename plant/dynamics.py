"""The plant: true follower dynamics and the range-gated measurements.

True dynamics (EL-dyn) for every follower at once, with the *true* θ_i:

    M_i(q_i) q̈_i + C_i(q_i, q̇_i) q̇_i + g_i(q_i) = u_i

Inputs are held constant over each round (zero-order hold, u_i(t) = u_i(t_k) on
[t_k, t_k + dt]).  The state (q, q̇) of all followers is integrated over the round with the
classical fourth-order Runge–Kutta method in ``plant_substeps`` equal substeps.  With u held,
the right-hand side is smooth, so RK4's error is O(h⁴) per unit time — far below the
controller's first-order sampling error (agent/law.py).

Measurements (SPEC.md "A follower may use only"): follower i receives its own absolute
q_i, q̇_i and, for each current neighbour j in Ḡ(t_k) (||q_i − q_j|| < R, leader j = 0
included when in range), q_i − q_j and q̇_i − q̇_j.  Nothing else.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from zflock.core.graph import adjacency
from zflock.core.models import LagrangeModel
from zflock.core.scenario import Scenario
from zflock.core.types import LeaderState, Measurement, PlantState


@dataclass(frozen=True)
class PlantParams:
    model: LagrangeModel
    theta: np.ndarray  # (n, pθ) true parameters
    dt_s: float
    substeps: int
    sensing_radius_m: float


def plant_params_from_scenario(sc: Scenario) -> PlantParams:
    theta = np.vstack([f.theta for f in sc.followers])
    theta.setflags(write=False)
    return PlantParams(
        model=sc.model, theta=theta, dt_s=sc.dt_s, substeps=sc.plant_substeps, sensing_radius_m=sc.sensing_radius_m
    )


def plant_init(sc: Scenario) -> PlantState:
    return PlantState(
        round=0,
        t=0.0,
        q=np.vstack([f.q0_m for f in sc.followers]).astype(float),
        qd=np.vstack([f.qd0_m_s for f in sc.followers]).astype(float),
    )


def measure(state: PlantState, leader: LeaderState, R: float) -> list[Measurement]:
    """The range-gated measurement of every follower at t_k; element i−1 is follower i's.

    All relative states are gathered at once over the edges of A (one subtraction for
    every (i, j) pair in range); follower i's rows are then a contiguous slice of them.
    The arrays of the measurements are read-only views of these gathers (nothing
    downstream writes to a measurement)."""
    if leader.round != state.round:
        raise ValueError(f"leader state is for round {leader.round}, plant is at round {state.round}")
    A = adjacency(state.q, leader.q, R)
    q_all = np.vstack([leader.q[None, :], state.q])  # index = agent id
    qd_all = np.vstack([leader.qd[None, :], state.qd])
    rows, cols = np.nonzero(A)  # row-major: each follower's neighbours in ascending id
    rel_q = state.q[rows] - q_all[cols]
    rel_qd = state.qd[rows] - qd_all[cols]
    q, qd = state.q.copy(), state.qd.copy()
    for a in (q, qd, cols, rel_q, rel_qd):
        a.flags.writeable = False
    ends = np.cumsum(A.sum(axis=1)).tolist()
    out = []
    lo = 0
    k = state.round
    for i0, hi in enumerate(ends):
        out.append(Measurement(round=k, follower_id=i0 + 1, q=q[i0], qd=qd[i0], neighbour_ids=cols[lo:hi],
                               rel_q=rel_q[lo:hi], rel_qd=rel_qd[lo:hi]))
        lo = hi
    return out


def _rk4(model: LagrangeModel, q, qd, u, theta, h: float):
    def f(q_, qd_):
        return qd_, model.acceleration(q_, qd_, u, theta)

    k1q, k1v = f(q, qd)
    k2q, k2v = f(q + 0.5 * h * k1q, qd + 0.5 * h * k1v)
    k3q, k3v = f(q + 0.5 * h * k2q, qd + 0.5 * h * k2v)
    k4q, k4v = f(q + h * k3q, qd + h * k3v)
    return (
        q + (h / 6.0) * (k1q + 2.0 * k2q + 2.0 * k3q + k4q),
        qd + (h / 6.0) * (k1v + 2.0 * k2v + 2.0 * k3v + k4v),
    )


def plant_step(state: PlantState, u: np.ndarray, params: PlantParams) -> PlantState:
    """Integrate every follower over [t_k, t_k + dt] under the held inputs u (n, p)."""
    u = np.asarray(u, dtype=float)
    if u.shape != state.q.shape:
        raise ValueError(f"controls have shape {u.shape}, expected {state.q.shape}")
    h = params.dt_s / params.substeps
    q, qd = state.q, state.qd
    for _ in range(params.substeps):
        q, qd = _rk4(params.model, q, qd, u, params.theta, h)
    return PlantState(round=state.round + 1, t=(state.round + 1) * params.dt_s, q=q, qd=qd)
