"""zflock's Python API: load a scenario, run it, open a finished run.

    import zflock
    sc = zflock.load("paper-case-2", duration_s=300, overrides={"law.alpha": 0.06})
    result = zflock.run(sc, mode="inproc")        # or "distributed"; out=None: a temporary run
    result.summary["final_velocity_error"]; result.arrays["q"]
    again = zflock.open_run(result.run_dir)       # a finished run directory, the same object

``zflock run`` on the command line is these functions plus printing (orchestrator/cli/):
``load`` is its ``SCENARIO --duration --dt --set``, ``run`` its run.  Every error they
raise on purpose is a ``zflock.errors.ZflockError`` (zflock/errors.py): a ``UsageError``
(a ``ValueError``) for input the caller can fix — ``ScenarioError`` names a field by its
dotted path, the others a parameter of these functions (``log_every = 0: ...``) — and a
``RunError`` (a ``RuntimeError``) for a run that cannot start (a busy port, no display for
the viewer).  The command line prints them as one line naming its flags, with exit
status 2.  docs/api.md documents every parameter.

A run's numbers are always in a run directory (``out``, or with ``out=None`` a temporary
one that the result owns and removes when it is closed or collected): the distributed run
needs one anyway (every process reads the resolved scenario from it, and writes its logs
there), the run's store is written as the run goes so memory does not grow with its length,
and ``result.arrays`` then reads the same files whether the result is fresh or opened later.
"""
from __future__ import annotations

import dataclasses
import math
import os
import shutil
import sys
import signal as _signal
import tempfile
import time
import weakref
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Literal, Sequence

from zflock.core.scenario import Scenario, ScenarioError, load_scenario, scenario_from_dict, apply_overrides
from zflock.errors import CliError, RunError, UsageError, ZflockError

Mode = Literal["inproc", "distributed"]
MODES = ("inproc", "distributed")

__all__ = ["load", "run", "open_run", "RunResult", "RunInterrupted", "Mode", "CliError", "ScenarioError",
           "override_text", "ZflockError", "UsageError", "RunError"]


# ----------------------------------------------------------------------------- load


def _toml_literal(value: Any, path: str) -> str:
    """``value`` as the TOML literal ``--set`` would read back as the same value."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)  # shortest repr: reads back as the same double
    if isinstance(value, str):
        import json

        return json.dumps(value)  # a TOML basic string
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return _toml_literal(value.tolist(), path)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_literal(v, path) for v in value) + "]"
    raise ScenarioError(path, value, "an override must be a number, a bool, a string or a list of them")


def override_text(field_path: str, value: Any) -> str:
    """``("law.alpha", 0.06)`` → ``"law.alpha=0.06"``: the ``--set`` text of an override,
    which ``zflock run --set`` reads back as exactly ``value``."""
    return f"{field_path}={_toml_literal(value, field_path)}"


def _override_list(overrides: Mapping[str, Any] | Iterable[str]) -> list[str]:
    if isinstance(overrides, Mapping):
        return [override_text(str(k), v) for k, v in overrides.items()]
    if isinstance(overrides, str):
        return [overrides]
    return [str(x) for x in overrides]


def load(scenario: str | os.PathLike | Scenario | Mapping, *, duration_s: float | None = None,
         dt_s: float | None = None, overrides: Mapping[str, Any] | Iterable[str] = ()) -> Scenario:
    """A validated, frozen ``Scenario``: a shipped scenario's name, a TOML file, a raw
    table as TOML parses it (a dict), or a ``Scenario`` to override further.  ``overrides`` are ``{"law.alpha": 0.06,
    "followers.2.theta": [42.0]}`` or ``--set`` texts ``["law.alpha=0.06"]``;
    ``duration_s`` and ``dt_s`` are ``--duration`` and ``--dt``.  They apply in the command
    line's order (the overrides, then the duration, then the step), are validated exactly
    like the file, and are recorded in ``sc.overrides`` (and so in the run's meta.json).
    A bad field raises ``ScenarioError`` naming its dotted path and value."""
    texts = _override_list(overrides)
    if duration_s is not None:
        texts.append(f"scenario.duration_s={float(duration_s)!r}")
    if dt_s is not None:
        texts.append(f"scenario.dt_s={float(dt_s)!r}")
    if isinstance(scenario, Scenario):
        sc = scenario_from_dict(apply_overrides(scenario.raw, texts))
        return dataclasses.replace(sc, overrides=tuple(scenario.overrides) + tuple(texts))
    if isinstance(scenario, Mapping):
        sc = scenario_from_dict(apply_overrides(dict(scenario), texts))
        return dataclasses.replace(sc, overrides=tuple(texts))
    return load_scenario(scenario, texts)


# ----------------------------------------------------------------------------- results


class RunArrays(Mapping):
    """The run's logged quantities by name, each a numpy array with one row per stored
    round (k, t, q, qd, q0, qd0, qdd0, adjacency, u, v, v_dot, s, theta_hat, alpha, beta,
    and the fault keys of a run with impairments; the store's layout, zflock/store/).
    Each is read from the run's store on first use and kept; ``reader`` is the store's
    ``RunReader`` (blocks of rows, the final record), opened on first use too."""

    def __init__(self, run_dir: Path):
        self._run_dir = run_dir
        self._reader = None
        self._data: dict = {}

    @property
    def reader(self):
        if self._reader is None:
            from zflock.store import open_run

            self._reader = open_run(self._run_dir)  # a StoreError (a RunError) names the path and the cause
        return self._reader

    def __getitem__(self, name: str):
        if name not in self._data:
            if name not in self.reader.quantities():
                raise KeyError(name)
            self._data[name] = self.reader.array(name)
        return self._data[name]

    def __iter__(self):
        return iter(self.reader.quantities())

    def __len__(self) -> int:
        return len(self.reader.quantities())

    def __repr__(self) -> str:
        return f"<arrays of {self._run_dir}: {', '.join(self)}>"


def _remove_tree(path: str) -> None:
    shutil.rmtree(path, ignore_errors=True)


class RunResult:
    """A run: its directory, ``summary`` (summary.json), ``meta`` (meta.json), the
    resolved ``scenario`` and its ``arrays``.  ``ok`` is whether it ran to its end;
    ``error`` says why not.  A result of ``run(out=None)`` owns its temporary directory:
    ``close()`` (or leaving a ``with`` block, or the result being collected) removes it."""

    def __init__(self, run_dir: Path, summary: dict, meta: dict, scenario: Scenario, *,
                 temporary: bool = False, signal: int | None = None, monitor=None):
        self.run_dir = Path(run_dir)
        self.summary = summary
        self.meta = meta
        self.scenario = scenario
        self.temporary = temporary
        self.signal = signal  # the signal that interrupted the run (None: it was not)
        self.monitor = monitor  # only with run(keep_monitor=True): the caller closes it (close())
        self.arrays = RunArrays(self.run_dir)
        self._cleanup = weakref.finalize(self, _remove_tree, str(self.run_dir)) if temporary else None

    @property
    def final(self) -> dict | None:
        """The final record (k = rounds planned: the state at the end of the horizon) as
        arrays by name, or None if the run did not reach its end."""
        return self.arrays.reader.final

    @property
    def reader(self):
        """The run store's ``zflock.store.RunReader`` (``iter_blocks`` for runs too
        long to hold in memory)."""
        return self.arrays.reader

    @property
    def error(self) -> str | None:
        return self.summary.get("error")

    @property
    def ok(self) -> bool:
        """It ran to its end: status "ok", or "ok_with_faults" (followers were lost and the
        run went on, ``runtime.on_follower_loss``; summary ``faults.outages``)."""
        return self.summary.get("status") in ("ok", "ok_with_faults")

    @property
    def mode(self) -> str:
        return self.summary.get("mode", self.meta.get("mode"))

    def close(self) -> None:
        """Close a kept monitor, and remove the directory of a temporary run."""
        if self.monitor is not None:
            self.monitor.close()
            self.monitor = None
        if self._cleanup is not None:
            self._cleanup()

    def __enter__(self) -> "RunResult":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        fve = self.summary.get("final_velocity_error")
        tail = f", final_velocity_error={fve:.3e}" if isinstance(fve, float) else ""
        return (f"RunResult({self.summary.get('scenario')!r}, mode={self.mode!r}, "
                f"status={self.summary.get('status')!r}, rounds={self.summary.get('rounds')}{tail}, "
                f"run_dir={str(self.run_dir)!r})")


class RunInterrupted(KeyboardInterrupt):
    """The run was stopped by SIGINT (Ctrl-C) or SIGTERM.  Its summary was written first:
    ``result`` holds the rounds that ran; ``signal`` is the signal's number."""

    def __init__(self, result: RunResult, signal: int):
        self.result = result
        self.signal = int(signal)
        super().__init__(f"{result.error} (logs up to round {result.summary.get('rounds')} are in {result.run_dir})")


def open_run(run_dir: str | os.PathLike) -> RunResult:
    """A finished run directory (one ``zflock run`` or ``zflock.run`` wrote) as the same
    ``RunResult`` the run returned."""
    import json

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise UsageError.about("run_dir", "no such run directory", value=str(run_dir))
    missing = [name for name in ("meta.json", "scenario.toml", "summary.json") if not (run_dir / name).is_file()]
    if missing:
        raise UsageError.about("run_dir", f"not a finished run directory (no {' and no '.join(missing)})",
                               value=str(run_dir))
    try:
        meta = json.loads((run_dir / "meta.json").read_text())
        summary = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError) as exc:
        raise UsageError.about("run_dir", f"cannot read the run: {exc}", value=str(run_dir)) from None
    sc = load_scenario(run_dir / "scenario.toml")
    sc = dataclasses.replace(sc, overrides=tuple(meta.get("overrides", ())))
    return RunResult(run_dir, summary, meta, sc)


# ----------------------------------------------------------------------------- running


@dataclass
class RunOutcome:
    """How a run went, whatever its mode: the error (None: it finished), the signal that
    interrupted it, and its timing — ``wall_s`` the whole run, ``startup_s`` until the
    rounds began, ``loop_s`` the rounds loop alone (None if it never started)."""

    error: str | None
    wall_s: float
    startup_s: float | None = None
    loop_s: float | None = None
    signal: int | None = None
    faults: dict | None = None  # lost followers: outages (and late answers, restarts) — zflock/core/outages.py


class LiveMonitor:
    """The Rerun monitor fed with telemetry batches, each record annotated with the
    Lyapunov function V (metrics.LyapunovTracker) so that V is watched live too."""

    LYAPUNOV_HZ = 25.0  # beyond 16 followers V is evaluated this often per simulated second (it is O(n²))

    def __init__(self, monitor, sc):
        from zflock.analysis.metrics import LyapunovTracker

        self._monitor = monitor
        every = 1 if sc.n_followers <= 16 else max(1, int(round(1.0 / (self.LYAPUNOV_HZ * sc.dt_s))))
        self._tracker = LyapunovTracker(sc, every=every)
        self.address = getattr(monitor, "address", None)

    def log_records(self, records: list[dict]) -> None:
        self._monitor.log_records(self._tracker.annotate(records))

    def event(self, text: str, level: str = "info") -> None:
        self._monitor.event(text, level)

    def health(self, sample: dict) -> None:
        """A health sample (orchestrator/run/health.py), for a wrapped monitor that shows them."""
        fn = getattr(self._monitor, "health", None)
        if fn is not None:
            fn(sample)

    def serve_until_interrupted(self) -> None:
        self._monitor.flush()
        self._monitor.serve_until_interrupted()

    def close(self) -> None:
        self._monitor.close()


def rerun_mode(values: str | Sequence[str]) -> tuple[str, str | None]:
    """``"save"``, ``["connect", URL]`` (``--rerun``'s words) → (mode, URL or None); a
    ``UsageError`` about ``rerun`` otherwise."""
    given = values
    values = values.split() if isinstance(values, str) else list(values)

    def bad(reason: str) -> UsageError:
        return UsageError.about("rerun", reason, value=given)

    if not values:
        raise bad("expected save, spawn, serve, off or connect URL")
    mode = values[0]
    if mode not in ("save", "spawn", "serve", "connect", "off"):
        raise bad("expected save, spawn, serve, off or connect URL")
    if mode == "connect":
        if len(values) != 2:
            raise bad("needs the viewer's URL too, e.g. rerun+http://127.0.0.1:9876/proxy")
        return mode, values[1]
    if len(values) != 1:
        raise bad(f"{mode} takes no further argument")
    return mode, None


def make_monitor(values: str | Sequence[str], run_dir: Path, meta: dict, sc, focus: int | None = None):
    """The live monitor ``--rerun`` asks for (None for ``off``); ``focus``: the follower
    whose sensing sphere and gains it draws (``--focus``, default 1)."""
    mode, url = rerun_mode(values)
    if mode == "off":
        return None
    from orchestrator.monitor import Monitor, MonitorError

    try:
        mon = Monitor(mode, run_dir, meta, url=url, focus=focus)
    except MonitorError as exc:
        if exc.param is not None:  # it names what it is about already (rerun = 'spawn': no display ...)
            raise
        raise MonitorError.about("rerun", str(exc), value=mode) from None
    if getattr(mon, "address", None):
        print(f"rerun viewer: {mon.address}")
    return LiveMonitor(mon, sc)


MONITOR_BATCH_AGE_S = 0.2
"""A paced in-process run hands the monitor the rounds it holds once they are this old (as
the plant sends its telemetry), so the live view follows a slow pace."""


def run_inproc_to_dir(sc, run_dir: Path, meta: dict, monitor=None, progress: bool = False,
                      outages=None, pace: float | None = None, start_paused: bool = False,
                      control=None) -> RunOutcome:
    """Run in-process into ``run_dir``; ``outages``: an ``OutageSchedule`` to replay;
    ``pace``, ``start_paused``: as ``run``'s; ``control``: the keys
    (orchestrator/run/console.py ``RunControl``), bound to the run's pacer."""
    from orchestrator.run.console import SharedPacer
    from orchestrator.run.health import HEALTH_S, HealthLog, ProcessSampler, call_health, make_sample
    from orchestrator.run.inproc import run_inproc
    from zflock.core.outages import ANSWERED_KEY, OutageTracker, records_answered
    from zflock.core.pacing import RoundTimes
    from orchestrator.run.progress import RunProgress
    from plant.dynamics import NonFiniteInput
    from zflock.store import RunLogWriter, StoreError

    t0 = time.perf_counter()
    writer = RunLogWriter(run_dir, meta)  # a StoreError: the run cannot start (run() says so, and cleans up)
    batch: list[dict] = []
    batch_rounds = sc.runtime.telemetry_batch_rounds
    error = interrupted = None
    display = RunProgress(sc.rounds, sc.dt_s, progress, hint=control.hint if control is not None else None)
    display.set_pace(pace)
    done = 0
    tracker = OutageTracker(sc.n_followers) if (outages or records_answered(sc.runtime.on_follower_loss)) else None
    # pace, pause, health (orchestrator/run/health.py): the loop's own timing, the keys acting on its pacer
    perf = time.perf_counter  # the loop's one clock (the pacer's too)
    pacing = SharedPacer(sc.dt_s, pace, paused=start_paused, clock=perf) if (
        pace is not None or start_paused or control is not None) else None
    if control is not None:
        control.bind(pacing)
    health = HealthLog(run_dir / "logs" / "health.jsonl")
    procs = ProcessSampler()
    times = RoundTimes()
    mask, starts, ends = times.mask, times.starts, times.ends
    me = {"zflock": os.getpid()}
    st = {"paused_at": None, "monitor_health": True, "batch_t": 0.0, "stepping": None}
    due = perf() + HEALTH_S  # the next health sample
    t_start = 0.0  # when the round under way started

    def send_batch() -> None:
        if monitor is not None and batch:
            monitor.log_records(batch)
            batch.clear()

    def sink(rec: dict) -> None:
        if tracker is not None and not rec["final"]:
            tracker.feed(rec["k"], rec[ANSWERED_KEY])
        writer.write(rec)
        if monitor is not None:
            if not batch:
                st["batch_t"] = perf()
            batch.append(rec)
            if len(batch) >= batch_rounds or rec["final"]:
                send_batch()

    def emit_health(last_started: int, last_ended: int) -> None:
        nonlocal due
        now = perf()
        due = now + HEALTH_S
        rate, p50, p99 = times.read(last_ended, now)
        if pacing is not None and rate:
            pacing.rate = rate * sc.dt_s
        k = max(last_started, 0)
        sample = make_sample(k=k, t=k * sc.dt_s, wall_s=now - t_loop, rounds_per_s=rate, round_ms_p50=p50,
                             round_ms_p99=p99, paused=pacing.paused if pacing is not None else False,
                             pace=pacing.pace if pacing is not None else None, telemetry_waiting=None,
                             monitor_waiting=None, rejected={}, processes=procs.sample(me))
        health.write(sample)
        if monitor is not None and st["monitor_health"]:
            st["monitor_health"] = call_health(monitor, sample)

    def on_round(k: int) -> None:
        nonlocal done, t_start
        done = k
        t = perf()
        j = (k - 1) & mask
        starts[j] = t_start  # the round's busy span: its start to its record taken
        ends[j] = t_start = t
        display.update_rounds(k, t_loop)
        if t >= due:
            emit_health(k - 1, k - 1)

    def before_round(k: int) -> None:
        """Round k (k = rounds: the final record) waits for its time, or for a resume."""
        nonlocal t_start
        if pacing.free:
            pacing.k_next = k
            return
        while True:
            if st["paused_at"] != k and pacing.halted():
                st["paused_at"] = k
                send_batch()  # the live view shows the paused state
                writer.flush()
                display.paused(k)
            if pacing.wait(k, until=due):
                break
            if perf() >= due:
                emit_health(k - 1, k - 1)
            if batch and perf() - st["batch_t"] >= MONITOR_BATCH_AGE_S:
                send_batch()
        if st["paused_at"] is not None and not pacing.halted():
            stepping = pacing.pacer.stepping
            if stepping:  # a step: its first round starts now
                if st["stepping"] != st["paused_at"]:
                    st["stepping"] = st["paused_at"]
                    display.paused(st["paused_at"], stepping + 1)
            else:
                st["paused_at"] = None
                display.paused(None)
        display.set_pace(pacing.pace)
        t_start = perf()

    display.start("in-process run")
    display.show_hint()
    t_loop = t_start = perf()
    display.update_rounds(0, t_loop)  # the rounds' bar from the start (paused at round 0, maybe)
    try:
        run_inproc(sc, sink, on_round=on_round, **({"outages": outages} if outages else {}),
                   **({"before_round": before_round} if pacing is not None else {}))
    except KeyboardInterrupt:
        error, interrupted = f"interrupted by SIGINT after {done} rounds", _signal.SIGINT
    except StoreError as exc:  # a full disk, an unwritable directory: the rounds flushed stay readable
        error = str(exc)
    except NonFiniteInput as exc:  # a follower's law diverged: the run fails, as the distributed one does
        error = str(exc)
    finally:
        t_end = time.perf_counter()
        if control is not None:
            control.unbind()
        try:
            emit_health(done - 1, done - 1)  # the last sample: how the run ended
        except Exception:  # noqa: BLE001 - health is for watching, never the run's outcome
            pass
        health.close()
        display.update_rounds(done, t_loop, final=True)
        display.stop()
        try:
            writer.close()
        except StoreError as exc:
            error = error or str(exc)
        if monitor is not None and batch:
            monitor.log_records(batch)
    return RunOutcome(error, wall_s=time.perf_counter() - t0, startup_s=t_loop - t0, loop_s=t_end - t_loop,
                      signal=interrupted, faults={"outages": tracker.outages} if tracker is not None else None)


def run_distributed_to_dir(sc, run_dir: Path, run_id: str, meta: dict, monitor=None, progress: bool = False,
                           **options) -> RunOutcome:
    """Run as separate processes into ``run_dir``; ``options``: the keyword options of
    ``orchestrator.run.distributed.run_distributed`` (``opts``, ``plant_listen``, ``external``,
    ``forkserver``, ...)."""
    from orchestrator.run.distributed import run_distributed

    t0 = time.perf_counter()
    # a run that cannot start raises its DistributedError (a RunError) or KeyExprError (a UsageError) as it is
    res = run_distributed(sc, run_dir, run_id, meta, monitor=monitor, progress=progress, **options)
    # the plant times its own rounds loop; after a failure it has not, and the orchestrator's
    # time from the plant's "ready" to the end stands in (None if the rounds never began)
    loop_s = res.loop_s if res.loop_s is not None else (res.wall_s if res.rounds > 0 else None)
    faults = None
    if res.outages or res.late_answers is not None or res.restarts:
        faults = {"outages": res.outages, "late_answers": res.late_answers, "restarts": res.restarts}
    return RunOutcome(res.error, wall_s=time.perf_counter() - t0, startup_s=res.startup_s, loop_s=loop_s,
                      signal=res.signal, faults=faults)


def _discard_run_dir(run_dir: Path, created: bool) -> None:
    """Remove what this invocation wrote into ``run_dir`` (all of it: it was new or empty)."""
    try:
        if created:
            shutil.rmtree(run_dir)
        else:
            for entry in run_dir.iterdir():
                shutil.rmtree(entry) if entry.is_dir() and not entry.is_symlink() else entry.unlink()
    except OSError:
        pass


def run(sc: Scenario, mode: Mode = "inproc", out: str | os.PathLike | None = None, *,
        overwrite: bool = False, run_id: str | None = None, figures: bool | None = None,
        rerun: str | Sequence[str] = "off", progress: bool = False, keep_monitor: bool = False,
        log_every: int = 1, on_start: Callable[[Path], None] | None = None, outages=None,
        pace: float | None = None, start_paused: bool = False, control=None,
        disk_check: bool = True, focus: int | None = None, **distributed: Any) -> RunResult:
    """Run ``sc`` and return its ``RunResult``.

    ``mode``: ``"inproc"`` (every role's step function in this process) or
    ``"distributed"`` (plant, leader and one process per follower over Zenoh); the two
    give the same numbers bit for bit.  ``out``: the run directory (new or empty;
    ``overwrite`` replaces an earlier run in it whole), or None for a temporary one that
    the result owns.  ``run_id`` names the run (its key prefix; default: scenario name,
    time, random suffix).  ``figures``: write the PNG figures (default: only with ``out``).
    ``rerun``: the monitor, as ``--rerun`` (``"off"`` by default, ``"save"``,
    ``"spawn"``, ``"serve"``, ``["connect", URL]``); ``keep_monitor`` leaves it open in
    ``result.monitor`` (``result.close()`` closes it).  ``progress``: the progress line.
    ``log_every`` = m > 1 stores every m-th round only (``--log-every``; the summary's
    metrics then come from those rounds).
    ``on_start(run_dir)`` is called once the directory is ready, before round 0.
    ``pace``: run at ``pace`` × real time (1 = real time; None, the default: as fast as it
    goes), in either mode, with the same numbers bit for bit (``--pace``; recorded in
    meta.json).  ``control``: an ``orchestrator.run.console.RunControl`` whose keys pause, step
    and pace the run as it goes (``zflock run`` on a terminal); ``start_paused`` starts the
    run paused at round 0 and needs one that reads keys (``control.active``).
    ``focus``: the follower whose sensing sphere and α_ij lines the live view draws
    (``--focus``; default 1).
    ``disk_check``: refuse a run whose planned store and recording would not fit in the
    free space (``orchestrator.run.runner.check_disk``; False: start anyway, and stop when the
    disk is full with every round stored so far).
    ``outages`` (in-process only): replay a distributed run's lost followers — a finished
    run's directory or summary.json, or its ``faults.outages`` list (``zflock run --inproc
    --outages RUN``; zflock/core/outages.py); the run then gives that run's numbers bit for
    bit (its scenario must be that run's, ``runs/RUN/scenario.toml``).
    ``distributed``: options of the distributed run (``opts`` a
    ``zflock.net.transport.ZenohOptions``, ``plant_listen``, ``external``, ``forkserver``;
    ``orchestrator.run.distributed.DistributedRun``).

    A run that fails mid-way returns its result (``ok`` False, ``error`` why), with every
    round it logged; Ctrl-C or SIGTERM raises ``RunInterrupted`` (a ``KeyboardInterrupt``)
    once the summary is written.  A run that cannot start raises a ``UsageError`` (a bad
    argument, named as the parameter: ``log_every = 0: ...``; a run directory that holds a
    run) or a ``RunError`` (a busy port, no display for the viewer), both ``ZflockError``,
    and leaves no run directory behind."""
    from orchestrator.run.runner import (
        check_disk, finalize, make_meta, new_run_id, prepare_run_dir,
    )

    if mode not in MODES:
        raise UsageError.about("mode", "expected 'inproc' or 'distributed'", value=mode)
    if mode == "inproc" and distributed:
        names = sorted(distributed)
        raise UsageError(f"{', '.join(names)}: options of the distributed run (mode='distributed')", param=names[0])
    schedule = None
    if outages is not None:
        from zflock.core.outages import OutageError, load_schedule

        if mode != "inproc":
            raise UsageError.about("outages", "an outage schedule is replayed by the in-process run (mode='inproc')")
        try:
            schedule = load_schedule(outages, sc.n_followers, sc.rounds)
        except OutageError as exc:
            raise OutageError.about("outages", str(exc)) from None
    if not isinstance(sc, Scenario):
        raise UsageError(f"sc: zflock.run needs a Scenario (zflock.load(...)), got {type(sc).__name__}", param="sc")
    rerun_kind, _ = rerun_mode(rerun)  # validate before starting anything
    if focus is not None and (isinstance(focus, bool) or not isinstance(focus, int)
                              or not 1 <= focus <= sc.n_followers):
        raise UsageError.about("focus", f"the run has followers 1..{sc.n_followers}", value=focus)
    if isinstance(log_every, bool) or not isinstance(log_every, int) or log_every < 1:
        raise UsageError.about("log_every", "need a whole number >= 1", value=log_every)
    from zflock.core.pacing import check_pace

    pace = check_pace(pace)  # a PacingError (a UsageError) about pace
    if start_paused and (control is None or not getattr(control, "active", False)):
        raise UsageError.about("start_paused", "nothing could resume the run — keys are read only when stdin and "
                               "stdout are a terminal (and the run is in its foreground)")
    if run_id is not None:  # a run id names a directory and a key prefix, in either mode
        from zflock.net.keys import KeyExprError, check_run_id

        try:
            check_run_id(run_id)
        except KeyExprError as exc:
            raise KeyExprError.about("run_id", str(exc)) from None
    run_id = run_id or new_run_id(sc)
    note = check_disk(Path(out) if out is not None else Path(tempfile.gettempdir()), sc, rerun_kind,
                      log_every, param="out" if out is not None else None) if disk_check else None
    if note:
        print(f"zflock: note: {note}", file=sys.stderr)
    temporary = out is None
    if temporary:
        run_dir = Path(tempfile.mkdtemp(prefix=f"zflock-{run_id}-"))
        created = True
    else:
        run_dir = Path(out)
        created = not run_dir.exists()
    if figures is None:
        figures = not temporary
    try:
        run_dir = prepare_run_dir(run_dir, sc, overwrite=overwrite)
    except BaseException:
        if temporary:
            _remove_tree(str(run_dir))
        raise
    if on_start is not None:
        on_start(run_dir)
    meta = make_meta(sc, mode, run_id, sc.overrides, log_every=log_every, pace=pace, start_paused=start_paused)
    t0 = time.perf_counter()
    monitor = None
    outcome = None
    not_started = False
    try:
        monitor = make_monitor(rerun, run_dir, meta, sc, focus)
        t_monitor = time.perf_counter()
        if mode == "inproc":
            outcome = run_inproc_to_dir(sc, run_dir, meta, monitor, progress=progress, outages=schedule, pace=pace,
                                        start_paused=start_paused, control=control)
        else:
            outcome = run_distributed_to_dir(sc, run_dir, run_id, meta, monitor, progress=progress, pace=pace,
                                             start_paused=start_paused, control=control, **distributed)
    except (UsageError, RunError):
        not_started = True  # an error before round 0 (no viewer, a busy port, an unwritable store): nothing was run
        raise
    finally:
        if outcome is None:  # nothing to summarise: close what was opened and leave
            if monitor is not None:
                monitor.close()
            if not_started or temporary:
                _discard_run_dir(run_dir, created)  # so that the same out works once the error is fixed
    wall_s = time.perf_counter() - t0
    error = outcome.error
    try:
        if monitor is not None:
            monitor.event("run finished" if error is None else f"run failed: {error}",
                          "info" if error is None else "error")
        # start-up includes the monitor's (a viewer spawned, a server bound)
        startup_s = None if outcome.startup_s is None else outcome.startup_s + (t_monitor - t0)
        # Ctrl-C means "stop now": the summary is written, the figures (seconds for a long run) are not
        summary = finalize(run_dir, sc, mode, wall_s, error, make_figures=figures and outcome.signal is None,
                           timing={"startup_s": startup_s, "loop_s": outcome.loop_s}, run_faults=outcome.faults)
    except BaseException:
        if monitor is not None:
            monitor.close()
        if temporary:
            _remove_tree(str(run_dir))
        raise
    keep = keep_monitor and monitor is not None and rerun_kind != "off"
    if monitor is not None and not keep:
        monitor.close()
    result = RunResult(run_dir, summary, meta, sc, temporary=temporary, signal=outcome.signal,
                       monitor=monitor if keep else None)
    if outcome.signal is not None:
        raise RunInterrupted(result, outcome.signal)
    return result
