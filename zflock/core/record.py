"""The per-round log record: one plain dict per round, the same in both run modes.

Round k's record (k = 0 .. rounds−1) holds the true state at t_k, the leader's state,
every follower's neighbour ids in that round's measurement, and every follower's
answer (``Controls``: u_i(t_k) and the controller states used at t_k).  A last record
(``final: True``, k = rounds) holds only the state reached at the end of the horizon.

Keys and shapes (n followers, p = dof, pθ = parameters):

    k int, t float [s], final bool
    q, qd (n, p)            true follower states [m], [m/s]
    q0, qd0, qdd0 (p,)      leader state
    neighbours              list of n lists of ints (sorted; 0 = leader)
    u, v, v_dot, s (n, p)   (not in the final record)
    theta_hat (n, pθ), alpha (n, n+1), beta (n,)
"""
from __future__ import annotations

from typing import Sequence

from zflock.core.graph import adjacency, neighbour_lists
from zflock.core.types import Controls, LeaderState, Measurement, PlantState

STATE_KEYS = ("q", "qd", "q0", "qd0", "qdd0")
CONTROL_KEYS = ("u", "v", "v_dot", "s", "theta_hat", "alpha", "beta")


def make_record(
    plant: PlantState, leader: LeaderState, measurements: Sequence[Measurement], controls: Controls
) -> dict:
    return {
        "k": int(plant.round),
        "t": float(plant.t),
        "final": False,
        "q": plant.q,
        "qd": plant.qd,
        "q0": leader.q,
        "qd0": leader.qd,
        "qdd0": leader.qdd,
        "neighbours": [m.neighbour_ids.tolist() for m in measurements],
        "u": controls.u,
        "v": controls.v,
        "v_dot": controls.v_dot,
        "s": controls.s,
        "theta_hat": controls.theta_hat,
        "alpha": controls.alpha,
        "beta": controls.beta,
    }


def make_final_record(plant: PlantState, leader: LeaderState, R: float) -> dict:
    A = adjacency(plant.q, leader.q, R)
    return {
        "k": int(plant.round),
        "t": float(plant.t),
        "final": True,
        "q": plant.q,
        "qd": plant.qd,
        "q0": leader.q,
        "qd0": leader.qd,
        "qdd0": leader.qdd,
        "neighbours": [[int(j) for j in ids] for ids in neighbour_lists(A)],
    }
