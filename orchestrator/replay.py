"""``zflock view RUN_DIR``: replay a finished run's log into Rerun.

The run directory's records (``log.msgpack``, read by ``orchestrator.runlog``) go to the
same ``Monitor`` a live run uses, in large batches (one ``send_columns`` per entity per
batch, not one call per value), so a replay shows exactly what the live view showed.
In ``save`` mode the output is ``RUN_DIR/replay.rrd`` (its own recording id, so it does
not merge with the live ``monitor.rrd`` when both are opened in one viewer).
"""
from __future__ import annotations

import importlib
import itertools
from pathlib import Path
from typing import Iterable

import numpy as np

from orchestrator.monitor import Monitor, MonitorError

REPLAY_RRD = "replay.rrd"
BATCH_ROUNDS = 2000


def replay_records(
    records: Iterable[dict],
    meta: dict,
    run_dir: Path,
    mode: str = "save",
    url: str | None = None,
    *,
    batch_rounds: int = BATCH_ROUNDS,
    rrd_name: str = REPLAY_RRD,
    notes: Iterable[str] = (),
) -> Path | None:
    """Feed ``records`` (any iterable, consumed ``batch_rounds`` at a time) to a Monitor;
    ``notes`` become warning events at the end.  Returns the .rrd written (every mode but
    ``off`` writes one), or None for ``off``."""
    if batch_rounds < 1:
        raise ValueError(f"batch_rounds = {batch_rounds}, need >= 1")
    run_dir = Path(run_dir)
    rid = f"{meta.get('run_id', run_dir.name)}-replay"
    with Monitor(mode, run_dir, meta, url=url, rrd_name=rrd_name, recording_id=rid,
                 flush_interval_s=0.0) as mon:
        it = iter(records)
        count = 0
        while batch := list(itertools.islice(it, batch_rounds)):
            mon.log_records(batch)
            count += len(batch)
        if count == 0:
            mon.event(f"replay of {run_dir}: the log holds no records", "warn")
        for note in notes:
            mon.event(note, "warn")
    return mon.rrd_path


def replay_run(run_dir: Path, mode: str = "save", url: str | None = None) -> Path | None:
    """Replay ``run_dir``: its records and meta (``orchestrator.runlog``), and, when the
    resolved ``scenario.toml`` is there, the Lyapunov function V of the whole run
    (``orchestrator.metrics.lyapunov_series``: it needs the scenario and t = 0, which a
    live batch does not have) attached to each record as ``lyapunov``."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise MonitorError(f"no run directory {run_dir}")
    runlog = importlib.import_module("orchestrator.runlog")  # the lead's run-directory reader
    meta = runlog.read_meta(run_dir)
    reader = getattr(runlog, "iter_records", None) or runlog.read_records
    records: Iterable[dict] = reader(run_dir)
    notes: list[str] = []
    V = _lyapunov_by_round(run_dir, runlog, notes)
    if V:
        records = (dict(r, lyapunov=V[r["k"]]) if r.get("k") in V and not r.get("final") else r
                   for r in records)
    return replay_records(records, meta, run_dir, mode, url, notes=notes)


def _lyapunov_by_round(run_dir: Path, runlog, notes: list[str]) -> dict[int, float]:
    """{k: V(t_k)} for the run, or {} (with the reason in ``notes``) if it cannot be had."""
    toml = run_dir / "scenario.toml"
    if not toml.exists():
        notes.append("V not shown: no scenario.toml in the run directory")
        return {}
    try:
        from orchestrator import metrics
        from zflock.scenario import load_scenario

        sc = load_scenario(toml)
        arrays = runlog.read_arrays(run_dir)
        V = np.asarray(metrics.lyapunov_series(arrays, sc), dtype=float)
        return {int(k): float(v) for k, v in zip(arrays["k"][: V.size], V)}
    except Exception as err:  # V is an extra; the replay goes on without it
        notes.append(f"V not shown: {type(err).__name__}: {err}")
        return {}
