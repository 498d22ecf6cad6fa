"""The Monitor: one run's telemetry (per-round log records), health samples and events
into a Rerun recording laid out by orchestrator/monitor/layout.py.  The Monitor keeps the
recording's lifecycle (its sinks and viewer, the worker, the queue) and hands each batch
to the views that draw it: world.py (the flock and its graph), series.py (flocking and the
agents' estimates), faults.py, status.py (health, the status line, events), all writing
through stream.py.

This package is the only part of the project that imports ``rerun`` (and only when a
``Monitor`` is opened in a mode other than ``off``).  It reads nothing from inside the
plant: its input is the per-round log record (docs/design.md, "Log record") as it
arrives in telemetry batches, or as a finished run's store replays it
(orchestrator/monitor/replay.py), and the health samples the run's supervisor makes once a second.

Entities ("round" is a sequence timeline, "sim_time" a duration timeline in seconds; every
temporal row carries both; ``Plan.page_path`` / ``band_path`` name the series folders):

    /world/leader, /world/followers     Points3D (labels, colours static)
    /world/velocities                   Arrows3D, q̇ · arrow_time_s
    /world/trails                       LineStrips3D, one segment per agent every trail_every
                                        rounds, shown for the last trail_s (blueprint window)
    /world/sensing/focus, .../all       Ellipsoids3D radius R: the focus follower's (shown),
                                        every agent's (hidden, a toggle)
    /world/edges/leader, follower, added   Ḡ(t)'s edges: with the leader, between followers
                                        (both at t = 0), absent at t = 0
    /world/edges/new, lost              edges added / lost this round (shown flash_s)
    /world/edges/dropped                edges whose measurement was lost this round
    /series/<quantity>/...              per-follower series: lines, or band and pages
    /series/distances/*, graph/*, lyapunov, gains/alpha, alpha_focus
    /gains/alpha                        Tensor: α now (heat map), every heat_every rounds
    /health/*                           from health samples (once a second of wall time)
    /faults/lost, lost_by_follower, state/F<i>   (impaired runs)
    /status                             TextDocument: round k of K, rate, ETA, pace, faults
    /events                             TextLog

Rows: the time series every round; the 3-D scene every round with a viewer attached,
every ``world_every``-th round in ``save`` mode (``SAVE_WORLD_HZ`` per simulated second),
on every change of the graph and on the final record; rows depend on k alone, not on how
records were batched.
"""
from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from orchestrator.monitor import layout as lay
from orchestrator.monitor.derive import MonitorError, MonitorMeta, derive, follower_colors, record_problem, stack
from orchestrator.monitor.faults import FaultsView
from orchestrator.monitor.series import CONSTANT_EVERY, AgentsView, FlockingView  # noqa: F401  (re-exported)
from orchestrator.monitor.status import HealthView, StatusView
from orchestrator.monitor.stream import Stream, index, rr
from orchestrator.monitor.viewers import normalise_url, port_open, spawn_native, start_web_server, stop_viewer
from orchestrator.monitor.world import LEADER_COLOR, GraphView, SceneView
from orchestrator.run.procgroup import lower_this_thread

log = logging.getLogger(__name__)

MODES = ("save", "spawn", "serve", "connect", "off")
"""``--rerun MODE``: save a .rrd only; also stream to a spawned native viewer, to a web
viewer served on loopback, or to an already running viewer (``connect URL``); or nothing."""

APP_ID = "zflock"  # the application ids begin with it (layout.Plan.app_id)
TIMELINE_ROUND = lay.TIMELINE_ROUND
TIMELINE_TIME = lay.TIMELINE_TIME
LIVE_FLUSH_S = 0.2  # the worker sends what is queued this often with a viewer attached
SAVE_FLUSH_S = 1.0  # ... and this often when only the .rrd is written (larger chunks, smaller file)
SAVE_WORLD_HZ = 25.0  # save mode: 3-D scene rows per simulated second (see world_every)
_LEVELS = {"debug": "DEBUG", "info": "INFO", "warn": "WARN", "warning": "WARN",
           "error": "ERROR", "critical": "CRITICAL", "trace": "TRACE"}

MAX_PENDING_ROUNDS = 4000
MAX_PENDING_BYTES = 32 << 20
"""Records queued for the worker at most (``MAX_PENDING_ROUNDS``, fewer for large flocks:
about ``MAX_PENDING_BYTES`` of records): beyond, ``log_records`` sends them itself (the
caller waits), so a monitor slower than the run holds its caller back instead of growing."""


class Inbox:
    """What the callers handed over and the worker has not sent yet: records, events and
    health samples, under one lock; the last round handed over (events default to it)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.closed = False
        self.max_records = MAX_PENDING_ROUNDS
        self.records: list[dict] = []
        self.events: list[tuple[int | None, float | None, str, str]] = []
        self.health: list[dict] = []
        self.last_k: int | None = None  # the last round handed over
        self.last_t = None

    def put_records(self, records: list[dict]) -> bool | None:
        """Queue ``records``; whether more are waiting than ``max_records`` (None: closed)."""
        with self.lock:
            if self.closed:
                return None
            self.records.extend(records)
            for r in records:
                k = r.get("k")
                if isinstance(k, int) and (self.last_k is None or k > self.last_k):
                    self.last_k, self.last_t = k, r.get("t")
            return len(self.records) > self.max_records

    def put_event(self, text: str, level: str, k: int | None, t: float | None) -> None:
        with self.lock:
            if k is None and self.last_k is not None:  # the last round handed over before it
                k, t = self.last_k, (self.last_t if t is None else t)
            self.events.append((k, t, text, level))

    def put_health(self, sample: dict) -> None:
        with self.lock:
            self.health.append(sample)

    def take(self) -> tuple[list[dict], list, list[dict]]:
        """Everything queued: (records, events, health samples)."""
        with self.lock:
            out = self.records, self.events, self.health
            self.records, self.events, self.health = [], [], []
            return out

    def close(self, is_open: bool) -> bool:
        """Take no more; whether it was open (and ``is_open``) until now."""
        with self.lock:
            was = is_open and not self.closed
            self.closed = True
            return was


class Monitor:
    """Feeds one run's telemetry into Rerun.

    ``Monitor(mode, run_dir, meta, url=None)``; ``mode`` is one of ``MODES``:

    - ``save``: write ``run_dir / rrd_name`` (default ``monitor.rrd``); no viewer needed.
    - ``spawn``: also stream to a native viewer started on port 9876 (or ``url``'s port);
      an already running viewer on that port is reused.
    - ``serve``: also stream to a ``rerun --serve-web`` started here, bound to 127.0.0.1;
      ``address`` is the web viewer's http URL.  ``close`` stops it.
    - ``connect``: also stream to the viewer at ``url`` (checked to be listening).
    - ``off``: every method is a no-op.

    Every mode but ``off`` writes the .rrd, so a live run can be looked at again.

    Cost off the caller's path: ``log_records``, ``health`` and ``event`` only queue; a
    worker thread sends what is queued every ``flush_interval_s`` (``LIVE_FLUSH_S`` with
    a viewer, ``SAVE_FLUSH_S`` in save mode).  ``flush_interval_s = 0`` sends synchronously
    inside each call instead (replay, tests).  Thread-safe.  A record the worker cannot log
    is dropped with a logged error and kept in ``errors``; the run goes on (synchronously,
    ``log_records`` raises MonitorError).  Batches should come in round order.

    Its 23 attributes: the recording's lifecycle (mode, sinks, viewer, worker, queue: 12),
    the run it shows (meta, plan, scene rows, the derivation's cache: 4) and the seven
    views it hands each batch to; the views keep their own state.
    """

    def __init__(self, mode: str, run_dir: Path, meta: dict, url: str | None = None, *,
                 rrd_name: str = "monitor.rrd", recording_id: str | None = None,
                 flush_interval_s: float | None = None, world_every: int | None = None,
                 focus: int | None = None) -> None:
        if mode not in MODES:
            raise MonitorError(f"unknown --rerun mode {mode!r}; one of {', '.join(MODES)}")
        self.mode = mode
        self.run_dir = Path(run_dir)
        self.address: str | None = None
        self.rrd_path: Path | None = None
        self._out: Stream | None = None  # the recording, once open
        self._server = None
        self._inbox = Inbox()
        self._send_lock = threading.RLock()  # serialises everything sent to rerun
        if flush_interval_s is None:
            flush_interval_s = SAVE_FLUSH_S if mode == "save" else LIVE_FLUSH_S
        self._flush_interval = float(flush_interval_s)
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self.errors: list[Exception] = []
        if mode == "off":
            return
        self.meta = MonitorMeta.from_dict(meta)
        self.plan = lay.plan(self.meta, focus)
        m, n = self.meta, self.meta.n_followers
        if world_every is None:
            dt = m.dt_s
            world_every = max(1, int(round(1.0 / (SAVE_WORLD_HZ * dt)))) if mode == "save" and dt else 1
        self.world_every = int(world_every)
        record_bytes = 8 * (n * (n + 1) + 24 * n + 16)  # α and the (n, p) blocks dominate
        self._inbox.max_records = max(100, min(MAX_PENDING_ROUNDS, MAX_PENDING_BYTES // record_bytes))
        self._lam_cache: dict = {}  # λmin(H) by graph (derive.lambda_min_h)
        live = self._open_live(mode, url)  # fails fast, before rerun is imported
        try:
            r = rr()
            self.run_dir.mkdir(parents=True, exist_ok=True)
            self.rrd_path = self.run_dir / rrd_name
            rec = r.RecordingStream(self.plan.app_id, recording_id=recording_id or m.run_id)
            sinks = [r.FileSink(str(self.rrd_path))]
            if live is not None:
                sinks.append(r.GrpcSink(live))
            rec.set_sinks(*sinks)
            # active, not only default: a viewer that showed another run of the app keeps that
            # run's layout for this one otherwise (a layout for another flock size)
            rec.send_blueprint(self.blueprint(), make_active=True, make_default=True)
            rec.send_recording_name(f"{m.scenario} {m.run_id}")
            self._open_views(rec)
        except BaseException:
            self._stop_server()
            raise
        if self._flush_interval > 0:
            self._worker = threading.Thread(target=self._run_worker, name="zflock-monitor", daemon=True)
            self._worker.start()

    # ----------------------------------------------------------------- modes

    def _open_live(self, mode: str, url: str | None) -> str | None:
        if mode == "save":
            return None
        if mode == "connect":
            url = normalise_url(url)
            from urllib.parse import urlsplit

            parts = urlsplit(url)
            if parts.port is not None and not port_open(parts.hostname or "127.0.0.1", parts.port, 2.0):
                raise MonitorError(f"no Rerun viewer is listening at {url}")
            self.address = url
            return url
        if mode == "spawn":
            self.address = spawn_native(url)
            return self.address
        if mode == "serve":
            self._server, grpc, self.address = start_web_server(self.run_dir / "rerun-serve.log")
            log.info("Rerun web viewer at %s", self.address)
            return grpc
        raise AssertionError(mode)

    def _stop_server(self) -> None:
        srv, self._server = self._server, None
        stop_viewer(srv)

    def serve_until_interrupted(self) -> None:
        """``serve`` mode: block until Ctrl-C or the server exits (for a CLI that keeps the
        web viewer up after the run).  Returns at once in other modes."""
        srv = self._server
        if srv is None:
            return
        try:
            srv.wait()
        except KeyboardInterrupt:
            pass

    def blueprint(self):
        return lay.blueprint(self.plan)

    # ----------------------------------------------------------------- the views

    def _open_views(self, rec) -> None:
        """The views, and their static rows (styles, colours, labels)."""
        m = self.meta
        colors = follower_colors(m.n_followers)
        agent_colors = np.vstack([np.asarray(LEADER_COLOR, dtype=np.uint8)[None], colors])
        out = self._out = Stream(rec, self.plan, colors)
        self._scene = SceneView(out, m, agent_colors)
        self._graph = GraphView(out, m)
        self._flocking = FlockingView(out, m)
        self._agents = AgentsView(out, m, agent_colors)
        self._faults = FaultsView(out, m)
        self._health_view = HealthView(out, m)
        self._status = StatusView(out, m, self._health_view, self._graph, self._faults)
        for view in (self._scene, self._graph, self._flocking, self._agents, self._health_view, self._faults):
            view.static()

    # ----------------------------------------------------------------- public API

    def log_records(self, records: Iterable[dict]) -> None:
        """Queue a batch of per-round log records (sent by the worker, or now if
        ``flush_interval_s`` is 0)."""
        if self._out is None:
            return
        backlog = self._inbox.put_records(list(records))
        if backlog is None:
            return
        if self._worker is None or backlog:
            self.flush()

    def event(self, text: str, level: str = "info", *, k: int | None = None, t: float | None = None) -> None:
        """A text event on /events at round ``k`` / time ``t`` (default: the last round
        logged when it is sent).  ``level``: debug, info, warn, error, critical.  Events
        queued together whose text differs only in the sender ("[agent-3] left ...")
        are shown as one line with the senders counted."""
        if self._out is None or self._inbox.closed:
            return
        self._inbox.put_event(str(text), _LEVELS.get(str(level).lower(), "INFO"), k, t)
        if self._worker is None:
            self.flush()

    def health(self, sample: dict) -> None:
        """A health sample (orchestrator/run/distributed.py, the in-process run: once a second of
        wall time) for the health views and the status line."""
        if self._out is None or self._inbox.closed or not isinstance(sample, dict):
            return
        self._inbox.put_health(dict(sample))
        if self._worker is None:
            self.flush()

    def status_text(self) -> str:
        """The one-line status: rounds done of K, time, rate and round time, ETA, pace, the
        loss policy, faults so far, the kernels (markdown)."""
        return self._status.text()

    def flush(self) -> None:
        """Send everything queued now."""
        if self._out is None:
            return
        with self._send_lock:
            pending, events, health = self._inbox.take()
            n = self.meta.n_followers
            whys = [record_problem(r, n) for r in pending]
            if self._worker is None:  # called by the caller: a bad record is its error
                why = next(filter(None, whys), None)
                if why:
                    raise MonitorError(why)
            else:  # drop what cannot be logged, keep the rest
                for why in filter(None, whys):
                    self.errors.append(MonitorError(why))
                    log.error("monitor dropped a record: %s", why)
                pending = [r for r, why in zip(pending, whys) if why is None]
            if pending:
                self._log_batch(pending)
            for sample in health:
                self._health_view.log(sample)
            if events:
                self._status.log_events(events)
            if pending or health:
                self._status.log()

    def _run_worker(self) -> None:
        lower_this_thread()  # the view waits for the CPU the rounds leave (procgroup.BACKGROUND_NICE)
        while not self._stop.wait(self._flush_interval):
            try:
                self.flush()
            except Exception as err:  # keep the run going; the records are in the store
                self.errors.append(err)
                log.error("monitor dropped a batch: %s", err, exc_info=len(self.errors) == 1)

    def close(self) -> None:
        """Send what is queued, finalise the .rrd (footer), stop a server this monitor
        started.  Idempotent."""
        if not self._inbox.close(self._out is not None):
            return
        self._stop.set()
        if self._worker is not None:
            self._worker.join()
        try:
            self.flush()
        finally:
            try:
                self._out.rec.flush(timeout_sec=10.0)
            except RuntimeError as err:  # a live sink whose viewer went away
                log.warning("rerun: %s", err)
            try:
                self._out.rec.disconnect()  # writes the .rrd footer
            finally:
                self._stop_server()

    def __enter__(self) -> Monitor:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ----------------------------------------------------------------- a batch of records

    def _log_batch(self, records: list[dict]) -> None:
        """One batch of round records: stacked, derived once, then each view's rows."""
        b = stack(records, self.meta.n_followers)
        d = derive(b, self.meta.sensing_radius_m, self._lam_cache)
        first = self._status.last_k is None  # the first batch logged
        ev: list[tuple[int, float, str, str]] = []
        prev = self._graph.previous(d.E)
        # the 3-D scene's rows: every round, or every world_every-th (and every change of the
        # graph, and the final record) when only the .rrd is written
        w = (b.k % self.world_every == 0) | b.final | (d.E != prev).any(axis=1)
        if first:
            w[0] = True
        idx_w = index(b.k[w], b.t[w])
        self._scene.log(b, d, w, idx_w)
        self._graph.log(b, d, prev, w, idx_w, ev)
        self._scene.log_trails(b, d)
        self._flocking.log(b, d)
        if b.a_rows.size:
            self._agents.log(b, ev, first)
        self._faults.log(b, ev)
        for r in np.flatnonzero(b.final):
            if not self._status.ended:
                self._status.ended = True
                self._faults.end(int(b.k[r]), float(b.t[r]))
                ev.append((int(b.k[r]), float(b.t[r]), f"run ended at round {b.k[r]}, t = {b.t[r]:g} s", "INFO"))
        if ev:
            self._out.events(*zip(*ev))
        self._status.note_rounds(b)
