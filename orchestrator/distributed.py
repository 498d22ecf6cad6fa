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
   (orchestrator/runlog.py) as they arrive (and to the monitor); every event goes to
   ``logs/events.log`` (and the monitor); a disk error ends the run like any failure;
5. the plant's ``finished`` or ``abort`` event ends the run; the orchestrator waits for
   the batches the event counts, lets the children exit, then terminates whatever is left.

SIGINT / SIGTERM on the orchestrator sends the plant a ``stop`` and ends the same way.
A child that exits early, or a plant that vanishes, ends the run with a message naming it.
"""
from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterable

import zenoh

from orchestrator.procgroup import stop_groups
from orchestrator.progress import RunProgress
from orchestrator.runlog import RunLogWriter, StoreError
from zflock.net import wire

if TYPE_CHECKING:
    from orchestrator.forkserver import ForkedProcess
from zflock.net.keys import RunKeys, check_run_id
from zflock.net.roleproc import ignore_stop_signals, peak_rss_mb
from zflock.net.transport import (
    Readiness, TransportError, ZenohOptions, child_env, free_port, loopback, open_session,
)

BLOCK = zenoh.CongestionControl.BLOCK
GRACE_S = 5.0  # children's time to exit on their own after the run ends
GRACE_FAILED_S = 1.5  # ... after a failed run (a frozen child will not exit by itself)
DRAIN_S = 10.0  # time to wait for the telemetry batches an end event announces


class DistributedError(RuntimeError):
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
    startup_s: float | None = None
    failed_process: str | None = None
    exit_codes: dict = field(default_factory=dict)
    peak_rss_mb: dict = field(default_factory=dict)  # per process, as reported or sampled
    rejected: dict = field(default_factory=dict)  # per process
    cpu_s: dict = field(default_factory=dict)  # per process, CPU seconds as reported at exit
    signal: int | None = None  # the signal (SIGINT, SIGTERM) that interrupted the run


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
                 forkserver: bool = True):
        self.sc = sc
        self.run_dir = Path(run_dir)
        self.run_id = check_run_id(run_id)
        self.keys = RunKeys(run_id)
        self.meta = meta
        self.monitor = monitor
        self.progress = progress
        self.opts = opts or ZenohOptions()
        self.plant_listen = tuple(plant_listen)
        self.external = set(external)
        self.on_round = on_round
        self.python = sys.executable
        self.also_connect = tuple(also_connect)  # more endpoints every launched child connects to (taps, tests)
        self.use_forkserver = bool(forkserver) and hasattr(os, "fork")  # orchestrator/forkserver.py
        self.forkserver = None
        self.dims = wire.Dims.of(sc)
        self.children: dict[str, Child] = {}
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.assembler = wire.TelemetryAssembler()
        self.rounds_logged = 0
        self.last_error: dict[str, str] = {}  # process name -> its last error event
        self.final_logged = False
        self.signal_received: int | None = None
        self._joined: set[str] = set()  # processes whose join is in events.log
        self._events_file = None
        self.store_error: str | None = None  # the first disk error (store or events.log): it ends the run
        self.result = DistributedResult(wall_s=0.0, error=None)
        names = ["plant", "leader"] + [f"agent-{i}" for i in range(1, sc.n_followers + 1)]
        unknown = self.external - set(names)
        if unknown:
            raise DistributedError(f"--external {', '.join(sorted(unknown))}: not a process of this run "
                                   f"(plant, leader, agent-1..agent-{sc.n_followers})")
        self.names = names

    # ------------------------------------------------------------------ callbacks (Zenoh threads)

    def _on_telemetry(self, sample: zenoh.Sample) -> None:
        self.q.put(("tel", sample.payload.to_bytes()))

    def _on_event(self, sample: zenoh.Sample) -> None:
        self.q.put(("ev", (str(sample.key_expr), sample.payload.to_bytes())))

    def _on_leave(self, name: str) -> None:
        self.q.put(("left", name))

    def _on_join(self, name: str) -> None:
        self.q.put(("joined", name))

    def _on_signal(self, signum, _frame) -> None:
        self.signal_received = signum
        self.q.put(("sig", signum))

    # ------------------------------------------------------------------ launching

    def _launch(self, name: str, module: str, extra: list[str], endpoints: ZenohOptions) -> None:
        logs = self.run_dir / "logs"
        out_path, err_path = logs / f"{name}.out", logs / f"{name}.err"
        cmd = [self.python, "-m", module, "--run", self.run_id, "--scenario", str(self.scenario_path)] + extra
        cmd += endpoints.cli_args()
        p = None
        if self.use_forkserver:
            from orchestrator.forkserver import ForkServer, ForkServerError

            try:
                if self.forkserver is None:
                    self.forkserver = ForkServer(self.run_id, self.env, self.python, logs / "forkserver.err")
                p = self.forkserver.spawn(name, f"{module}.process", cmd[3:], out_path, err_path)
            except ForkServerError as exc:
                self._log_line("orchestrator", "warning", f"{exc}; starting processes without it")
                self.use_forkserver = False
        if p is None:
            with open(out_path, "wb") as out, open(err_path, "wb") as err:
                p = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=err, env=self.env,
                                     start_new_session=True, close_fds=True)
        self.children[name] = Child(name, cmd, p, out_path, err_path)

    def _open_session(self) -> zenoh.Session:
        if self.opts.listen:
            self.my_listen = list(self.opts.listen)
            return open_session(self.opts)
        for attempt in range(3):  # a free port can be taken between the probe and the bind
            self.my_listen = [loopback(free_port())]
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
            packed = self.assembler.feed(part)
        except wire.WireError as exc:
            self._log_line("orchestrator", "warning", f"rejected a telemetry message: {exc}")
            return
        if packed is None:
            return
        records = []
        for data in packed:
            try:
                rec = wire.unpack_record(data, self.dims)
            except wire.WireError as exc:
                self._log_line("orchestrator", "warning", f"rejected a telemetry record: {exc}")
                continue
            try:
                writer.write(rec)
            except StoreError as exc:  # a full disk: the run stops (the rounds loop reads store_error)
                self.store_error = self.store_error or str(exc)
            records.append(rec)
            if rec["final"]:
                self.final_logged = True
            else:
                self.rounds_logged += 1
        if self.monitor is not None and records:
            try:
                self.monitor.log_records(records)
            except Exception as exc:  # noqa: BLE001 - a viewer problem must not cost the run
                self._log_line("orchestrator", "warning", f"monitor failed, disabled: {type(exc).__name__}: {exc}")
                self.monitor = None
        if self.on_round is not None:
            self.on_round(self, self.rounds_logged)

    def _log_line(self, sender: str, level: str, text: str) -> None:
        line = f"{time.strftime('%H:%M:%S')} [{sender}] {level}: {text}\n"
        if self._events_file is not None:
            try:
                self._events_file.write(line)
                self._events_file.flush()
            except OSError as exc:  # a full disk: no more events.log, and the run stops
                self._events_file = None
                self.store_error = self.store_error or f"cannot write {self.run_dir / 'logs' / 'events.log'}: {exc.strerror}"
        if self.monitor is not None:  # events are few (joins, leaves, rejections, the end)
            try:
                self.monitor.event(f"[{sender}] {text}", level)
            except Exception:  # noqa: BLE001
                pass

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
            self._log_line("orchestrator", "warning", f"rejected an event: {exc}")
            return None
        if ev.sender == "plant" and ev.kind == "ready":
            # the plant declares its token before it sends "ready", but the token's news
            # travels another way and can come second: the join goes first in events.log
            self._log_presence("joined", "plant")
        self._log_line(ev.sender, ev.level, ev.text)
        if ev.level == "error" and ev.sender != "plant":
            self.last_error[ev.sender] = ev.text
        st = ev.stats or {}
        if isinstance(st.get("peak_rss_mb"), (int, float)):
            self.result.peak_rss_mb[ev.sender] = float(st["peak_rss_mb"])
        if isinstance(st.get("cpu_s"), (int, float)):
            self.result.cpu_s[ev.sender] = float(st["cpu_s"])
        if isinstance(st.get("rejected"), int):
            self.result.rejected[ev.sender] = st["rejected"]
        return ev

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
        subs: list = []
        display = RunProgress(sc.rounds, sc.dt_s, self.progress)
        try:
            session = self._open_session()
            subs = [session.declare_subscriber(self.keys.telemetry, self._on_telemetry),
                    session.declare_subscriber(self.keys.event_all, self._on_event)]
            ready = Readiness(session, self.keys, on_leave=self._on_leave, on_join=self._on_join)
            stop_pub = session.declare_publisher(self.keys.event("orchestrator"), congestion_control=BLOCK)
            token = session.liveliness().declare_token(self.keys.alive("orchestrator"))
            self._log_line("orchestrator", "info", f"run {self.run_id}: listening on {', '.join(self.my_listen)}")

            # endpoints of the children
            my_eps = [_endpoint_for_children(e) for e in self.my_listen]
            if "plant" not in self.external:
                plant_listen = list(self.plant_listen) or [loopback(free_port())]
                plant_eps = [_endpoint_for_children(e) for e in plant_listen]
            else:
                plant_listen, plant_eps = [], list(self.opts.connect)
            base = ZenohOptions(config_file=self.opts.config_file, tuned=self.opts.tuned,
                                connect_timeout_ms=self.opts.connect_timeout_ms)
            display.start(f"starting {len(self.names) - len(self.external)} processes")
            taps = list(self.also_connect)
            if "plant" not in self.external:
                self._launch("plant", "plant", [], base.with_endpoints(listen=plant_listen, connect=my_eps + taps))
            child_opts = base.with_endpoints(connect=plant_eps + my_eps + taps)
            if "leader" not in self.external:
                self._launch("leader", "leader", [], child_opts)
            for i in range(1, sc.n_followers + 1):
                if f"agent-{i}" not in self.external:
                    self._launch(f"agent-{i}", "agent", ["--id", str(i)], child_opts)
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
                        t_ready = time.perf_counter()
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
                display.update_startup(n_ready, len(self.names))
            self.result.startup_s = time.perf_counter() - t_start

            # the rounds
            stop_sent = False
            stop_deadline = 0.0
            while ended is None and t_ready is not None:  # a failed startup ends with SIGTERM
                if error is not None and not stop_sent:
                    # ask the plant to end the run: its abort event comes after the telemetry it has
                    try:
                        stop_pub.put(wire.encode_event("stop", error, run=self.run_id, sender="orchestrator",
                                                       k=max(self.rounds_logged, 0), level="error"))
                    except zenoh.ZError:
                        pass
                    stop_sent = True
                    stop_deadline = time.monotonic() + 3.0
                if stop_sent and (time.monotonic() > stop_deadline or self._plant_gone(ready)):
                    ended = self._await_end_event(writer, 0.5)
                    break
                kind, item, ev = self._pump(writer, 0.1)
                if self.store_error is not None and error is None:
                    error = self.store_error
                if kind == "tel":
                    display.update_rounds(self.rounds_logged, t_ready)
                elif ev is not None and ev.sender == "plant" and ev.kind in ("finished", "abort"):
                    ended = ev
                    if ev.kind == "abort" and error is None:
                        error = ev.text
                        self.result.failed_process = ev.who
                    if ev.kind == "finished":
                        self.result.loop_s = ev.stats.get("loop_s")
                elif kind == "sig" and error is None:
                    error = f"interrupted by {signal.Signals(item).name} after {self.rounds_logged} logged rounds"
                if ended is None and error is None and ((kind == "left" and item == "plant")
                                                        or self._plant_gone(ready)):
                    # a plant that ends on its own sends its end event before its token leaves;
                    # give that event a moment to come through the other callback thread (an
                    # end event already read, the plant gone since, is the end: not a loss)
                    ended = self._await_end_event(writer)
                    if ended is None:
                        error = self._lost_message("plant")
                        self.result.failed_process = "plant"
                    elif ended.kind == "abort":
                        error = ended.text
                        self.result.failed_process = ended.who
                    else:
                        self.result.loop_s = ended.stats.get("loop_s")
            if ended is not None:
                if self.signal_received is not None and ended.kind == "abort":
                    error = f"interrupted by {signal.Signals(self.signal_received).name} during round {ended.k}"
                self._drain(ended, writer)
            display.update_rounds(self.rounds_logged, t_ready, final=True)
            self.result.error = self._with_cause(error)
        except TransportError as exc:
            raise DistributedError(str(exc)) from None
        finally:
            t_end = time.perf_counter()
            display.stop()
            ignore_stop_signals()
            self._stop_children()
            if self.forkserver is not None:
                self.forkserver.close()
            self._drain_events()
            self.result.exit_codes = {n: c.popen.returncode for n, c in self.children.items()}
            self.result.peak_rss_mb.setdefault("orchestrator", peak_rss_mb())
            for sub in subs:
                try:
                    sub.undeclare()
                except (zenoh.ZError, RuntimeError):
                    pass
            if token is not None:
                token.undeclare()
            if ready is not None:
                ready.close()
            if session is not None:
                session.close()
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
            self._restore_signals(old_handlers)
        return self.result

    def _drain(self, ended: wire.Event, writer) -> None:
        """Take in the telemetry batches the plant's end event says it sent."""
        want = ended.stats.get("batches")
        if not isinstance(want, int):
            return
        deadline = time.monotonic() + DRAIN_S
        while self.assembler.next_seq < want and time.monotonic() < deadline:
            if self._pump(writer, 0.1)[0] is not None:
                deadline = time.monotonic() + DRAIN_S  # still working through a backlog
        if self.assembler.next_seq < want:
            self._log_line("orchestrator", "warning",
                           f"only {self.assembler.next_seq} of {want} telemetry batches arrived")

    def _drain_events(self, quiet_s: float = 0.1) -> None:
        """Log the events still in flight from children that have just exited."""
        while True:
            try:
                kind, item = self.q.get(timeout=quiet_s)
            except queue.Empty:
                return
            if kind == "ev":
                self._handle_event(item)
            else:
                self._log_presence(kind, item)  # every process's leave is logged, not only the first's

    def _plant_gone(self, ready: Readiness) -> bool:
        child = self.children.get("plant")
        if child is not None:
            return child.popen.poll() is not None
        with ready.cond:
            return "plant" not in ready.present

    def _await_end_event(self, writer, wait_s: float = 1.0) -> wire.Event | None:
        """The plant's finished/abort event, if it arrives within ``wait_s`` of the last
        message taken in: a backlog of telemetry queued ahead of it (a monitor slower than
        the run) is worked through first, however long that takes."""
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            kind, _, ev = self._pump(writer, 0.05)
            if kind is None:
                continue
            deadline = time.monotonic() + wait_s
            if ev is not None and ev.sender == "plant" and ev.kind in ("finished", "abort"):
                return ev
        return None

    def _pump(self, writer, timeout_s: float):
        """Take one queued message (waiting up to ``timeout_s``) and do what every phase
        does with it: telemetry is logged, an event decoded and logged, a join or a leave
        written to events.log.  Returns ``(kind, item, event)``: ``event`` the decoded
        event or None, ``kind`` None if nothing came."""
        try:
            kind, item = self.q.get(timeout=timeout_s)
        except queue.Empty:
            return None, None, None
        ev = None
        if kind == "tel":
            self._handle_telemetry(item, writer)
        elif kind == "ev":
            ev = self._handle_event(item)
        else:
            self._log_presence(kind, item)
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
        stop_groups([c.popen for c in self.children.values()])
        # a process group may hold grandchildren: make sure none survive
        for c in self.children.values():
            try:
                os.killpg(c.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass

    def _write_report(self) -> None:
        r = self.result
        report = {
            "run_id": self.run_id, "error": r.error, "failed_process": r.failed_process,
            "rounds_logged": r.rounds, "final_logged": self.final_logged,
            "wall_s": r.wall_s, "loop_s": r.loop_s, "startup_s": r.startup_s,
            "exit_codes": r.exit_codes, "peak_rss_mb": r.peak_rss_mb, "rejected": r.rejected, "cpu_s": r.cpu_s,
            "processes": {n: {"pid": c.pid, "cmd": c.cmd} for n, c in self.children.items()},
            "external": sorted(self.external),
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


def run_distributed(sc, run_dir: Path, run_id: str, meta: dict, **kw) -> DistributedResult:
    """Run ``sc`` as separate processes into ``run_dir`` (see ``DistributedRun``)."""
    return DistributedRun(sc, run_dir, run_id, meta, **kw).run()
