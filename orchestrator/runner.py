"""What every run does around its rounds, whatever the mode: a run id and directory, the
meta file, and at the end ``summary.json`` and the figures (also after a failure, from
whatever rounds were logged)."""
from __future__ import annotations

import json
import os
import secrets
import time
from pathlib import Path

import numpy as np

from orchestrator import figures, metrics
from orchestrator.runlog import read_arrays
from zflock.core.faults import FaultTally
from zflock.core.scenario import Scenario, write_scenario


def new_run_id(sc: Scenario) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return f"{sc.name}-{stamp}-{secrets.token_hex(3)}"


def default_run_dir(run_id: str) -> Path:
    return Path("runs") / run_id


def make_meta(sc: Scenario, mode: str, run_id: str, overrides: list[str] | tuple = ()) -> dict:
    return {
        "run_id": run_id,
        "mode": mode,
        "scenario": sc.name,
        "scenario_digest": sc.digest,
        "overrides": list(overrides),
        "n_followers": sc.n_followers,
        "dof": sc.dof,
        "n_params": sc.model.n_params,
        "param_names": list(sc.model.param_names),
        "theta_true": [f.theta.tolist() for f in sc.followers],
        "dt_s": sc.dt_s,
        "duration_s": sc.duration_s,
        "rounds_planned": sc.rounds,
        "law": sc.law.kind,
        "sensing_radius_m": sc.sensing_radius_m,
        "d_bar_m": sc.potential.d_bar_m,
        "collision_bound_m": sc.collision_distance_m,
        "impairments": {"network": sc.network.impaired, "u_max_N": sc.plant.u_max_N},
        "started_unix": time.time(),
        "pid": os.getpid(),
    }


def prepare_run_dir(run_dir: Path, sc: Scenario) -> Path:
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_scenario(sc, run_dir / "scenario.toml")
    return run_dir


def _rounds_with_controls(arrays: dict) -> int:
    return int(arrays["u"].shape[0]) if arrays["u"].ndim > 1 else 0


def summarise(arrays: dict, sc: Scenario, mode: str, wall_s: float, error: str | None,
              lyapunov: np.ndarray | None = None) -> dict:
    """The summary of a run from its arrays; ``lyapunov`` is V per round when the caller
    has it already (computed here otherwise)."""
    K = _rounds_with_controls(arrays)
    have_state = arrays["q"].ndim == 3 and arrays["q"].shape[0] > 0
    summary = {
        "scenario": sc.name,
        "mode": mode,
        "status": "ok" if error is None else "failed",
        "error": error,
        "law": sc.law.kind,
        "followers": sc.n_followers,
        "rounds": K,
        "rounds_planned": sc.rounds,
        "dt": sc.dt_s,
        "duration_s": K * sc.dt_s,
        "wall_s": wall_s,
        "rounds_per_s": K / wall_s if wall_s > 0 else None,
    }
    if have_state:
        ve = metrics.velocity_error(arrays)
        dmin = metrics.min_distance_series(arrays)
        e0, added, lost, events = metrics.edge_changes(arrays["adjacency"])
        lam = metrics.lambda_min_series(arrays["adjacency"])
        summary.update(
            {
                "final_velocity_error": float(ve[-1].max()),
                "final_velocity_error_per_follower": ve[-1].tolist(),
                "min_distance": float(dmin.min()),
                "min_distance_round": int(np.argmin(dmin)),
                "collision": bool(dmin.min() <= sc.collision_distance_m),
                "edges_initial": e0,
                "edges_added": added,
                "edges_lost": lost,
                "edge_events": [[k, kind, e] for k, kind, e in events][:200],
                "lambda_min_H0": float(lam[0]),
                "lambda_min_H_min": float(lam.min()),
            }
        )
    tally = FaultTally(sc.n_followers)  # the modelled impairments' counts (zflock/core/faults.py)
    tally.add(arrays)
    if tally.any:
        summary["faults"] = tally.summary()
    if K > 0:
        V = metrics.lyapunov_series(arrays, sc) if lyapunov is None else lyapunov
        summary["lyapunov_initial"] = float(V[0])
        summary["lyapunov_final"] = float(V[-1])
        summary["lyapunov_max_increase"] = float(np.max(V - np.minimum.accumulate(V)))
        summary["theta_hat_final"] = arrays["theta_hat"][-1].tolist()
        if sc.law.kind == "C":
            summary["beta_final"] = arrays["beta"][-1].tolist()
            summary["alpha_max_final"] = float(arrays["alpha"][-1].max())
    return summary


def finalize(run_dir: Path, sc: Scenario, mode: str, wall_s: float, error: str | None = None,
             make_figures: bool = True) -> dict:
    """Write ``arrays.npz``, ``summary.json`` and the figures from what was logged."""
    run_dir = Path(run_dir)
    arrays = read_arrays(run_dir)  # the writer's arrays.npz, or rebuilt from log.msgpack
    lyap = metrics.lyapunov_series(arrays, sc) if _rounds_with_controls(arrays) > 0 else None
    summary = summarise(arrays, sc, mode, wall_s, error, lyap)
    if make_figures:
        try:
            summary["figures"] = figures.write_all(arrays, sc, run_dir, lyap)
        except Exception as exc:  # a figure must never cost the run its summary
            summary["figures_error"] = f"{type(exc).__name__}: {exc}"
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
