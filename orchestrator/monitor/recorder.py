"""The Monitor: one run's telemetry (per-round log records), health samples and events
into a Rerun recording laid out by orchestrator/monitor/layout.py.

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
import time
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from orchestrator.monitor import layout as lay
from orchestrator.monitor.derive import (
    MonitorError, MonitorMeta, agent_label, alpha_heat, alpha_summary, band, derive, edge_label, edge_mask,
    edge_pairs, follower_colors, lambda_min_h, record_problem, run_starts, stack, theta_errors,
)
from orchestrator.monitor.viewers import normalise_url, port_open, spawn_native, start_web_server, stop_viewer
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
CONSTANT_EVERY = 64  # rounds between the points of a constant series (reference lines)
EVENTS_PER_BATCH = 8  # edge changes or saturations named per batch; the rest counted
FAULT_SUMMARY_S = 10.0  # lost measurements: one summary event per this many simulated seconds

LEADER_COLOR = (255, 196, 0)
EDGE_STYLE = {  # colour, width [UI points]
    "leader": ((255, 196, 0, 200), 1.2),
    "follower": ((130, 170, 230, 150), 0.9),
    "added": ((60, 230, 110, 230), 1.6),
    "new": ((60, 255, 120, 255), 3.0),
    "lost": ((255, 50, 50, 255), 3.0),
    "dropped": ((255, 80, 40, 230), 1.8),
}
BAND_STYLE = (((190, 190, 190), 1.0), ((255, 255, 255), 2.5), ((150, 150, 150), 1.0))
_LEVELS = {"debug": "DEBUG", "info": "INFO", "warn": "WARN", "warning": "WARN",
           "error": "ERROR", "critical": "CRITICAL", "trace": "TRACE"}

MAX_PENDING_ROUNDS = 4000
MAX_PENDING_BYTES = 32 << 20
"""Records queued for the worker at most (``MAX_PENDING_ROUNDS``, fewer for large flocks:
about ``MAX_PENDING_BYTES`` of records): beyond, ``log_records`` sends them itself (the
caller waits), so a monitor slower than the run holds its caller back instead of growing."""


def _rr():
    import rerun as rr

    return rr


def _sender_order(name: str) -> tuple:
    """plant, leader, orchestrator, then agent-1, agent-2, ... in number order."""
    if name.startswith("agent-") and name[6:].isdigit():
        return (1, int(name[6:]), "")
    return (0, 0, name)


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
        self._rec = None
        self._server = None
        self._closed = False
        self._lock = threading.Lock()  # guards _pending, _events, _health and _closed
        self._send_lock = threading.RLock()  # serialises everything sent to rerun
        self._pending: list[dict] = []
        self._queued_k: int | None = None  # the last round handed to log_records (events default to it)
        self._queued_t = None
        self._events: list[tuple[int | None, float | None, str, str]] = []
        self._health: list[dict] = []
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
        self._init_state(world_every)
        live = self._open_live(mode, url)  # fails fast, before rerun is imported
        try:
            rr = _rr()
            self.run_dir.mkdir(parents=True, exist_ok=True)
            self.rrd_path = self.run_dir / rrd_name
            rec = rr.RecordingStream(self.plan.app_id, recording_id=recording_id or self.meta.run_id)
            sinks = [rr.FileSink(str(self.rrd_path))]
            if live is not None:
                sinks.append(rr.GrpcSink(live))
            rec.set_sinks(*sinks)
            # active, not only default: a viewer that showed another run of the app keeps that
            # run's layout for this one otherwise (a layout for another flock size)
            rec.send_blueprint(self.blueprint(), make_active=True, make_default=True)
            rec.send_recording_name(f"{self.meta.scenario} {self.meta.run_id}")
            self._rec = rec
            self._log_static()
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

    # ----------------------------------------------------------------- state

    def _init_state(self, world_every: int | None) -> None:
        m = self.meta
        n = m.n_followers
        self._colors = follower_colors(n)
        self._agent_colors = np.vstack([np.asarray(LEADER_COLOR, dtype=np.uint8)[None], self._colors])
        self._pairs = edge_pairs(n)
        self._lam_cache: dict = {}  # λmin(H) by graph (derive.lambda_min_h)
        self._lam_cache_delivered: dict = {}
        self._edge0: np.ndarray | None = None  # (E,) edges at the reference round
        self._last_edges: np.ndarray | None = None
        self._last_k: int | None = None
        self._t_of_last = 0.0
        self._trail_last: np.ndarray | None = None  # (n+1, 3) the last trail point of every agent
        if world_every is None:
            dt = m.dt_s
            world_every = max(1, int(round(1.0 / (SAVE_WORLD_HZ * dt)))) if self.mode == "save" and dt else 1
        self.world_every = int(world_every)
        record_bytes = 8 * (n * (n + 1) + 24 * n + 16)  # α and the (n, p) blocks dominate
        self._max_pending = max(100, min(MAX_PENDING_ROUNDS, MAX_PENDING_BYTES // record_bytes))
        self._arrow_time: float | None = m.arrow_time_s
        self._ended = False
        self._theta0: np.ndarray | None = None  # θ̂_i of the first round seen, (n, pθ)
        self._alpha_ever = np.zeros((n, n + 1), dtype=bool)
        self._focus_cols: np.ndarray | None = None  # α_fj's columns j shown
        self._last_dropped: np.ndarray | None = None
        self._last_saturated: np.ndarray | None = None
        self._lane: np.ndarray | None = None  # (n,) per-follower state index (lanes)
        self._lost_by_follower = np.zeros(n, dtype=np.int64)
        self._lost_window = np.zeros(n, dtype=np.int64)  # measurements lost in the current summary window
        self._lost_window_idx: int | None = None  # that window: t in [idx, idx + 1) · FAULT_SUMMARY_S
        self._saturated_rounds = 0
        self._outage_rounds = 0
        self._edges_added = 0
        self._edges_lost = 0
        self._last_health: dict | None = None
        self._health_prev: tuple[float, int] | None = None  # (wall_s, rejected total) of the last sample
        self._wall0 = time.monotonic()
        self._rate_ref: tuple[float, int] | None = None  # (wall, k) to estimate the rate without health
        self._rate_est: float | None = None

    # ----------------------------------------------------------------- static styling

    def _lines_style(self, path: str, names: list[str], colors: list, widths: list | None = None) -> None:
        rr = _rr()
        self._rec.log(path, rr.SeriesLines(names=names, colors=colors, widths=widths), static=True)

    def _quantity_style(self, key: str) -> None:
        p = self.plan
        q = p.quantities[key]
        cols = [tuple(int(x) for x in c) for c in self._colors]
        width = [1.5]
        for a, b in p.follower_pages[key]:
            names = [q.series_name(i, c) for i in range(a, b + 1) for c in range(q.per)]
            colors = [cols[i - 1] for i in range(a, b + 1) for _ in range(q.per)]
            self._lines_style(p.page_path(key, a, b), names, colors, width)
        if p.banded(key):
            tails = [""] if q.per == 1 else [f" {x}" for x in q.per_names]
            names, colors, widths = [], [], []
            for tail in tails:
                for label, (col, w) in zip(("max", "median", "min"), BAND_STYLE):
                    names.append(label + tail)
                    colors.append(col)
                    widths.append(w)
            self._lines_style(p.band_path(key), names, colors, widths)

    def _log_static(self) -> None:
        rr = _rr()
        rec, m, p = self._rec, self.meta, self.plan
        n, R = m.n_followers, m.sensing_radius_m
        ui = rr.components.Radius.ui_points
        labels = [f"F{i}" if (p.labels_all or i == p.focus) else "" for i in range(1, n + 1)]
        rec.log("/world/leader", rr.Points3D.from_fields(colors=[LEADER_COLOR], radii=ui([p.point_radius_ui * 1.6]),
                                                          labels=["leader"], show_labels=True), static=True)
        rec.log("/world/followers", rr.Points3D.from_fields(colors=self._colors, radii=ui([p.point_radius_ui]),
                                                             labels=labels, show_labels=True), static=True)
        rec.log("/world/velocities", rr.Arrows3D.from_fields(colors=self._agent_colors, radii=ui([1.0])), static=True)
        focus_color = np.append(self._colors[p.focus - 1], 70).astype(np.uint8)
        rec.log("/world/sensing/focus", rr.Ellipsoids3D.from_fields(
            half_sizes=[[R, R, R]], colors=[focus_color], fill_mode=rr.components.FillMode.MajorWireframe,
            line_radii=ui([0.4])), static=True)
        all_colors = np.hstack([self._agent_colors, np.full((n + 1, 1), 60, dtype=np.uint8)])
        rec.log("/world/sensing/all", rr.Ellipsoids3D.from_fields(
            half_sizes=[[R, R, R]], colors=all_colors, fill_mode=rr.components.FillMode.MajorWireframe,
            line_radii=ui([0.4])), static=True)
        for kind, (col, w) in EDGE_STYLE.items():
            rec.log(f"/world/edges/{kind}", rr.LineStrips3D.from_fields(colors=[col], radii=ui([w])), static=True)
        trail_colors = np.hstack([self._agent_colors, np.full((n + 1, 1), 200, dtype=np.uint8)])
        rec.log("/world/trails", rr.LineStrips3D.from_fields(colors=trail_colors, radii=ui([1.5])), static=True)

        for key in p.quantities:
            self._quantity_style(key)
        if m.saturation:
            self._lines_style("/series/u_norm/limit", ["u_max_N (plant.u_max_N)"], [(255, 255, 255)], [2.0])
        self._lines_style("/series/distances/min_pair", ["closest pair"], [(255, 255, 255)], [2.5])
        self._lines_style("/series/distances/nn_max", ["nearest: max"],
                          [(120, 170, 255)], [1.2])
        self._lines_style("/series/distances/nn_median", ["nearest: median"], [(120, 220, 255)], [1.8])
        if m.d_bar_m is not None:
            self._lines_style("/series/distances/d_bar", ["d̄"], [(90, 200, 90)], [1.0])
        self._lines_style("/series/distances/R", ["R"], [(140, 140, 140)], [1.0])
        if m.collision_bound_m is not None:
            self._lines_style("/series/distances/collision", ["collision"], [(255, 60, 60)], [1.5])
        self._lines_style("/series/graph/lambda_min_H", ["λmin(H) of Ḡ(t)"], [(120, 220, 120)], [2.0])
        self._lines_style("/series/graph/zero", ["0: a follower the leader does not reach"], [(255, 60, 60)], [1.0])
        if m.links_impaired:
            self._lines_style("/series/graph/lambda_min_H_delivered", ["λmin(H) of the graph the followers used"],
                              [(220, 120, 220)], [1.2])
        self._lines_style("/series/lyapunov", ["V"], [(230, 180, 90)], [2.0])
        if m.gains:
            self._lines_style("/series/gains/alpha", ["max α_ij", "mean α_ij over neighbours"],
                              [(255, 210, 60), (255, 150, 40)], [2.0, 1.5])
        self._lines_style("/health/rate/rounds_per_s", ["rounds/s"], [(120, 220, 255)], [2.0])
        self._lines_style("/health/rate/pace", ["paced: pace / dt"], [(255, 200, 80)], [1.0])
        self._lines_style("/health/round_ms", ["median", "p99"], [(120, 220, 255), (255, 140, 60)], [2.0, 1.2])
        procs = ["plant", "leader", "orchestrator", "followers max", "followers median"]
        pcols = [(255, 120, 60), (255, 200, 0), (200, 200, 200), (120, 170, 255), (120, 220, 255)]
        self._lines_style("/health/cpu", procs, pcols, [1.5] * 5)
        self._lines_style("/health/memory", procs, pcols, [1.5] * 5)
        self._lines_style("/health/queues", ["telemetry batches waiting (plant)", "records waiting (monitor)",
                                             "rejected messages / s"],
                          [(120, 220, 255), (255, 200, 0), (255, 60, 60)], [1.5] * 3)
        if m.links_impaired:
            self._lines_style("/faults/lost", ["measurements lost"], [(255, 80, 40)], [1.0])
        if p.fault_lanes:
            conf = rr.StateConfiguration(values=["ok", "saturated", "lost"],
                                         labels=["answering", "u saturated", "lost: drifts with u = 0"],
                                         colors=[[60, 150, 60], [230, 170, 40], [220, 50, 50]])
            for i in range(1, n + 1):
                rec.log(f"/faults/state/F{i}", conf, static=True)

    # ----------------------------------------------------------------- public API

    def log_records(self, records: Iterable[dict]) -> None:
        """Queue a batch of per-round log records (sent by the worker, or now if
        ``flush_interval_s`` is 0)."""
        if self._rec is None:
            return
        records = list(records)
        with self._lock:
            if self._closed:
                return
            self._pending.extend(records)
            for r in records:
                k = r.get("k")
                if isinstance(k, int) and (self._queued_k is None or k > self._queued_k):
                    self._queued_k, self._queued_t = k, r.get("t")
            backlog = len(self._pending) > self._max_pending
        if self._worker is None or backlog:
            self.flush()

    def event(self, text: str, level: str = "info", *, k: int | None = None, t: float | None = None) -> None:
        """A text event on /events at round ``k`` / time ``t`` (default: the last round
        logged when it is sent).  ``level``: debug, info, warn, error, critical.  Events
        queued together whose text differs only in the sender ("[agent-3] left ...")
        are shown as one line with the senders counted."""
        if self._rec is None or self._closed:
            return
        with self._lock:
            if k is None and self._queued_k is not None:  # the last round handed over before it
                k, t = self._queued_k, (self._queued_t if t is None else t)
            self._events.append((k, t, str(text), _LEVELS.get(str(level).lower(), "INFO")))
        if self._worker is None:
            self.flush()

    def health(self, sample: dict) -> None:
        """A health sample (orchestrator/run/distributed.py, the in-process run: once a second of
        wall time) for the health views and the status line."""
        if self._rec is None or self._closed or not isinstance(sample, dict):
            return
        with self._lock:
            self._health.append(dict(sample))
        if self._worker is None:
            self.flush()

    def flush(self) -> None:
        """Send everything queued now."""
        if self._rec is None:
            return
        with self._send_lock:
            with self._lock:
                pending, self._pending = self._pending, []
                events, self._events = self._events, []
                health, self._health = self._health, []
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
                self._log_health(sample)
            if events:
                self._send_grouped(events)
            if pending or health:
                self._log_status()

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
        with self._lock:
            if self._rec is None or self._closed:
                self._closed = True
                return
            self._closed = True
        self._stop.set()
        if self._worker is not None:
            self._worker.join()
        try:
            self.flush()
        finally:
            try:
                self._rec.flush(timeout_sec=10.0)
            except RuntimeError as err:  # a live sink whose viewer went away
                log.warning("rerun: %s", err)
            try:
                self._rec.disconnect()  # writes the .rrd footer
            finally:
                self._stop_server()

    def __enter__(self) -> Monitor:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ----------------------------------------------------------------- low-level sends

    @staticmethod
    def _index(k: np.ndarray, t: np.ndarray) -> list:
        rr = _rr()
        return [rr.TimeColumn(TIMELINE_ROUND, sequence=np.asarray(k, dtype=np.int64)),
                rr.TimeColumn(TIMELINE_TIME, duration=np.asarray(t, dtype=float))]

    def _scalars(self, path: str, k: np.ndarray, t: np.ndarray, values: np.ndarray) -> None:
        rr = _rr()
        values = np.asarray(values, dtype=float)
        if values.ndim == 1:
            values = values[:, None]
        col = rr.Scalars.columns(scalars=values.reshape(-1))
        if values.shape[1] > 1:
            col = col.partition(np.full(values.shape[0], values.shape[1]))
        self._rec.send_columns(path, indexes=self._index(k, t), columns=col)

    def _at(self, path: str, k: int, t: float, archetype) -> None:
        rec = self._rec
        rec.set_time(TIMELINE_ROUND, sequence=int(k))
        rec.set_time(TIMELINE_TIME, duration=float(t))
        try:
            rec.log(path, archetype)
        finally:
            rec.reset_time()

    def _send_events(self, ks: Sequence[int], ts: Sequence[float], texts: Sequence[str],
                     levels: Sequence[str]) -> None:
        if not texts:
            return
        rr = _rr()
        order = np.argsort(np.asarray(ks), kind="stable")
        self._rec.send_columns(
            "/events", indexes=self._index(np.asarray(ks)[order], np.asarray(ts, dtype=float)[order]),
            columns=rr.TextLog.columns(text=[texts[o] for o in order], level=[levels[o] for o in order]))

    def _send_grouped(self, events: list[tuple[int | None, float | None, str, str]]) -> None:
        """Queued events; those whose text differs only in its "[sender] " head, one line."""
        groups: dict[tuple[str, str], list] = {}
        order: list[tuple[str, str]] = []
        for k, t, text, level in events:
            sender, body = "", text
            if text.startswith("[") and "] " in text:
                sender, body = text[1:text.index("] ")], text[text.index("] ") + 2:]
            key = (level, body if sender else text)
            if key not in groups:
                groups[key] = []
                order.append(key)
            groups[key].append((k, t, sender, text))
        ks, ts, texts, levels = [], [], [], []
        for key in order:
            items = groups[key]
            k, t = items[-1][0], items[-1][1]
            if k is None:
                k, t = (self._last_k or 0), (self._t_of_last if t is None else float(t))
            elif t is None:
                t = int(k) * (self.meta.dt_s or 0.0)
            senders = sorted((s for *_, s, _ in items if s), key=_sender_order)
            if len(items) == 1 or len(senders) != len(items):
                for _, _, _, text in items:
                    ks.append(int(k)), ts.append(float(t)), texts.append(text), levels.append(key[0])
                continue
            shown = ", ".join(senders[:3]) + (f" … {senders[-1]}" if len(senders) > 4 else
                                              (f", {senders[3]}" if len(senders) == 4 else ""))
            ks.append(int(k)), ts.append(float(t)), levels.append(key[0])
            texts.append(f"[{len(senders)} processes: {shown}] {key[1]}")
        self._send_events(ks, ts, texts, levels)

    def _per_follower(self, key: str, k: np.ndarray, t: np.ndarray, X: np.ndarray) -> None:
        """A per-follower quantity X (K, n) or (K, n, per) to its lines (pages) and band."""
        p = self.plan
        X = np.asarray(X, dtype=float)
        if X.ndim == 2:
            X = X[:, :, None]
        K = X.shape[0]
        if not K:
            return
        rows = np.flatnonzero(k % p.page_every == 0) if p.page_every > 1 else np.arange(K)
        if rows.size:
            for a, b in p.follower_pages[key]:
                self._scalars(p.page_path(key, a, b), k[rows], t[rows], X[rows, a - 1:b, :].reshape(rows.size, -1))
        if p.banded(key):
            self._scalars(p.band_path(key), k, t,
                          np.concatenate([band(X[:, :, c]) for c in range(X.shape[2])], axis=1))

    # ----------------------------------------------------------------- a batch of records

    def _log_batch(self, records: list[dict]) -> None:
        """One batch of round records: stacked, derived once, then each view's rows."""
        b = stack(records, self.meta.n_followers)
        d = derive(b, self.meta.sensing_radius_m, self._lam_cache)
        ev: list[tuple[int, float, str, str]] = []
        E = d.E
        prev = np.vstack([(self._last_edges if self._last_edges is not None else E[0])[None], E[:-1]])
        # the 3-D scene's rows: every round, or every world_every-th (and every change of the
        # graph, and the final record) when only the .rrd is written
        w = (b.k % self.world_every == 0) | b.final | (E != prev).any(axis=1)
        if self._last_k is None:
            w[0] = True
        idx_w = self._index(b.k[w], b.t[w])
        self._log_scene(b, d, w, idx_w)
        self._log_graph(b, d, prev, w, idx_w, ev)
        self._log_trails(b, d)
        self._log_flocking(b, d)
        if b.a_rows.size:
            self._log_agents(b, ev)
        self._log_faults(b, ev)
        self._log_end(b, ev)
        if ev:
            self._send_events(*zip(*ev))
        self._note_rate(b)

    def _log_scene(self, b, d, w: np.ndarray, idx_w: list) -> None:
        """Where the agents are and where they head (the flock view's points and arrows)."""
        rr = _rr()
        rec, n, R = self._rec, self.meta.n_followers, self.meta.sensing_radius_m
        Kw = int(w.sum())
        Pw = d.P[w]
        rec.send_columns("/world/leader", indexes=idx_w, columns=rr.Points3D.columns(positions=Pw[:, 0]))
        rec.send_columns("/world/followers", indexes=idx_w,
                         columns=rr.Points3D.columns(positions=Pw[:, 1:].reshape(-1, 3)).partition(np.full(Kw, n)))
        if self._arrow_time is None:  # fixed by the first batch that moves
            vmax = float(np.max(np.linalg.norm(d.V, axis=2)))
            if vmax > 1e-12:
                self._arrow_time = 0.3 * R / vmax
        scale = 1.0 if self._arrow_time is None else self._arrow_time
        rec.send_columns("/world/velocities", indexes=idx_w, columns=rr.Arrows3D.columns(
            origins=Pw.reshape(-1, 3), vectors=(d.V[w] * scale).reshape(-1, 3)).partition(np.full(Kw, n + 1)))
        rec.send_columns("/world/sensing/focus", indexes=idx_w,
                         columns=rr.Ellipsoids3D.columns(centers=Pw[:, self.plan.focus]))
        rec.send_columns("/world/sensing/all", indexes=idx_w, columns=rr.Ellipsoids3D.columns(
            centers=Pw.reshape(-1, 3)).partition(np.full(Kw, n + 1)))

    def _log_graph(self, b, d, prev: np.ndarray, w: np.ndarray, idx_w: list, ev: list) -> None:
        """The edges by class, flashes of each round's changes, and an event for each change."""
        m, R, E = self.meta, self.meta.sensing_radius_m, d.E
        if self._edge0 is None:
            self._edge0 = E[0].copy()
            names = [edge_label(a, c) for a, c in self._pairs[E[0]]]
            ref = "t = 0" if b.k[0] == 0 else f"round {b.k[0]} (the monitor joined late)"
            shown = ", ".join(names[:12]) + (f" and {len(names) - 12} more" if len(names) > 12 else "")
            lam0 = float(d.lam[0])
            ev.append((int(b.k[0]), float(b.t[0]), f"graph at {ref}: {len(names)} edges ({shown or 'none'}); "
                       f"λmin(H) = {lam0:.4g}" + ("" if lam0 > 1e-9 else ": the leader does not reach every follower"),
                       "INFO" if lam0 > 1e-9 else "WARN"))
        e0 = self._edge0
        is_leader = self._pairs[:, 1] == 0
        new = E & ~prev
        lost = ~E & prev
        classes = {"leader": E & e0 & is_leader, "follower": E & e0 & ~is_leader, "added": E & ~e0}
        if m.links_impaired:
            dropped = np.zeros_like(E)
            if b.f_rows.size:
                dropped[b.f_rows] = edge_mask(b.dropped) & E[b.f_rows]
            classes["dropped"] = dropped
        Pw = d.P[w]
        for kind, mask in classes.items():
            self._edges(kind, mask[w], Pw, idx_w)
        for kind, mask in (("new", new), ("lost", lost)):  # only rows where it happened
            rows = np.flatnonzero(mask.any(axis=1))
            if rows.size:
                self._edges(kind, mask[rows], d.P[rows], self._index(b.k[rows], b.t[rows]))
        rows, cols = np.nonzero(new | lost)
        self._edges_added += int(new.sum())
        self._edges_lost += int(lost.sum())
        for r, c in list(zip(rows, cols))[:EVENTS_PER_BATCH]:
            a, j = self._pairs[c]
            added = bool(E[r, c])
            ev.append((int(b.k[r]), float(b.t[r]), f"edge {edge_label(a, j)} {'added' if added else 'lost'} "
                       f"(d = {d.D[r, a, j]:.1f} m, R = {R:g} m)", "INFO" if added else "WARN"))
        if rows.size > EVENTS_PER_BATCH:
            r0, r1 = int(rows[EVENTS_PER_BATCH]), int(rows[-1])
            ev.append((int(b.k[r1]), float(b.t[r1]), f"… and {rows.size - EVENTS_PER_BATCH} more edge changes "
                       f"in rounds {b.k[r0]}–{b.k[r1]}", "INFO"))
        self._last_edges = E[-1].copy()

    def _log_trails(self, b, d) -> None:
        """A segment per agent every trail_every rounds (and at the final record)."""
        tr = np.flatnonzero((b.k % self.plan.trail_every == 0) | b.final)
        if not tr.size:
            return
        starts = np.concatenate([(self._trail_last if self._trail_last is not None else d.P[tr[0]])[None],
                                 d.P[tr[:-1]]])
        strips = np.stack([starts, d.P[tr]], axis=2).reshape(-1, 2, 3)  # (T·(n+1), 2, 3)
        self._rec.send_columns("/world/trails", indexes=self._index(b.k[tr], b.t[tr]),
                               columns=_rr().LineStrips3D.columns(strips=strips).partition(
                                   np.full(tr.size, self.meta.n_followers + 1)))
        self._trail_last = d.P[tr[-1]].copy()

    def _log_flocking(self, b, d) -> None:
        """The flocking views: velocity error, distances against their bounds, λmin(H), V, ‖u‖."""
        m, R = self.meta, self.meta.sensing_radius_m
        self._per_follower("velocity_error", b.k, b.t, d.verr)
        self._scalars("/series/distances/min_pair", b.k, b.t, d.dmin)
        nn = band(d.nearest)
        self._scalars("/series/distances/nn_max", b.k, b.t, nn[:, 0])
        self._scalars("/series/distances/nn_median", b.k, b.t, nn[:, 1])
        self._scalars("/series/graph/lambda_min_H", b.k, b.t, d.lam)
        const = (b.k % CONSTANT_EVERY == 0) | b.final
        if const.any():
            kc, tc, c1 = b.k[const], b.t[const], np.ones(int(const.sum()))
            self._scalars("/series/distances/R", kc, tc, R * c1)
            if m.d_bar_m is not None:
                self._scalars("/series/distances/d_bar", kc, tc, m.d_bar_m * c1)
            if m.collision_bound_m is not None:
                self._scalars("/series/distances/collision", kc, tc, m.collision_bound_m * c1)
            self._scalars("/series/graph/zero", kc, tc, 0.0 * c1)
        if d.lyapunov is not None:
            rows_c, vals = d.lyapunov
            self._scalars("/series/lyapunov", b.k[rows_c], b.t[rows_c], vals)
        if b.u_rows.size:
            ku, tu = b.k[b.u_rows], b.t[b.u_rows]
            self._per_follower("u_norm", ku, tu, np.linalg.norm(b.u, axis=2))
            if m.saturation:
                cu = (ku % CONSTANT_EVERY == 0)
                if cu.any():
                    self._scalars("/series/u_norm/limit", ku[cu], tu[cu], np.full(int(cu.sum()), m.u_max_N))

    def _log_end(self, b, ev: list) -> None:
        for r in np.flatnonzero(b.final):
            if not self._ended:
                self._ended = True
                if self._lost_window.any():
                    self._summarise_lost(int(b.k[r]), float(b.t[r]))
                ev.append((int(b.k[r]), float(b.t[r]), f"run ended at round {b.k[r]}, t = {b.t[r]:g} s", "INFO"))

    def _note_rate(self, b) -> None:
        """The rounds/s the status shows, measured over a second or more of wall time."""
        now = time.monotonic()
        if self._rate_ref is None:
            self._rate_ref = (now, int(b.k[0]))
        elif now - self._rate_ref[0] >= 1.0:
            self._rate_est = (int(b.k[-1]) - self._rate_ref[1]) / (now - self._rate_ref[0])
            self._rate_ref = (now, int(b.k[-1]))
        self._last_k = int(b.k[-1])
        self._t_of_last = float(b.t[-1])

    def _edges(self, kind: str, mask: np.ndarray, P: np.ndarray, index: list) -> None:
        rr = _rr()
        rows, cols = np.nonzero(mask)
        a, c = self._pairs[cols, 0], self._pairs[cols, 1]
        strips = np.stack([P[rows, a], P[rows, c]], axis=1) if rows.size else np.zeros((0, 2, 3))
        self._rec.send_columns(f"/world/edges/{kind}", indexes=index,
                               columns=rr.LineStrips3D.columns(strips=strips).partition(mask.sum(axis=1)))

    def _log_agents(self, b, ev: list) -> None:
        rr = _rr()
        m, p = self.meta, self.plan
        n = m.n_followers
        ka, ta = b.ka, b.ta
        th = b.theta_hat
        if self._theta0 is None:
            self._theta0 = th[0].copy()
            if b.ka[0] != 0:
                ev.append((int(ka[0]), float(ta[0]), f"θ̂_i(0) taken at round {ka[0]} (the monitor joined late)", "INFO"))
        if m.theta_true is not None and m.theta_true.shape == th.shape[1:]:
            err, _ = theta_errors(th, m.theta_true)
            self._per_follower("theta_error", ka, ta, err)
        if self._theta0.shape == th.shape[1:]:
            self._per_follower("theta_drift", ka, ta, th - self._theta0[None])
        if not m.gains:
            return
        A = b.A_nb if b.nb_rows.size == b.k.size else None
        if A is not None:
            self._alpha_ever |= A[b.a_rows].any(axis=0)
        else:  # α moves only where the graph has been: what moved away from α(0) marks it
            self._alpha_ever |= (b.alpha != b.alpha[:1]).any(axis=0)
        self._per_follower("gains", ka, ta, b.beta)
        self._scalars("/series/gains/alpha", ka, ta, alpha_summary(b.alpha, self._alpha_ever))
        f = p.focus
        if self._focus_cols is None:  # every other agent up to 16 followers; beyond, its neighbours so far
            ever = [j for j in np.flatnonzero(self._alpha_ever[f - 1]) if j != f]
            cols = [j for j in range(n + 1) if j != f] if n <= lay.PAGE_SERIES or not ever else ever
            self._focus_cols = np.asarray(cols[:lay.PAGE_SERIES], dtype=np.int64)
            names = [f"α_{f}{agent_label(int(j)).replace('F', '') if j else '0'} ({agent_label(int(j))})"
                     for j in self._focus_cols]
            colors = [tuple(int(x) for x in self._agent_colors[j]) for j in self._focus_cols]
            self._lines_style("/series/alpha_focus", names, colors, [1.5])
        self._scalars("/series/alpha_focus", ka, ta, b.alpha[:, f - 1, self._focus_cols])
        heat = np.flatnonzero(ka % p.heat_every == 0)
        if heat.size == 0 and self._last_k is None:
            heat = np.array([0])
        for r in heat:
            M = alpha_heat(b.alpha[r])
            top = float(np.nanmax(M)) if np.isfinite(M).any() else 0.0
            self._at("/gains/alpha", int(ka[r]), float(ta[r]),
                     rr.Tensor(np.nan_to_num(M, nan=0.0), dim_names=["follower i", "agent j (0 = leader)"],
                               value_range=[0.0, top if top > 0 else 1.0]))

    def _log_faults(self, b, ev: list) -> None:
        """The fault series, lanes and events of a batch (records carrying the fault keys)."""
        rr = _rr()
        m = self.meta
        n = m.n_followers
        if b.f_rows.size:
            fk, ft = b.k[b.f_rows], b.t[b.f_rows]
            per = b.dropped.sum(axis=2)  # (Kf, n)
            self._scalars("/faults/lost", fk, ft, per.sum(axis=1).astype(float))
            self._scalars("/series/graph/lambda_min_H_delivered", fk, ft, self._lam_delivered(b.delivered))
            self._lost_by_follower += per.sum(axis=0)
            # one summary event per FAULT_SUMMARY_S simulated seconds (and one at the end)
            window = np.floor(ft / FAULT_SUMMARY_S).astype(np.int64)
            for u in np.unique(window):
                sel = window == u
                if self._lost_window_idx is not None and u != self._lost_window_idx:
                    first = int(np.flatnonzero(sel)[0])
                    self._summarise_lost(int(fk[first]), float(ft[first]))
                self._lost_window_idx = int(u)
                self._lost_window += per[sel].sum(axis=0)
            self._at("/faults/lost_by_follower", int(fk[-1]), float(ft[-1]),
                     rr.BarChart(self._lost_by_follower.astype(float), abscissa=np.arange(1, n + 1, dtype=float)))
            self._last_dropped = b.dropped[-1].copy()
        if b.s_rows.size:
            self._saturated_rounds += int(b.saturated.sum())
            hits = run_starts(b.saturated, self._last_saturated)
            for hit in hits[:EVENTS_PER_BATCH]:
                r = int(b.s_rows[hit[0]])
                ev.append((int(b.k[r]), float(b.t[r]), f"F{hit[1] + 1}'s input saturated (‖u‖ > plant.u_max_N)", "WARN"))
            if len(hits) > EVENTS_PER_BATCH:
                r = int(b.s_rows[hits[-1][0]])
                ev.append((int(b.k[r]), float(b.t[r]), f"… and {len(hits) - EVENTS_PER_BATCH} more saturations",
                           "WARN"))
            self._last_saturated = b.saturated[-1].copy()
        if b.o_rows.size:
            self._outage_rounds += int((~b.answered).sum())
        if self.plan.fault_lanes and (b.s_rows.size or b.o_rows.size):
            self._log_lanes(b)

    def _lam_delivered(self, delivered: np.ndarray) -> np.ndarray:
        return lambda_min_h(delivered, self._lam_cache_delivered)

    def _summarise_lost(self, k: int, t: float) -> None:
        w = self._lost_window
        total = int(w.sum())
        if total and self._lost_window_idx is not None:
            top = np.argsort(-w, kind="stable")[:3]
            most = ", ".join(f"F{i + 1} {int(w[i]):,}" for i in top if w[i] > 0)
            t0 = self._lost_window_idx * FAULT_SUMMARY_S
            self._send_events([k], [t], [f"{total:,} measurements lost in t = {t0:g}–{t0 + FAULT_SUMMARY_S:g} s "
                                         f"(most: {most})"], ["INFO"])
        self._lost_window = np.zeros_like(w)

    def _log_lanes(self, b) -> None:
        """The followers × time strip: a state change per follower when its state changes."""
        rr = _rr()
        n = self.meta.n_followers
        K = b.k.size
        state = np.zeros((K, n), dtype=np.int8)  # 0 ok, 1 saturated, 2 lost
        if b.s_rows.size:
            state[b.s_rows] = np.where(b.saturated, 1, state[b.s_rows])
        if b.o_rows.size:
            state[b.o_rows] = np.where(~b.answered, 2, state[b.o_rows])
        has = np.zeros(K, dtype=bool)
        has[b.s_rows] = True
        has[b.o_rows] = True
        rows = np.flatnonzero(has)
        if not rows.size:
            return
        S = state[rows]
        prev = np.vstack([(self._lane if self._lane is not None else np.full(n, -1, dtype=np.int8))[None], S[:-1]])
        names = ("ok", "saturated", "lost")
        for i in range(n):
            ch = np.flatnonzero(S[:, i] != prev[:, i])
            if ch.size:
                self._rec.send_columns(f"/faults/state/F{i + 1}", indexes=self._index(b.k[rows[ch]], b.t[rows[ch]]),
                                       columns=rr.StateChange.columns(state=[names[s] for s in S[ch, i]]))
        self._lane = S[-1].copy()

    # ----------------------------------------------------------------- health and status

    def _log_health(self, s: dict) -> None:
        def num(key):
            v = s.get(key)
            return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) else np.nan

        k = s.get("k")
        if not isinstance(k, int) or isinstance(k, bool) or k < 0:
            return  # not a sample of this run's rounds: nothing to place it at
        t = num("t")
        if not np.isfinite(t):
            t = k * (self.meta.dt_s or 0.0)
        kk, tt = np.array([k]), np.array([t])
        self._scalars("/health/rate/rounds_per_s", kk, tt, [num("rounds_per_s")])
        pace = num("pace")
        if np.isfinite(pace) and self.meta.dt_s:
            self._scalars("/health/rate/pace", kk, tt, [pace / self.meta.dt_s])
        self._scalars("/health/round_ms", kk, tt, [[num("round_ms_p50"), num("round_ms_p99")]])
        procs = s.get("processes") if isinstance(s.get("processes"), dict) else {}

        def per(field):
            def val(name):
                v = procs.get(name, {}) if isinstance(procs.get(name), dict) else {}
                x = v.get(field)
                return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else np.nan

            own = val("orchestrator")
            if not np.isfinite(own):
                own = val("zflock")
            agents = [val(nm) for nm in procs if nm.startswith("agent-")]
            agents = [x for x in agents if np.isfinite(x)]
            return [val("plant"), val("leader"), own, max(agents) if agents else np.nan,
                    float(np.median(agents)) if agents else np.nan]

        self._scalars("/health/cpu", kk, tt, [per("cpu_pct")])
        self._scalars("/health/memory", kk, tt, [per("rss_mb")])
        rejected = s.get("rejected") if isinstance(s.get("rejected"), dict) else {}
        total = sum(int(v) for v in rejected.values() if isinstance(v, int) and not isinstance(v, bool))
        wall = num("wall_s")
        rate = np.nan
        if self._health_prev is not None and np.isfinite(wall) and wall > self._health_prev[0]:
            rate = max(0, total - self._health_prev[1]) / (wall - self._health_prev[0])
        if np.isfinite(wall):
            self._health_prev = (wall, total)
        self._scalars("/health/queues", kk, tt, [[num("telemetry_waiting"), num("monitor_waiting"), rate]])
        self._last_health = s

    def status_text(self) -> str:
        """The one-line status: rounds done of K, time, rate and round time, ETA, pace, the
        loss policy, faults so far, the kernels (markdown)."""
        m = self.meta
        k = self._last_k
        K = m.rounds_planned
        h = self._last_health or {}
        parts = []
        if k is None:
            parts.append("waiting for the first round")
        else:  # rounds done, as the progress line counts them: the last record logged is round done − 1
            done = k if self._ended else k + 1
            t_done = self._t_of_last + (0.0 if self._ended else (m.dt_s or 0.0))
            how = "**finished**: " if self._ended else ("**paused** after " if h.get("paused") else "")
            of = f" of {K:,}" if K is not None else ""
            T = f" of {m.duration_s:g}" if m.duration_s else ""
            parts.append(f"{how}**{done:,}**{of} rounds · t = {t_done:.2f}{T} s")
        rate = h.get("rounds_per_s") if isinstance(h.get("rounds_per_s"), (int, float)) else self._rate_est
        if rate:
            text = f"{rate:,.0f} rounds/s"
            p50, p99 = h.get("round_ms_p50"), h.get("round_ms_p99")
            if isinstance(p50, (int, float)) and isinstance(p99, (int, float)):
                text += f" (round {p50:.2f} ms, p99 {p99:.2f} ms)"
            parts.append(text)
            if k is not None and K is not None and not self._ended and not h.get("paused") and rate > 0:
                parts.append(f"ETA {max(0, K - k - 1) / rate:,.0f} s")
        pace = h.get("pace", m.pace)
        parts.append("as fast as it goes" if not pace else f"pace ×{pace:g}")
        parts.append(f"on follower loss: {m.loss_policy}")
        faults = []
        if m.links_impaired:
            faults.append(f"{int(self._lost_by_follower.sum()):,} measurements lost")
        if m.saturation:
            faults.append(f"{self._saturated_rounds:,} saturated inputs")
        if m.outages:
            faults.append(f"{self._outage_rounds:,} follower-rounds lost")
        faults.append(f"{self._edges_added} edges added, {self._edges_lost} lost")
        parts.append("faults: " + ", ".join(faults) if len(faults) > 1 else faults[0])
        kern = h.get("kernels") or m.kernels
        if kern:
            parts.append(f"kernels: {kern}")
        parts.append(f"{m.n_followers} followers, {m.mode}")
        return " · ".join(parts)

    def _log_status(self) -> None:
        rr = _rr()
        k = self._last_k if self._last_k is not None else 0
        self._at("/status", k, self._t_of_last, rr.TextDocument(self.status_text(), media_type="text/markdown"))
