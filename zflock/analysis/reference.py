"""The continuous-time closed loop, for checking the sampled-data run against it.

The same pure functions as the distributed run (``plant.dynamics.measure``,
``agent.law.agent_rates``, the model's ``acceleration``) assembled into one ODE

    Ẋ = F(t, X),   X = (q, q̇, v, θ̂, α, β) of every follower

with the controller's continuous-time right-hand sides and u_i(t) applied without hold;
the leader is the closed-form q_0(t).  Solved by scipy's ``solve_ivp`` (DOP853) to tight
tolerances, it is the "high-accuracy continuous-time solution" that the sampled run
(ZOH inputs + forward-Euler controller states, agent/law.py) must approach as dt → 0.
Each pair's potential family is fixed from the graph at t = 0, as the followers do.
"""
from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

from agent.law import AgentState, agent_params_from_scenario, agent_rates
from leader.trajectories import kinematics, leader_params_from_scenario
from plant.dynamics import measure, plant_init, plant_params_from_scenario
from zflock.core.graph import adjacency
from zflock.core.scenario import Scenario
from zflock.core.types import LeaderState, PlantState


class ClosedLoop:
    def __init__(self, sc: Scenario):
        self.sc = sc
        self.n, self.p, self.pt = sc.n_followers, sc.dof, sc.model.n_params
        self.plant = plant_params_from_scenario(sc)
        self.leader = leader_params_from_scenario(sc)
        self.agents = [agent_params_from_scenario(sc, i) for i in range(1, self.n + 1)]
        p0 = plant_init(sc)
        # follower i's round-0 neighbour mask over agents 0..n, as agent/law.py records it
        self.initial = list(adjacency(p0.q, sc.leader.q0_m, sc.sensing_radius_m))
        n, p, pt = self.n, self.p, self.pt
        self._sizes = [n * p, n * p, n * p, n * pt, n * (n + 1), n]

    def x0(self) -> np.ndarray:
        p0 = plant_init(self.sc)
        return np.concatenate(
            [
                p0.q.ravel(),
                p0.qd.ravel(),
                np.concatenate([a.v0 for a in self.agents]),
                np.concatenate([a.theta_hat0 for a in self.agents]),
                np.concatenate([np.full(self.n + 1, a.alpha0) for a in self.agents]),
                np.array([a.beta0 for a in self.agents]),
            ]
        )

    def unpack(self, X: np.ndarray):
        parts = np.split(X, np.cumsum(self._sizes)[:-1])
        n, p, pt = self.n, self.p, self.pt
        return (
            parts[0].reshape(n, p),
            parts[1].reshape(n, p),
            parts[2].reshape(n, p),
            parts[3].reshape(n, pt),
            parts[4].reshape(n, n + 1),
            parts[5],
        )

    def rhs(self, t: float, X: np.ndarray) -> np.ndarray:
        q, qd, v, th, al, be = self.unpack(X)
        q0, qd0, qdd0 = kinematics(self.leader, t)
        meas = measure(PlantState(0, t, q, qd), LeaderState(0, t, q0, qd0, qdd0), self.sc.sensing_radius_m)
        u = np.empty_like(q)
        dv, dth, dal, dbe = np.empty_like(v), np.empty_like(th), np.empty_like(al), np.empty_like(be)
        for i0, params in enumerate(self.agents):
            st = AgentState(0, v[i0], th[i0], al[i0], float(be[i0]), self.initial[i0])
            r = agent_rates(st, meas[i0], params, self.initial[i0])
            u[i0], dv[i0], dth[i0], dal[i0], dbe[i0] = r.u, r.v_dot, r.theta_hat_dot, r.alpha_dot, r.beta_dot
        qdd = self.plant.model.acceleration(q, qd, u, self.plant.theta)
        return np.concatenate([qd.ravel(), qdd.ravel(), dv.ravel(), dth.ravel(), dal.ravel(), dbe])

    def solve(self, t_eval: np.ndarray, rtol: float = 1e-10, atol: float = 1e-10):
        sol = solve_ivp(self.rhs, (0.0, float(t_eval[-1])), self.x0(), method="DOP853", t_eval=t_eval,
                        rtol=rtol, atol=atol)
        if not sol.success:
            raise RuntimeError(f"reference solve failed: {sol.message}")
        return sol
