"""What every run does around its rounds, whatever the mode: a run id and directory, the
meta file, and at the end ``summary.json`` and the figures (also after a failure, from
whatever rounds were logged), read from the run's store in blocks."""
from __future__ import annotations

import json
import os
import secrets
import shutil
import time
from pathlib import Path

from zflock.analysis import metrics
from orchestrator.run.health import kernels_in_use
from zflock.store import SUMMARY_NAME, StoreError, open_run
from zflock.core.faults import FAULT_KEYS, FaultTally
from zflock.core.scenario import Scenario, write_scenario
from zflock.errors import UsageError


def new_run_id(sc: Scenario) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return f"{sc.name}-{stamp}-{secrets.token_hex(3)}"


def default_run_dir(run_id: str) -> Path:
    return Path("runs") / run_id


def make_meta(sc: Scenario, mode: str, run_id: str, overrides: list[str] | tuple = (), log_every: int = 1,
              pace: float | None = None, start_paused: bool = False) -> dict:
    """The run's meta.json; ``log_every`` = m stores every m-th round only (the writer
    reads it from here); ``pace`` the run's pace at its start (× real time; None: as fast
    as it goes; keys may change it as it runs, which changes no number)."""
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
        "impairments": {"network": sc.network.impaired, "u_max_N": sc.plant.u_max_N,
                        "on_follower_loss": sc.runtime.on_follower_loss},
        "log_every": int(log_every),
        "initial_positions_m": [sc.leader.q0_m.tolist()] + [f.q0_m.tolist() for f in sc.followers],
        "kernels": kernels_in_use(),
        "pace": pace,
        "start_paused": bool(start_paused),
        "started_unix": time.time(),
        "pid": os.getpid(),
    }


class RunDirError(UsageError):
    """The run directory (``out``) cannot be used: the message names it."""


RUN_MARKERS = ("meta.json", "scenario.toml", "store.zarr", "log.msgpack", "summary.json")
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

    def refused(reason: str) -> RunDirError:
        return RunDirError.about("out", reason, value=str(run_dir))

    if run_dir.is_dir() and any(run_dir.iterdir()):
        if not holds_run(run_dir):
            raise refused("the directory is not empty and holds no run; choose a new or empty directory")
        if not overwrite:
            raise refused("already holds a run; choose another directory or pass overwrite=True to replace it")
        try:
            for entry in run_dir.iterdir():
                if entry.is_dir() and not entry.is_symlink():
                    shutil.rmtree(entry)
                else:
                    entry.unlink()
        except OSError as exc:
            raise refused(f"cannot remove the earlier run: {_why(exc)}: {exc.filename}") from None
    elif run_dir.exists() and not run_dir.is_dir():
        raise refused("exists and is not a directory")
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        write_scenario(sc, run_dir / "scenario.toml")
    except OSError as exc:
        where = f" ({exc.filename})" if exc.filename and str(exc.filename) != str(run_dir) else ""
        raise refused(f"cannot create the run directory: {_why(exc)}{where}") from None
    _reserve_summary_room(run_dir)
    return run_dir


SUMMARY_ROOM = ".summary-room"
"""A file holding ``SUMMARY_ROOM_BYTES`` of disk for ``summary.json``, made when the run
directory is and removed just before the summary is written: a run that fills the disk
still leaves room to say so."""
SUMMARY_ROOM_BYTES = 128 * 1024  # a summary is 2–15 kB (the largest: a faulted swarm-64)


def _reserve_summary_room(run_dir: Path) -> None:
    try:
        with open(run_dir / SUMMARY_ROOM, "wb") as f:
            f.write(b"\0" * SUMMARY_ROOM_BYTES)  # written, not sparse: the blocks are the run's
    except OSError:  # a disk too full for this is too full for the run, which says so itself
        (run_dir / SUMMARY_ROOM).unlink(missing_ok=True)


def write_summary(run_dir: Path, summary: dict) -> None:
    """Write ``summary.json`` whole or not at all: the room set aside for it is given back
    first, the text goes to a temporary file that replaces the summary only once written."""
    run_dir = Path(run_dir)
    (run_dir / SUMMARY_ROOM).unlink(missing_ok=True)
    part = run_dir / (SUMMARY_NAME + ".part")
    try:
        part.write_text(json.dumps(summary, indent=2))
        os.replace(part, run_dir / SUMMARY_NAME)
    finally:
        part.unlink(missing_ok=True)


STORE_BYTES_PER_FOLLOWER = 160
"""store.zarr per round and follower, compressed (measured: 480 B a round at N = 4, 2.3 kB at
16, 9.8 kB at 64: benchmarks/memory.py); impaired links add their fault arrays."""
RRD_BYTES = (1200, 60)
"""monitor.rrd per round, ``save`` mode: a constant and a part per follower (measured:
1.7 / 2.4 / 4.7 kB a round at N = 4 / 16 / 64, benchmarks/monitor_cost.py); with a viewer
attached the 3-D scene is sent every round, about three times as much."""
DISK_MARGIN = 0.9  # a run planned to write more than this share of the free space is refused


def planned_bytes(sc: Scenario, rerun: str, log_every: int = 1) -> dict[str, float]:
    """About how many bytes a run will write: ``store`` (store.zarr), ``recording``
    (monitor.rrd, 0 with ``rerun`` "off"), ``total``."""
    n, rounds = sc.n_followers, sc.rounds
    per_follower = STORE_BYTES_PER_FOLLOWER * (1.5 if sc.network.impaired else 1.0)
    store = rounds / max(1, int(log_every)) * (per_follower * n + 200)
    rrd = 0.0 if rerun == "off" else rounds * (RRD_BYTES[0] + RRD_BYTES[1] * n) * (1 if rerun == "save" else 3)
    return {"store": store, "recording": rrd, "total": store + rrd}


def _size(b: float) -> str:
    for unit, scale in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if b >= scale:
            return f"{b / scale:.3g} {unit}"
    return f"{b:.0f} B"


def check_disk(run_dir: Path, sc: Scenario, rerun: str, log_every: int = 1, param: str | None = "out") -> str | None:
    """Refuse (``RunDirError``, with the figures) a run whose planned store and recording
    would not fit in the free space where ``run_dir`` goes; a note (returned) when they
    would take more than half of it; None otherwise.  ``param``: the parameter that gave
    ``run_dir`` (None: a temporary directory nobody named)."""
    where = Path(run_dir).resolve()
    while not where.exists() and where != where.parent:
        where = where.parent
    try:
        usage = shutil.disk_usage(where)
    except OSError:
        return None
    if usage.total == 0:  # a pseudo file system (/proc): creating the directory says why not
        return None
    free = usage.free
    plan = planned_bytes(sc, rerun, log_every)
    what = (f"about {_size(plan['total'])} ({sc.rounds:,} rounds of {sc.n_followers} followers: store.zarr "
            f"≈ {_size(plan['store'])}" + (f", monitor.rrd ≈ {_size(plan['recording'])}" if plan["recording"] else "")
            + f") against {_size(free)} free on {where}")
    if plan["total"] > DISK_MARGIN * free:
        cures = ["a shorter duration_s=S", "log_every=M to store every M-th round"]
        if plan["recording"]:
            cures.append("rerun='off'")
        cures.append("disk_check=False to start anyway")
        reason = f"this run would write {what}: it does not fit; try {', '.join(cures)}"
        raise RunDirError.about(param, reason, value=str(run_dir)) if param else RunDirError(f"{run_dir}: {reason}")
    if plan["total"] > 0.5 * free:
        return f"this run will write {what}"
    return None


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


def summarise_run(run, sc: Scenario, mode: str, wall_s: float, error: str | None,
                  timing: dict | None = None, run_faults: dict | None = None) -> dict:
    """The summary of a run from its store (``runlog.RunReader``), read block by block
    (metrics.RunSummariser): memory does not grow with the run's length; ``timing``:
    ``startup_s`` and ``loop_s`` (``run_rates``).  With
    ``log_every`` = m > 1 the metrics come from the logged rounds only, and say so.
    ``run_faults``: what the run itself counted of lost followers (``outages``, and in a
    distributed run ``late_answers``, ``restarts``: zflock/core/outages.py), into
    ``faults``; a run that finished with outages has status "ok_with_faults"."""
    summ = metrics.RunSummariser(sc)
    tally = FaultTally(sc.n_followers)  # the modelled impairments' counts (zflock/core/faults.py)
    keys = list(metrics.SUMMARY_ROW_KEYS + metrics.SUMMARY_CONTROL_KEYS)
    if run is not None:
        keys += [name for name in FAULT_KEYS if name in run.quantities()]
    if run is not None and run.rounds:
        for block in run.iter_blocks(keys):
            summ.feed(block)
            tally.add(block)
    final = run.final if run is not None else None
    if final is not None:
        summ.feed_final(final)
    received = int(run.attrs.get("rounds_received", run.rounds)) if run is not None else 0
    K = max(received, run.rounds) if run is not None else 0
    summary = {
        "scenario": sc.name,
        "mode": mode,
        "status": "failed" if error is not None else
                  ("ok_with_faults" if run_faults and run_faults.get("outages") else "ok"),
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
    if run is not None and run.log_every > 1:
        summary["log_every"] = run.log_every
        summary["rounds_logged"] = run.rounds
        summary["metrics_from"] = (f"the logged rounds only: every {run.log_every}th round "
                                   f"({run.rounds} of {K}) and the final state")
    summary.update(summ.result())
    if tally.any:
        summary["faults"] = tally.summary()
    if run_faults is not None:
        extra = {k: v for k, v in run_faults.items() if v is not None}
        extra["policy"] = sc.runtime.on_follower_loss
        summary.setdefault("faults", {}).update(extra)
    return summary


def finalize(run_dir: Path, sc: Scenario, mode: str, wall_s: float, error: str | None = None,
             make_figures: bool = True, timing: dict | None = None, run_faults: dict | None = None) -> dict:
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
    summary = summarise_run(run, sc, mode, wall_s, error, timing, run_faults)
    if store_error is not None:
        summary["store_error"] = store_error
    if run is not None and not run.complete:
        summary["store_incomplete"] = run.describe()
    if make_figures and run is not None:
        try:
            from zflock.analysis import figures  # matplotlib (≈ 0.4–0.8 s to import): only when figures are made

            summary["figures"] = figures.write_all(run, sc, run_dir)
        except Exception as exc:  # noqa: BLE001 — a figure must never cost the run its summary
            summary["figures_error"] = f"{type(exc).__name__}: {exc}"
    try:
        write_summary(run_dir, summary)
    except OSError as exc:
        summary["summary_error"] = f"cannot write {run_dir / 'summary.json'}: {exc.strerror or exc}"
    return summary
