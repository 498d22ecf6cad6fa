"""Parameter sweeps on Dask: the product of a grid of scenario fields (and K seeds where
the scenario has random parts), each point one ``zflock.run``, into one table.

    zflock sweep paper-case-2 --grid law.alpha=0.02,0.04,0.06 --seeds 1 --workers 2 --out sweeps/a
    zflock.sweep("paper-case-2", {"law.alpha": [0.02, 0.04, 0.06]}, out="sweeps/a", workers=2)

OUT/ holds sweep.json (what the sweep is), results.parquet (one row per point: the grid
fields, the point's summary flattened, its digest, overrides and run directory), one
figure of a summary field against the first grid field, and with --keep-runs each point's
run directory.  A point is the run ``zflock run`` with the same --set texts would make,
bit for bit; points are named by their resolved scenario's digest, so the same command
after an interruption runs only what is missing.  Points run on a loopback
``distributed.LocalCluster`` with Dask's temporary TLS credentials, or on the cluster at
``scheduler``; or, with ``mode="distributed"`` and ``cluster``, each point is a run placed
on that cluster's workers (as ``zflock run --cluster``) whose orchestrator is a subprocess
here (docs/cluster.md, "Sweeps placed on a cluster").  Seeds, resuming, the table's
columns and clusters: docs/api.md, "zflock.sweep".
"""
from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import sys
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from zflock.api import Mode, MODES, override_text
from zflock.core.scenario import ScenarioError, apply_overrides, parse_override, read_raw
from zflock.errors import CliError, RunError, UsageError  # noqa: F401 - CliError: the name this module had

TABLE_NAME = "results.parquet"
SWEEP_NAME = "sweep.json"
RUNS_DIR = "runs"
SEED_FIELD = "network.seed"
DEFAULT_PLOT = "final_velocity_error"
_JSON_COLUMNS_KEY = b"zflock.json_columns"


# ----------------------------------------------------------------------------- the grid


@dataclass(frozen=True)
class Axis:
    """One ``--grid FIELD=V1,V2,...``: a scenario field's dotted path and its values."""

    field: str
    values: tuple


def _split_values(text: str) -> list[str]:
    """``0.1,[1.0, 2.0],"a,b"`` → ``["0.1", "[1.0, 2.0]", '"a,b"']``: commas inside
    brackets or quotes do not split."""
    out, depth, quote, cur = [], 0, None, []
    for ch in text:
        if quote:
            if ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append("".join(cur).strip())
            cur = []
            continue
        cur.append(ch)
    out.append("".join(cur).strip())
    return out


def parse_grid(text: str) -> Axis:
    """``law.alpha=0.02,0.04`` → ``Axis("law.alpha", (0.02, 0.04))``; each value is read as
    ``--set`` reads one (a TOML value, else a bare string)."""
    if "=" not in text:
        raise UsageError.about("grid", "must look like FIELD=V1,V2,..., e.g. law.alpha=0.02,0.04", value=text)
    name, values_text = text.split("=", 1)
    name = name.strip()
    parts = _split_values(values_text)
    if not name or any(not p for p in parts):
        raise UsageError.about("grid", "must look like FIELD=V1,V2,..., e.g. law.alpha=0.02,0.04 (no empty value)",
                               value=text)
    values = []
    for part in parts:
        try:
            _, value = parse_override(f"{name}={part}")
        except ScenarioError as exc:
            raise UsageError.about("grid", str(exc), value=text) from None
        if value in values:
            raise UsageError(f"grid {name}: the value {part} is given twice", param="grid")
        values.append(value)
    return Axis(name, tuple(values))


def _axes(grid: Mapping[str, Sequence] | Iterable[str] | Iterable[Axis]) -> list[Axis]:
    if isinstance(grid, Mapping):
        axes = []
        for name, values in grid.items():
            values = list(values) if not isinstance(values, (str, bytes)) else [values]
            if not values:
                raise UsageError(f"grid {name}: no values", param="grid")
            axes.append(Axis(str(name), tuple(v.tolist() if hasattr(v, "tolist") else v for v in values)))
    else:
        axes = [g if isinstance(g, Axis) else parse_grid(str(g)) for g in grid]
    if not axes:
        raise UsageError.about("grid", "a sweep needs at least one grid field, e.g. law.alpha=0.02,0.04")
    seen = set()
    for ax in axes:
        if ax.field in seen:
            raise UsageError(f"grid {ax.field}: given twice (a field is swept by one grid entry)", param="grid")
        seen.add(ax.field)
    return axes


def _field_of(text: str) -> str:
    return text.split("=", 1)[0].strip()


# ----------------------------------------------------------------------------- points


@dataclass
class Point:
    """One run of the sweep: its grid values (and seed), its override texts in the
    command line's order, and its resolved scenario's digest."""

    values: dict  # grid field -> value, and network.seed -> seed for a replicate
    overrides: list[str]
    digest: str
    random: bool
    n_followers: int = 0

    def label(self) -> str:
        return " ".join(f"{k}={json.dumps(v)}" for k, v in self.values.items())

    def row_head(self, seed_column: bool) -> dict:
        head = dict(self.values)
        if seed_column:
            head.setdefault(SEED_FIELD, None)
        return head


def _load_point(raw: dict, texts: list[str]):
    from zflock.api import load

    return load(raw, overrides=texts)


def make_points(raw: dict, axes: list[Axis], base_set: list[str], tail: list[str],
                seeds: int) -> tuple[list[Point], list[str]]:
    """Every point of the grid × seeds, each validated; returns (points, notes)."""
    points: list[Point] = []
    notes: list[str] = []
    n_fixed = 0
    for combo in itertools.product(*[ax.values for ax in axes]):
        values = {ax.field: v for ax, v in zip(axes, combo)}
        grid_texts = [override_text(f, v) for f, v in values.items()]
        label = " ".join(f"{f}={json.dumps(v)}" for f, v in values.items())
        texts = base_set + grid_texts + tail
        seeded = False
        try:
            sc = _load_point(raw, texts)
        except ScenarioError as exc:
            if not (exc.field == SEED_FIELD and exc.value is None):
                raise UsageError(f"grid point {label}: {exc}", param="grid") from exc  # .__cause__: the field
            # a [network] field that may draw and no seed yet: the sweep's seeds are the point's
            seeded = True
            texts = base_set + grid_texts + [override_text(SEED_FIELD, 0)] + tail
            try:
                sc = _load_point(raw, texts)
            except ScenarioError as exc:
                raise UsageError(f"grid point {label}: {exc}", param="grid") from exc  # .__cause__: the field
        if not sc.network.random:  # e.g. drop_probability = 0: every seed is the same run
            n_fixed += 1
            points.append(Point({**values, SEED_FIELD: 0} if seeded else values, texts, sc.digest, False,
                                sc.n_followers))
            continue
        s0 = 0 if seeded else sc.network.seed
        for seed in range(s0, s0 + seeds):
            texts_r = base_set + grid_texts + [override_text(SEED_FIELD, seed)] + tail
            try:
                sc = _load_point(raw, texts_r)
            except ScenarioError as exc:
                raise UsageError(f"grid point {label} {SEED_FIELD}={seed}: {exc}", param="grid") from exc
            points.append(Point({**values, SEED_FIELD: seed}, texts_r, sc.digest, True, sc.n_followers))
    if seeds > 1 and n_fixed:
        total = n_fixed + (len(points) - n_fixed) // seeds
        if n_fixed == total:
            raise UsageError.about("seeds", "no point of this sweep has random parts (a [network] loss, delay jitter "
                                   "or noise, whose draws network.seed keys), so every seed would be the same run; "
                                   "use seeds=1, or sweep a scenario with random parts", value=seeds)
        notes.append(f"{n_fixed} of {total} grid points have no random parts and run once each, not {seeds} times")
    digests = [p.digest for p in points]
    if len(set(digests)) != len(digests):
        raise UsageError.about("grid", "two points resolve to the same scenario (a value that equals another once "
                               "validated, e.g. 1 and 1.0)")
    return points, notes


# ----------------------------------------------------------------------------- the table


def flatten_summary(summary: Mapping, prefix: str = "") -> dict:
    """``{"faults": {"totals": {"dropped": 3}}}`` → ``{"faults.totals.dropped": 3}``."""
    out = {}
    for key, value in summary.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten_summary(value, name + "."))
        else:
            out[name] = value
    return out


class SweepTable:
    """results.parquet as a list of rows (plain Python values), rewritten whole after each
    new row (to a temporary file renamed over it: a killed sweep leaves the last table)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.rows: list[dict] = []
        if self.path.exists():
            self.rows = read_table(self.path)

    def by_digest(self) -> dict[str, dict]:
        return {r["digest"]: r for r in self.rows if r.get("digest")}

    def add(self, row: dict) -> None:
        self.rows = [r for r in self.rows if r.get("digest") != row.get("digest")] + [row]
        self.write()

    def write(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        columns: dict[str, None] = {}
        for r in self.rows:
            for k in r:
                columns.setdefault(k, None)
        data, as_json = {}, []
        for col in columns:
            values = [r.get(col) for r in self.rows]
            try:
                data[col] = pa.array(values)
            except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError, ValueError, OverflowError):
                data[col] = pa.array([None if v is None else json.dumps(v) for v in values], type=pa.string())
                as_json.append(col)
        table = pa.table(data).replace_schema_metadata({_JSON_COLUMNS_KEY: json.dumps(as_json).encode()})
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        pq.write_table(table, tmp)
        os.replace(tmp, self.path)


def read_table(path: str | os.PathLike) -> list[dict]:
    """The rows of a sweep's results.parquet as plain Python values (JSON columns decoded)."""
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except Exception as exc:  # noqa: BLE001 - pyarrow's errors are several types
        raise UsageError(f"{path}: not a readable sweep table: {exc}") from None
    meta = table.schema.metadata or {}
    as_json = set(json.loads(meta.get(_JSON_COLUMNS_KEY, b"[]")))
    rows = table.to_pylist()
    for r in rows:
        for col in as_json:
            if r.get(col) is not None:
                r[col] = json.loads(r[col])
    return rows


# ----------------------------------------------------------------------------- one point (on a worker)


def run_point(task: dict) -> dict:
    """Run one point (on a Dask worker): load its scenario from the raw table and override
    texts, ``zflock.run`` it, and return its row.  An exception becomes a row with status
    "error" (the table says which point and why; the others go on)."""
    from zflock import api

    head = dict(task["head"])
    tail = {"digest": task["digest"], "overrides": list(task["overrides"]), "run_dir": task["out"]}
    try:
        sc = api.load(task["raw"], overrides=task["overrides"])
        if sc.digest != task["digest"]:
            raise RunError(f"this worker resolves the point to scenario {sc.digest}, the client to {task['digest']} "
                           "(another zflock version on the worker?)")
        with api.run(sc, task["mode"], task["out"], overwrite=True, figures=task["figures"],
                     **task.get("options", {})) as res:
            summary = res.summary
    except api.RunInterrupted as exc:
        summary = exc.result.summary
    except Exception as exc:  # noqa: BLE001 - a point's failure is data, not the sweep's end
        return {**head, "status": "error", "error": f"{type(exc).__name__}: {' '.join(str(exc).split())}", **tail}
    return {**head, **flatten_summary(summary), **tail}


# ----------------------------------------------------------------------------- the sweep


@dataclass
class SweepResult:
    """A sweep: its directory, the table's path, the rows of this sweep's points (in grid
    order), how many ran now / were already in the table / failed, and the figure."""

    out: Path
    table_path: Path
    rows: list[dict]
    ran: int
    skipped: int
    failed: int
    figure: Path | None
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.failed == 0


def _base_identity(raw: dict, base_set: list[str], tail: list[str]) -> str:
    """The digest of the base table (the scenario file with --set, --duration, --dt applied)."""
    table = apply_overrides(raw, base_set + tail)  # a ScenarioError names the field
    return hashlib.sha256(json.dumps(table, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:16]


def _check_out(out: Path, identity: dict) -> None:
    """``out`` is new, empty, or holds a sweep of the same base (it is then resumed)."""
    spec = out / SWEEP_NAME

    def refused(reason: str) -> UsageError:
        return UsageError.about("out", reason, value=str(out))

    if spec.exists():
        try:
            old = json.loads(spec.read_text())
        except (OSError, ValueError) as exc:
            raise refused(f"{SWEEP_NAME} cannot be read: {exc}") from None
        if old.get("base_digest") != identity["base_digest"]:
            raise refused(f"holds a sweep of another base scenario ({old.get('scenario')} with "
                          f"{' '.join(old.get('base_overrides', [])) or 'no overrides'}); choose another directory")
    elif out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise refused(f"{'is not a directory' if not out.is_dir() else 'not empty and holds no sweep'}; "
                      "choose a new or empty directory")


def _make_client(workers: int, scheduler: str | None):
    import logging

    from distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout="20s"), None
        except (OSError, TimeoutError) as exc:
            raise RunError.about("scheduler", f"cannot connect: {exc}", value=scheduler) from None
    # security=True: Dask's temporary credentials — the scheduler listens on tls:// and takes
    # only clients and workers that hold this cluster's certificate, so another user of the
    # host cannot connect to the loopback port and have code run as ours (a tcp:// scheduler
    # runs whatever a client sends)
    try:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address="127.0.0.1:0",
                               host="127.0.0.1", security=True, silence_logs=logging.ERROR)
    except Exception as exc:  # noqa: BLE001 - Dask's workers did not start: say why if we can
        script = getattr(sys.modules.get("__main__"), "__file__", None)
        hint = (f"; if {script} calls zflock.sweep at its top level, put the call under "
                f"{GUARD!r}: Dask starts each worker process by importing the script again") if script else ""
        raise RunError(f"could not start {workers} local Dask worker process(es) ({type(exc).__name__}: {exc}){hint}",
                       param="workers") from None
    return Client(cluster), cluster


GUARD = 'if __name__ == "__main__":'


def _refuse_while_a_worker_starts() -> None:
    """A script that calls ``sweep`` at its top level, run again by a Dask worker process
    as it starts (multiprocessing's spawn imports the parent's main module): refused in one
    line naming the cure, instead of multiprocessing's bootstrapping error from every worker."""
    import multiprocessing

    if getattr(multiprocessing.current_process(), "_inheriting", False):
        raise UsageError(f"zflock.sweep was called while a worker process was starting (it imports the script that "
                         f"started it): put the call under {GUARD!r}")


def sweep(scenario: str | os.PathLike, grid: Mapping[str, Sequence] | Iterable[str], *, out: str | os.PathLike,
          seeds: int = 1, workers: int | None = None, duration_s: float | None = None, dt_s: float | None = None,
          overrides: Mapping[str, Any] | Iterable[str] = (), scheduler: str | None = None, mode: Mode = "inproc",
          keep_runs: bool = False, plot: str = DEFAULT_PLOT, progress: bool = False,
          cluster: str | None = None, place: Iterable[str] = (), security: bool = True,
          echo=None) -> SweepResult:
    """Run the grid's points (× ``seeds``) on Dask into ``out`` and return the sweep.

    ``grid``: ``{"law.alpha": [0.02, 0.04]}`` or ``--grid`` texts; ``overrides``,
    ``duration_s``, ``dt_s``: as ``zflock.load`` (the base every point shares);
    ``workers``: the LocalCluster's worker processes (default: the CPU count), unless
    ``scheduler`` names an existing cluster; ``keep_runs``: keep each point's run directory
    (with its figures) under ``out/runs/``; ``plot``: the summary field drawn against the
    first grid field; ``progress``: Dask's progress bar on a terminal, else a line per
    point; ``echo(text)``: where those lines go (default: stdout).

    ``cluster`` (with ``mode="distributed"``, not with ``scheduler``): each point is a run
    placed on that Dask cluster's workers (its plant, leader and followers, as ``zflock run
    --cluster``; ``place`` as ``--place``), the point's orchestrator a subprocess of this
    one, ``workers`` points at a time; ``security=False``: the points' Zenoh without TLS
    (``--security off``; needed for a tcp:// scheduler)."""
    from zflock.api import _override_list

    _refuse_while_a_worker_starts()
    echo = echo or (lambda text: print(text, flush=True))
    if mode not in MODES:
        raise UsageError.about("mode", "expected 'inproc' or 'distributed'", value=mode)
    cluster, place, options = _placed_options(cluster, place, security, mode, scheduler)
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise UsageError.about("seeds", "need a whole number >= 1", value=seeds)
    workers = (os.cpu_count() or 1) if workers is None else workers
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise UsageError.about("workers", "need a whole number >= 1", value=workers)
    axes = _axes(grid)
    raw = read_raw(scenario)
    base_set = _override_list(overrides)
    tail = ([f"scenario.duration_s={float(duration_s)!r}"] if duration_s is not None else []) + \
           ([f"scenario.dt_s={float(dt_s)!r}"] if dt_s is not None else [])
    fixed = {_field_of(t): t for t in base_set + tail}
    for ax in axes:
        if ax.field in fixed:
            raise UsageError(f"grid {ax.field}: also fixed by {fixed[ax.field]!r} (a field is either swept or set)",
                             param="grid")
        if ax.field == SEED_FIELD and seeds > 1:
            raise UsageError(f"grid {SEED_FIELD} with seeds={seeds}: choose one way of varying the seed", param="grid")
    points, notes = make_points(raw, axes, base_set, tail, seeds)
    if cluster is not None:
        _probe_cluster(cluster, place, points, security)
    out = Path(out)
    identity = {"scenario": str(scenario), "name": raw.get("scenario", {}).get("name"),
                "base_digest": _base_identity(raw, base_set, tail), "base_overrides": base_set + tail}
    _check_out(out, identity)
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / SWEEP_NAME).write_text(json.dumps({
            **identity, "grid": {ax.field: list(ax.values) for ax in axes}, "seeds": seeds, "mode": mode,
            "points": len(points), "keep_runs": keep_runs,
            **({"cluster": cluster, "place": place} if cluster is not None else {})}, indent=2))
    except OSError as exc:
        raise UsageError.about("out", f"cannot write the sweep: {exc.strerror or exc}", value=str(out)) from None
    for note in notes:
        echo(f"note: {note}")
    table = SweepTable(out / TABLE_NAME)
    done = {d for d, r in table.by_digest().items() if r.get("status") == "ok"}
    todo = [p for p in points if p.digest not in done]
    seed_column = any(p.random for p in points)
    skipped = len(points) - len(todo)
    if skipped:
        echo(f"{skipped} of {len(points)} points are already in {out / TABLE_NAME}: "
             + ("nothing to run" if not todo else f"running the other {len(todo)}"))
    failed = 0
    if todo:
        failed = _run_points(todo, raw, out, mode, keep_runs, seed_column, table, workers, scheduler, progress, echo,
                             plot, options=options, cluster=cluster)
    rows_by_digest = table.by_digest()
    rows = [rows_by_digest[p.digest] for p in points if p.digest in rows_by_digest]
    figure = None
    try:
        figure = plot_sweep(rows, axes, plot, out, raw, base_set, tail)
        if figure is None and rows:
            notes.append(f"no figure: no point of the table has a number in its {plot!r} column")
            echo(f"note: {notes[-1]}")
    except Exception as exc:  # noqa: BLE001 - a figure must never cost the sweep its table
        notes.append(f"figure not drawn: {type(exc).__name__}: {exc}")
        echo(f"note: {notes[-1]}")
    return SweepResult(out, out / TABLE_NAME, rows, ran=len(todo), skipped=skipped, failed=failed, figure=figure,
                       notes=notes)


def _run_points(todo: list[Point], raw: dict, out: Path, mode: str, keep_runs: bool, seed_column: bool,
                table: SweepTable, workers: int, scheduler: str | None, progress: bool, echo,
                plot: str = DEFAULT_PLOT, options: dict | None = None, cluster: str | None = None) -> int:
    """Submit the points to Dask (or, placed on ``cluster``, run their orchestrators here),
    write each row as it comes; returns how many failed."""
    tasks = [{"raw": raw, "overrides": p.overrides, "digest": p.digest, "mode": mode, "head": p.row_head(seed_column),
              "out": str((out / RUNS_DIR / p.digest).resolve()) if keep_runs else None, "figures": keep_runs,
              "options": dict(options or {})}
             for p in todo]
    labels = {p.digest: p.label() for p in todo}
    if cluster is not None:
        return _run_points_here(tasks, labels, table, workers, cluster, echo, plot)
    from distributed import as_completed

    where = scheduler or f"a local cluster of {workers} worker process{'es' if workers > 1 else ''}"
    echo(f"running {len(todo)} point{'s' if len(todo) > 1 else ''} ({mode}) on {where}")
    client, cluster = _make_client(workers, scheduler)
    import importlib.util

    if importlib.util.find_spec("bokeh") is not None and getattr(client, "dashboard_link", None):
        echo(f"Dask dashboard: {client.dashboard_link}")  # only with bokeh installed
    lock = threading.Lock()
    stopping = threading.Event()
    counts = {"done": 0, "failed": 0}
    errors: list[BaseException] = []
    bar = progress and sys.stdout.isatty()
    t0 = time.monotonic()
    futures = []

    def collect() -> None:
        try:
            for fut in as_completed(futures):
                if stopping.is_set() or fut.cancelled():
                    break  # interrupted: a cancelled point is not a failed one, and is not written
                try:
                    row = fut.result()
                except Exception as exc:  # noqa: BLE001 - a worker that died: the point's row says so
                    task = tasks[futures.index(fut)]
                    row = {**task["head"], "status": "error", "error": f"{type(exc).__name__}: {exc}",
                           "digest": task["digest"], "overrides": task["overrides"], "run_dir": task["out"]}
                with lock:
                    if stopping.is_set():
                        break
                    table.add(row)
                    counts["done"] += 1
                    ok = row.get("status") == "ok"
                    counts["failed"] += not ok
                    if not bar or not ok:
                        what = (f"{plot} {row[plot]:.4g}" if ok and _is_number(row.get(plot))
                                else f"{row.get('status')}: {row.get('error')}")
                        echo(f"point {counts['done']}/{len(tasks)} ({labels[row['digest']]}): {what}  "
                             f"[{time.monotonic() - t0:.0f} s]")
        except BaseException as exc:  # noqa: BLE001 - handed to the main thread
            errors.append(exc)

    try:
        futures.extend(client.map(run_point, tasks, key=[f"zflock-point-{t['digest']}" for t in tasks], pure=False))
        collector = threading.Thread(target=collect, name="zflock-sweep-collect", daemon=True)
        collector.start()
        if bar:
            from distributed import progress as dask_progress

            dask_progress(futures, multi=False)
            print()
        while collector.is_alive():
            collector.join(0.2)
        if errors:
            raise errors[0]
    except KeyboardInterrupt:
        stopping.set()
        for fut in futures:
            fut.cancel()
        with lock:
            echo(f"interrupted: {counts['done']} of {len(tasks)} points were written to {table.path}; "
                 "the same command resumes the sweep")
        raise
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return counts["failed"]


# ----------------------------------------------------------------------------- points placed on a cluster


def _placed_options(cluster, place, security, mode, scheduler) -> tuple[str | None, list[str], dict]:
    """Check ``cluster``, ``place`` and ``security`` against the mode and ``scheduler``:
    (the scheduler's address, the --place texts, the options of each point's run)."""
    place = [place] if isinstance(place, str) else list(place or ())
    if not isinstance(security, bool):
        raise UsageError.about("security", "need True (on) or False (off)", value=security)
    options: dict = {} if security else {"security": False}
    if cluster is None:
        if place:
            raise UsageError.about("place", "places a point's processes on a cluster's workers: give the cluster "
                                   "too (--cluster ADDRESS)", value=place[0])
        if not security and mode != "distributed":
            raise UsageError("security off (--security off): the Zenoh of distributed points; an in-process "
                             "point has none (--mode distributed)", param="security")
        return None, place, options
    if scheduler is not None:
        raise UsageError.about("cluster", "places each point's processes on that cluster's workers, the points' "
                               f"orchestrators running here; not together with the scheduler {scheduler} (whose "
                               "workers run whole points): choose one", value=cluster)
    if mode != "distributed":
        raise UsageError.about("cluster", "places each point's processes on the cluster's workers, so every point "
                               f"is a distributed run: use the distributed mode (--mode distributed), not {mode}",
                               value=cluster)
    from orchestrator.run.distributed.cluster import check_address

    cluster = check_address(cluster, security)  # keys over tcp:// refused here, before anything runs
    return cluster, place, {**options, "cluster": cluster, "place": place}


def _probe_cluster(cluster: str, place: list[str], points: list[Point], security: bool) -> None:
    """Connect once before any point runs: an unreachable scheduler, a zflock version the
    workers do not run, or ``place`` that names no process or worker is one error, not
    every point's row."""
    from orchestrator.run.distributed.cluster import Cluster, parse_place, plan_placement
    from zflock.net.keys import run_processes

    for n in sorted({p.n_followers for p in points}):
        parse_place(place, n)
    client = Cluster(cluster, security=security)
    try:
        for n in sorted({p.n_followers for p in points}):
            plan_placement(run_processes(n), client.workers, place, n)
    finally:
        client.close()


def _dask_config() -> dict | None:
    """Dask's configuration in this process (its TLS files, set by ``dask.config.set`` or
    read from files and variables), for a point's orchestrator subprocess."""
    try:
        import dask

        return dict(dask.config.config)
    except ImportError:  # pragma: no cover - a dependency of zflock
        return None


def _point_main() -> None:
    """A point's orchestrator, in a subprocess of the sweep: reads its task (a length and a
    pickle) from stdin, runs it (``run_point``), writes its row (a pickle) to the task's
    ``row_path``.  stdin closed (the sweep gone) is SIGTERM: the run stops and cleans up."""
    import pickle
    import signal

    stdin = sys.stdin.buffer
    head = stdin.read(8)
    n = int.from_bytes(head, "big") if len(head) == 8 else 0
    data = b""
    while len(data) < n:
        chunk = stdin.read(n - len(data))
        if not chunk:
            sys.exit(1)  # the sweep went before it sent the task
        data += chunk
    msg = pickle.loads(data)
    if msg.get("dask_config") is not None:
        import dask

        dask.config.update(dask.config.config, msg["dask_config"], priority="new")

    def watch() -> None:
        while stdin.read(65536):
            pass
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, name="zflock-point-stdin", daemon=True).start()
    row = run_point(msg["task"])
    tmp = msg["row_path"] + ".tmp"
    with open(tmp, "wb") as f:
        pickle.dump(row, f)
    os.replace(tmp, msg["row_path"])


def _point_subprocess(task: dict, cfg: dict | None, procs: dict, lock: threading.Lock,
                      stopping: threading.Event) -> dict | None:
    """Run one point's orchestrator as a subprocess (``_point_main``) and return its row
    (None: the sweep was interrupted before it started)."""
    import pickle
    import subprocess
    import tempfile

    fd, row_path = tempfile.mkstemp(prefix="zflock-point-", suffix=".row")
    os.close(fd)
    os.unlink(row_path)
    payload = pickle.dumps({"task": task, "dask_config": cfg, "row_path": row_path})
    root = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([root] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    key = task["digest"]
    err = b""
    try:
        with lock:
            if stopping.is_set():
                return None
            p = subprocess.Popen([sys.executable, "-c", "from zflock.sweeps import _point_main; _point_main()"],
                                 stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                 start_new_session=True, env=env)  # Ctrl-C reaches it from the sweep, as SIGTERM
            procs[key] = p
        try:
            p.stdin.write(len(payload).to_bytes(8, "big") + payload)
            p.stdin.flush()
        except (BrokenPipeError, OSError):
            pass
        err = p.stderr.read()
        p.wait()
        try:
            p.stdin.close()
        except OSError:
            pass
        try:
            with open(row_path, "rb") as f:
                return pickle.load(f)
        except (OSError, EOFError, pickle.UnpicklingError):
            lines = [ln for ln in err.decode(errors="replace").splitlines() if ln.strip()]
            why = lines[-1].strip() if lines else "no output"
            return {**task["head"], "status": "error",
                    "error": f"the point's orchestrator ended with status {p.returncode} and no row: {why}",
                    "digest": task["digest"], "overrides": task["overrides"], "run_dir": task["out"]}
    finally:
        with lock:
            procs.pop(key, None)
        for path in (row_path, row_path + ".tmp"):
            try:
                os.unlink(path)
            except OSError:
                pass


def _run_points_here(tasks: list[dict], labels: dict, table: SweepTable, workers: int, cluster: str, echo,
                     plot: str) -> int:
    """Each point a run placed on ``cluster``, its orchestrator a subprocess of this one
    (its own run id, Dask client and Zenoh session), ``workers`` at a time; returns how
    many failed.  Ctrl-C stops the running points (SIGTERM: each cleans up its placed
    processes) and writes none of them."""
    import concurrent.futures as cf
    import signal

    n = min(workers, len(tasks))
    echo(f"running {len(tasks)} point{'s' if len(tasks) > 1 else ''} (distributed) placed on the cluster at "
         f"{cluster}, {n} at a time from this host")
    cfg = _dask_config()
    lock = threading.Lock()
    stopping = threading.Event()
    procs: dict = {}
    counts = {"done": 0, "failed": 0}
    t0 = time.monotonic()
    pool = cf.ThreadPoolExecutor(max_workers=n, thread_name_prefix="zflock-sweep-point")
    futures = [pool.submit(_point_subprocess, t, cfg, procs, lock, stopping) for t in tasks]
    try:
        for fut in cf.as_completed(futures):
            row = fut.result()
            if row is None or stopping.is_set():
                continue
            table.add(row)
            counts["done"] += 1
            ok = row.get("status") == "ok"
            counts["failed"] += not ok
            what = (f"{plot} {row[plot]:.4g}" if ok and _is_number(row.get(plot))
                    else f"{row.get('status')}: {row.get('error')}")
            echo(f"point {counts['done']}/{len(tasks)} ({labels[row['digest']]}): {what}  "
                 f"[{time.monotonic() - t0:.0f} s]")
    except KeyboardInterrupt:
        with lock:
            stopping.set()
            for p in procs.values():
                try:
                    p.send_signal(signal.SIGTERM)
                except (ProcessLookupError, OSError):
                    pass
        for fut in futures:
            fut.cancel()
        pool.shutdown(wait=True)  # each running point ends its run and its placed processes
        echo(f"interrupted: {counts['done']} of {len(tasks)} points were written to {table.path}; "
             "the same command resumes the sweep")
        raise
    finally:
        pool.shutdown(wait=True)
    return counts["failed"]


# ----------------------------------------------------------------------------- the figure


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _theorem2_bound(raw: dict, base_set: list[str], tail: list[str], values: dict) -> float | None:
    """Theorem 2's gain bound of the line's scenario (law B only)."""
    from zflock.analysis.metrics import graph_check

    texts = base_set + [override_text(k, v) for k, v in values.items() if k != SEED_FIELD] + tail
    try:
        sc = _load_point(raw, texts + ([override_text(SEED_FIELD, 0)] if SEED_FIELD in values else []))
    except ScenarioError:
        return None
    return graph_check(sc).get("theorem2_alpha_bound") if sc.law.kind == "B" else None


SUMMARY_LABELS = {
    "final_velocity_error": "max_i ‖q̇_i − q̇_0‖ at the end [m/s]",
    "min_distance": "closest pair over the run [m]",
    "lambda_min_H0": "λmin(H(0)) [–]",
    "lambda_min_H_min": "min over the run of λmin(H) [–]",
    "lyapunov_initial": "V(0) [–]",
    "lyapunov_final": "V at the end [–]",
    "lyapunov_max_increase": "largest increase of V [–]",
    "alpha_max_final": "max α_ij at the end [m/s²]",
    "rounds_per_s": "rounds per second [1/s]",
    "wall_s": "wall time [s]",
    "loop_s": "rounds loop [s]",
    "startup_s": "start-up [s]",
    "edge_events_total": "edges added and lost [count]",
    "min_distance_round": "round of the closest approach [round]",
}
"""Axis labels (with units) of the summary fields a sweep plots; any other field is shown by its name."""


def summary_label(field_name: str) -> str:
    return SUMMARY_LABELS.get(field_name, field_name)


def plot_sweep(rows: list[dict], axes: list[Axis], y_field: str, out: Path, raw: dict, base_set: list[str],
               tail: list[str]) -> Path | None:
    """``y_field`` against the first grid field, one line per combination of the others
    (the mean over seeds, their range shaded); a vertical line at Theorem 2's α bound when
    the x axis is law B's α.  Returns the PNG's path (None: nothing to draw)."""
    rows = [r for r in rows if r.get("status") == "ok" and _is_number(r.get(y_field))]
    if not rows:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    x_field = axes[0].field
    others = [ax.field for ax in axes[1:]]
    x_values = list(axes[0].values)
    numeric_x = all(_is_number(v) for v in x_values)
    x_pos = {json.dumps(v): (v if numeric_x else i) for i, v in enumerate(x_values)}
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(json.dumps([r.get(f) for f in others]), []).append(r)
    bounds = set()
    for key, members in groups.items():
        by_x: dict[str, list[float]] = {}
        for r in members:
            by_x.setdefault(json.dumps(r.get(x_field)), []).append(float(r[y_field]))
        xs = sorted(by_x, key=lambda k: x_pos[k])
        X = np.array([x_pos[k] for k in xs], dtype=float)
        Y = [np.array(by_x[k]) for k in xs]
        mean = np.array([y.mean() for y in Y])
        label = ", ".join(f"{f} = {json.dumps(v)}" for f, v in zip(others, json.loads(key))) or None
        (line,) = ax.plot(X, mean, marker="o", ms=4, label=label)
        if any(len(y) > 1 for y in Y):
            ax.fill_between(X, [y.min() for y in Y], [y.max() for y in Y], color=line.get_color(), alpha=0.2, lw=0)
        if x_field == "law.alpha":
            bounds.add(_theorem2_bound(raw, base_set, tail, dict(zip(others, json.loads(key)))))
    ys = np.array([float(r[y_field]) for r in rows])
    if np.all(ys > 0) and ys.max() / ys.min() > 20:
        ax.set_yscale("log")
    bounds.discard(None)
    if len(bounds) == 1:
        b = bounds.pop()
        ax.axvline(b, color="0.3", ls="--", lw=1, label=f"Theorem 2 bound α = {b:.4f}")
    if not numeric_x:
        ax.set_xticks(list(range(len(x_values))), [json.dumps(v) for v in x_values])
    seeds = max(len([r for r in rows if all(r.get(f) == g.get(f) for f in [x_field, *others])]) for g in rows)
    name = raw.get("scenario", {}).get("name", "")
    ax.set_xlabel(x_field)
    ax.set_ylabel(summary_label(y_field))
    ax.set_title(f"{name}: {y_field} against {x_field}"
                 + (f" (mean of {seeds} seeds, range shaded)" if seeds > 1 else ""), fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / f"{y_field}.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
