"""The distributed run: launch the plant, the leader and one OS process per follower,
collect their telemetry and logs over Zenoh, and stop every process it started.

Topology (peers in Zenoh's default peer_to_peer routing do not forward between other
peers, so whoever must talk is linked directly):

            ┌──────────── orchestrator (listens O) ────────────┐
            │ telemetry, events, liveliness        events, liveliness
          plant (listens P, connects O) ── meas/ctrl, leader/req/state ── agent-i, leader
                                                          (connect P and O)

Sequence:
1. the orchestrator opens its session (listening on O), subscribes to ``telemetry`` and
   ``event``, watches liveliness, and declares ``alive/orchestrator/0``;
2. it starts the plant (``--listen P --connect O``), the leader and the followers
   (``--connect P --connect O``), each in its own session/process group, stdout and
   stderr to ``logs/<name>.out|err``, the resolved scenario file from the run directory;
3. every child declares its liveliness token once its publishers are matched; the plant
   starts round 0 once it sees every token (and announces ``ready``);
4. telemetry batches are validated and their records handed to the run's store writer
   (orchestrator/runlog.py) as they arrive, and to the monitor through a queue and thread
   of its own (a slow viewer queues or loses its own data, never the run's log); every
   event goes to ``logs/events.log`` (and the monitor); a disk error ends the run like any
   failure;
5. the plant's ``finished`` or ``abort`` event ends the run; the orchestrator waits for
   the batches the event counts, lets the children exit, then terminates whatever is left.

SIGINT / SIGTERM on the orchestrator sends the plant a ``stop`` and ends the same way.

Lost followers (``runtime.on_follower_loss`` "drift" / "restart", plant/process.py): the
run goes on.  Its outages are read from the telemetry itself — every record of such a run
carries ``answered`` (zflock/core/outages.py ``OutageTracker``) — and must equal the
outages the plant's ``finished`` lists, else the run is not ok.  Under "restart" the
plant's warning that follower i is lost (``stats.outage``) makes the orchestrator kill
what is left of its process (a frozen one) and start it again with ``--rejoin`` after
``runtime.restart_backoff_s`` (doubled for each further restart of it), at most
``runtime.restart_attempts`` times per follower; the new process uses the same
certificate and key (issued for its name at the start) and the fork server if there is one.
A child that exits early, or a plant that vanishes, ends the run with a message naming it.

The verdict cannot be faked by a message (issue 9).  With ``--security off`` any process
that reaches a listener can publish on any key, so an end event on ``event/plant`` is a
*claim*, checked against what the orchestrator sees:

* the run is ``ok`` only if the plant's ``finished`` came on ``event/plant``, every planned
  round and the final record were logged, and the telemetry is whole — no batch lost, no
  two different versions of one (``wire.TelemetryAssembler``), records in round order;
  otherwise the error names what is missing ("the plant reported 'finished' after 301 of
  6000 rounds, but 301 of 6000 rounds were logged ...");
* a ``finished`` ends the run only once the final record is in (or the plant is gone); an
  ``abort`` only once the plant is gone, or ``CLAIM_CONFIRM_S`` have passed with no round
  logged since — an abort after which rounds go on being logged was not the plant's, and
  is reported and ignored;
* a ``stop`` on ``event/orchestrator`` is never this orchestrator's own (its publisher is
  remote-only), so a plant stopped by it is named as stopped by a forged stop;
* a watchdog on round progress: no round logged for ``runtime.round_timeout_s`` +
  ``WATCHDOG_MARGIN_S`` (the plant's own timeout would have reported by then) ends the run
  naming what it knows — the plant's process state, its last line on stderr (it reports
  a put it is stuck in), who has lost its liveliness token.

Pace, pause, step (``pace``, ``start_paused``; keys on a terminal, orchestrator/console.py):
the plant is given ``--pace`` / ``--start-paused`` and is steered with controls on
``control/plant`` (zflock/net/wire.py "control"; access control lets only this
orchestrator send them, only the plant receive them), each with the next sequence number.
The orchestrator keeps what it asked for: while it asked for a pause the watchdog gives
no stall verdict (a process that exits or loses its token still ends the run); paced, it
allows the paced round time too.  The plant says when it paused and resumed and which
control did it; a pause this orchestrator did not ask for (a forged control with
``--security off``) is named by the watchdog once the quiet time passes its limit.

Health: once a second (``_tick``) a sample (orchestrator/health.py) — the plant's latest
"health" event, which is not written to events.log, with the CPU and memory of every local
process, the monitor's backlog and every process's rejections — goes to
``logs/health.jsonl`` and to the monitor (``monitor.health(sample)``, in its feed's thread).

Inbound messages go through an ``Inbox`` (zflock/net/inbox.py): size and header checked in
the Zenoh callback, bounded per key, rejections counted per reason and written to
events.log at most once per reason per second; a process's own events are limited to
``EVENT_LINES_PER_S`` lines a second in events.log, and every text there is printable
(``wire.printable``) under the sender named by the key, not by the message.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterable

import zenoh

from orchestrator.health import HEALTH_S, HealthLog, ProcessSampler, call_health, kernels_in_use, make_sample
from orchestrator.procgroup import lower_this_thread, signal_groups, stop_groups
from orchestrator.progress import RunProgress
from orchestrator.runlog import RunLogWriter, StoreError
from zflock.core.outages import ANSWERED_KEY, OutageTracker, records_answered
from zflock.net import wire
from zflock.net.inbox import Backlog, Gate, Inbox, RejectLog

if TYPE_CHECKING:
    from orchestrator.forkserver import ForkedProcess
from zflock.net.keys import RunKeys, check_run_id
from zflock.net.roleproc import ignore_stop_signals, peak_rss_mb
from zflock.net.security import MONITOR, Identity, RunCredentials, SecurityError, listener_sans
from zflock.net.transport import (
    ACCEPT_MARGIN, Readiness, TransportError, ZenohOptions, child_env, free_port, loopback, name_order, open_session,
)
from zflock.errors import RunError

BLOCK = zenoh.CongestionControl.BLOCK
GRACE_S = 5.0  # children's time to exit on their own after the run ends
GRACE_FAILED_S = 1.5  # ... after a failed run (a frozen child will not exit by itself)
DRAIN_S = 10.0  # time to wait for the telemetry batches an end event announces (from the last batch taken in)
CLAIM_CONFIRM_S = 2.0  # an abort claim stands once the plant is gone, or this long after it with no round logged
WATCHDOG_MARGIN_S = 2.0  # beyond runtime.round_timeout_s: no round logged for that long and the run is stuck
EVENT_LINES_PER_S = 100  # events.log lines per sender per second; beyond, counted
MONITOR_BACKLOG = 2048  # telemetry batches waiting for the monitor; beyond, the monitor skips (and counts) them
MONITOR_BACKLOG_BYTES = 128 * 2**20  # and the most bytes of their arrays (a batch at N = 64 is megabytes)


class DistributedError(RunError):
    """The distributed run could not be set up (one line, for the CLI)."""


@dataclass
class Child:
    name: str
    cmd: list[str]
    popen: "subprocess.Popen | ForkedProcess"  # ForkedProcess: a child of orchestrator/forkserver.py
    out_path: Path
    err_path: Path

    @property
    def pid(self) -> int:
        return self.popen.pid

    def last_error_line(self) -> str:
        """The last line of the child's stderr, if it reports an error."""
        try:
            lines = [ln.strip() for ln in self.err_path.read_text(errors="replace").splitlines() if ln.strip()]
        except OSError:
            return ""
        if not lines:
            return ""
        last = lines[-1]
        return last[:300] if ("error" in last.lower() or "exception" in last.lower() or ": " in last
                              and not last[:2].isdigit()) else ""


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


def _endpoint_for_children(endpoint: str) -> str:
    """Children on this host reach a wildcard listener through loopback."""
    for wild, local in (("0.0.0.0", "127.0.0.1"), ("[::]", "[::1]")):
        if f"/{wild}:" in endpoint:
            return endpoint.replace(f"/{wild}:", f"/{local}:")
    return endpoint


class DistributedRun:
    """One distributed run.  ``external`` names processes started by hand elsewhere (the
    run waits for their liveliness tokens); ``plant_listen`` / ``opts.listen`` fix the
    plant's and the orchestrator's endpoints (default: free loopback ports);
    ``on_round(run, rounds_logged)`` is called after every telemetry batch."""

    def __init__(self, sc, run_dir: Path, run_id: str, meta: dict, *, monitor=None, progress: bool = True,
                 opts: ZenohOptions | None = None, plant_listen: Iterable[str] = (),
                 external: Iterable[str] = (), on_round: Callable[["DistributedRun", int], None] | None = None,
                 also_connect: Iterable[str] = (),
                 forkserver: bool = True, security: bool = True, tls_sans: Iterable[str] = (),
                 bundles: Path | None = None, pace: float | None = None, start_paused: bool = False,
                 control=None):
        self.sc = sc
        self.run_dir = Path(run_dir)
        self.run_id = check_run_id(run_id)
        self.keys = RunKeys(run_id)
        self.meta = meta
        self.monitor = monitor
        self.progress = progress
        self.opts = opts or ZenohOptions()
        if self.opts.accept_pending is None:  # every process of the run dials this one (transport.ACCEPT_MARGIN)
            self.opts = dataclasses.replace(self.opts, accept_pending=sc.n_followers + ACCEPT_MARGIN)
        self.plant_listen = tuple(plant_listen)
        self.external = set(external)
        self.on_round = on_round
        self.python = sys.executable
        self.also_connect = tuple(also_connect)  # more endpoints every launched child connects to (taps, tests)
        self.use_forkserver = bool(forkserver) and hasattr(os, "fork")  # orchestrator/forkserver.py
        self.forkserver = None
        self.dims = wire.Dims.of(sc)
        self.rounds_planned = sc.rounds  # (a property computed on each use: read per record)
        self.limits = wire.Limits.of(sc, run_id)
        self.children: dict[str, Child] = {}
        self._launch_args: dict[str, tuple] = {}  # name -> _launch's (module, extra, endpoints), to start it again
        self.rejects = RejectLog(self._report_rejects)
        self.inbox = Inbox(self.rejects)
        self.tel_gate = Gate("telemetry", key=self.keys.telemetry, max_bytes=self.limits.telemetry, capacity=8192,
                             prefixes=(wire.header_prefix("telemetry", run_id),),
                             explain=lambda d: wire.explain_header(d, "telemetry", run_id))
        self.ev_gate = Gate("events", max_bytes=self.limits.event, capacity=1024,
                            prefixes=(wire.header_prefix("event", run_id),),
                            explain=lambda d: wire.explain_header(d, "event", run_id))
        self.assembler = wire.TelemetryAssembler(max_parts=self.limits.telemetry_parts,
                                                 max_records=self.limits.telemetry_records)
        self.rounds_logged = 0
        self.last_k = -1  # the last round logged
        self.last_error: dict[str, str] = {}  # process name -> its last error event
        self.final_logged = False
        self.signal_received: int | None = None
        self._joined: set[str] = set()  # processes whose join is in events.log
        self.claims: list[_Claim] = []  # end events on event/plant, not yet confirmed or refuted
        self.refuted: list[str] = []  # end events on event/plant that the run went on after (forged)
        self.forged_stops: list[str] = []  # texts of stops on event/orchestrator (never this orchestrator's)
        self.stop_sent = False
        self.record_problems: list[str] = []
        self._conflicts_logged = 0
        self._last_progress = time.monotonic()
        self._events_seen: deque[bytes] = deque(maxlen=4096)  # digests of the events taken, to drop replays
        self._events_seen_set: set[bytes] = set()
        self._ev_lines: dict[str, int] = {}  # sender -> lines this second
        self._ev_suppressed: dict[str, int] = {}
        self._ev_window_t0 = time.monotonic()
        self.feed: _MonitorFeed | None = None
        self._events_file = None
        self.store_error: str | None = None  # the first disk error (store or events.log): it ends the run
        self.result = DistributedResult(wall_s=0.0, error=None)
        self.tolerant = records_answered(sc.runtime.on_follower_loss)
        self.outage_tracker = OutageTracker(sc.n_followers)
        self.retired: list[Child] = []  # processes of followers that were started again
        self._restart_due: dict[int, float] = {}  # follower -> when to start it again
        self._restarts: dict[int, int] = {}  # follower -> restarts so far
        # pace and pause (module docstring): what this orchestrator asked for, and what the plant says
        from zflock.core.pacing import check_pace

        self.pace = check_pace(pace)
        self.paused_asked = bool(start_paused)  # this orchestrator wants the plant paused
        self.key_control = control  # orchestrator/console.py RunControl: the keys, bound once the rounds begin
        self._control_pub = None
        self._control_seq = 0
        self._controls_sent: dict[int, str] = {}  # seq -> cmd of every control sent
        self.plant_paused: dict | None = None  # the plant's last "paused" stats while it says it is paused
        self.plant_health: dict | None = None  # the plant's last "health" stats
        self.foreign_controls: list[str] = []  # what the plant says controls this orchestrator did not send did
        self.display: RunProgress | None = None
        self._t_ready: float | None = None
        self._health_due = 0.0
        self.health_log: HealthLog | None = None
        self._procs = ProcessSampler()
        self._kernels = kernels_in_use()
        self.health_samples = 0
        names = ["plant", "leader"] + [f"agent-{i}" for i in range(1, sc.n_followers + 1)]
        unknown = self.external - set(names) - {MONITOR}
        if unknown:
            raise DistributedError(f"--external {', '.join(sorted(unknown))}: not a process of this run "
                                   f"(plant, leader, agent-1..agent-{sc.n_followers}, or monitor)")
        self.names = names  # the processes the run waits for (a monitor only reads: it is not waited for)
        self.bundle_names = sorted(self.external, key=name_order)  # each gets a certificate bundle
        self.external.discard(MONITOR)
        self.security = bool(security)
        self.scheme = "tls" if self.security else "tcp"
        self.tls_sans = tuple(tls_sans)
        self.bundles = Path(bundles) if bundles is not None else None
        self.credentials = None  # zflock/net/security.RunCredentials of a secured run
        if not self.security and (self.tls_sans or self.bundles is not None):
            raise DistributedError("--tls-san and --tls-bundles are for certificates: with --security off there are none")
        for what, eps in (("--listen", self.opts.listen), ("--plant-listen", self.plant_listen),
                          ("--connect", self.opts.connect)):
            for ep in eps:
                if not ep.startswith(self.scheme + "/"):
                    raise DistributedError(
                        f"{what} {ep}: with --security {'on' if self.security else 'off'} the endpoints are "
                        f"{self.scheme}/HOST:PORT" + (" (or run with --security off)" if self.security else ""))

    # ------------------------------------------------------------------ callbacks (other threads)

    def _on_leave(self, name: str) -> None:
        self.inbox.put("left", name)

    def _on_join(self, name: str) -> None:
        self.inbox.put("joined", name)

    def _on_signal(self, signum, _frame) -> None:
        self.signal_received = signum
        self.inbox.put("sig", signum)

    # ------------------------------------------------------------------ launching

    def _launch(self, name: str, module: str, extra: list[str], endpoints: ZenohOptions) -> None:
        self._launch_all([(name, module, extra, endpoints)])

    def _launch_all(self, specs: list[tuple[str, str, list[str], ZenohOptions]], together: bool = False) -> None:
        """Start each ``(name, module, extra flags, endpoints)``: forked by the fork server,
        all asked for in one request (it forks them back to back; with ``together`` none
        runs before all are forked), or — without it, or for any it could not start — as
        fresh interpreters."""
        logs = self.run_dir / "logs"
        planned = []
        for name, module, extra, endpoints in specs:
            cmd = [self.python, "-m", module, "--run", self.run_id, "--scenario", str(self.scenario_path)] + extra
            cmd += endpoints.cli_args()
            planned.append((name, module, extra, endpoints, cmd, logs / f"{name}.out", logs / f"{name}.err"))
        forked = {}
        if self.use_forkserver:
            from orchestrator.forkserver import ForkServer, ForkServerError

            try:
                if self.forkserver is None:
                    self.forkserver = ForkServer(self.run_id, self.env, self.python, logs / "forkserver.err")
                    if self.credentials is not None:
                        self.forkserver.remove_at_exit(self.credentials.private_paths)
                got = self.forkserver.spawn_many([(name, f"{module}.process", cmd[3:], out_path, err_path)
                                                  for name, module, _, _, cmd, out_path, err_path in planned],
                                                 together=together)
            except ForkServerError as exc:
                got = {name: exc for name, *_ in planned}
            failed = [g for g in got.values() if isinstance(g, ForkServerError)]
            if failed:
                self._log_line("orchestrator", "warning", f"{failed[0]}; starting processes without it")
                self.use_forkserver = False
            forked = {name: g for name, g in got.items() if not isinstance(g, ForkServerError)}
        for name, module, extra, endpoints, cmd, out_path, err_path in planned:
            p = forked.get(name)
            if p is None:
                with open(out_path, "wb") as out, open(err_path, "wb") as err:
                    p = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=err, env=self.env,
                                         start_new_session=True, close_fds=True)
            self.children[name] = Child(name, cmd, p, out_path, err_path)
            self._launch_args[name] = (module, extra, endpoints)

    # ------------------------------------------------------------------ lost followers

    def _on_outage(self, outage) -> None:
        """The plant lost a follower (its warning's ``stats.outage``): under "restart",
        plan to start it again (bounded attempts, back-off)."""
        if self.sc.runtime.on_follower_loss != "restart" or not isinstance(outage, dict):
            return
        i = outage.get("follower")
        name = f"agent-{i}"
        if type(i) is not int or name not in self._launch_args or i in self._restart_due:
            return
        done = self._restarts.get(i, 0)
        rt = self.sc.runtime
        if done >= rt.restart_attempts:
            self._log_line("orchestrator", "warning", f"{name} lost again: not restarted ({done} of "
                           f"runtime.restart_attempts = {rt.restart_attempts} restarts used); it drifts")
            return
        wait_s = rt.restart_backoff_s * 2 ** done
        self._restart_due[i] = time.monotonic() + wait_s
        self._log_line("orchestrator", "info", f"{name} lost: restarting it in {wait_s:g} s "
                       f"(restart {done + 1} of {rt.restart_attempts})")

    def _restart_due_followers(self) -> None:
        """Start again the followers whose back-off is over: what is left of the old
        process (a frozen one) is killed first."""
        if not self._restart_due:
            return
        now = time.monotonic()
        for i in [i for i, t in self._restart_due.items() if t <= now]:
            del self._restart_due[i]
            name = f"agent-{i}"
            old = self.children.get(name)
            if old is not None:
                signal_groups([old.popen], signal.SIGKILL, 2.0)
                self.retired.append(old)
            module, extra, endpoints = self._launch_args[name]
            logs = self.run_dir / "logs"
            n = self._restarts[i] = self._restarts.get(i, 0) + 1
            for suffix in ("out", "err"):  # the old process's logs stay, renamed
                path = logs / f"{name}.{suffix}"
                if path.exists():
                    path.replace(logs / f"{name}.{n - 1}.{suffix}")
            extra = [*extra, "--rejoin"] if "--rejoin" not in extra else extra
            try:
                self._launch(name, module, extra, endpoints)
            except OSError as exc:
                self._log_line("orchestrator", "error", f"cannot start {name} again: {exc}")
                continue
            self.result.restarts[name] = n
            try:
                (logs / "processes.json").write_text(json.dumps(
                    {nm: {"pid": c.pid, "cmd": c.cmd} for nm, c in self.children.items()}, indent=1) + "\n")
            except OSError:
                pass
            self._log_line("orchestrator", "info", f"started {name} again (pid {self.children[name].pid}, "
                           f"--rejoin; restart {n} of {self.sc.runtime.restart_attempts})")

    def _issue_credentials(self) -> None:
        """The run's CA and a certificate for every process (zflock/net/security.py):
        certificates into the run directory, keys into a private directory, a bundle for
        each external process; the orchestrator's own session uses its certificate."""
        names = [n for n in self.names if n not in self.external] + ["orchestrator"]
        sans = listener_sans(list(self.opts.listen) + list(self.plant_listen), self.tls_sans)
        t0 = time.perf_counter()
        try:
            self.credentials = RunCredentials(self.run_id, names, cert_dir=self.run_dir / "certs",
                                              external=self.bundle_names, sans=sans, bundles=self.bundles)
        except SecurityError as exc:
            raise DistributedError(str(exc)) from None
        self.result.credentials_s = time.perf_counter() - t0
        self.opts = dataclasses.replace(self.opts, tls_dir=self.credentials.key_dir,
                                        identity=Identity("orchestrator", self.run_id, self.sc.n_followers))
        self._log_line("orchestrator", "info",
                       f"{len(names) + len(self.bundle_names)} certificates of the run's own CA in "
                       f"{self.result.credentials_s * 1000:.0f} ms (certs/; names for the listeners: {', '.join(sans)})")
        for name, where in self.credentials.bundle_dirs.items():
            text = (f"certificate bundle for {name}: {where} — copy it to the host that runs {name} and give "
                    f"it as --tls-dir (it is removed when the run ends)")
            self._log_line("orchestrator", "info", text)
            print(f"zflock: {text}", file=sys.stderr, flush=True)

    def _open_session(self) -> zenoh.Session:
        if self.opts.listen:
            self.my_listen = list(self.opts.listen)
            return open_session(self.opts)
        for attempt in range(3):  # a free port can be taken between the probe and the bind
            self.my_listen = [loopback(free_port(), self.scheme)]
            try:
                return open_session(self.opts.with_endpoints(listen=self.my_listen))
            except TransportError as exc:
                if "address already in use" not in str(exc) or attempt == 2:
                    raise
        raise AssertionError("unreachable")

    # ------------------------------------------------------------------ telemetry and events

    def _handle_telemetry(self, payload: bytes, writer) -> None:
        try:
            part = wire.decode_telemetry_part(payload, run=self.run_id)
            batches = self.assembler.feed(part)
        except wire.WireError as exc:
            self.rejects.note(self.keys.telemetry, str(exc), payload)
            return
        self._log_conflicts()
        for _seq, packed in batches:
            self._take_batch(packed, writer)

    def _log_conflicts(self) -> None:
        conflicts = self.assembler.conflicts
        while self._conflicts_logged < len(conflicts):
            self._log_line("orchestrator", "error", f"telemetry: {conflicts[self._conflicts_logged]} — a process "
                           "other than the plant publishes on its key (nothing authenticates senders with "
                           "--security off); the run cannot be reported ok")
            self._conflicts_logged += 1

    def _take_batch(self, packed: list[bytes], writer) -> None:
        """Log a released batch's records, in round order; a record out of order is kept out
        of the log and counted against the verdict."""
        records = []
        rounds = self.rounds_planned
        columns: dict = {}  # the batch's arrays, one block per quantity (when each record decoded compiled)
        decoded = wire.unpack_records(packed, self.dims, columns)
        for rec in decoded:  # each a dict, or the WireError it raised
            if type(rec) is not dict:
                self.rejects.note(self.keys.telemetry, f"a record of a telemetry batch: {rec}")
                self._record_problem(f"a telemetry record did not decode ({rec})")
                continue
            k, final = rec["k"], rec["final"]
            want = self.last_k + 1 if not self.final_logged else None
            if final and (want is None or k != want or k != rounds):
                self._record_problem(f"a final record for round {k} where round {want} was next "
                                     f"(the run has {rounds} rounds)")
                continue
            if not final and (want is None or k < want or k >= rounds):
                self._record_problem(f"a record for round {k} where round {want} was next")
                continue
            if not final and k > want:
                self._record_problem(f"rounds {want}..{k - 1} missing from the telemetry")
            if self.tolerant and not final:
                answered = rec.get(ANSWERED_KEY)
                if answered is None:
                    self._record_problem(f"the record of round {k} has no '{ANSWERED_KEY}' (the run's "
                                         f"runtime.on_follower_loss is {self.sc.runtime.on_follower_loss!r})")
                    continue
                self.outage_tracker.feed(k, answered)
            records.append(rec)
            self.last_k = k
            if final:
                self.final_logged = True
            else:
                self.rounds_logged += 1
        if records:
            try:
                # the batch's rows in one copy per quantity (from the decoder's blocks if every record was taken)
                writer.write_many(records, columns if len(records) == len(decoded) else None)
            except StoreError as exc:  # a full disk: the run stops (the rounds loop reads store_error)
                self.store_error = self.store_error or str(exc)
            self._last_progress = time.monotonic()
            if self.feed is not None:
                self.feed.records(records)
        if self.on_round is not None:
            self.on_round(self, self.rounds_logged)

    def _record_problem(self, text: str) -> None:
        if len(self.record_problems) < 20:
            self.record_problems.append(text)
            self._log_line("orchestrator", "error", f"telemetry: {text}")

    def _log_line(self, sender: str, level: str, text: str) -> None:
        text = wire.printable(text)
        line = f"{time.strftime('%H:%M:%S')} [{wire.printable(sender)}] {level}: {text}\n"
        if self._events_file is not None:
            try:
                self._events_file.write(line)
                self._events_file.flush()
            except OSError as exc:  # a full disk: no more events.log, and the run stops
                self._events_file = None
                self.store_error = self.store_error or f"cannot write {self.run_dir / 'logs' / 'events.log'}: {exc.strerror}"
        if self.feed is not None:  # events are few (joins, leaves, rejections, the end): rate-limited below
            self.feed.event(f"[{sender}] {text}", level)

    def _report_rejects(self, text: str, total: int) -> None:
        self._log_line("orchestrator", "warning", text)

    def _handle_event(self, item: tuple[str, bytes]):
        """An event, its sender taken from the key it came on (``event/<name>``: only
        ``<name>`` may publish there) and checked against the message's own field."""
        key, payload = item
        sender = self.keys.name_of_event(key)
        try:
            if sender is None:
                raise wire.WireError(f"{key!r} is not a process's event key")
            ev = wire.decode_event(payload, run=self.run_id, sender=sender)
        except wire.WireError as exc:
            self.rejects.note(key, str(exc), payload)
            return None
        digest = hashlib.blake2b(payload, digest_size=16).digest()
        if digest in self._events_seen_set:
            self.rejects.note(key, "an exact copy of an event already taken (a replay)", payload)
            return None
        if len(self._events_seen) == self._events_seen.maxlen:
            self._events_seen_set.discard(self._events_seen[0])
        self._events_seen.append(digest)
        self._events_seen_set.add(digest)
        if sender == "orchestrator":  # never this orchestrator's own: its publisher is remote-only
            if len(self.forged_stops) < 20:
                self.forged_stops.append(ev.text)
                self._log_line("orchestrator", "warning",
                               f"a '{ev.kind}' on {key} that this orchestrator did not send ({ev.text!r}): another "
                               "process publishes as the orchestrator (nothing authenticates senders with "
                               "--security off)")
            return None
        if ev.kind == "health":  # once a second, for the health samples; not for events.log
            if sender == "plant":
                self.plant_health = ev.stats
            else:
                self.rejects.note(key, f"a 'health' event from {sender} (only the plant's are taken)", payload)
            return None
        if sender == "plant" and ev.kind == "ready":
            pace = (ev.stats or {}).get("pace")
            if pace is None or (type(pace) is float and math.isfinite(pace) and pace > 0):
                self.pace = pace  # the plant's own (one started by hand may have been given another --pace)
                if self.display is not None:
                    self.display.set_pace(pace)
            # the plant declares its token before it sends "ready", but the token's news
            # travels another way and can come second: the join goes first in events.log
            self._log_presence("joined", "plant")
        if ev.kind in ("log", "rejected") and not self._may_log(sender):
            pass
        else:
            self._log_line(sender, ev.level, ev.text)
        if ev.level == "error" and ev.sender != "plant":
            self.last_error[sender] = ev.text
        st = ev.stats or {}
        if sender == "plant" and ev.kind == "log" and "outage" in st:
            self._on_outage(st["outage"])
        if sender == "plant" and ev.kind == "log" and ("paused" in st or "pace" in st):
            self._on_plant_control(st)
        if isinstance(st.get("peak_rss_mb"), (int, float)):
            self.result.peak_rss_mb[sender] = float(st["peak_rss_mb"])
        if isinstance(st.get("cpu_s"), (int, float)):
            self.result.cpu_s[sender] = float(st["cpu_s"])
        if isinstance(st.get("rejected"), int):
            self.result.rejected[sender] = st["rejected"]
        return ev

    def _may_log(self, sender: str) -> bool:
        """At most EVENT_LINES_PER_S log lines a second from one sender in events.log."""
        n = self._ev_lines.get(sender, 0) + 1
        self._ev_lines[sender] = n
        if n <= EVENT_LINES_PER_S:
            return True
        self._ev_suppressed[sender] = self._ev_suppressed.get(sender, 0) + 1
        return False

    # ------------------------------------------------------------------ pace, pause, health

    def key(self, ch: str) -> None:
        """A key pressed on the terminal (orchestrator/console.py; any thread): acted on by
        the run's main thread."""
        self.inbox.put("key", ch)

    def control(self, cmd: str, value=None) -> None:
        """Send the plant a control (any thread; the run's main thread sends it): "pause",
        "resume", "step" (``value`` rounds), "pace" (``value`` × real time, or None)."""
        self.inbox.put("control", (cmd, value))

    def _rate(self) -> float | None:
        """How fast the run goes now, × real time (from the plant's health)."""
        h = self.plant_health
        rate = h.get("rounds_per_s") if h else None
        return None if not rate else rate * self.sc.dt_s

    def _on_key(self, ch: str) -> None:
        from orchestrator.console import actions_for_key

        for cmd, value in actions_for_key(ch, paused=self.paused_asked, pace=self.pace, rate=self._rate(),
                                          dt_s=self.sc.dt_s):
            self.send_control(cmd, value)

    def send_control(self, cmd: str, value=None) -> None:
        """A control to the plant, with the next sequence number; what it asks for is what
        the watchdog then expects (``_stalled``)."""
        if self._control_pub is None:
            return
        rounds = value if cmd == "step" else None
        pace = value if cmd == "pace" else None
        try:
            payload = wire.encode_control(cmd, run=self.run_id, seq=self._control_seq + 1, k=max(self.last_k, 0),
                                          rounds=rounds, pace=pace)
        except (wire.WireError, TypeError, ValueError) as exc:
            self._log_line("orchestrator", "warning", f"control {cmd} {value!r} not sent: {exc}")
            return
        self._control_seq += 1
        self._controls_sent[self._control_seq] = cmd
        if len(self._controls_sent) > 4096:  # (keys held down): the plant names the last few only
            del self._controls_sent[next(iter(self._controls_sent))]
        try:
            self._control_pub.put(payload)
        except zenoh.ZError as exc:
            self._log_line("orchestrator", "warning", f"control {cmd} not sent: {exc}")
            return
        if cmd == "pause" or cmd == "step":
            self.paused_asked = True
        elif cmd == "resume":
            self.paused_asked = False
        else:
            self.pace = pace
            if self.display is not None:
                self.display.set_pace(pace)
        self._last_progress = time.monotonic()  # the quiet time counts from what was asked last
        what = {"step": f"step {value} round{'s' if value != 1 else ''}", "pace": f"pace {_pace_text(pace)}"}.get(cmd, cmd)
        self._log_line("orchestrator", "info", f"asked the plant to {what} (control {self._control_seq})")

    def _on_plant_control(self, st: dict) -> None:
        """The plant says it paused, resumed or changed its pace, and which control did it."""
        by = st.get("control")
        seq = by.get("seq") if isinstance(by, dict) else None
        cmd = by.get("cmd") if isinstance(by, dict) else None
        k = st.get("k") if type(st.get("k")) is int else None
        ours = (type(seq) is int and self._controls_sent.get(seq) == cmd) or (cmd == "start" and seq == 0)
        if cmd == "start" and (self.key_control is None or not self.key_control.active) and not self.paused_asked:
            ours = False  # started paused by hand, and this orchestrator reads no keys that could resume it
        if "paused" in st:
            paused = st.get("paused") is True
            if paused:
                self.plant_paused = {"k": k, "control": by, "ours": ours}
                if ours and cmd == "start":
                    self.paused_asked = True  # a plant started paused by hand: the keys resume it
            else:
                self.plant_paused = None
            self._last_progress = time.monotonic()
            if self.display is not None:
                step = st.get("step")
                self.display.paused(k if paused else None, step if type(step) is int and step > 0 else 0)
        if "pace" in st and isinstance(st.get("pace"), (int, float, type(None))) and self.display is not None:
            self.display.set_pace(st.get("pace"))
        if not ours and by is not None:
            what = (f"paused at round {k}" if st.get("paused") is True else f"resumed at round {k}" if "paused" in st
                    else f"set to pace {_pace_text(st.get('pace'))} from round {k}")
            how = ("started paused (--start-paused by hand) and this orchestrator reads no keys to resume it "
                   "(stdin/stdout not a terminal)" if cmd == "start" else
                   f"by a control this orchestrator did not send (control {str(seq)[:20]}, {str(cmd)[:16]!r})")
            text = f"the plant says it was {what} {how}"
            if len(self.foreign_controls) < 20:
                self.foreign_controls.append(text)
            self._log_line("orchestrator", "warning", text + (" — another process publishes as the orchestrator "
                                                                "(nothing authenticates senders with --security off)"
                                                                if cmd != "start" else ""))

    def _health_sample(self) -> dict | None:
        """One health sample (orchestrator/health.py), or None before the rounds began."""
        if self._t_ready is None:
            return None
        h = self.plant_health or {}
        k = h.get("k", max(self.last_k, 0))
        pids = {name: c.pid for name, c in self.children.items() if c.popen.poll() is None}
        pids["orchestrator"] = os.getpid()
        rejected = dict(self.result.rejected)
        if "rejected" in h:
            rejected["plant"] = h["rejected"]
        rejected["orchestrator"] = self.rejects.total
        return make_sample(
            k=k, t=h.get("t", k * self.sc.dt_s), wall_s=time.perf_counter() - self._t_ready,
            rounds_per_s=h.get("rounds_per_s"), round_ms_p50=h.get("round_ms_p50"), round_ms_p99=h.get("round_ms_p99"),
            paused=h.get("paused", self.paused_asked), pace=h.get("pace", self.pace),
            telemetry_waiting=h.get("telemetry_waiting"),
            monitor_waiting=self.feed.backlog.items if self.feed is not None else None,
            rejected=rejected, processes=self._procs.sample(pids), kernels=self._kernels)

    def _health_tick(self) -> None:
        self._health_due = time.monotonic() + HEALTH_S
        sample = self._health_sample()
        if sample is None:
            return
        self.health_samples += 1
        log = self.health_log
        if log is not None:
            log.write(sample)
            if log.error is not None and log.samples >= 0:
                self._log_line("orchestrator", "warning", f"{log.error}: no more health samples are written")
                log.samples = -1 << 62  # (said once)
        if self.feed is not None:
            self.feed.health(sample)

    def _tick(self) -> None:
        """Once a second: the rejections and the events not shown; a health sample."""
        self.rejects.flush()
        now = time.monotonic()
        if self._t_ready is not None and now >= self._health_due:
            self._health_tick()
        if now - self._ev_window_t0 >= 1.0:
            for sender, count in self._ev_suppressed.items():
                self._log_line("orchestrator", "warning",
                               f"{count} more events from {sender} in the last {now - self._ev_window_t0:.1f} s "
                               f"not shown (more than {EVENT_LINES_PER_S} a second)")
            self._ev_lines.clear()
            self._ev_suppressed.clear()
            self._ev_window_t0 = now
        if self.feed is not None and self.feed.failed is not None:
            exc, self.feed = self.feed.failed, None
            self._log_line("orchestrator", "warning", f"monitor failed, disabled: {type(exc).__name__}: {exc}")

    # ------------------------------------------------------------------ the run

    def run(self) -> DistributedResult:
        sc = self.sc
        logs = self.run_dir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        self.scenario_path = (self.run_dir / "scenario.toml").resolve()
        if not self.scenario_path.exists():
            from zflock.core.scenario import write_scenario

            write_scenario(sc, self.scenario_path)
        self.env = child_env(self.opts)
        try:
            self._events_file = open(logs / "events.log", "a", encoding="utf-8")
            writer = RunLogWriter(self.run_dir, self.meta)
        except (OSError, StoreError) as exc:
            raise DistributedError(f"cannot write the run directory: {exc}") from None
        old_handlers = self._install_signals()
        t_start = time.perf_counter()
        t_ready = None
        session = None
        ready = None
        token = None
        display = self.display = RunProgress(sc.rounds, sc.dt_s, self.progress,
                                             hint=self.key_control.hint if self.key_control is not None else None)
        display.set_pace(self.pace)
        self.health_log = HealthLog(logs / "health.jsonl")
        if self.monitor is not None:
            self.feed = _MonitorFeed(self.monitor)
        try:
            if self.use_forkserver:  # its imports (≈ 0.25 s of CPU) overlap the credentials and our session
                from orchestrator.forkserver import ForkServer

                self.forkserver = ForkServer(self.run_id, self.env, self.python, logs / "forkserver.err")
            if self.security:
                self._issue_credentials()
                if self.forkserver is not None:  # the keys go with the server even if we are killed
                    self.forkserver.remove_at_exit(self.credentials.private_paths)
            session = self._open_session()
            self.inbox.subscribe(session, self.keys.telemetry, self.tel_gate)
            self.inbox.subscribe(session, self.keys.event_all, self.ev_gate)
            ready = Readiness(session, self.keys, on_leave=self._on_leave, on_join=self._on_join)
            # remote-only: a stop on event/orchestrator that this orchestrator hears is someone else's
            stop_pub = session.declare_publisher(self.keys.event("orchestrator"), congestion_control=BLOCK,
                                                 allowed_destination=zenoh.Locality.REMOTE)
            self._control_pub = session.declare_publisher(self.keys.control, congestion_control=BLOCK,
                                                          allowed_destination=zenoh.Locality.REMOTE)
            token = session.liveliness().declare_token(self.keys.alive("orchestrator"))
            self._log_line("orchestrator", "info", f"run {self.run_id}: listening on {', '.join(self.my_listen)}")

            # endpoints of the children
            my_eps = [_endpoint_for_children(e) for e in self.my_listen]
            if "plant" not in self.external:
                plant_listen = list(self.plant_listen) or [loopback(free_port(), self.scheme)]
                plant_eps = [_endpoint_for_children(e) for e in plant_listen]
            else:
                plant_listen, plant_eps = [], list(self.opts.connect)
            base = ZenohOptions(config_file=self.opts.config_file, tuned=self.opts.tuned,
                                connect_timeout_ms=self.opts.connect_timeout_ms, tls_dir=self.opts.tls_dir)
            display.start(f"starting {len(self.names) - len(self.external)} processes")
            taps = list(self.also_connect)
            child_opts = base.with_endpoints(connect=plant_eps + my_eps + taps)
            # the plant first (its listener must be up before the followers connect), then
            # the followers forked all before any runs: forking N children one after the
            # other while the earlier ones start competes with them for the CPU (at 256
            # followers the forks spread over seconds)
            plant_flags = (["--pace", repr(self.pace)] if self.pace is not None else []) + \
                (["--start-paused"] if self.paused_asked else [])
            specs = [("plant", "plant", plant_flags, base.with_endpoints(listen=plant_listen, connect=my_eps + taps)),
                     ("leader", "leader", [], child_opts)]
            self._launch_all([spec for spec in specs if spec[0] not in self.external])
            self._launch_all([(f"agent-{i}", "agent", ["--id", str(i)], child_opts) for i in range(1, sc.n_followers + 1)
                              if f"agent-{i}" not in self.external], together=True)
            (self.run_dir / "logs" / "processes.json").write_text(json.dumps(
                {name: {"pid": c.pid, "cmd": c.cmd} for name, c in self.children.items()}, indent=1) + "\n")
            if self.external:
                self._log_line("orchestrator", "info",
                               f"waiting for external processes: {', '.join(sorted(self.external))} "
                               f"(plant at {', '.join(plant_eps) or '?'}, orchestrator at {', '.join(my_eps)})")

            # startup: until the plant says ready
            deadline = time.monotonic() + sc.runtime.startup_timeout_s + 15.0
            error = None
            ended = None
            while t_ready is None and error is None:
                kind, item, ev = self._pump(writer, 0.1)
                if ev is not None and ev.sender == "plant":
                    if ev.kind == "ready":
                        t_ready = self._t_ready = time.perf_counter()
                        self._health_due = time.monotonic() + HEALTH_S
                    elif ev.kind == "abort":
                        error, ended = ev.text, ev
                elif kind == "sig":
                    error = f"interrupted by {signal.Signals(item).name} during startup"
                error = error or self._check_children(during="startup")
                if error is None and time.monotonic() > deadline:
                    missing = sorted(set(self.names) - ready.present)
                    error = f"not ready after {sc.runtime.startup_timeout_s:g} s: missing {', '.join(missing[:8])}"
                with ready.cond:
                    n_ready = len(ready.present & set(self.names))
                # the plant says ready once it sees every process: our own view of their
                # liveliness tokens may lag it (fork-server children start in well under 0.5 s)
                display.update_startup(len(self.names) if t_ready is not None else n_ready, len(self.names))
            self.result.startup_s = time.perf_counter() - t_start

            # the rounds: until an end claim is confirmed, the plant is gone, or an error
            stop_deadline = 0.0
            self._last_progress = time.monotonic()
            if t_ready is not None:
                display.update_rounds(self.rounds_logged, t_ready)  # the rounds' bar (paused at round 0, maybe)
                if self.key_control is not None:
                    self.key_control.bind(self)  # the keys steer the run from here on
                    display.show_hint()
            while ended is None and t_ready is not None:  # a failed startup ends with SIGTERM
                if error is not None and not self.stop_sent:
                    # ask the plant to end the run: its abort event comes after the telemetry it has
                    try:
                        stop_pub.put(wire.encode_event("stop", error, run=self.run_id, sender="orchestrator",
                                                       k=max(self.rounds_logged, 0), level="error"))
                    except zenoh.ZError:
                        pass
                    self.stop_sent = True
                    stop_deadline = time.monotonic() + 3.0
                if self.stop_sent and (time.monotonic() > stop_deadline or self._plant_gone(ready)):
                    ended = self._await_end_event(writer, 0.5)
                    break
                kind, item, ev = self._pump(writer, 0.1)
                if self._restart_due and not self.stop_sent:
                    self._restart_due_followers()
                if self.store_error is not None and error is None:
                    error = self.store_error
                if kind == "tel" or kind is None:  # (idle: the last batch's count shows, e.g. when paused)
                    display.update_rounds(self.rounds_logged, t_ready)
                elif kind == "key" and not self.stop_sent:
                    self._on_key(item)
                elif kind == "control" and not self.stop_sent:
                    self.send_control(*item)
                elif kind == "sig" and error is None:
                    error = f"interrupted by {signal.Signals(item).name} after {self.rounds_logged} logged rounds"
                if self.stop_sent:
                    ended = next((c.ev for c in self.claims if c.ev.kind == "abort"), None)
                    continue
                if error is not None:
                    continue
                ended = self._confirmed_end(ready)
                if ended is None and ((kind == "left" and item == "plant") or self._plant_gone(ready)):
                    # a plant that ends on its own sends its end event before its token leaves;
                    # give that event a moment to come through (an end event already read,
                    # the plant gone since, is the end: not a loss)
                    ended = self._confirmed_end(ready) or self._await_end_event(writer)
                    if ended is None:
                        error = self._lost_message("plant")
                        self.result.failed_process = "plant"
                    break
                if ended is None:
                    error = self._stalled(ready)
            if t_ready is not None:
                self._health_tick()  # the last sample: how the rounds ended
            if ended is not None:
                if ended.kind == "finished":
                    self.result.loop_s = ended.stats.get("loop_s")
                    self.result.warm_loop_s = ended.stats.get("warm_loop_s")
                self._drain(ended, writer)
            for _seq, packed in self.assembler.finish(self._claimed_batches(ended)):
                self._take_batch(packed, writer)
            self._log_conflicts()
            display.update_rounds(self.rounds_logged, t_ready, final=True)
            self.result.error = self._verdict(error, ended)
        except TransportError as exc:
            raise DistributedError(str(exc)) from None
        finally:
            t_end = time.perf_counter()
            if self.key_control is not None:
                self.key_control.unbind()
            display.stop()
            ignore_stop_signals()
            self._stop_children()
            if self.forkserver is not None:
                self.forkserver.close()
            self._drain_events()
            self.rejects.flush(force=True)
            self.result.exit_codes = {n: c.popen.returncode for n, c in self.children.items()}
            self.result.peak_rss_mb.setdefault("orchestrator", peak_rss_mb())
            self.inbox.close()
            if self.feed is not None:
                self.feed.close()  # the run ends once the monitor's backlog is in
                if self.feed.stuck:
                    self._log_line("orchestrator", "warning", f"the monitor took no telemetry for 30 s; "
                                   f"{self.feed.backlog.items} batches not shown (the run's log has them all)")
                if self.feed.dropped:
                    self._log_line("orchestrator", "warning", f"the monitor fell behind: {self.feed.dropped} "
                                   f"telemetry batches were not shown (the run's log has them all)")
            if token is not None:
                token.undeclare()
            if ready is not None:
                ready.close()
            if session is not None:
                session.close()
            if self.credentials is not None:
                self.credentials.close()  # every process of ours is gone: no key outlives the run
            try:
                writer.close()
            except StoreError as exc:
                self.result.error = self.result.error or str(exc)
            self.result.rounds = self.rounds_logged
            self.result.signal = self.signal_received
            self.result.wall_s = (t_end - t_ready) if t_ready is not None else (t_end - t_start)
            self._write_report()
            if self._events_file is not None:
                self._events_file.close()
            if self.health_log is not None:
                self.health_log.close()
            self._restore_signals(old_handlers)
        return self.result

    def _drain(self, ended: wire.Event, writer) -> None:
        """Take in the telemetry batches the plant's end event says it sent (waiting up to
        DRAIN_S from the last batch that came: a backlog may still be on its way)."""
        want = self._claimed_batches(ended)
        if want is None or (ended.kind == "finished" and self.final_logged):
            return
        deadline = time.monotonic() + DRAIN_S
        while self.assembler.next_seq < want and time.monotonic() < deadline:
            seq = self.assembler.next_seq
            self._pump(writer, 0.1)
            if self.assembler.next_seq > seq:
                deadline = time.monotonic() + DRAIN_S  # still working through a backlog
        if self.assembler.next_seq < want:
            self._log_line("orchestrator", "warning",
                           f"only {self.assembler.next_seq} of {want} telemetry batches arrived")

    @staticmethod
    def _claimed_batches(ended: wire.Event | None) -> int | None:
        want = ended.stats.get("batches") if ended is not None else None
        return want if isinstance(want, int) and 0 <= want < 1 << 40 else None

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
        child = self.children.get("plant")
        if child is not None:
            return child.popen.poll() is not None
        with ready.cond:
            return "plant" not in ready.present

    def _claim(self, ev: wire.Event) -> None:
        """An end event on event/plant: a claim until what follows confirms it."""
        if len(self.claims) >= 32:
            return
        self.claims.append(_Claim(ev, time.monotonic(), self.rounds_logged))
        planned = self.sc.rounds
        if ev.kind == "finished" and (ev.k != planned or ev.stats.get("rounds") != planned):
            self._log_line("orchestrator", "warning",
                           f"a 'finished' on event/plant at round {ev.k} of {planned} ({self.rounds_logged} logged): "
                           "the run ends only once the plant's final record is in (or the plant is gone)")

    def _confirmed_end(self, ready: Readiness) -> wire.Event | None:
        """The end of the run, once a claim stands: a ``finished`` with the final record
        logged; an ``abort`` with the plant gone, or CLAIM_CONFIRM_S after it with no round
        logged since.  An abort after which rounds went on is dropped as forged."""
        gone = None
        for c in list(self.claims):
            ev = c.ev
            if ev.kind == "finished":
                if self.final_logged:
                    return ev
                continue
            if self.last_k >= ev.k or (self.rounds_logged > c.rounds_logged
                                       and time.monotonic() - c.t >= CLAIM_CONFIRM_S):
                self.claims.remove(c)
                text = (f"ignored an 'abort' on event/plant ({ev.text!r}, blaming {ev.who or 'no one'}): "
                        f"the plant went on to log round {self.last_k} — not the plant's (forged)")
                self.refuted.append(text)
                self._log_line("orchestrator", "warning", text)
                continue
            if gone is None:
                gone = self._plant_gone(ready)
            if gone or time.monotonic() - c.t >= CLAIM_CONFIRM_S:
                return ev
        return None

    def _await_end_event(self, writer, wait_s: float = 1.0) -> wire.Event | None:
        """The plant's finished/abort event, if it arrives within ``wait_s`` of the last
        message taken in: a backlog of telemetry queued ahead of it (a monitor slower than
        the run) is worked through first, however long that takes.  A claim that stands —
        a 'finished' with the final record logged, an 'abort' no logged round has gone
        past — ends the wait at once; one that does not yet (a forged 'finished' read
        before the plant's own, which is still queued behind its last telemetry) is
        returned only when nothing more comes within ``wait_s``."""
        deadline = time.monotonic() + wait_s
        while True:
            fin = [c.ev for c in self.claims if c.ev.kind == "finished"]
            standing = [c.ev for c in self.claims
                        if (c.ev.kind == "finished" and self.final_logged)
                        or (c.ev.kind == "abort" and self.last_k < c.ev.k)]
            if standing:
                return ([e for e in standing if e.kind == "finished"] or standing)[-1]
            if time.monotonic() >= deadline:
                return (fin or [self.claims[-1].ev])[-1] if self.claims else None
            kind, _, _ = self._pump(writer, 0.05)
            if kind == "tel":
                deadline = time.monotonic() + wait_s

    def _pump(self, writer, timeout_s: float):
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
            self._handle_telemetry(item, writer)
        elif gate is self.ev_gate:
            kind = "ev"
            ev = self._handle_event((key, item))
            if ev is not None and ev.sender == "plant" and ev.kind in ("finished", "abort"):
                self._claim(ev)
        else:
            kind = key
            self._log_presence(kind, item)
        if self.rejects.due() or (self._t_ready is not None and time.monotonic() >= self._health_due):
            self._tick()
        return kind, item, ev

    def _log_presence(self, kind: str, name) -> None:
        """A join (once per process) or a leave, to events.log.  A leave is news, not a
        failure: every process leaves at the end, and a loss mid-run is reported as an
        error by whoever notices it (the plant's abort, the orchestrator's end)."""
        if kind == "joined" and name not in self._joined:
            self._joined.add(name)
            self._log_line(name, "info", "joined the run (liveliness token declared)")
        elif kind == "left":
            self._log_line(name, "info", "left the run (liveliness token gone)")

    # ------------------------------------------------------------------ the verdict

    def _verdict(self, error: str | None, ended: wire.Event | None) -> str | None:
        """The run's error, or None when it is ok (module docstring): every planned round
        and the final record logged, a 'finished' from event/plant, the telemetry whole."""
        planned = self.sc.rounds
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
        problems = []
        if error is None:
            if ended is None:
                problems.append(f"the plant ended without reporting 'finished' ({self.rounds_logged} of {planned} "
                                "rounds logged)")
            elif self.rounds_logged != planned or not self.final_logged:
                claimed = ended.stats.get("rounds", ended.k)
                what = f"{self.rounds_logged} of {planned} rounds" + ("" if self.final_logged else
                                                                      " and no final record")
                problems.append(f"the plant reported 'finished' after {claimed} of {planned} rounds, but {what} "
                                "were logged")
        lost = self.assembler.lost
        if lost:
            shown = ", ".join(map(str, lost[:8])) + (f" and {len(lost) - 8} more" if len(lost) > 8 else "")
            problems.append(f"telemetry batch{'es' if len(lost) > 1 else ''} {shown} lost")
        dropped = (ended.stats.get("telemetry_dropped") if ended is not None else None) or 0
        if isinstance(dropped, int) and dropped > 0:
            problems.append(f"the plant dropped {dropped} telemetry batches (its sender was blocked up to "
                            f"{ended.stats.get('telemetry_blocked_max_s')} s: a telemetry reader that stopped reading)")
        if self.assembler.conflicts:
            problems.append(f"conflicting telemetry ({self.assembler.conflicts[0]}"
                            + (f" and {len(self.assembler.conflicts) - 1} more" if len(self.assembler.conflicts) > 1
                               else "") + "): another process publishes on the telemetry key")
        if self.record_problems:
            problems.append(f"telemetry records out of order ({self.record_problems[0]})")
        self.result.outages = [dict(o) for o in self.outage_tracker.outages]
        if self.tolerant and ended is not None and ended.kind == "finished":
            claimed = ended.stats.get("outages")
            total = ended.stats.get("outages_total")
            late = ended.stats.get("late_answers")
            if isinstance(late, list) and len(late) == self.sc.n_followers and all(type(x) is int for x in late):
                self.result.late_answers = late
            if total != len(self.result.outages) or (claimed != self.result.outages[:len(claimed)]
                                                     if isinstance(claimed, list) else True):
                problems.append(f"the plant reported {total!r} outages ({str(claimed)[:200]}), the telemetry shows "
                                f"{len(self.result.outages)} ({str(self.result.outages)[:200]})")
        self.result.integrity = {
            "telemetry_lost": list(lost[:100]), "telemetry_conflicts": list(self.assembler.conflicts),
            "telemetry_duplicates": self.assembler.duplicates, "record_problems": list(self.record_problems),
            "refuted_end_events": list(self.refuted), "forged_stops": list(self.forged_stops),
            "end_events": [f"{c.ev.kind}: {c.ev.text}" for c in self.claims][:32],
            "rejected_by_orchestrator": self.rejects.total,
            "telemetry_batches": {"claimed": self._claimed_batches(ended), "received": self.assembler.next_seq},
        }
        if self.tolerant:
            self.result.integrity["outages"] = self.result.outages[:100]
        if not problems:
            return error
        return "; ".join(([error] if error else []) + problems)

    def _stalled(self, ready: Readiness) -> str | None:
        """The watchdog on round progress: None while rounds are being logged; once none has
        been for runtime.round_timeout_s + WATCHDOG_MARGIN_S (the plant's own watchdog would
        have reported by then), what is known of the cause."""
        quiet = time.monotonic() - self._last_progress
        timeout = float(self.sc.runtime.round_timeout_s)
        if self.paused_asked:
            return None  # paused as asked: no round is due (a process that leaves still ends the run)
        paced = self.sc.dt_s / self.pace if self.pace is not None else 0.0  # a paced round's own time
        if quiet <= timeout + WATCHDOG_MARGIN_S + paced:
            return None
        head = (f"no round logged for {quiet:.1f} s (" + (f"the last was round {self.last_k}" if self.last_k >= 0
                                                          else "none yet")
                + f"; runtime.round_timeout_s = {timeout:g} s" + (f", pace {_pace_text(self.pace)}" if paced else "")
                + ") and no timeout reported by the plant")
        causes, others = [], []
        held = self.plant_paused
        if held is not None:  # the plant says it is paused, and not as this orchestrator asked
            by = held.get("control") or {}
            if by.get("cmd") == "start" and not held["ours"]:
                cause = (f"the plant says it was started paused at round {held['k']} (--start-paused by hand) and "
                         "this orchestrator reads no keys to resume it (stdin/stdout not a terminal)")
            elif not held["ours"]:
                cause = (f"the plant says it was paused at round {held['k']} by a control this orchestrator did not "
                         f"send (control {str(by.get('seq'))[:20]}, {str(by.get('cmd'))[:16]!r}: with --security off "
                         "anyone may publish as the orchestrator)")
            else:
                cause = (f"the plant says it is paused at round {held['k']}, and the resume this orchestrator sent "
                         "was not taken" + (f" ({self.foreign_controls[-1]})" if self.foreign_controls else ""))
            self.result.failed_process = None
            return f"{head}: {cause}"
        causes += self.foreign_controls[-2:]  # e.g. a forged pace that holds every round back
        plant = self.children.get("plant")
        if plant is not None and _process_state(plant.pid) in ("T", "t"):
            causes.append("the plant's process is stopped (SIGSTOP or a debugger)")
        said = plant.last_error_line() if plant is not None else ""
        if "blocked for" in said:
            causes.append(f"the plant says: {said}")
        with ready.cond:
            present = set(ready.present)
        for name in self.names:
            c = self.children.get(name)
            if c is not None and name != "plant" and _process_state(c.pid) in ("T", "t"):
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
        if error is None or not cause or cause in error:
            return error
        return f"{error} — {who}: {cause}"

    def _lost_message(self, name: str) -> str:
        child = self.children.get(name)
        code = child.popen.poll() if child is not None else None
        how = f" (exit status {code})" if code is not None else ""
        last = child.last_error_line() if child is not None else ""
        return f"{name} exited unexpectedly{how} after {self.rounds_logged} logged rounds" + (f": {last}" if last else "")

    def _check_children(self, during: str) -> str | None:
        for name, c in self.children.items():
            code = c.popen.poll()
            if code is None:
                continue
            last = c.last_error_line()
            return f"{name} exited during {during} with status {code}" + (f": {last}" if last else "")
        return None

    def _stop_children(self) -> None:
        """Let the children exit on their own, then SIGTERM, then SIGKILL their groups."""
        deadline = time.monotonic() + (GRACE_S if self.result.error is None else GRACE_FAILED_S)
        for c in self.children.values():
            try:
                c.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        stop_groups([c.popen for c in [*self.children.values(), *self.retired]])
        # a process group may hold grandchildren: make sure none survive
        for c in [*self.children.values(), *self.retired]:
            try:
                os.killpg(c.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass

    def _write_report(self) -> None:
        r = self.result
        report = {
            "run_id": self.run_id, "error": r.error, "failed_process": r.failed_process,
            "rounds_logged": r.rounds, "final_logged": self.final_logged,
            "wall_s": r.wall_s, "loop_s": r.loop_s, "warm_loop_s": r.warm_loop_s, "startup_s": r.startup_s,
            "exit_codes": r.exit_codes, "peak_rss_mb": r.peak_rss_mb, "rejected": r.rejected, "cpu_s": r.cpu_s,
            "integrity": r.integrity,
            "outages": r.outages, "late_answers": r.late_answers, "restarts": r.restarts,
            "processes": {n: {"pid": c.pid, "cmd": c.cmd} for n, c in self.children.items()},
            "external": sorted(self.external),
            "security": {"mode": "on" if self.security else "off", "credentials_s": r.credentials_s,
                         "certificates": "certs/" if self.security else None,
                         "bundles": {n: str(p) for n, p in self.credentials.bundle_dirs.items()}
                         if self.credentials is not None else {}},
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


@dataclass
class _Claim:
    """An end event on event/plant, when it came and how many rounds were logged then."""

    ev: wire.Event
    t: float
    rounds_logged: int


def _pace_text(pace) -> str:
    from zflock.core.pacing import pace_text

    return pace_text(pace)


def _process_state(pid: int) -> str | None:
    """The state letter of process ``pid`` in /proc (R, S, T stopped, Z, ...), or None."""
    try:
        with open(f"/proc/{int(pid)}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()[0].decode()
    except (OSError, IndexError, ValueError):
        return None


class _MonitorFeed:
    """The live view's own queue and thread: the orchestrator hands each batch of records
    (and each events.log line) over and goes on, so a monitor slower than the run never
    holds up the collection of telemetry.  Up to MONITOR_BACKLOG batches and
    MONITOR_BACKLOG_BYTES bytes of their arrays wait (zflock/net/inbox.py ``Backlog``) — the
    monitor then lags; beyond that it skips batches (``dropped``; the run's log has them
    all).  ``close`` waits for the backlog.  A monitor that raises on records is disabled
    (``failed``); one that cannot show events only loses the events."""

    def __init__(self, monitor, max_batches: int = MONITOR_BACKLOG, max_bytes: int = MONITOR_BACKLOG_BYTES):
        self.monitor = monitor
        self.backlog = Backlog(max_batches, max_bytes)
        self.dropped = 0
        self.failed: BaseException | None = None
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="zflock-monitor-feed", daemon=True)
        self._thread.start()

    @staticmethod
    def batch_bytes(records: list[dict]) -> int:
        """The bytes a batch holds: its arrays' buffers, plus a little per other value."""
        return sum(getattr(value, "nbytes", 64) for record in records for value in record.values())

    def records(self, records: list[dict]) -> None:
        if self.failed is not None:
            return
        size = self.batch_bytes(records)
        if not self.backlog.admit(size):
            self.dropped += 1
            return
        self._q.put(("records", (records, size)))

    def event(self, text: str, level: str) -> None:
        if self.failed is None and self.backlog.items < self.backlog.max_items:
            self._q.put(("event", (text, level)))

    def health(self, sample: dict) -> None:
        """A health sample (orchestrator/health.py) for ``monitor.health``: skipped if the
        monitor has no such method or it once raised (``health_failed``)."""
        if (self.failed is None and self.health_failed is None and getattr(self.monitor, "health", None) is not None
                and self.backlog.items < self.backlog.max_items):
            self._q.put(("health", sample))

    health_failed: BaseException | None = None

    def _run(self) -> None:
        lower_this_thread()  # V and the view's records: after the rounds (procgroup.BACKGROUND_NICE)
        while True:
            item = self._q.get()
            if item is None:
                return
            what, data = item
            if what == "records":
                data, size = data
                self.backlog.release(size)
                if self.failed is None:
                    try:
                        self.monitor.log_records(data)
                    except Exception as exc:  # noqa: BLE001 - a viewer problem must not cost the run
                        self.failed = exc
            elif what == "health":
                if self.failed is None and self.health_failed is None:
                    try:
                        self.monitor.health(data)
                    except Exception as exc:  # noqa: BLE001 - a viewer problem must not cost the run
                        self.health_failed = exc
            elif self.failed is None:
                try:
                    self.monitor.event(*data)
                except Exception:  # noqa: BLE001
                    pass

    def close(self, stuck_s: float = 30.0) -> None:
        """Wait for the backlog — as long as the monitor takes batches in; one that has
        taken none for ``stuck_s`` is left behind (``stuck``)."""
        self._q.put(None)
        while self._thread.is_alive():
            waiting = self.backlog.items
            self._thread.join(stuck_s)
            if self._thread.is_alive() and self.backlog.items >= waiting:
                self.stuck = True
                return

    stuck = False


def run_distributed(sc, run_dir: Path, run_id: str, meta: dict, **kw) -> DistributedResult:
    """Run ``sc`` as separate processes into ``run_dir`` (see ``DistributedRun``)."""
    return DistributedRun(sc, run_dir, run_id, meta, **kw).run()
