"""The plant as its own OS process: the hub of a distributed run.

    python -m plant --run RUN_ID --scenario runs/RUN_ID/scenario.toml \\
                    --listen tcp/0.0.0.0:7447 [--connect tcp/ORCH_HOST:PORT]

The plant listens; the leader, the followers and the orchestrator connect to it.  It holds
the true state and parameters and runs the lock-step rounds (docs/design.md "Round k").

``Plant`` is the round loop: it owns the round state and the lock under which one thread
at a time acts on it (``_head`` starts a round, ``_tail`` ends it, ``_advance`` goes from
one to the next, ``_drive`` is the main thread's part), decides what a lost process or a
passed deadline does (``_check``), and hands every other job to a collaborator:

    Truth         (plant/truth.py)        round k's measurements sensed and encoded, the
                                          answers stacked and the state stepped
    ControlIntake (plant/intake.py)       the followers' answers, taken in Zenoh's callback
                                          thread into the open round
    LeaderFeed    (plant/leader_feed.py)  the leader's states, asked for a batch ahead
    OutageBook    (plant/outages.py)      liveliness, lost followers, outages, rejoins
    TelemetryOut  (plant/telemetry.py)    the records batched and put by a sender thread
    PaceKeeper    (plant/pace.py)         pace, pause and step, round times, health events

The thread that takes a round's last answer starts the next round itself when the round
can simply go on; everything else (leader batches, events, controls, lost processes,
deadlines, pauses, the end) stays with the main thread, and the two take turns under
``_lock`` (docs/design.md, "The plant process").  Inputs pass the gates of one bounded
inbox (zflock/net/inbox.py).  A failure (``Abort``: a process silent past
``runtime.round_timeout_s`` or gone, a conflict, a stop, a signal) sends the records out,
an ``abort`` event naming the process and the round and ``stop`` to the others: exit 1.
"""
from __future__ import annotations

import contextlib
import queue
import sys
import threading
import time
import traceback
from time import perf_counter

import zenoh

from plant.dynamics import plant_params_from_scenario
from plant.intake import ControlIntake
from plant.leader_feed import LeaderFeed
from plant.outages import OutageBook
from plant.pace import HEALTH_S, PaceKeeper
from plant.telemetry import (
    TELEMETRY_CLOSE_S, TELEMETRY_MAX_AGE_S, TelemetryOut, TelemetrySender, collector_options,
)
from plant.truth import Truth
from zflock.net import wire
from zflock.core.record import make_final_record
from zflock.net.inbox import CONTROL, WAKE, Gate, Inbox
from zflock.net.roleproc import (
    EXIT_ABORTED, EXIT_OK, ProcessLog, RoleSetupError, RoundLoopGC, Stopped, cpu_s, ignore_stop_signals,
    load_role_inputs, peak_rss_mb, role_main,
)
from zflock.net.cliargs import add_role_arguments, parse_pace
from zflock.net.transport import Readiness, Watchdog, open_session

BLOCK = zenoh.CongestionControl.BLOCK
REMOTE = zenoh.Locality.REMOTE
WARMUP_ROUNDS = 50
"""The plant also times its loop from the start of this round on (``warm_loop_s`` in its
``finished`` stats): the bare floor's warm-up (orchestrator/bench/floor.py ``--warmup``), so
``zflock bench`` times both after the same first rounds, which run on cold paths."""
CLOSE_LOCK_S = 2.0
"""How long a failing plant waits for a round the answer thread is running (a few hundred
µs normally) before it ends the run anyway (that thread is then stuck in a put)."""


def _some(names: list[str], shown: int = 8) -> str:
    """"a, b, c" — or the first ``shown`` names and "and K more"."""
    return ", ".join(names[:shown]) + (f" and {len(names) - shown} more" if len(names) > shown else "")


class Abort(Exception):
    """The run cannot go on; ``who`` is the process to blame (or None), ``k`` the round."""

    def __init__(self, text: str, who: str | None, k: int):
        super().__init__(text)
        self.text, self.who, self.k = text, who, k


class Plant:
    """The round loop (module docstring).

    Its attributes: the run's configuration; the collaborators; what ``run`` makes with
    the session (the log, the inbox, the watchdog, the publishers, the token); the round
    loop's own state; and, bound once, the collaborators' objects the per-round path
    (``_round_complete`` → ``_advance`` → ``_tail``, ``_head``) reads as one attribute each
    with no call in between (``_have``, the leader states; ``_vanished``; ``_starts``,
    ``_ends``, ``_tmask``, the round times; ``pacer`` and ``_held``) — more than twenty
    for that reason.  More than 300 lines for another: besides the round loop (about 330)
    it holds the run's lifecycle (``run``: open, ready, the rounds, the end event, one
    teardown; about 170), which reads and writes the same round state and collaborators,
    so a class of its own for it would reach into this one's attributes throughout."""

    def __init__(self, sc, keys, opts, *, collector: bool = True, startup_timeout_s: float | None = None,
                 pace: float | None = None, start_paused: bool = False):
        self.sc, self.keys, self.opts = sc, keys, opts
        self.collector = collector
        self.timeout_s = float(sc.runtime.round_timeout_s)
        self.startup_s = sc.runtime.startup_timeout_s if startup_timeout_s is None else startup_timeout_s
        n, dims, run_id = sc.n_followers, wire.Dims.of(sc), keys.run_id
        watched = {"leader"} | {f"agent-{i}" for i in range(1, n + 1)} | ({"orchestrator"} if collector else set())
        lim = wire.Limits.of(sc, run_id)
        # the collaborators (module docstring): they log to ``log`` once ``run`` makes it
        self._log: ProcessLog | None = None
        self.pace = PaceKeeper(dt_s=sc.dt_s, rounds=sc.rounds, pace=pace, start_paused=start_paused,
                               control_key=keys.control, run_id=run_id, max_bytes=lim.control)
        self._book = OutageBook(n, dims, run_id, sc.runtime.on_follower_loss, watched, None, wake=self._wake_main)
        self._intake = ControlIntake(n=n, run_id=run_id, digest=sc.digest, dims=dims, keys=keys, max_bytes=lim.ctrl,
                                     book=self._book, log=None, complete=self._round_complete, wake=self._wake_main)
        self._feed = LeaderFeed(run_id=run_id, digest=sc.digest, dims=dims, rounds=sc.rounds,
                                batch_rounds=sc.runtime.leader_batch_rounds, key=keys.leader_state,
                                req_key=keys.leader_req, max_bytes=lim.leader_state, log=None)
        self._tel = TelemetryOut(None, run_id, sc.runtime.telemetry_batch_rounds)  # its sender: ``run``
        self._truth: Truth | None = None  # made once the leader's round 0 is in
        self.tolerant = self._book.tolerant  # lost followers drift (else: the run ends)
        # the round loop (``_head``/``_tail``): run under ``_lock`` by whichever thread completes a round
        self._lock = threading.Lock()
        self.k = 0  # the round under way
        self._closing = False  # the main thread is ending the run: the answer thread starts no round
        self._finished = False  # the last round's controls are applied
        self._waiting: int | None = None  # the round the plant waits to start (pace or pause); None: one is under way
        self.rounds_from_answer_thread = 0  # rounds started by ``_round_complete`` (the rest: by the main thread)
        self._t_warm: float | None = None  # when round WARMUP_ROUNDS started
        self._putting: tuple[float, str] | None = None  # (since, what) while the round loop puts the measurements
        self._token = None  # alive/plant/0, once declared
        # the per-round path's bindings (class docstring)
        self.pacer = self.pace.pacer
        self._held = not self.pacer.free  # the answer thread asks the pacer before it starts a round
        self._have = self._feed.states  # round -> leader state
        self._vanished = self._book.vanished  # watched processes whose liveliness token vanished
        times = self.pace.times
        self._starts, self._ends, self._tmask = times.starts, times.ends, times.mask

    @property
    def log(self) -> ProcessLog | None:
        """The plant's log (``run`` makes it with the session); the collaborators log to it too."""
        return self._log

    @log.setter
    def log(self, log: ProcessLog) -> None:
        self._log = self.pace.log = self._book.log = self._intake.log = self._feed.log = log

    # ------------------------------------------------------------------ lost processes

    def _lose(self, i: int, k: int, why: str) -> None:
        """Follower i is lost from round k (from k + 1 if its answer for k is in): its
        outage begins, and its process is told to stop."""
        start = self._book.lose(i, k, why, self._intake.round)
        if start is None:
            return
        try:  # a frozen process that wakes up must leave, not answer rounds it no longer has
            self.meas_pubs[i - 1].put(wire.encode_event("stop", f"agent-{i} lost from round {start}: {why}",
                                                        run=self.keys.run_id, sender="plant", k=k, level="error"))
        except zenoh.ZError:
            pass

    def wake(self) -> None:
        """The watchdog's deadline passed: wake the round loop — and if it is stuck in a
        put, say so on stderr (a put to Zenoh would block the same way)."""
        putting = self._putting or self._feed.putting
        if putting is not None:
            since, what = putting
            print(f"{time.strftime('%H:%M:%S')} [plant] error: blocked for {time.monotonic() - since:.1f} s in a put "
                  f"on {what}: a subscriber that stopped reading holds up Zenoh's lowlatency transport, which has "
                  "no send timeout", file=sys.stderr, flush=True)
        self.inbox.wake()

    def _wake_main(self) -> None:
        """Wake the main thread (an abort posted, a process vanished, every answer of a round in at its start)."""
        self.inbox.wake()

    # ------------------------------------------------------------------ the main thread's messages

    def _on_event(self, payload: bytes, k: int) -> None:
        """An event on the orchestrator's key: a ``stop`` ends the run."""
        key = self.keys.event("orchestrator")
        try:
            ev = wire.decode_event(payload, run=self.keys.run_id, sender="orchestrator")
        except wire.WireError as exc:
            self._log.reject(key, str(exc), payload)
            return
        if ev.kind != "stop":
            self._log.reject(key, f"a '{ev.kind}' event where only 'stop' is acted on", payload)
            return
        raise Abort(f"stopped by the orchestrator during round {k}: {ev.text}", None, k)

    def _on_control(self, payload: bytes) -> None:
        """A control from the orchestrator (``PaceKeeper.take_control``): pause, resume, step
        or pace; the answer thread's view of the pacer (``_held``) follows it."""
        if self.pace.take_control(payload, self._next_round(), self._waiting):
            self._halt(self._waiting)
        self._held = not self.pacer.free

    def _next_round(self) -> int:
        """The round a control acts from: the one waited for, or the one after the round
        under way (0 before round 0)."""
        if self._waiting is not None:
            return self._waiting
        return 0 if self._intake.round is None else self.k + 1

    def _check(self, k: int, answers, leader) -> None:
        """A lost process, or round k's deadline passed with answers (or the leader's
        state) missing: a follower lost (under "drift" / "restart"), or Abort."""
        vanished = self._vanished  # (appended to by the liveliness thread, meanwhile too)
        if vanished and self.tolerant:
            for who in [w for w in vanished if w.startswith("agent-")]:
                vanished.remove(who)
                self._lose(int(who[6:]), k, "its process exited (its liveliness token vanished)")
        # a follower that vanished since the line above (two lost with one host) is a loss
        # for the next call, not an abort
        fatal = [w for w in vanished if not (self.tolerant and w.startswith("agent-"))]
        if fatal:
            who = fatal[0]
            raise Abort(f"{who} exited (its liveliness token vanished) during round {k}", who, k)
        if self.watchdog.expired():
            late = [f"agent-{i + 1}" for i, a in enumerate(answers) if a is None] if answers is not None else []
            note = self._intake.refused_note
            if self.tolerant and late and leader is not None:
                for who in late:
                    self._lose(int(who[6:]), k, f"it did not answer round {k} within {self.timeout_s:g} s "
                                                f"(runtime.round_timeout_s){note(who, k)}")
                return
            refused = note(late[0], k) if late else ""
            if leader is None:
                late.append("leader")
            names = _some(late)
            raise Abort(f"{names} did not answer round {k} within {self.timeout_s:g} s "
                        f"(runtime.round_timeout_s){refused}", late[0] if late else None, k)

    # ------------------------------------------------------------------ the round loop

    def _round_complete(self, r) -> None:
        """Round r's last answer, in the answer thread: apply the controls and start the
        next round right here — no hand-off to the main thread, whose wake-up (a condition
        variable, the GIL handed over) sat on every round's serial path.  Only a round that
        can simply go on is run here (every answer in, the next leader state at hand, no lost
        process, no abort pending, not the last round, the lock free); anything else wakes
        the main thread, which decides as it always did (``_step``)."""
        lock = self._lock
        if not self._closing and lock.acquire(blocking=False):
            try:
                if self._intake.round is r and r.k + 1 < self.sc.rounds and self._can_go_on(r):
                    self.rounds_from_answer_thread += 1
                    self._advance(r)
                    return
            except Exception as exc:  # noqa: BLE001 - the main thread ends the run with it
                self.inbox.put("error", exc)
                return
            finally:
                lock.release()
        self.inbox.wake()

    def _can_go_on(self, r) -> bool:
        return (not r.missing and r.k + 1 in self._have and self._intake.abort is None and not self._vanished
                and (not self._held or self.pacer.due(r.k + 1)))

    def _drive(self) -> None:
        """The main thread during the rounds: take leader batches, events and wake-ups from
        the inbox and, under ``_lock``, act on the round under way (``_step``) — which
        usually the answer thread has already moved on (``_round_complete``)."""
        get, log, leader_gate, control_gate, lock = self.inbox.get, self._log, self._feed.gate, self.pace.gate, \
            self._lock
        pace = self.pace
        timeout = HEALTH_S
        while not self._finished:
            try:
                gate, what, payload = get(timeout=timeout)
            except queue.Empty:
                gate = what = payload = None
            with lock:
                if gate is None:
                    log.tick()
                elif gate is leader_gate:
                    self._feed.take(payload, self.k)
                elif gate is control_gate:
                    self._on_control(payload)
                elif gate is CONTROL:
                    if what == "error":
                        raise payload
                elif gate is not WAKE:
                    self._on_event(payload, self.k)
                if not self._finished:
                    self._step()
                now = time.monotonic()
                if now >= pace.health_due:
                    self._health(now)
                # until the next health event, or the round waited for is due (never a busy loop:
                # a wait of 0 is a round that starts right after the next wake-up's _step)
                timeout = pace.health_due - now
                w = self._waiting
                if w is not None:
                    due_in = self.pacer.wait_s(w)
                    if due_in is not None and due_in < timeout:
                        timeout = due_in

    def _step(self) -> None:
        """Round k's state seen from the main thread: an abort posted, a lost process, the
        round's deadline passed (``_check``), or the round complete and the next leader
        state in — then the main thread runs the round on itself."""
        abort = self._intake.abort
        if abort is not None:
            raise abort
        w = self._waiting
        if w is not None:  # no round in flight: the pace or a pause holds the next one
            if self._vanished:
                self._check(w, None, self._have.get(w))  # a lost process still ends the run (or is lost)
            if self.pacer.due(w):
                self._go(w)
            return
        r = self._intake.round
        k, have = r.k, self._have
        if self._vanished or r.missing or k + 1 not in have:
            self._check(k, r.blocks, have.get(k + 1))  # a lost process, or the round's deadline passed
            if r.missing or k + 1 not in have:
                return
        self._advance(r)

    def _advance(self, r) -> None:
        """Round r's controls applied; round r.k + 1 started — or, when the pacer says not
        yet, waited for (``_wait_at``) — or the loop ends.  Under ``_lock``."""
        self._tail(r)
        t = perf_counter()
        k = r.k
        self._ends[k & self._tmask] = t
        k += 1
        if self._held and not self.pacer.due(k):
            self._wait_at(k)
        elif k < self.sc.rounds:
            self._head(k, t)
        else:
            self._finished = True
            self.watchdog.disarm()

    def _go(self, k: int) -> None:
        """Round k is due: start it (k = rounds: the end of the run)."""
        self._waiting = None
        if k < self.sc.rounds:
            self._head(k)
        else:
            self._finished = True
            self.watchdog.disarm()

    def _head(self, k: int, t: float | None = None) -> None:
        """The start of round k (docs/design.md "Round k"): sense, the N measurements out, the
        leader asked ahead, round k − 1 logged while the followers compute.  ``t``: its
        start stamp, if the caller has taken one."""
        self._starts[k & self._tmask] = perf_counter() if t is None else t
        if self._held:
            self.pacer.started(k)
        log = self._log
        self.k = log.k = k
        if k == WARMUP_ROUNDS:
            self._t_warm = time.perf_counter()
        self.watchdog.arm(self.timeout_s)  # the round's bound covers its puts too
        book = self._book
        if book.joins:
            book.take_back(k)
        r = self._intake.open_round(k)  # before the measurements: the answers may come right after them
        if self.tolerant:
            book.fill(r)  # the rows of the followers lost before round k
            if not r.missing:
                self.inbox.wake()
        payloads = self._truth.measure(k)
        self._putting = (time.monotonic(), self._meas_key)
        out = book.out
        for i0, (p, m) in enumerate(zip(self.meas_pubs, payloads)):
            if out and i0 + 1 in out:
                continue  # a lost follower: no measurement (its body is still sensed by the others)
            p.put(m)
        self._putting = None
        feed = self._feed
        feed.ask(k + feed.batch)
        self._tel.log_done()  # log round k−1 while the followers compute round k
        self._loop_gc.tick(k)
        log.tick()

    def _tail(self, r) -> None:
        """The end of round k: the answers stacked, the plant stepped, the round kept for the log."""
        k, have = r.k, self._have
        leader_next = have[k + 1]
        have.pop(k - 1, None)  # rounds arrive in order and each round drops the one before
        if self.tolerant:
            book = self._book
            done = self._tel.done = self._truth.step(r.blocks, leader_next, book.answered)
            book.rows = done[3].flat  # the controls: a lost follower's row is held from its last one
        else:
            self._tel.done = self._truth.step(r.blocks, leader_next, None)

    # ------------------------------------------------------------------ pace, pause, health

    def _wait_at(self, k: int) -> None:
        """Round k is not due yet (the pace) or the plant is paused: no round in flight until
        it is, the watchdog disarmed (``_head`` arms it again), so no pause loses anyone."""
        self._waiting = k
        self.watchdog.disarm()
        if self.pacer.halted:
            self._halt(k)
        else:
            due_in = self.pacer.wait_s(k)
            if due_in is not None and due_in > TELEMETRY_MAX_AGE_S:  # a slow pace: the record out now, not later
                self._tel.log_done()
                self._tel.flush()

    def _halt(self, k: int) -> None:
        """Paused before round k: what the plant holds of the telemetry goes out (the live
        view shows the paused state), and it says so (once per pause)."""
        if self.pace.announced == k:
            return
        self._tel.log_done()
        self._tel.flush()
        self.pace.say_paused(k)

    def _health(self, now: float) -> None:
        """The once-a-second "health" event (``PaceKeeper.health``).  Main thread, under ``_lock``."""
        w = self._waiting
        if w is not None:
            last_ended = last_started = w - 1
        elif self._finished:
            last_ended = last_started = self.sc.rounds - 1
        else:
            last_started = self.k
            last_ended = self.k - 1
        self.pace.health(now, last_started, last_ended, self._tel.sender.waiting)

    def _wait_first_leader_state(self):
        """Wait for the leader's state of round 0 (before any measurement goes out; every
        later round is moved on by ``_round_complete`` or ``_drive``) and return it.
        Raises Abort on timeout, a lost process, a stop request or an error."""
        have, get, log, leader_gate = self._have, self.inbox.get, self._log, self._feed.gate
        while True:
            abort = self._intake.abort
            if abort is not None:
                raise abort
            if self._vanished:
                self._check(0, None, have.get(0))
            if 0 in have:
                break
            try:
                gate, what, payload = get(timeout=1.0)
            except queue.Empty:
                log.tick()
                continue
            if gate is leader_gate:
                self._feed.take(payload, self.k)
            elif gate is self.pace.gate:
                self._on_control(payload)
            elif gate is WAKE:  # a lost process or the watchdog: the state is not in yet
                self._check(0, None, None)
            elif gate is CONTROL:
                if what == "error":
                    raise payload
            else:
                self._on_event(payload, 0)
        self.watchdog.disarm()
        return have[0]

    # ------------------------------------------------------------------ the run

    def run(self) -> int:
        """The run, from readiness to the end event: EXIT_OK, or EXIT_ABORTED after an abort
        event.  What it opens is closed in one place, the ExitStack (last opened, first
        closed)."""
        params = plant_params_from_scenario(self.sc)
        tel_opts = collector_options(self.opts) if self.collector else None
        with contextlib.ExitStack() as stack:
            tel_session = open_session(tel_opts) if tel_opts is not None else None
            if tel_session is not None:
                stack.callback(self._close_telemetry_session, tel_session)
            session = stack.enter_context(open_session(self.opts))
            ready, required = self._open(session, tel_session)
            self._loop_gc = loop_gc = RoundLoopGC()
            # closed in this order: the lock (if a failing run took it), the collector, the watchdog,
            # the subscriptions (callbacks must not touch a closing session), liveliness, the token, the log
            stack.callback(self._log.close)
            stack.callback(self._undeclare_token)
            stack.callback(ready.close)
            stack.callback(self.inbox.close)
            stack.callback(self.watchdog.close)
            stack.callback(loop_gc.stop)
            try:
                self._run_rounds(session, ready, required, params)
                return EXIT_OK
            except Exception as exc:  # noqa: BLE001 - every failure ends the run the same clean way
                self._closing = True  # the answer thread starts no round from here on
                ignore_stop_signals()
                self._book.watching = False
                # the round state is the answer thread's while it runs a round; one stuck in a
                # put (a subscriber that stopped reading) is not waited for
                if self._lock.acquire(timeout=CLOSE_LOCK_S):
                    stack.callback(self._lock.release)
                self._abort_run(exc)
                return EXIT_ABORTED

    def _open(self, session, tel_session) -> tuple[Readiness, list]:
        """The log, the inbox and its subscriptions, the watchdog, liveliness and the
        publishers, on ``session`` (telemetry on ``tel_session`` if there is one); the
        readiness watch and the publishers it must see matched."""
        keys, n, run_id = self.keys, self.sc.n_followers, self.keys.run_id
        self.log = log = ProcessLog("plant", run_id, session, keys)
        lim = wire.Limits.of(self.sc, run_id)
        self.inbox = Inbox(log.rejects)
        stop_gate = Gate("stop", key=keys.event("orchestrator"), max_bytes=lim.event, capacity=16,
                         prefixes=(wire.header_prefix("event", run_id),),
                         explain=lambda d: wire.explain_header(d, "event", run_id))
        self.inbox.subscribe(session, session.declare_keyexpr(keys.prefix + "/ctrl/*"), self._intake.gate)
        self.inbox.subscribe(session, keys.leader_state, self._feed.gate)
        self.inbox.subscribe(session, keys.event("orchestrator"), stop_gate)
        self.inbox.subscribe(session, keys.control, self.pace.gate)
        self.watchdog = Watchdog(self)
        ready = Readiness(session, keys, on_leave=self._book.on_leave, on_join=self._book.on_join)
        pub = lambda key, s=session: ready.watch(s.declare_publisher(  # noqa: E731
            s.declare_keyexpr(key), congestion_control=BLOCK, express=True, allowed_destination=REMOTE))
        # (declared key expressions: both ends, and access control, look up a resource id, not the key text)
        self.meas_pubs = [pub(keys.meas(i)) for i in range(1, n + 1)]
        self._feed.pub = pub(keys.leader_req)
        tel_pub = pub(keys.telemetry, tel_session or session)
        self._tel.sender = TelemetrySender(tel_pub)
        return ready, [*self.meas_pubs, self._feed.pub] + ([tel_pub] if self.collector else [])

    def _run_rounds(self, session, ready, required: list, params) -> None:
        """Readiness, round 0 .. rounds − 1, the final record and the "finished" event."""
        sc, keys, log, n, tel = self.sc, self.keys, self._log, self.sc.n_followers, self._tel
        missing = ready.wait_for_names(self._book.watched, self.startup_s, required)
        if missing:
            shown = _some(missing)
            raise Abort(f"not ready after {self.startup_s:g} s (runtime.startup_timeout_s): missing {shown}", None, 0)
        self._book.watching = True
        self._token = session.liveliness().declare_token(keys.alive("plant"))
        # counted as the orchestrator's console counts them (the processes of the roles; the
        # orchestrator, which waits for them, named apart)
        log.event("ready", f"all {n + 2} processes{' and the orchestrator' if self.collector else ''} ready; "
                  f"starting {sc.rounds} rounds"
                  + (f" at {self.pacer.pace:g} × real time" if self.pacer.pace is not None else "")
                  + (", paused at round 0" if self.pacer.paused else ""),
                  stats={"pace": self.pacer.pace, "paused": self.pacer.paused})
        codec = wire.MeasEncoder(keys.run_id, sc.digest)
        self._meas_key = keys.prefix + "/meas"
        self.watchdog.arm(self.timeout_s)
        self._feed.ask(0)
        leader0 = self._wait_first_leader_state()
        truth = self._truth = Truth(sc, params, wire.Dims.of(sc), codec, leader0)
        self._loop_gc.start()
        t0 = time.perf_counter()
        cpu0 = cpu_s()
        if sc.rounds:
            with self._lock:
                times = self.pace.start_timing(time.monotonic())
                self._starts, self._ends, self._tmask = times.starts, times.ends, times.mask
                self.pacer.reanchor(0)  # round 0 is due now, the rounds after it at the pace
                if self._held and not self.pacer.due(0):
                    self._wait_at(0)  # --start-paused
                else:
                    self._head(0)
            self._drive()  # the rounds: run by the answer thread, or by this one when it cannot
            self._health(time.monotonic())  # the last one: how the rounds ended
        plant, leader = truth.plant, truth.leader
        t_end = time.perf_counter()
        loop_s = t_end - t0
        warm_loop_s = None if self._t_warm is None else t_end - self._t_warm
        self._closing = True
        self.k = log.k = sc.rounds
        tel.log_done()
        tel.log_record(make_final_record(plant, leader, sc.sensing_radius_m))
        tel.flush()
        self._book.watching = False
        tel_done = tel.sender.close(TELEMETRY_CLOSE_S)
        stats = {"rounds": sc.rounds, "loop_s": loop_s, "warm_loop_s": warm_loop_s,
                 "warmup_rounds": WARMUP_ROUNDS, "batches": tel.seq,
                 "rejected": log.rejected, "peak_rss_mb": peak_rss_mb(), "cpu_s": cpu_s(),
                 "loop_cpu_s": cpu_s() - cpu0, **tel.sender.stats()}
        if self.tolerant:
            stats.update(self._book.stats())
        if not tel_done:
            log.error(f"{tel.sender.waiting} telemetry batches not sent after {TELEMETRY_CLOSE_S:g} s: "
                      f"the telemetry sender is blocked in a put (a reader that stopped reading)")
        stats["rounds_from_answer_thread"] = self.rounds_from_answer_thread
        log.event("finished", f"{sc.rounds} rounds in {loop_s:.3f} s ({self.rounds_from_answer_thread} "
                              "started from the answer thread)", stats=stats)
        self._stop_all("run finished", "info")

    def _abort_run(self, exc: Exception) -> None:
        """The run failed with ``exc``: what is held of the telemetry out, the abort event,
        "stop" to everyone."""
        log, tel = self._log, self._tel
        # the round under way, or — between rounds (the pace, a pause) — the one not yet
        # started: never a round already logged, which would make the abort a forger's
        k = self._waiting if self._waiting is not None else self.k
        if isinstance(exc, Stopped):
            exc = Abort(f"plant stopped by {exc} during round {k}", None, k)
        elif not isinstance(exc, Abort):
            traceback.print_exc()
            exc = Abort(f"plant failed during round {k}: {type(exc).__name__}: {exc}", "plant", k)
        self.watchdog.disarm()
        stats = {"rounds": exc.k, "batches": tel.seq, "rejected": log.rejected, "peak_rss_mb": peak_rss_mb()}
        if self.tolerant:
            stats.update(self._book.stats())
        try:
            tel.log_done()
            tel.flush()
        except zenoh.ZError:
            pass
        tel.sender.close(TELEMETRY_CLOSE_S / 2)
        # counted after the flush above: the orchestrator drains as many batches as this says,
        # and a count taken before it let the last one (the rounds since the last flush) arrive
        # after the run was written, under load
        stats.update(tel.sender.stats(), batches=tel.seq)
        log.k = k  # between rounds: dated to the next (the last logged one is done)
        log.event("abort", exc.text, level="error", who=exc.who, stats=stats)
        self._stop_all(exc.text, "error")

    def _stop_all(self, text: str, level: str) -> None:
        msg = wire.encode_event("stop", text, run=self.keys.run_id, sender="plant", k=self.k, level=level)
        for p in [*self.meas_pubs, self._feed.pub]:
            try:
                p.put(msg)
            except zenoh.ZError:
                pass

    def _undeclare_token(self) -> None:
        if self._token is not None:
            self._token.undeclare()

    def _close_telemetry_session(self, tel_session) -> None:
        sender = self._tel.sender
        if sender is None or sender.put_since is None:
            tel_session.close()  # (a sender stuck in a put would keep close waiting: the exit ends it)


def run_plant(sc, keys, opts, *, collector: bool = True, startup_timeout_s: float | None = None,
              pace: float | None = None, start_paused: bool = False) -> int:
    return Plant(sc, keys, opts, collector=collector, startup_timeout_s=startup_timeout_s, pace=pace,
                 start_paused=start_paused).run()


def build_parser(ap) -> None:
    add_role_arguments(ap, "plant")


def _run(ns) -> int:
    try:
        pace = parse_pace(ns.pace)
    except ValueError as exc:
        raise RoleSetupError(str(exc)) from None
    sc, keys, opts = load_role_inputs(ns)
    return run_plant(sc, keys, opts, collector=ns.collector, startup_timeout_s=ns.startup_timeout, pace=pace,
                     start_paused=ns.start_paused)


def main(argv: list[str] | None = None, prog: str = "python -m plant") -> int:
    return role_main(build_parser, _run, argv, prog)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
