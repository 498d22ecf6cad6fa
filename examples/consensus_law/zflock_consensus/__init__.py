"""A control law from outside zflock: non-adaptive consensus flocking on a nominal model.

The double-integrator flocking law of Olfati-Saber (IEEE TAC 51(3), 2006, algorithm 2:
a gradient term plus velocity consensus, and navigational feedback from the group's
reference) with the reference's feedback only where the follower senses it (the leader
as an "informed agent's" neighbour, Su, Wang & Lin, IEEE TAC 54(2), 2009). The potential
is the scenario's, the paper's own V_ij. The Lagrange dynamics are inverted with a fixed
nominal parameter vector θ_nom = θ̂_i(0), a computed torque that does not adapt:

    a_i = −P_i − γ Σ_{j ∈ N_i, j ≠ 0} (q̇_i − q̇_j) − γ_0 a_i0 (q̇_i − q̇_0)   [m/s²]
    u_i = Y_i(q_i, q̇_i, a_i, q̇_i) θ_nom          (= M̂_i a_i + Ĉ_i q̇_i + ĝ_i)

    P_i = Σ_j ∂V_ij/∂q_i over current neighbours, the pair's family fixed at t = 0 (as the
          built-in laws do)

The law uses only the follower's Measurement: q_i, q̇_i and the relative states of
current neighbours. Compared with the paper's laws it has no leader-velocity estimate
v_i, no θ̂ adaptation and no discontinuous term, so it cannot cancel an accelerating
leader. Followers that do not sense the leader follow it through consensus, with a lag.
What it logs in the paper's fields:

- v_i = q̇_i, so s_i = 0;
- v̇_i = a_i;
- θ̂_i = θ_nom;
- α_ij = 0 and β_i = 0.

Use it as ``law.kind = "zflock_consensus:ConsensusFlocking"`` with this directory on
PYTHONPATH, or as ``law.kind = "consensus"`` once installed (``pip install -e
examples/consensus_law`` registers the entry point ``zflock.laws: consensus``).
``paper-case-3-consensus.toml`` beside this package is paper-case-3 under this law.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

from agent.law import FollowerLaw
from zflock.core.types import AgentOutput, Measurement

__all__ = ["ConsensusFlocking", "ConsensusParameters", "ConsensusState"]


@dataclass(frozen=True)
class ConsensusParameters:
    """The ``[law]`` table's own fields (validated by zflock's scenario loader)."""

    gamma: float = field(metadata={"positive": True, "doc": "velocity-consensus gain γ over follower neighbours [1/s]"})
    leader_gain: float = field(metadata={"min": 0.0, "doc": "γ_0, the gain on the leader's relative velocity "
                                                        "where the follower senses the leader [1/s]"})


class ConsensusState(NamedTuple):
    """Before round ``round``: the follower's record of its round-0 neighbours (which pair
    family of V_ij applies), None before round 0's measurement."""

    round: int
    initial_neighbours: tuple | None


class ConsensusFlocking(FollowerLaw):
    """Non-adaptive consensus flocking (the module docstring)."""

    Parameters = ConsensusParameters
    reads = ("theta_hat0",)  # θ_nom; Γ and v_i(0) are not used

    def __init__(self, params):
        super().__init__(params)
        self.gains: ConsensusParameters = params.law.params
        self.theta_nom = tuple(float(x) for x in params.theta_hat0)

    def initial_state(self) -> ConsensusState:
        return ConsensusState(0, None)

    def step(self, state: ConsensusState, meas: Measurement) -> tuple[ConsensusState, AgentOutput]:
        params = self.params
        if meas.follower_id != params.follower_id or meas.round != state.round:
            raise ValueError(f"follower {params.follower_id} at round {state.round} got follower "
                             f"{meas.follower_id}'s round {meas.round}")
        ids = [int(j) for j in meas.neighbour_ids]
        initial = state.initial_neighbours
        if initial is None:  # round 0: the pairs within R now keep the barrier family
            mask = [False] * (params.n_followers + 1)
            for j in ids:
                mask[j] = True
            initial = tuple(mask)
        q = [float(x) for x in meas.q]
        qd = [float(x) for x in meas.qd]
        p = len(q)
        slope = params.potential.slope
        g, g0 = self.gains.gamma, self.gains.leader_gain
        a = [0.0] * p
        for j, rq, rv in zip(ids, meas.rel_q, meas.rel_qd):
            rq = [float(x) for x in rq]
            d = math.hypot(*rq)
            w = slope(d, initial[j]) / d  # ∂V_ij/∂q_i = (q_i − q_j) V'(d) / d
            k = g0 if j == 0 else g
            for c in range(p):
                a[c] -= rq[c] * w + k * float(rv[c])
        Y = params.model.regressor_point(q, qd, a, qd)
        u = tuple(sum(Y[c][m] * self.theta_nom[m] for m in range(len(self.theta_nom))) for c in range(p))
        out = AgentOutput(round=meas.round, follower_id=params.follower_id, u=u, v=tuple(qd), v_dot=tuple(a),
                          s=(0.0,) * p, theta_hat=self.theta_nom, alpha=(0.0,) * (params.n_followers + 1), beta=0.0)
        return ConsensusState(state.round + 1, initial), out
