"""Helpers for tests/test_monitor.py and tests/test_viewer.py (imported, not a pytest
conftest): synthetic per-round log records in the format of docs/design.md ("Log
record"), so the monitor's tests depend on neither the core nor a run; and summing a
.rrd's rows per entity with Rerun's own reader.

The synthetic flock starts from the paper's initial positions and eases each
follower towards a slot around the moving leader; with R = 200 m this adds edges
(leader–F2, F1–F3, ...) and, because F4 swings out and back, loses F3–F4 for a while.
Nothing here is the paper's dynamics; it only has to move and rewire.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

N_FOLLOWERS = 4
ROUNDS = 50
DT_S = 2.0
R_M = 200.0
COLLISION_BOUND_M = 10.0
THETA_TRUE = np.array([[30.0 + 5 * i] for i in range(1, N_FOLLOWERS + 1)])  # m_i [kg]

_Q0_0 = np.array([-80.0, 200.0, 0.0])
_Q_0 = np.array([[-80.0, 90.0, 0.0], [100.0, 90.0, 0.0], [100.0, -100.0, 0.0], [-80.0, -100.0, 0.0]])
_SLOTS = np.array([[-70.0, -60.0, 0.0], [60.0, -60.0, 0.0], [60.0, -150.0, 0.0], [-70.0, -150.0, 0.0]])
_QD0 = np.array([0.1, 0.1, 0.2])


def synthetic_meta(run_id: str = "test-run") -> dict:
    return {
        "scenario": "synthetic",
        "run_id": run_id,
        "n_followers": N_FOLLOWERS,
        "dof": 3,
        "sensing_radius_m": R_M,
        "collision_bound_m": COLLISION_BOUND_M,
        "theta_true": THETA_TRUE.tolist(),
        "param_names": ["m"],
        "dt_s": DT_S,
        "law": "C",
        "d_bar_m": 80.0,
        "rounds_planned": ROUNDS,
        "duration_s": ROUNDS * DT_S,
        "mode": "inproc",
        "initial_positions_m": [_Q0_0.tolist()] + _Q_0.tolist(),
    }


def _neighbours(q0: np.ndarray, q: np.ndarray, R: float) -> list[list[int]]:
    P = np.vstack([q0[None], q])
    D = np.linalg.norm(P[:, None] - P[None], axis=2)
    return [[j for j in range(P.shape[0]) if j != i and D[i, j] < R] for i in range(1, P.shape[0])]


def synthetic_records(rounds: int = ROUNDS, *, final: bool = True, lyapunov: bool = True) -> list[dict]:
    """``rounds`` records k = 0..rounds−1 (each with the agent part), then, if ``final``,
    one record k = rounds with ``final: True`` and the true state only."""
    n = N_FOLLOWERS
    out = []
    horizon = DT_S * rounds
    for k in range(rounds + (1 if final else 0)):
        t = k * DT_S
        s = 0.5 - 0.5 * np.cos(np.pi * min(t / horizon, 1.0))  # eases 0 -> 1
        ds = 0.5 * np.pi / horizon * np.sin(np.pi * min(t / horizon, 1.0))
        q0 = _Q0_0 + _QD0 * t
        away = np.zeros((n, 3))
        away[3] = [-60.0 * np.sin(np.pi * s), 0.0, 0.0]  # F4 swings out and back
        target = _SLOTS + q0
        q = _Q_0 + (target - _Q_0) * s + away
        qd = (target - _Q_0) * ds + _QD0 * s
        rec = {
            "k": k, "t": t, "q": q, "qd": qd,
            "q0": q0, "qd0": _QD0.copy(), "qdd0": np.zeros(3),
            "neighbours": _neighbours(q0, q, R_M),
        }
        if k == rounds:
            rec["final"] = True
        else:
            v = _QD0 * s * np.ones((n, 1))
            rec.update({
                "u": np.full((n, 3), 0.01 * np.cos(0.1 * k)),
                "v": v, "v_dot": np.zeros((n, 3)), "s": qd - v,
                "theta_hat": THETA_TRUE * (1.0 - np.exp(-0.05 * k)) + 5.0 * np.exp(-0.05 * k),
                "alpha": 0.001 * k * np.ones((n, n + 1)),
                "beta": 0.002 * k * np.arange(1, n + 1, dtype=float),
            })
            if lyapunov:
                rec["lyapunov"] = 100.0 * np.exp(-0.03 * k)
        out.append(rec)
    return out


def rrd_rows(path: Path, *, timeline: str = "round") -> dict[str, int]:
    """Rows per entity path over every temporal chunk on ``timeline`` of the file's one
    recording (static rows are not counted)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    (store,) = [s for s in reader.recordings()]
    rows: dict[str, int] = {}
    for ch in reader.stream(store=store).to_chunks():
        if ch.is_static or timeline not in ch.timeline_names:
            continue
        rows[ch.entity_path] = rows.get(ch.entity_path, 0) + ch.num_rows
    return rows


def rrd_entities(path: Path) -> set[str]:
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    (store,) = reader.recordings()
    return set(reader.store(store=store).schema().entity_paths())
