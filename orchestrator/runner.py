"""What every run does around its rounds, whatever the mode: a run id and directory, the
meta file, and at the end ``summary.json`` and the figures (also after a failure, from
whatever rounds were logged), read from the run's store in blocks."""
from __future__ import annotations

import json
import os
import secrets
import time
from pathlib import Path

from orchestrator import figures, metrics
from orchestrator.runlog import StoreError, open_run
from zflock.core.scenario import Scenario, write_scenario


def new_run_id(sc: Scenario) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return f"{sc.name}-{stamp}-{secrets.token_hex(3)}"


def default_run_dir(run_id: str) -> Path:
    return Path("runs") / run_id


def make_meta(sc: Scenario, mode: str, run_id: str, overrides: list[str] | tuple = (), log_every: int = 1) -> dict:
    """The run's meta.json; ``log_every`` = m stores every m-th round only (the writer
    reads it from here)."""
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
        "log_every": int(log_every),
        "started_unix": time.time(),
        "pid": os.getpid(),
    }


def prepare_run_dir(run_dir: Path, sc: Scenario) -> Path:
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_scenario(sc, run_dir / "scenario.toml")
    return run_dir


def summarise_run(run, sc: Scenario, mode: str, wall_s: float, error: str | None) -> dict:
    """The summary of a run from its store (``runlog.RunReader``), read block by block
    (metrics.RunSummariser): memory does not grow with the run's length.  With
    ``log_every`` = m > 1 the metrics come from the logged rounds only, and say so."""
    summ = metrics.RunSummariser(sc)
    keys = list(metrics.SUMMARY_ROW_KEYS + metrics.SUMMARY_CONTROL_KEYS)
    if run is not None and run.rounds:
        for block in run.iter_blocks(keys):
            summ.feed(block)
    final = run.final if run is not None else None
    if final is not None:
        summ.feed_final(final)
    received = int(run.attrs.get("rounds_received", run.rounds)) if run is not None else 0
    K = max(received, run.rounds) if run is not None else 0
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
    if run is not None and run.log_every > 1:
        summary["log_every"] = run.log_every
        summary["rounds_logged"] = run.rounds
        summary["metrics_from"] = (f"the logged rounds only: every {run.log_every}th round "
                                   f"({run.rounds} of {K}) and the final state")
    summary.update(summ.result())
    return summary


def finalize(run_dir: Path, sc: Scenario, mode: str, wall_s: float, error: str | None = None,
             make_figures: bool = True) -> dict:
    """Write ``summary.json`` and the figures from what the store holds (also after a
    failure).  A store that cannot be read, or a summary that cannot be written (a full
    disk), is reported in the summary (``store_error``, ``summary_error``) rather than
    raised: the caller prints the summary either way."""
    run_dir = Path(run_dir)
    try:
        run = open_run(run_dir)
        store_error = None
    except StoreError as exc:
        run, store_error = None, str(exc)
    summary = summarise_run(run, sc, mode, wall_s, error)
    if store_error is not None:
        summary["store_error"] = store_error
    if run is not None and not run.complete:
        summary["store_incomplete"] = run.describe()
    if make_figures and run is not None:
        try:
            summary["figures"] = figures.write_all(run, sc, run_dir)
        except Exception as exc:  # a figure must never cost the run its summary
            summary["figures_error"] = f"{type(exc).__name__}: {exc}"
    try:
        (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    except OSError as exc:
        summary["summary_error"] = f"cannot write {run_dir / 'summary.json'}: {exc.strerror or exc}"
    return summary
