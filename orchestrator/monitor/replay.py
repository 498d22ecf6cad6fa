"""``zflock view RUN_DIR``: replay a finished run's log into Rerun.

The run's store (``store.zarr``, read block by block by ``zflock.store``, so memory
does not grow with the run) goes, as per-round records, to the same ``Monitor`` a live run
uses, in large batches (one ``send_columns`` per entity per batch, not one call per value),
so a replay shows what the live view showed.  A store the writer did not close (a killed
run) replays up to its last flush, with an event saying how many rounds it holds.
In ``save`` mode the output is ``RUN_DIR/replay.rrd`` (its own recording id, so it does
not merge with the live ``monitor.rrd`` when both are opened in one viewer).
"""
from __future__ import annotations

import importlib
import itertools
from pathlib import Path
from typing import Callable, Iterable

from orchestrator.monitor import Monitor, MonitorError

REPLAY_RRD = "replay.rrd"
BATCH_ROUNDS = 2000
BATCH_BYTES = 32 << 20  # a replay batch holds about this much of records at most (large flocks: fewer rounds)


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
    annotate: Callable[[list[dict]], list[dict]] | None = None,
    health: Iterable[dict] = (),
    focus: int | None = None,
) -> Path | None:
    """Feed ``records`` (any iterable, consumed ``batch_rounds`` at a time) to a Monitor,
    each batch first through ``annotate`` if given (a failing ``annotate`` is noted and
    dropped), the ``health`` samples (in round order) beside the batches they belong to;
    ``notes`` become warning events at the end.  Returns the .rrd written (every mode but
    ``off`` writes one), or None for ``off``."""
    if batch_rounds < 1:
        raise ValueError(f"batch_rounds = {batch_rounds}, need >= 1")
    run_dir = Path(run_dir)
    rid = f"{meta.get('run_id', run_dir.name)}-replay"
    with Monitor(mode, run_dir, meta, url=url, rrd_name=rrd_name, recording_id=rid,
                 flush_interval_s=0.0, world_every=1, focus=focus) as mon:  # a replay shows every round
        it = iter(records)
        count = 0
        notes = list(notes)
        samples = list(health)
        while batch := list(itertools.islice(it, batch_rounds)):
            last_k = max(int(r["k"]) for r in batch)
            while samples and isinstance(samples[0].get("k"), int) and samples[0]["k"] <= last_k:
                mon.health(samples.pop(0))
            if annotate is not None:
                try:
                    batch = annotate(batch)
                except Exception as err:  # noqa: BLE001 — V is an extra; the replay goes on without it
                    notes.append(f"V not shown after round {count}: {type(err).__name__}: {err}")
                    annotate = None
            mon.log_records(batch)
            count += len(batch)
        for sample in samples:
            mon.health(sample)
        if count == 0:
            mon.event(f"replay of {run_dir}: the log holds no records", "warn")
        for note in notes:
            mon.event(note, "warn")
    return mon.rrd_path


def replay_run(run_dir: Path, mode: str = "save", url: str | None = None, focus: int | None = None) -> Path | None:
    """Replay ``run_dir``: its records and meta (``zflock.store``), and, when the
    resolved ``scenario.toml`` is there, the Lyapunov function V attached to each record
    as ``lyapunov`` by the same ``metrics.LyapunovTracker`` the live view uses."""
    runlog = importlib.import_module("zflock.store")  # looked up at call time (tests substitute it)
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise MonitorError(f"no run directory {run_dir}")
    reader = runlog.open_run(run_dir)  # a StoreError (a RunError) names the path and the cause
    meta = reader.meta
    notes: list[str] = []
    if not reader.complete or reader.rounds == 0:
        notes.append(f"replay of {run_dir}: the store holds {reader.describe()}")
    tracker = _lyapunov_tracker(run_dir, notes)
    n = int(meta.get("n_followers", 1))
    record_bytes = 8 * (n * (n + 1) + 24 * n + 16)  # α and the (n, p) blocks dominate
    batch = int(max(50, min(BATCH_ROUNDS, BATCH_BYTES // record_bytes)))
    return replay_records(reader.iter_records(), meta, run_dir, mode, url, notes=notes, batch_rounds=batch,
                          annotate=tracker.annotate if tracker is not None else None,
                          health=read_health(run_dir, notes), focus=focus)


def read_health(run_dir: Path, notes: list[str]) -> list[dict]:
    """The run's health samples (``logs/health.jsonl``, one JSON object a line, written once
    a second of the run), in round order; a line that does not parse is skipped and counted
    in ``notes``; none for a run that has no file."""
    import json

    path = Path(run_dir) / "logs" / "health.jsonl"
    out, bad = [], 0
    try:
        with open(path, encoding="utf-8") as f:
            for line in f:
                try:
                    sample = json.loads(line)
                except ValueError:
                    bad += 1
                    continue
                if isinstance(sample, dict) and isinstance(sample.get("k"), int):
                    out.append(sample)
                else:
                    bad += 1
    except FileNotFoundError:
        return []
    except OSError as exc:
        notes.append(f"health not shown: cannot read {path}: {exc.strerror}")
        return []
    if bad:
        notes.append(f"{bad} lines of {path} were not health samples: skipped")
    return sorted(out, key=lambda s: s["k"])


def _lyapunov_tracker(run_dir: Path, notes: list[str]):
    """The run's ``LyapunovTracker``, or None (with the reason in ``notes``)."""
    toml = run_dir / "scenario.toml"
    if not toml.exists():
        notes.append("V not shown: no scenario.toml in the run directory")
        return None
    try:
        from zflock.analysis.metrics import LyapunovTracker
        from zflock.core.scenario import load_scenario

        return LyapunovTracker(load_scenario(toml))
    except Exception as err:  # noqa: BLE001 — V is an extra; the replay goes on without it
        notes.append(f"V not shown: {type(err).__name__}: {err}")
        return None
