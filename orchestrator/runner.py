"""What every run does around its rounds, whatever the mode: a run id and directory, the
meta file, and at the end ``summary.json`` and the figures (also after a failure, from
whatever rounds were logged)."""
from __future__ import annotations

import json
import os
import secrets
import shutil
import time
from pathlib import Path

import numpy as np

from orchestrator import figures, metrics
from orchestrator.cli import CliError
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


class RunDirError(CliError):
    """The run directory cannot be used (one line for the CLI, naming the directory)."""


RUN_MARKERS = ("meta.json", "scenario.toml", "log.msgpack", "summary.json")
"""A directory holding any of these holds a run (``--overwrite`` may replace it)."""


def holds_run(path: Path) -> bool:
    return any((Path(path) / name).exists() for name in RUN_MARKERS)


def _why(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def prepare_run_dir(run_dir: Path, sc: Scenario, overwrite: bool = False) -> Path:
    """Create ``run_dir`` and write the resolved scenario into it.

    A directory that is not empty is refused (``RunDirError``) and left exactly as it was:
    a run never shares its directory with an earlier one.  ``overwrite`` replaces a
    directory that holds a run (``RUN_MARKERS``) whole — everything in it is deleted
    first, so nothing of the earlier run survives beside the new one; a non-empty
    directory that holds no run is refused even then (``--out ~ --overwrite`` must not
    empty a home directory)."""
    run_dir = Path(run_dir)
    if run_dir.is_dir() and any(run_dir.iterdir()):
        if not holds_run(run_dir):
            raise RunDirError(f"--out {run_dir}: the directory is not empty and holds no run; "
                              "choose a new or empty directory")
        if not overwrite:
            raise RunDirError(f"--out {run_dir}: already holds a run; choose another directory "
                              "or pass --overwrite to replace it")
        try:
            for entry in run_dir.iterdir():
                if entry.is_dir() and not entry.is_symlink():
                    shutil.rmtree(entry)
                else:
                    entry.unlink()
        except OSError as exc:
            raise RunDirError(f"--out {run_dir}: cannot remove the earlier run: {_why(exc)}: {exc.filename}") from None
    elif run_dir.exists() and not run_dir.is_dir():
        raise RunDirError(f"--out {run_dir}: exists and is not a directory")
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        write_scenario(sc, run_dir / "scenario.toml")
    except OSError as exc:
        where = f" ({exc.filename})" if exc.filename and str(exc.filename) != str(run_dir) else ""
        raise RunDirError(f"--out {run_dir}: cannot create the run directory: {_why(exc)}{where}") from None
    return run_dir


def _rounds_with_controls(arrays: dict) -> int:
    return int(arrays["u"].shape[0]) if arrays["u"].ndim > 1 else 0


_WALL = object()


def run_rates(rounds: int, wall_s: float, startup_s: float | None = None, loop_s=_WALL) -> dict:
    """The summary's timing: ``wall_s`` the whole run (start-up, the rounds, the shutdown),
    ``startup_s`` until round 0 began, ``loop_s`` the rounds loop alone, and
    ``rounds_per_s`` = rounds / ``loop_s``: the loop's rate, start-up not included (at 200
    followers start-up is most of a short run's wall time).  A caller that gives no
    ``loop_s`` timed the loop alone as ``wall_s``; ``loop_s`` None: no round ran."""
    if loop_s is _WALL:
        loop_s = wall_s
    return {"wall_s": wall_s, "startup_s": startup_s, "loop_s": loop_s,
            "rounds_per_s": rounds / loop_s if loop_s else None}


def summarise(arrays: dict, sc: Scenario, mode: str, wall_s: float, error: str | None,
              lyapunov: np.ndarray | None = None, timing: dict | None = None) -> dict:
    """The summary of a run from its arrays; ``lyapunov`` is V per round when the caller
    has it already (computed here otherwise); ``timing``: ``startup_s`` and ``loop_s``
    (``run_rates``)."""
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
        **run_rates(K, wall_s, **(timing or {})),
        "assumptions": metrics.theorem_assumptions(sc),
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
             make_figures: bool = True, timing: dict | None = None) -> dict:
    """Write ``arrays.npz``, ``summary.json`` and the figures from what was logged."""
    run_dir = Path(run_dir)
    arrays = read_arrays(run_dir)  # the writer's arrays.npz, or rebuilt from log.msgpack
    lyap = metrics.lyapunov_series(arrays, sc) if _rounds_with_controls(arrays) > 0 else None
    summary = summarise(arrays, sc, mode, wall_s, error, lyap, timing)
    if make_figures:
        try:
            summary["figures"] = figures.write_all(arrays, sc, run_dir, lyap)
        except Exception as exc:  # a figure must never cost the run its summary
            summary["figures_error"] = f"{type(exc).__name__}: {exc}"
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
