"""The per-round log record: one plain dict per round, the same in both run modes.

Round k's record (k = 0 .. rounds−1) holds the true state at t_k, the leader's state,
every follower's neighbour ids in that round's measurement, and every follower's
answer (``Controls``: u_i(t_k) and the controller states used at t_k).  A last record
(``final: True``, k = rounds) holds only the state reached at the end of the horizon.

Keys and shapes (n followers, p = dof, pθ = parameters):

    k int, t float [s], final bool
    q, qd (n, p)            true follower states [m], [m/s]
    q0, qd0, qdd0 (p,)      leader state
    neighbours              list of n lists of ints (sorted; 0 = leader): the proximity
                            graph Ḡ(t_k) (||q_i − q_j|| < R), also when links are impaired
    u, v, v_dot, s (n, p)   (not in the final record)
    theta_hat (n, pθ), alpha (n, n+1), beta (n,)

α travels sparse wherever it is packed (zflock/net/wire/records.py ``pack_record``: the telemetry,
a legacy log): row i−1 against its own entry α_ii, which no round changes (α̇_ij is zero
off the graph, and i is never its own neighbour), listing the other columns whose bits
differ — the neighbours follower i has had — with their values (``alpha_sparse``,
``alpha_dense``): O(edges), not O(n²), and lossless for any law's α.  Readers get the
dense (n, n+1) α back (wire.unpack_record, the run store).

Optional keys, only in rounds of a scenario with impairments (zflock/core/faults.py,
``FAULT_KEYS``; never in the final record), so a run without them logs today's bytes:

    delivered (n, n+1) bool, dropped (n, n+1) bool, delayed (n,) int64, noisy (n,) bool
                            when ``[network]`` impairs anything: the graph follower i used
                            (its measurement's neighbours; ``neighbours`` stays Ḡ(t_k)),
                            the measurements lost, how many it got late, whether noisy
    saturated (n,) bool, u_applied (n, p)
                            when ``plant.u_max_N`` is set: u beyond the limit, and the u the
                            plant integrated (``u`` stays the commanded one)
    answered (n,) bool      in every round of a run whose ``runtime.on_follower_loss`` is
                            not "abort": follower i's answer was used (False: lost, its row
                            of u is 0; zflock/core/outages.py)
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from zflock.core import kernels
from zflock.core.faults import FAULT_KEYS, OUTAGE_KEYS, RoundFaults
from zflock.core.graph import adjacency, neighbour_lists
from zflock.core.types import Controls, LeaderState, Measurement, Measurements, PlantState

STATE_KEYS = ("q", "qd", "q0", "qd0", "qdd0")
CONTROL_KEYS = ("u", "v", "v_dot", "s", "theta_hat", "alpha", "beta")
OPTIONAL_KEYS = FAULT_KEYS + OUTAGE_KEYS  # fixed-shape arrays some rounds carry (the shapes: faults.fault_key_shapes)


def make_record(
    plant: PlantState, leader: LeaderState, measurements: Sequence[Measurement], controls: Controls,
    faults: RoundFaults | None = None,
) -> dict:
    """Round k's record; ``faults`` (from the sensing step, ``plant.dynamics.sense``) adds
    the optional fault keys and, when the measurements are not Ḡ(t_k), its neighbours."""
    rec = {
        "k": int(plant.round),
        "t": float(plant.t),
        "final": False,
        "q": plant.q,
        "qd": plant.qd,
        "q0": leader.q,
        "qd0": leader.qd,
        "qdd0": leader.qdd,
        "neighbours": (measurements.neighbour_lists() if isinstance(measurements, Measurements)
                       else [list(map(int, m.neighbour_ids)) for m in measurements]),  # (arrays or the wire's tuples)
        "u": controls.u,
        "v": controls.v,
        "v_dot": controls.v_dot,
        "s": controls.s,
        "theta_hat": controls.theta_hat,
        "alpha": controls.alpha,
        "beta": controls.beta,
    }
    if faults is not None:
        nb = faults.neighbours()
        if nb is not None:
            rec["neighbours"] = nb
        rec.update(faults.record_fields(controls.u))
    return rec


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


def alpha_sparse(alpha) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """α (n, n+1) by rows against each row's own entry α_ii (column i of row i−1):
    (fill (n,) float64, offsets (n+1,) int64, cols (E,) int64, vals (E,) float64) —
    row i−1's columns whose bits differ from its fill are cols[offsets[i−1]:offsets[i]]
    (ascending), their values the same entries of vals.  ``alpha_dense`` inverts it bit
    for bit, whatever the values."""
    a = np.asarray(alpha, dtype=np.float64)
    if kernels.AVAILABLE:
        return kernels.alpha_sparse(a)
    n = a.shape[0]
    if a.shape != (n, n + 1):
        raise ValueError(f"alpha has shape {a.shape}, expected ({n}, {n + 1})")
    fill = a[np.arange(n), np.arange(1, n + 1)].copy()
    moved = np.ascontiguousarray(a).view(np.int64) != fill.view(np.int64)[:, None]
    rows, cols = np.nonzero(moved)
    offsets = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=n), out=offsets[1:])
    return fill, offsets, cols.astype(np.int64), a[rows, cols]


def alpha_dense(fill, offsets, cols, vals) -> np.ndarray:
    """The (n, n+1) α of ``alpha_sparse``'s four arrays (assumed checked: offsets from 0
    to E non-decreasing, columns in 0..n)."""
    n = len(fill)
    out = np.empty((n, n + 1))
    out[:] = np.asarray(fill, dtype=np.float64)[:, None]
    if len(cols):
        out[np.repeat(np.arange(n), np.diff(offsets)), cols] = vals
    return out
