"""The distributed run: the plant, the leader and one OS process per follower launched,
their telemetry and events collected over Zenoh, every process stopped at the end;
docs/design.md "The distributed run" has the sequence, the verdict and the watchdog.

    network.py    who takes part and how they link: endpoints, the run's CA, the session
    children.py   the run's processes: started, restarted after a loss, stopped
    telemetry.py  the plant's telemetry: reassembled, in round order, into the store
    eventlog.py   events.log, and each event's checks as it comes in
    claims.py     the plant's end events, confirmed or refuted
    steering.py   pace, pause and step, as asked and as the plant did them
    health.py     the once-a-second health samples
    feed.py       the live view's own queue and thread
    cluster.py    a run placed on a Dask cluster's workers (``cluster=``): its processes
                  are the run's external ones, started there by long-running Dask tasks

``DistributedRun`` (here) holds them and runs the phases; none of them but the network's
session and the run itself touches Zenoh.
"""
from __future__ import annotations

import contextlib
import functools
import json
import queue
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import zenoh

from orchestrator.run.distributed.health import HealthReporter
from orchestrator.run.distributed.eventlog import EVENT_LINES_PER_S, EventIntake, EventLog  # noqa: F401
from orchestrator.run.distributed.children import GRACE_FAILED_S, GRACE_S, Child, Children, process_state  # noqa: F401
from orchestrator.run.distributed.claims import CLAIM_CONFIRM_S, Claim, EndClaims, claimed_batches  # noqa: F401
from orchestrator.run.distributed.steering import PlantSteering
from orchestrator.run.distributed.network import DistributedError, RunNetwork, endpoint_for_children  # noqa: F401
from orchestrator.run.distributed.telemetry import TelemetryIntake
from orchestrator.run.distributed.feed import MONITOR_BACKLOG, MONITOR_BACKLOG_BYTES, MonitorFeed  # noqa: F401
from orchestrator.run.progress import RunProgress
from zflock.store import RunLogWriter, StoreError
from zflock.core.outages import records_answered
from zflock.net import wire
from zflock.net.inbox import Gate, Inbox, RejectLog
from zflock.net.keys import RunKeys, check_run_id
from zflock.net.roleproc import ignore_stop_signals, peak_rss_mb
from zflock.net.transport import Readiness, TransportError, ZenohOptions, child_env

BLOCK = zenoh.CongestionControl.BLOCK
DRAIN_S = 10.0  # time to wait for the telemetry batches an end event announces (from the last batch taken in)
WATCHDOG_MARGIN_S = 2.0  # beyond runtime.round_timeout_s: no round logged for that long and the run is stuck


@dataclass
class DistributedResult:
    wall_s: float  # from the plant's "ready" to the end of the run
    error: str | None
    rounds: int = 0  # rounds logged (records with controls)
    loop_s: float | None = None  # the plant's own timing of the round loop
    warm_loop_s: float | None = None  # ... from the start of round plant.process.WARMUP_ROUNDS on (None if fewer)
    startup_s: float | None = None
    failed_process: str | None = None
    exit_codes: dict = field(default_factory=dict)
    peak_rss_mb: dict = field(default_factory=dict)  # per process, as reported or sampled
    rejected: dict = field(default_factory=dict)  # per process
    cpu_s: dict = field(default_factory=dict)  # per process, CPU seconds as reported at exit
    signal: int | None = None  # the signal (SIGINT, SIGTERM) that interrupted the run
    integrity: dict = field(default_factory=dict)  # what the checks of the verdict found (see the module docstring)
    credentials_s: float | None = None  # time to make the run's CA and certificates (secured runs)
    outages: list = field(default_factory=list)  # [{follower, from_round, to_round}] from the telemetry
    late_answers: list | None = None  # per follower, answers of a lost follower the plant dropped
    restarts: dict = field(default_factory=dict)  # follower name -> processes started again


class DistributedRun:
    """One distributed run.  ``external`` names processes started by hand elsewhere (the
    run waits for their liveliness tokens); ``plant_listen`` / ``opts.listen`` fix the
    plant's and the orchestrator's endpoints (default: free loopback ports);
    ``on_round(run, rounds_logged)`` is called after every telemetry batch.

    Its jobs are its collaborators' (RunNetwork, Children, TelemetryIntake, EventIntake and
    EventLog, EndClaims, PlantSteering, HealthReporter, MonitorFeed, the cluster's
    PlacedProcesses); what is left here is the run's phases in order (``run``: files,
    session, processes, start-up, rounds, end) and the verdict, which read one another's
    outcome — the first error, the end event, who vanished and when, the round times —
    more than twenty attributes and some 700 lines for that reason: a class per phase
    would pass all of that state from one to the next."""

    def __init__(self, sc, run_dir: Path, run_id: str, meta: dict, *, monitor=None, progress: bool = True,
                 opts: ZenohOptions | None = None, plant_listen: Iterable[str] = (),
                 external: Iterable[str] = (), on_round: Callable[["DistributedRun", int], None] | None = None,
                 also_connect: Iterable[str] = (),
                 forkserver: bool = True, security: bool = True, tls_sans: Iterable[str] = (),
                 bundles: Path | None = None, pace: float | None = None, start_paused: bool = False,
                 control=None, cluster: str | None = None, place: Iterable[str] = ()):
        self.sc = sc
        self.run_dir = Path(run_dir)
        self.run_id = check_run_id(run_id)
        self.keys = RunKeys(run_id)
        self.meta = meta
        self.monitor = monitor
        self.progress = progress
        self.cluster = self.placed = None
        placed: list[str] = []
        if cluster is not None:  # every process is placed on the cluster's workers (cluster.py)
            opts, plant_listen, placed = self._place(cluster, place, opts, plant_listen, external, security)
            external = placed
        elif place:
            from zflock.errors import UsageError

            raise UsageError.about("place", "places processes on a cluster's workers: give cluster= too "
                                   "(--cluster ADDRESS)", value=list(place)[0])
        try:
            self.net = RunNetwork(sc, self.run_id, self.run_dir, opts, plant_listen=plant_listen, external=external,
                                  also_connect=also_connect, security=security, tls_sans=tls_sans, bundles=bundles,
                                  placed=placed)
        except BaseException:
            if self.cluster is not None:
                self.cluster.close()
            raise
        self.on_round = on_round
        self.dims = wire.Dims.of(sc)
        self.rounds_planned = sc.rounds  # (a property computed on each use: read per record)
        self.limits = wire.Limits.of(sc, run_id)
        self.rejects = RejectLog(self._report_rejects)
        self.inbox = Inbox(self.rejects)
        self.tel_gate = Gate("telemetry", key=self.keys.telemetry, max_bytes=self.limits.telemetry, capacity=8192,
                             prefixes=(wire.header_prefix("telemetry", run_id),),
                             explain=lambda d: wire.explain_header(d, "telemetry", run_id))
        self.ev_gate = Gate("events", max_bytes=self.limits.event, capacity=1024,
                            prefixes=(wire.header_prefix("event", run_id),),
                            explain=lambda d: wire.explain_header(d, "event", run_id))
        self.last_error: dict[str, str] = {}  # process name -> its last error event
        self.signal_received: int | None = None
        self.end = EndClaims(sc.rounds, self._log_line)  # the plant's end events, confirmed or refuted (claims.py)
        self.claims = self.end.claims
        self.intake = EventIntake(self.keys, run_id, self.rejects.note, self._log_line)  # checks events (eventlog.py)
        self.forged_stops = self.intake.forged  # texts of events on event/orchestrator (never this orchestrator's)
        self.stop_sent = False
        self._last_progress = time.monotonic()
        self.feed: MonitorFeed | None = None
        self.events: EventLog | None = None  # logs/events.log, once the run has begun
        self.store_error: str | None = None  # the first disk error (store or events.log): it ends the run
        self.result = DistributedResult(wall_s=0.0, error=None)
        self.tolerant = records_answered(sc.runtime.on_follower_loss)
        self.telemetry = TelemetryIntake(run_id, self.keys.telemetry, self.dims, sc.rounds, self.limits,
                                         tolerant=self.tolerant, policy=sc.runtime.on_follower_loss,
                                         note_reject=self.rejects.note, log_line=self._log_line,
                                         on_batch=self._on_batch)
        self.scenario_path = (self.run_dir / "scenario.toml").resolve()
        self.procs = Children(self.run_dir, run_id, self.scenario_path, child_env(self.net.opts), sys.executable,
                              sc.runtime,
                              forkserver=forkserver, log_line=self._log_line)
        self.children = self.procs.procs  # name -> Child (children.py), the current process of each
        self.result.restarts = self.procs.restarts
        self.key_control = control  # orchestrator/run/console.py RunControl: the keys, bound once the rounds begin
        self.steer = PlantSteering(run_id, sc.dt_s, pace, start_paused, log_line=self._log_line,
                                   keys_active=lambda: self.key_control is not None and self.key_control.active)
        self.display: RunProgress | None = None
        self.health: HealthReporter | None = None  # logs/health.jsonl and the live view's health, once the run begins

    def _place(self, address: str, place, opts, plant_listen, external, security: bool):
        """Connect to the cluster and plan where each process runs (cluster.py
        ``connect_and_plan``): (the Zenoh options, the plant's listeners, the names placed)."""
        from orchestrator.run.distributed.cluster import connect_and_plan

        self.cluster, self.plan, opts, plant_listen, names = connect_and_plan(
            address, place, self.sc, opts, plant_listen, external, security)
        self.meta["placement"] = {"cluster": self.cluster.address,
                                  "processes": {n: {"host": s.host, "worker": s.worker} for n, s in self.plan.items()}}
        return opts, plant_listen, names

    # ------------------------------------------------------------------ callbacks (other threads)

    def _on_leave(self, name: str) -> None:
        self.inbox.put("left", name)

    def _on_join(self, name: str) -> None:
        self.inbox.put("joined", name)

    def _on_signal(self, signum, _frame) -> None:
        self.signal_received = signum
        self.inbox.put("sig", signum)

    @property
    def credentials(self):
        """zflock/net/security.py RunCredentials of a secured run (None before, or off)."""
        return self.net.credentials

    @property
    def names(self) -> list[str]:
        return self.net.names

    # ------------------------------------------------------------------ telemetry and events

    def _log_line(self, sender: str, level: str, text: str) -> None:
        if self.events is not None:
            self.events.line(sender, level, text)
        elif self.feed is not None:
            self.feed.event(f"[{sender}] {wire.printable(text)}", level)

    def _on_batch(self, took: bool) -> None:
        """After every telemetry batch: the rounds are moving (the watchdog's clock), and
        ``on_round``."""
        if took:
            self._last_progress = time.monotonic()
        if self.on_round is not None:
            self.on_round(self, self.telemetry.rounds_logged)

    def _disk_error(self, text: str) -> None:
        """A write to the run directory failed (a full disk): the run stops with the first."""
        self.store_error = self.store_error or text

    def _report_rejects(self, text: str, total: int) -> None:
        self._log_line("orchestrator", "warning", text)

    def _handle_event(self, item: tuple[str, bytes]):
        """An event, its sender taken from the key it came on (``event/<name>``: only
        ``<name>`` may publish there) and checked against the message's own field."""
        key, payload = item
        ev = self.intake.decode(key, payload)
        if ev is None:
            return None
        sender = ev.sender
        if ev.kind == "health":  # once a second, for the health samples; not for events.log
            if sender == "plant":
                if self.health is not None:
                    self.health.plant(ev.stats)
            else:
                self.rejects.note(key, f"a 'health' event from {sender} (only the plant's are taken)", payload)
            return None
        if sender == "plant" and ev.kind == "ready":
            self.steer.on_ready(ev.stats)
            # the plant declares its token before it sends "ready", but the token's news
            # travels another way and can come second: the join goes first in events.log
            self._log_presence("joined", "plant")
        if ev.kind in ("log", "rejected") and self.events is not None and not self.events.may_log(sender):
            pass
        else:
            self._log_line(sender, ev.level, ev.text)
        if ev.level == "error" and ev.sender != "plant":
            self.last_error[sender] = ev.text
        st = ev.stats or {}
        if sender == "plant" and ev.kind == "log" and "outage" in st:
            self.procs.on_outage(st["outage"])  # (a placed follower: started again on a live worker)
        if sender == "plant" and ev.kind == "log" and isinstance(st.get("rejoin"), dict):
            self.procs.on_rejoin(st["rejoin"].get("follower"))
        if sender == "plant" and ev.kind == "log" and ("paused" in st or "pace" in st):
            self.steer.on_plant(st)
            if "paused" in st:
                self._last_progress = time.monotonic()
        if isinstance(st.get("peak_rss_mb"), (int, float)):
            self.result.peak_rss_mb[sender] = float(st["peak_rss_mb"])
        if isinstance(st.get("cpu_s"), (int, float)):
            self.result.cpu_s[sender] = float(st["cpu_s"])
        if isinstance(st.get("rejected"), int):
            self.result.rejected[sender] = st["rejected"]
        return ev

    # ------------------------------------------------------------------ pace, pause, health

    def key(self, ch: str) -> None:
        """A key pressed on the terminal (orchestrator/run/console.py; any thread): acted on by
        the run's main thread."""
        self.inbox.put("key", ch)

    def control(self, cmd: str, value=None) -> None:
        """Send the plant a control (any thread; the run's main thread sends it): "pause",
        "resume", "step" (``value`` rounds), "pace" (``value`` × real time, or None)."""
        self.inbox.put("control", (cmd, value))

    def _on_key(self, ch: str) -> None:
        if self.steer.on_key(ch, self.health.rate() if self.health is not None else None, self.telemetry.last_k):
            self._last_progress = time.monotonic()  # the quiet time counts from what was asked last

    def send_control(self, cmd: str, value=None) -> None:
        """A control to the plant (steering.py); the watchdog's quiet time counts from it."""
        if self.steer.send(cmd, value, self.telemetry.last_k):
            self._last_progress = time.monotonic()

    def _health_tick(self) -> None:
        if self.health is not None:
            rejected = {**self.result.rejected, "orchestrator": self.rejects.total}
            self.health.report(last_k=self.telemetry.last_k, paused_asked=self.steer.paused_asked,
                               pace=self.steer.pace, pids=self.procs.live_pids(), rejected=rejected, feed=self.feed)

    def _tick(self) -> None:
        """Once a second: the rejections and the events not shown; a health sample."""
        self.rejects.flush()
        if self.placed is not None:
            self.placed.tick()  # a worker gone: its processes lost (the plant decides what that means)
        if self.health is not None and self.health.due():
            self._health_tick()
        if self.events is not None:
            self.events.tick()
        if self.feed is not None and self.feed.failed is not None:
            exc, self.feed = self.feed.failed, None
            self._log_line("orchestrator", "warning", f"monitor failed, disabled: {type(exc).__name__}: {exc}")

    # ------------------------------------------------------------------ the run

    def run(self) -> DistributedResult:
        """The run, in phases: the run directory's files, the orchestrator's session, the
        processes, their start-up, the rounds, the end.  Every resource is closed by the one
        ``ExitStack`` that opened it, in the reverse order (``_teardown``'s steps)."""
        try:
            self._open_files()
        except BaseException:
            if self.cluster is not None:
                self.cluster.close()
            raise
        self._t_start = time.perf_counter()
        self._t_ready = self._t_end = None
        with contextlib.ExitStack() as stack:
            if self.cluster is not None:
                stack.callback(self.cluster.close)  # the client, once its tasks are done
            stack.callback(self._close_files)  # last: the store (its error), the result, the report, the logs
            stack.callback(self._restore_signals, self._install_signals())
            self._open_display(stack)
            try:
                ready, stop_pub = self._open_network(stack)
                stack.callback(self._stop_processes)  # every process of ours, then what they still sent
                stack.callback(self._end_interaction)  # first: the end time, the keys, no more Ctrl-C
                self._launch_processes()
                ended, error = self._startup(ready)
                if self._t_ready is not None:  # a failed start-up ends with SIGTERM
                    ended, error = self._rounds(ready, stop_pub, error)
                    self._health_tick()  # the last sample: how the rounds ended
                if ended is not None:
                    if ended.kind == "finished":
                        self.result.loop_s = ended.stats.get("loop_s")
                        self.result.warm_loop_s = ended.stats.get("warm_loop_s")
                    self._drain(ended)
                self.telemetry.finish(claimed_batches(ended))
                self.display.update_rounds(self.telemetry.rounds_logged, self._t_ready, final=True)
                self.result.error = self._verdict(error, ended)
            except TransportError as exc:
                raise DistributedError(str(exc)) from None
        return self.result

    # ------------------------------------------------------------------ the phases

    def _open_files(self) -> None:
        """The run directory: the resolved scenario, logs/events.log, the store's writer,
        logs/health.jsonl."""
        logs = self.run_dir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        if not self.scenario_path.exists():
            from zflock.core.scenario import write_scenario

            write_scenario(self.sc, self.scenario_path)
        try:
            self.events = EventLog(logs / "events.log", on_disk_error=self._disk_error)
            self.telemetry.writer = RunLogWriter(self.run_dir, self.meta)
        except (OSError, StoreError) as exc:
            raise DistributedError(f"cannot write the run directory: {exc}") from None
        self.health = HealthReporter(logs / "health.jsonl", self.sc.dt_s, self._log_line)

    def _open_display(self, stack: contextlib.ExitStack) -> None:
        """The progress line and the live view's feed."""
        sc = self.sc
        self.display = RunProgress(sc.rounds, sc.dt_s, self.progress,
                                   hint=self.key_control.hint if self.key_control is not None else None)
        self.display.set_pace(self.steer.pace)
        self.steer.display = self.display
        stack.callback(self.display.stop)
        if self.monitor is not None:
            self.feed = self.events.feed = self.telemetry.feed = MonitorFeed(self.monitor)
            stack.callback(self._close_feed)

    def _open_network(self, stack: contextlib.ExitStack):
        """The fork server (early: its imports overlap the rest), the run's CA and
        certificates, the orchestrator's session, its subscriptions, its publishers (the
        stop and the controls: remote-only, so a stop this orchestrator hears is someone
        else's) and its liveliness token.  Returns (readiness, the stop's publisher)."""
        self.procs.start_forkserver()  # its imports (≈ 0.25 s of CPU) overlap the credentials and our session
        if self.net.security:
            credentials = self.net.issue_credentials(self._log_line)
            self.result.credentials_s = self.net.credentials_s
            stack.callback(credentials.close)  # after every process of ours is gone: no key outlives the run
            self.procs.remove_at_exit(credentials.private_paths)  # the keys go even if we are killed
        session = self.net.open_session()
        stack.callback(session.close)
        self.inbox.subscribe(session, self.keys.telemetry, self.tel_gate)
        self.inbox.subscribe(session, self.keys.event_all, self.ev_gate)
        ready = Readiness(session, self.keys, on_leave=self._on_leave, on_join=self._on_join)
        stack.callback(ready.close)
        stop_pub = session.declare_publisher(self.keys.event("orchestrator"), congestion_control=BLOCK,
                                             allowed_destination=zenoh.Locality.REMOTE)
        self.steer.publisher = session.declare_publisher(self.keys.control, congestion_control=BLOCK,
                                                         allowed_destination=zenoh.Locality.REMOTE)
        token = session.liveliness().declare_token(self.keys.alive("orchestrator"))
        stack.callback(token.undeclare)
        self._log_line("orchestrator", "info", f"run {self.run_id}: listening on {', '.join(self.net.my_listen)}")
        return ready, stop_pub

    def _launch_processes(self) -> None:
        """The plant first (its listener must be up before the followers connect), then the
        followers forked all before any runs: forking N children one after the other while
        the earlier ones start competes with them for the CPU (at 256 followers the forks
        spread over seconds)."""
        sc, external = self.sc, self.net.external
        plant_opts, child_opts, plant_eps, my_eps = self.net.children()
        self.display.start(f"starting {len(self.net.local)} processes")
        specs = [("plant", "plant", self.steer.plant_flags(), plant_opts), ("leader", "leader", [], child_opts)]
        self.procs.launch_all([spec for spec in specs if spec[0] not in external])
        self.procs.launch_all([(f"agent-{i}", "agent", ["--id", str(i)], child_opts)
                               for i in range(1, sc.n_followers + 1) if f"agent-{i}" not in external], together=True)
        self.procs.write_processes_json()
        if self.cluster is not None:
            self._launch_placed(specs + [(f"agent-{i}", "agent", ["--id", str(i)], child_opts)
                                         for i in range(1, sc.n_followers + 1)])
        elif external:
            self._log_line("orchestrator", "info",
                           f"waiting for external processes: {', '.join(sorted(external))} "
                           f"(plant at {', '.join(plant_eps) or '?'}, orchestrator at {', '.join(my_eps)})")

    def _launch_placed(self, specs: list[tuple]) -> None:
        """Start every process on its worker (cluster.py ``start_placed``)."""
        from orchestrator.run.distributed.cluster import placement_text, start_placed

        text = f"placed on the cluster {self.cluster.address}: {placement_text(self.plan)}"
        self._log_line("orchestrator", "info", text)
        print(f"zflock: {text}", file=sys.stderr, flush=True)
        self.placed = start_placed(self.cluster, self.plan, self.run_id, self.run_dir / "logs", self.net, specs,
                                   scenario=self.scenario_path.read_bytes(),
                                   timeout_s=float(self.sc.runtime.startup_timeout_s), log_line=self._log_line)
        for name in self.placed.procs:
            if name.startswith("agent-"):
                self.procs.elsewhere[name] = functools.partial(self.placed.restart, name)
        self.placed.on_lost = self.procs.on_placed_lost
        plant_eps, my_eps = self.net.children()[2:]
        self._log_line("orchestrator", "info", f"{len(specs)} processes started on the cluster's workers "
                       f"(plant at {', '.join(plant_eps)}, orchestrator at {', '.join(my_eps)})")

    def _startup(self, ready: Readiness) -> tuple[wire.Event | None, str | None]:
        """Until the plant says ready (``_t_ready``), or an error: (an end event, an error)."""
        sc = self.sc
        deadline = time.monotonic() + sc.runtime.startup_timeout_s + 15.0
        error = ended = None
        while self._t_ready is None and error is None:
            kind, item, ev = self._pump(0.1)
            if ev is not None and ev.sender == "plant":
                if ev.kind == "ready":
                    self._t_ready = time.perf_counter()
                    self.health.start(self._t_ready)
                elif ev.kind == "abort":
                    error, ended = ev.text, ev
            elif kind == "sig":
                error = f"interrupted by {signal.Signals(item).name} during startup"
            error = error or self.procs.first_exit(during="startup")
            if error is None and self.placed is not None:
                error = self.placed.first_exit(during="startup")
            if error is None and time.monotonic() > deadline:
                missing = sorted(set(self.names) - ready.present)
                error = f"not ready after {sc.runtime.startup_timeout_s:g} s: missing {', '.join(missing[:8])}"
            with ready.cond:
                n_ready = len(ready.present & set(self.names))
            # the plant says ready once it sees every process: our own view of their
            # liveliness tokens may lag it (fork-server children start in well under 0.5 s)
            self.display.update_startup(len(self.names) if self._t_ready is not None else n_ready, len(self.names))
        self.result.startup_s = time.perf_counter() - self._t_start
        return ended, error

    def _rounds(self, ready: Readiness, stop_pub, error: str | None) -> tuple[wire.Event | None, str | None]:
        """Until an end claim is confirmed, the plant is gone, or an error (then the plant is
        asked to stop: its abort event comes after the telemetry it has)."""
        display, t_ready = self.display, self._t_ready
        stop_deadline = 0.0
        ended = None
        self._last_progress = time.monotonic()
        display.update_rounds(self.telemetry.rounds_logged, t_ready)  # the rounds' bar (paused at round 0, maybe)
        if self.key_control is not None:
            self.key_control.bind(self)  # the keys steer the run from here on
            display.show_hint()
        while ended is None:
            if error is not None and not self.stop_sent:
                try:
                    stop_pub.put(wire.encode_event("stop", error, run=self.run_id, sender="orchestrator",
                                                   k=max(self.telemetry.rounds_logged, 0), level="error"))
                except zenoh.ZError:
                    pass
                self.stop_sent = True
                stop_deadline = time.monotonic() + 3.0
            if self.stop_sent and (time.monotonic() > stop_deadline or self._plant_gone(ready)):
                ended = self._await_end_event(0.5)
                break
            kind, item, ev = self._pump(0.1)
            if self.procs.restarts_due and not self.stop_sent:
                self.procs.restart_due()
            if error is None and (self.store_error or self.telemetry.store_error):
                error = self.store_error or self.telemetry.store_error
            if kind == "tel" or kind is None:  # (idle: the last batch's count shows, e.g. when paused)
                display.update_rounds(self.telemetry.rounds_logged, t_ready)
            elif kind == "key" and not self.stop_sent:
                self._on_key(item)
            elif kind == "control" and not self.stop_sent:
                self.send_control(*item)
            elif kind == "sig" and error is None:
                error = f"interrupted by {signal.Signals(item).name} after {self.telemetry.rounds_logged} logged rounds"
            if self.stop_sent:
                ended = self.end.first_abort()
                continue
            if error is not None:
                continue
            ended = self._confirmed_end(ready)
            if ended is None and ((kind == "left" and item == "plant") or self._plant_gone(ready)):
                # a plant that ends on its own sends its end event before its token leaves;
                # give that event a moment to come through (an end event already read,
                # the plant gone since, is the end: not a loss)
                ended = self._confirmed_end(ready) or self._await_end_event()
                if ended is None:
                    error = self.procs.lost_message("plant", self.telemetry.rounds_logged)
                    self.result.failed_process = "plant"
                break
            if ended is None:
                error = self._stalled(ready)
        return ended, error

    # ------------------------------------------------------------------ the teardown (in the order it runs)

    def _end_interaction(self) -> None:
        """The end time; the keys no longer steer; a second Ctrl-C no longer interrupts."""
        self._t_end = time.perf_counter()
        if self.key_control is not None:
            self.key_control.unbind()
        ignore_stop_signals()

    def _stop_processes(self) -> None:
        """Every process of ours (and the fork server) stopped; the events they still sent
        logged; the rejections written; the inbox closed."""
        self.procs.stop(failed=self.result.error is not None)
        if self.placed is not None:
            self.placed.stop(GRACE_FAILED_S if self.result.error is not None else GRACE_S)
        self._drain_events()
        self.rejects.flush(force=True)
        self.result.exit_codes = self.procs.exit_codes()
        if self.placed is not None:
            self.result.exit_codes.update(self.placed.exit_codes())
            for name, st in self.placed.stats().items():
                self.result.cpu_s.setdefault(name, st["cpu_s"])
                self.result.peak_rss_mb.setdefault(name, st["peak_rss_mb"])
        self.result.peak_rss_mb.setdefault("orchestrator", peak_rss_mb())
        self.inbox.close()

    def _close_feed(self) -> None:
        """The run ends once the monitor's backlog is in (or it takes none for 30 s)."""
        feed = self.feed
        if feed is None:
            return
        feed.close()
        if feed.stuck:
            self._log_line("orchestrator", "warning", f"the monitor took no telemetry for 30 s; "
                           f"{feed.backlog.items} batches not shown (the run's log has them all)")
        if feed.dropped:
            self._log_line("orchestrator", "warning", f"the monitor fell behind: {feed.dropped} "
                           f"telemetry batches were not shown (the run's log has them all)")

    def _close_files(self) -> None:
        """The store closed (a failed close is the run's error), the result's last fields,
        logs/distributed.json, events.log and health.jsonl."""
        t_end = self._t_end if self._t_end is not None else time.perf_counter()
        try:
            self.telemetry.writer.close()
        except StoreError as exc:
            self.result.error = self.result.error or str(exc)
        r = self.result
        r.rounds = self.telemetry.rounds_logged
        r.signal = self.signal_received
        r.wall_s = t_end - (self._t_ready if self._t_ready is not None else self._t_start)
        self._write_report()
        self.events.close()
        self.health.close()

    def _drain(self, ended: wire.Event) -> None:
        """Take in the telemetry batches the plant's end event says it sent (waiting up to
        DRAIN_S from the last batch that came: a backlog may still be on its way)."""
        want = claimed_batches(ended)
        if want is None or (ended.kind == "finished" and self.telemetry.final_logged):
            return
        deadline = time.monotonic() + DRAIN_S
        while self.telemetry.assembler.next_seq < want and time.monotonic() < deadline:
            seq = self.telemetry.assembler.next_seq
            self._pump(0.1)
            if self.telemetry.assembler.next_seq > seq:
                deadline = time.monotonic() + DRAIN_S  # still working through a backlog
        if self.telemetry.assembler.next_seq < want:
            self._log_line("orchestrator", "warning",
                           f"only {self.telemetry.assembler.next_seq} of {want} telemetry batches arrived")

    def _drain_events(self, quiet_s: float = 0.1) -> None:
        """Log the events still in flight from children that have just exited."""
        deadline = time.monotonic() + 2.0  # a flood must not keep this going
        while time.monotonic() < deadline:
            try:
                gate, key, item = self.inbox.get(timeout=quiet_s)
            except queue.Empty:
                return
            if gate is self.ev_gate:
                self._handle_event((key, item))
            else:
                self._log_presence(key, item)  # every process's leave is logged, not only the first's

    def _plant_gone(self, ready: Readiness) -> bool:
        gone = self.procs.gone("plant")
        if gone is not None:
            return gone
        with ready.cond:
            return "plant" not in ready.present

    def _confirmed_end(self, ready: Readiness) -> wire.Event | None:
        t = self.telemetry
        return self.end.confirmed(last_k=t.last_k, rounds_logged=t.rounds_logged, final_logged=t.final_logged,
                                  plant_gone=lambda: self._plant_gone(ready))

    def _await_end_event(self, wait_s: float = 1.0) -> wire.Event | None:
        """The plant's finished/abort event, if it arrives within ``wait_s`` of the last
        message taken in: a backlog of telemetry queued ahead of it (a monitor slower than
        the run) is worked through first, however long that takes.  A claim that stands —
        a 'finished' with the final record logged, an 'abort' no logged round has gone
        past — ends the wait at once; one that does not yet (a forged 'finished' read
        before the plant's own, which is still queued behind its last telemetry) is
        returned only when nothing more comes within ``wait_s``."""
        deadline = time.monotonic() + wait_s
        while True:
            ev = self.end.standing(last_k=self.telemetry.last_k, final_logged=self.telemetry.final_logged)
            if ev is not None:
                return ev
            if time.monotonic() >= deadline:
                return self.end.last()
            kind, _, _ = self._pump(0.05)
            if kind == "tel":
                deadline = time.monotonic() + wait_s

    def _pump(self, timeout_s: float):
        """Take one queued message (waiting up to ``timeout_s``) and do what every phase
        does with it: telemetry is logged, an event decoded and logged (an end event on
        event/plant becomes a claim), a join or a leave written to events.log.  Returns
        ``(kind, item, event)``: ``event`` the decoded event or None, ``kind`` None if
        nothing came."""
        try:
            gate, key, item = self.inbox.get(timeout=timeout_s)
        except queue.Empty:
            self._tick()
            return None, None, None
        ev = None
        if gate is self.tel_gate:
            kind = "tel"
            self.telemetry.handle(item)
        elif gate is self.ev_gate:
            kind = "ev"
            ev = self._handle_event((key, item))
            if ev is not None and ev.sender == "plant" and ev.kind in ("finished", "abort"):
                self.end.add(ev, self.telemetry.rounds_logged)
        else:
            kind = key
            self._log_presence(kind, item)
        if self.rejects.due() or (self.health is not None and self.health.due()):
            self._tick()
        return kind, item, ev

    def _log_presence(self, kind: str, name) -> None:
        if self.events is not None:
            self.events.presence(kind, name)

    # ------------------------------------------------------------------ the verdict

    def _verdict(self, error: str | None, ended: wire.Event | None) -> str | None:
        """The run's error, or None when it is ok (module docstring): every planned round
        and the final record logged, a 'finished' from event/plant, the telemetry whole."""
        if error is None and ended is not None and ended.kind == "abort":
            error = ended.text
            self.result.failed_process = ended.who
            if self.forged_stops and not self.stop_sent and "stopped by the orchestrator" in ended.text:
                error = (f"the plant was stopped by a 'stop' on event/orchestrator that this orchestrator did not "
                         f"send (forged): {ended.text}")
                self.result.failed_process = None
        if self.signal_received is not None and ended is not None and ended.kind == "abort":
            error = f"interrupted by {signal.Signals(self.signal_received).name} during round {ended.k}"
        error = self._with_cause(error)
        problems = self.telemetry.verdict_problems(ended, error)
        self.result.outages = self.telemetry.outages()
        if self.tolerant and ended is not None and ended.kind == "finished":
            late = ended.stats.get("late_answers")
            if isinstance(late, list) and len(late) == self.sc.n_followers and all(type(x) is int for x in late):
                self.result.late_answers = late
        self.result.integrity = {
            **self.telemetry.integrity(claimed_batches(ended)),
            "refuted_end_events": list(self.end.refuted), "forged_stops": list(self.forged_stops),
            "end_events": self.end.texts(), "rejected_by_orchestrator": self.rejects.total,
        }
        if not problems:
            return error
        return "; ".join(([error] if error else []) + problems)

    def _stalled(self, ready: Readiness) -> str | None:
        """The watchdog on round progress: None while rounds are being logged; once none has
        been for runtime.round_timeout_s + WATCHDOG_MARGIN_S (the plant's own watchdog would
        have reported by then), what is known of the cause."""
        quiet = time.monotonic() - self._last_progress
        timeout = float(self.sc.runtime.round_timeout_s)
        if self.steer.paused_asked:
            return None  # paused as asked: no round is due (a process that leaves still ends the run)
        paced = self.steer.paced_round_s()
        if quiet <= timeout + WATCHDOG_MARGIN_S + paced:
            return None
        last = self.telemetry.last_k
        head = (f"no round logged for {quiet:.1f} s (" + (f"the last was round {last}" if last >= 0 else "none yet")
                + f"; runtime.round_timeout_s = {timeout:g} s"
                + (f", pace {_pace_text(self.steer.pace)}" if paced else "")
                + ") and no timeout reported by the plant")
        causes, others = [], []
        cause = self.steer.hold_cause()
        if cause is not None:  # the plant says it is paused, and not as this orchestrator asked
            self.result.failed_process = None
            return f"{head}: {cause}"
        causes += self.steer.foreign[-2:]  # e.g. a forged pace that holds every round back
        plant = self.children.get("plant")
        if self.procs.stopped("plant"):
            causes.append("the plant's process is stopped (SIGSTOP or a debugger)")
        said = plant.last_error_line() if plant is not None else ""
        if "blocked for" in said:
            causes.append(f"the plant says: {said}")
        with ready.cond:
            present = set(ready.present)
        for name in self.names:
            if name != "plant" and self.procs.stopped(name):
                others.append((name, f"{name}'s process is stopped (SIGSTOP or a debugger)"))
            elif name not in present:
                (causes.append if name == "plant" else others.append)(
                    "the plant's liveliness token is gone" if name == "plant"
                    else (name, f"{name}'s liveliness token is gone"))
        if not causes and not others:
            causes.append("the plant is alive (liveliness token present) but neither advances nor reports")
        self.result.failed_process = "plant" if causes else others[0][0]
        causes += [text for _, text in others]
        return f"{head}: {'; '.join(causes)}"

    def _with_cause(self, error: str | None) -> str | None:
        """The run's error, with the failed process's own last error line when it sent one
        (e.g. "agent-3 exited ... — agent-3: cannot take part in this run: ...")."""
        who = self.result.failed_process
        cause = self.last_error.get(who) if who else None
        if self.placed is not None and who:
            self.placed.tick(force=True)  # (its worker gone by now, perhaps: the message says so)
        where = self.placed.where(who) if self.placed is not None and who else None
        if error is not None and where and where not in error:
            error = f"{error} [{who} placed on {where}]"
        if error is None or not cause or cause in error:
            return error
        return f"{error} — {who}: {cause}"

    def _write_report(self) -> None:
        r = self.result
        report = {
            "run_id": self.run_id, "error": r.error, "failed_process": r.failed_process,
            "rounds_logged": r.rounds, "final_logged": self.telemetry.final_logged,
            "wall_s": r.wall_s, "loop_s": r.loop_s, "warm_loop_s": r.warm_loop_s, "startup_s": r.startup_s,
            "exit_codes": r.exit_codes, "peak_rss_mb": r.peak_rss_mb, "rejected": r.rejected, "cpu_s": r.cpu_s,
            "integrity": r.integrity,
            "outages": r.outages, "late_answers": r.late_answers, "restarts": r.restarts,
            "processes": {**{n: {"pid": c.pid, "cmd": c.cmd} for n, c in self.children.items()},
                          **(self.placed.report() if self.placed is not None else {})},
            **self.net.report(),
        }
        try:
            (self.run_dir / "logs" / "distributed.json").write_text(json.dumps(report, indent=2))
        except OSError:
            pass

    # ------------------------------------------------------------------ signals

    def _install_signals(self):
        if threading.current_thread() is not threading.main_thread():
            return None
        return {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}

    def _restore_signals(self, old) -> None:
        if old:
            for s, h in old.items():
                signal.signal(s, h)


def _pace_text(pace) -> str:
    from zflock.core.pacing import pace_text

    return pace_text(pace)


def run_distributed(sc, run_dir: Path, run_id: str, meta: dict, **kw) -> DistributedResult:
    """Run ``sc`` as separate processes into ``run_dir`` (see ``DistributedRun``)."""
    return DistributedRun(sc, run_dir, run_id, meta, **kw).run()


_MonitorFeed = MonitorFeed  # the name tests and older code use
_Claim = Claim  # the name tests use
