"""The leader's motion (agent 0): q_0(t), q̇_0(t), q̈_0(t), closed form in t = k · dt.

The leader never listens to followers (the proximity graph is directed: no edge into the leader), so its
state is a pure function of the round number: ``leader_state(params, k)``.

* ``constant``:  q̇_0 = c                    (paper case 1: c = [0.1, 0.1, 0.2] m/s)
* ``sinusoid``:  q̇_0,c(t) = o_c + a_c sin(ω t + φ_c), ω = 2π / period
                 q_0,c(t) = q_0,c(0) + o_c t + (a_c / ω)(cos φ_c − cos(ω t + φ_c))
                 (paper cases 2–3: a = [0.1, 0.1, 0], φ = [0, π/2, 0], o = [0, 0, 0.2],
                 period 60 s, i.e. q̇_0 = [0.1 sin(2πt/60), 0.1 cos(2πt/60), 0.2])
* ``waypoints``: scipy's C² cubic spline through the waypoints, clamped (q̇_0 = 0) at both
                 ends, at rest after the last one.

``max_accel_norm`` gives sup_t ||q̈_0(t)||, from which Assumption 1's
σ_l = sqrt(n) · sup ||q̈_0|| (||1_n ⊗ q̈_0|| ≤ σ_l) follows.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from zflock.core.scenario import LeaderSpec, Scenario
from zflock.core.types import LeaderState


@dataclass(frozen=True)
class LeaderParams:
    spec: LeaderSpec
    dt_s: float

    @cached_property
    def _spline(self):
        from scipy.interpolate import CubicSpline

        return CubicSpline(self.spec.times_s, self.spec.positions_m, axis=0, bc_type="clamped")


def leader_params_from_scenario(sc: Scenario) -> LeaderParams:
    return LeaderParams(spec=sc.leader, dt_s=sc.dt_s)


def kinematics(params: LeaderParams, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q_0, q̇_0, q̈_0) at time t [s]; for ``constant`` and ``sinusoid`` t may also be a
    column of times (m, 1), giving rows (m, p) of the same floats (``leader_states``)."""
    sp = params.spec
    if sp.kind == "constant":
        q = sp.q0_m + sp.velocity_m_s * t
        return q, np.broadcast_to(sp.velocity_m_s, q.shape).copy(), np.zeros_like(q)
    if sp.kind == "sinusoid":
        w = 2.0 * np.pi / sp.period_s
        ph = w * t + sp.phase_rad
        q = sp.q0_m + sp.offset_m_s * t + (sp.amplitude_m_s / w) * (np.cos(sp.phase_rad) - np.cos(ph))
        qd = sp.offset_m_s + sp.amplitude_m_s * np.sin(ph)
        qdd = sp.amplitude_m_s * w * np.cos(ph)
        return q, qd, qdd
    if sp.kind == "waypoints":
        t_end = sp.times_s[-1]
        if t >= t_end:
            return sp.positions_m[-1].copy(), np.zeros_like(sp.q0_m), np.zeros_like(sp.q0_m)
        s = params._spline
        return s(t), s(t, 1), s(t, 2)
    raise ValueError(f"leader.kind = {sp.kind!r}: unknown leader motion")


def leader_state(params: LeaderParams, k: int) -> LeaderState:
    """The leader's state at round k (t = k · dt)."""
    t = k * params.dt_s
    q, qd, qdd = kinematics(params, t)
    return LeaderState(round=k, t=t, q=q, qd=qd, qdd=qdd)


def leader_states(params: LeaderParams, first: int, count: int) -> list[LeaderState]:
    """``[leader_state(params, k) for k in first .. first + count − 1]`` — the same floats,
    bit for bit (each element is the same IEEE operations on the same t = k · dt;
    tests/test_leader.py holds them together) — computed for the whole batch at once: the
    leader process answers the plant's requests a batch at a time, and one call per round
    cost more than the formulas."""
    ks = range(first, first + count)
    ts = [k * params.dt_s for k in ks]  # as leader_state: a Python int times a float
    sp = params.spec
    if sp.kind == "waypoints" or count == 0:
        return [leader_state(params, k) for k in ks]
    q, qd, qdd = kinematics(params, np.array(ts)[:, None])
    return [LeaderState(round=k, t=tk, q=q[j], qd=qd[j], qdd=qdd[j]) for j, (k, tk) in enumerate(zip(ks, ts))]


def max_accel_norm(params: LeaderParams, horizon_s: float) -> float:
    """sup ||q̈_0(t)|| over [0, horizon] (closed form where there is one, else sampled)."""
    sp = params.spec
    if sp.kind == "constant":
        return 0.0
    if sp.kind == "sinusoid":
        w = 2.0 * np.pi / sp.period_s
        # ||a ⊙ cos(ωt + φ)|| ω: sample one period finely (exact for the paper's case)
        ts = np.linspace(0.0, sp.period_s, 4097)
        acc = sp.amplitude_m_s[None, :] * w * np.cos(w * ts[:, None] + sp.phase_rad[None, :])
        return float(np.linalg.norm(acc, axis=1).max())
    ts = np.linspace(0.0, min(horizon_s, float(sp.times_s[-1])), 20001)
    return float(np.linalg.norm(params._spline(ts, 2), axis=1).max())
