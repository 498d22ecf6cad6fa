"""The plant as its own OS process: the hub of a distributed run.

    python -m plant --run RUN_ID --scenario runs/RUN_ID/scenario.toml \\
                    --listen tcp/0.0.0.0:7447 [--connect tcp/ORCH_HOST:PORT]

The plant listens; the leader, the followers and the orchestrator connect to it.  It holds
the true state and true parameters and runs the lock-step rounds (design.md "Round k"):

    before round 0   leader/req [0, B) → leader/state of rounds 0 .. B−1
    round k          sense(plant_k, leader_k, ...)  →  meas/<i> for every follower i (impairments: plant/dynamics.py)
                     leader/req for the next B rounds once fewer than B are asked for
                     (B = runtime.leader_batch_rounds: the leader answers a batch ahead)
                     wait for ctrl/<i> of round k from every follower and leader state k+1
                     record = make_record(plant_k, leader_k, meas, controls)  → telemetry batch
                     plant_{k+1} = plant_step(plant_k, stack(u_i), params)
    after the last   make_final_record → telemetry; "finished" event; "stop" to everyone

Receiving: subscribers on the keys addressed to the plant only (``ctrl/*``,
``leader/state``, ``event/orchestrator``) feed one bounded inbox (zflock/net/inbox.py): in
Zenoh's callback a payload is checked for size (``wire.Limits``) and header (its type, run
and a round the plant can act on) before it is queued, so a flood of junk never reaches
the round loop, and nothing ever blocks a Zenoh thread.  Every message that got through is
validated (zflock/net/wire.py) against the key it came on, the round and the scenario's
shapes; a failure is counted with its reason (a line per reason per second) and dropped.
An exact copy of an answer already taken is dropped too; a second, *different* valid answer
of a follower for a round (this one or the last ``CONFLICT_WINDOW``), or a second leader
batch for rounds already taken, aborts the run naming it: without authentication nothing
says which one is genuine, and the round may already rest on the forged one.

Who runs a round: the followers' answers are validated where Zenoh delivers them (the
callback thread of the ``ctrl/*`` subscription, ``_on_ctrl``), and the thread that takes a
round's last answer applies the controls and starts the next round itself (``_advance``:
``plant_step``, sensing, the N measurements out, the leader asked ahead, the last round
logged) — at N = 4 the main thread's wake-up for every round (a condition variable, the
GIL handed over) was a sizeable share of a 0.3 ms round.  It does so only when the round
can simply go on: every answer in, the next leader state at hand, no lost process, no
abort posted, not the last round.  Everything else — leader batches, events, lost
processes, the round's deadline, the end of the run — stays with the main thread
(``_drive``/``_step``/``_check``), which then runs the round itself; the two take turns
under one lock, so the round state has one writer at a time and every policy below acts
as it did when the main thread ran every round.

Telemetry goes out from a thread of its own (``TelemetrySender``) on a session of its own
that connects only where the plant connects (the orchestrator) and listens nowhere, so
no one who connects to the plant's endpoint receives it, and no reader, however slow,
holds up a round: a backlog beyond ``TELEMETRY_BACKLOG`` batches is dropped and counted
(the orchestrator sees the missing sequence numbers).

Lost followers (``runtime.on_follower_loss``, zflock/core/outages.py): under "abort" (the
default) a lost follower ends the run as below.  Under "drift" and "restart" a follower
whose liveliness token vanishes, or that has not answered round k within
``runtime.round_timeout_s``, is *lost* from that round (from k + 1 if its answer for k
was in): its row is ``outages.lost_row`` (u = 0, integrated by ``plant_step``), it gets
no more measurements but a ``stop`` (so a frozen process that wakes up leaves), an answer
it sends later is dropped and counted (``late_answers``), and a warning event carries
``stats.outage`` = {follower, from_round, to_round: None} (the orchestrator restarts it
under "restart").  Every round's record then has ``answered``.  A process that declares
``alive/agent/<i>`` again while i is lost (a restart, or ``zflock agent --rejoin``) is
taken back at the next round boundary k₂: it is sent round k₂'s measurement and its answer
is waited for like any other (the outage's ``to_round`` = k₂; if it does not answer, the
outage goes on).  The plant and the leader stay fail-fast.

Failures (``Abort``): a follower or the leader that does not answer within
``runtime.round_timeout_s`` of the round's start (a watchdog thread wakes the receive
loop; if a round is stuck in a put — Zenoh's lowlatency transport writes to a subscriber's
socket with no timeout, so one that stopped reading blocks the sender — the watchdog says
so on stderr, where the orchestrator's own watchdog reads it), a process whose liveliness token vanishes (reported by Zenoh in milliseconds for a
killed process), a ``stop`` event from the orchestrator, or SIGINT/SIGTERM.  The plant then
publishes every record it has, an ``abort`` event naming the process and the round, and
``stop`` to the others, and exits with status 1.

Pace and pause (``--pace X``, ``--start-paused``, and the orchestrator's controls on
``control/plant``, zflock/net/wire.py "control"): a ``Pacer`` (zflock/core/pacing.py) says
when the next round may start.  While it says not yet — paced and not due, or paused —
``_can_go_on`` says no, so the thread that takes a round's last answer leaves it to the
main thread, which applies the round's controls and waits (``_wait_at``): no round in
flight, the round watchdog disarmed (armed again by the next round's start), so a pause
of any length loses no follower and aborts nothing; its inbox wait is shortened to the
next round's due time (never a busy loop) and it starts that round itself.  On a pause
it logs and flushes the telemetry it holds (the last completed round's record and the
pending batch: the live view shows the paused state) and says "paused at round k"
(stats ``{"paused": true, "k": k, "control": ...}``), and "resumed" when it goes on.  A
control is taken in the main thread, and only if its sequence number is above the last
one taken (a replayed old control is rejected and counted).  The numbers are those of an
unpaced run bit for bit: the pacer only says when.

Health: once a second of wall time the main thread (under ``_lock``) sends a "health"
event (wire.HEALTH_FIELDS: the last round started, rounds per second and the p50 / p99 of
the rounds' busy spans over the last second, pause and pace, the telemetry backlog,
rejections, CPU and memory).  The round path pays for it one ``perf_counter`` and two
stores into preallocated arrays per round (``RoundTimes``).

Readiness: the plant waits until every follower, the leader and (unless
``--no-collector``) the orchestrator have declared their liveliness tokens and every
one of its publishers is matched, then declares ``alive/plant/0`` and starts round 0.
"""
from __future__ import annotations

import dataclasses
import queue
import sys
import threading
import time
import traceback
from collections import deque
from time import perf_counter

import numpy as np
import zenoh

from plant.dynamics import (
    plant_init, plant_params_from_scenario, plant_step, plant_step_and_measure, sense, sensing_init,
)
from zflock.core.outages import lost_row, records_answered
from zflock.core.pacing import Pacer, RoundTimes, pace_text
from zflock.net import wire
from zflock.core.record import make_final_record
from zflock.core.types import Controls
from zflock.net.inbox import CONTROL, WAKE, Backlog, Gate, Inbox
from zflock.net.roleproc import (
    CONFLICT_WINDOW, EXIT_ABORTED, EXIT_OK, ProcessLog, RoleSetupError, RoundLoopGC, Stopped, cpu_s,
    ignore_stop_signals, load_role_inputs, peak_rss_mb, role_main, rss_mb,
)
from zflock.net.cliargs import add_role_arguments, parse_pace
from zflock.net.transport import Readiness, Watchdog, open_session

BLOCK = zenoh.CongestionControl.BLOCK
REMOTE = zenoh.Locality.REMOTE
TELEMETRY_MAX_AGE_S = 0.2
TELEMETRY_BACKLOG = 1024
"""Most telemetry batches waiting for the sender thread (50 rounds each by default)."""
TELEMETRY_BACKLOG_BYTES = 64 * 2**20
"""Most bytes of telemetry waiting for the sender thread: with many followers a batch is
megabytes, and a count alone would let a stalled reader hold gigabytes in the plant."""
MAX_OUTAGES_SENT = 64
"""Most outages the plant's end event lists (with their total: an event stays small)."""
TELEMETRY_CLOSE_S = 5.0
"""How long the plant waits, at the end, for its telemetry backlog to go out."""
WARMUP_ROUNDS = 50
"""The plant also times its loop from the start of this round on (``warm_loop_s`` in its
``finished`` stats): the bare floor's warm-up (orchestrator/floor.py ``--warmup``), so
``zflock bench`` times both after the same first rounds, which run on cold paths."""
CLOSE_LOCK_S = 2.0
"""How long a failing plant waits for a round the answer thread is running (a few hundred
µs normally) before it ends the run anyway (that thread is then stuck in a put)."""
HEALTH_S = 1.0
"""Wall time between two "health" events."""


def _some(names: list[str], shown: int = 8) -> str:
    """"a, b, c" — or the first ``shown`` names and "and K more"."""
    return ", ".join(names[:shown]) + (f" and {len(names) - shown} more" if len(names) > shown else "")


class Abort(Exception):
    """The run cannot go on; ``who`` is the process to blame (or None), ``k`` the round."""

    def __init__(self, text: str, who: str | None, k: int):
        super().__init__(text)
        self.text, self.who, self.k = text, who, k


class _Round:
    """The answers of one round, filled in by the answer thread (``Plant._on_ctrl``), whose
    last one moves the round loop on (``Plant._round_complete``)."""

    __slots__ = ("k", "blocks", "missing", "taken")

    def __init__(self, k: int, n: int, taken: list):
        self.k = k
        self.blocks: list = [None] * n  # agent-i's validated float block at i − 1
        self.missing = n
        self.taken = taken  # the payloads taken, for replays and conflicts (Plant._ctrl_taken[k])


class TelemetrySender:
    """The plant's telemetry batches, put by a thread of their own: the round loop hands a
    batch over and goes on, so a reader that stops reading (with Zenoh's lowlatency
    transport a put waits for every subscriber's socket) holds up this thread, never a
    round.  At most ``max_batches`` batches and ``max_bytes`` bytes wait (a batch alone
    larger than ``max_bytes`` still goes when nothing waits); beyond that a batch is dropped
    and counted — its sequence number stays used, so the orchestrator sees the gap and the
    run is not reported ok."""

    def __init__(self, publisher, max_batches: int = TELEMETRY_BACKLOG, max_bytes: int = TELEMETRY_BACKLOG_BYTES):
        self._pub = publisher
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.backlog = Backlog(max_batches, max_bytes)
        self.sent = 0
        self.dropped = 0
        self.failed = 0
        self.put_since: float | None = None  # when the put under way began
        self.blocked_max_s = 0.0
        self._thread = threading.Thread(target=self._run, name="zflock-telemetry", daemon=True)
        self._thread.start()

    def send(self, parts: list[bytes]) -> bool:
        size = sum(len(part) for part in parts)
        if not self.backlog.admit(size):
            self.dropped += 1
            return False
        self._q.put((parts, size))
        return True

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            parts, size = item
            t0 = self.put_since = time.monotonic()
            try:
                for part in parts:
                    self._pub.put(part)
            except zenoh.ZError:
                self.failed += 1
            self.put_since = None
            self.blocked_max_s = max(self.blocked_max_s, time.monotonic() - t0)
            self.sent += 1
            self.backlog.release(size)

    @property
    def waiting(self) -> int:
        return self.backlog.items

    @property
    def waiting_bytes(self) -> int:
        return self.backlog.bytes

    def close(self, timeout_s: float) -> bool:
        """Let the backlog go out (up to ``timeout_s``); False if the thread is stuck."""
        self._q.put(None)
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def stats(self) -> dict:
        return {"telemetry_sent": self.sent, "telemetry_dropped": self.dropped, "telemetry_unsent": self.backlog.items,
                "telemetry_failed": self.failed, "telemetry_blocked_max_s": round(self.blocked_max_s, 3)}


def collector_options(opts):
    """Zenoh options of the plant's telemetry session: connect where the plant connects
    (the orchestrator), listen nowhere — peers do not forward between other peers, so only
    the processes the plant connects to receive it.  None when the plant connects nowhere
    (the orchestrator connects to it instead): telemetry then goes out on the main session."""
    if not opts.connect:
        return None
    return dataclasses.replace(opts.connecting_only(), listen=())


class Plant:
    def __init__(self, sc, keys, opts, *, collector: bool = True, startup_timeout_s: float | None = None,
                 pace: float | None = None, start_paused: bool = False):
        self.sc = sc
        self.keys = keys
        self.opts = opts
        self.run_id = keys.run_id
        self.n = sc.n_followers
        self.dims = wire.Dims.of(sc)
        self.digest = sc.digest
        self.collector = collector
        self.timeout_s = float(sc.runtime.round_timeout_s)
        self.startup_s = sc.runtime.startup_timeout_s if startup_timeout_s is None else startup_timeout_s
        self.batch_rounds = int(sc.runtime.telemetry_batch_rounds)
        self.watched: set[str] = {"leader"} | {f"agent-{i}" for i in range(1, self.n + 1)}
        if collector:
            self.watched.add("orchestrator")
        self.running = False
        self.lost: list[str] = []
        self.k = 0
        # telemetry
        self._pending: list = []  # the batch's records: bytes, or a round's values packed at the flush (_log_packed)
        self._pending_first_k = 0
        self._pending_last_k = 0
        self._last_flush = time.monotonic()
        self._seq = 0
        self._done = None  # (plant_k, leader_k, meas, controls) of the last completed round, not yet logged
        self.telemetry: TelemetrySender | None = None
        # what was taken, to tell replays from conflicting second messages
        self._ctrl_taken: dict[int, list] = {}  # round -> [payload of follower i's answer or None]
        self._leader_taken: dict[int, bytes] = {}  # first round of a batch -> its payload (the last few)
        self._putting: tuple[float, str] | None = None  # (since, what) while the round loop is in a put
        self._round: _Round | None = None  # the round whose answers are being gathered (None before round 0)
        self._abort: Abort | None = None  # posted by the answer thread
        self._ctrl_prefixes = wire.HeaderPrefixes("ctrl", self.run_id)
        self.ctrl_codec = wire.CtrlDecoder(self.run_id, self.digest, self.dims)
        self._leader_prefixes = wire.HeaderPrefixes("leader_state", self.run_id)
        # leader states, asked for in batches of B rounds, a batch ahead
        self.leader_batch = int(sc.runtime.leader_batch_rounds)
        self._leader: dict[int, object] = {}  # round -> LeaderState, received, not yet used
        self._leader_asked = 0  # rounds 0 .. _leader_asked−1 have been asked for
        self._leader_pending: deque[tuple[int, int]] = deque()  # (first, count) asked, not yet received
        # lost followers (module docstring): only under "drift" / "restart"
        self.tolerant = records_answered(sc.runtime.on_follower_loss)
        self.out: set[int] = set()  # followers lost and not back
        self.outages: list[dict] = []  # {follower, from_round, to_round}, in the order they began
        self.late = [0] * self.n  # answers of lost followers, dropped
        self._rejected: dict[int, tuple[int, str]] = {}  # follower -> (round, why) of the last answer on its key refused
        self._joins: list[int] = []  # lost followers whose liveliness token came back (Zenoh's thread)
        self._take_lock = threading.Lock()  # a loss and an answer of the same follower never cross
        self._answered = None  # this round's answered flags (n,) bool
        self._done_answered = None  # ... of the round in ``_done``
        self._rows = None  # the last round's control rows (for ``lost_row``)
        self._late_prefixes: tuple[bytes, ...] = ()  # ctrl headers of the rounds lost followers were lost in
        # the round loop (``_head``/``_tail``): run under ``_lock`` by whichever thread completes a round
        self._lock = threading.Lock()
        self._closing = False  # the main thread is ending the run: the answer thread starts no round
        self._finished = False  # the last round's controls are applied
        self.rounds_from_answer_thread = 0  # rounds started by ``_round_complete`` (the rest: by the main thread)
        self._plant = self._leader_now = self._sensing = self._meas = self._faults = None
        self._next_meas = None  # round k + 1's measurements, sensed with the step when that applies (_tail)
        self._t_warm: float | None = None  # when round WARMUP_ROUNDS started
        # pace and pause (module docstring): under ``_lock``
        self.pacer = Pacer(sc.dt_s, pace, paused=start_paused)
        self._held = not self.pacer.free  # the answer thread asks the pacer before it starts a round
        self._waiting: int | None = None  # the round the plant waits to start (pace or pause); None: one is under way
        self._announced: int | None = None  # the round the plant said it paused at (None: running, or said so)
        self._control_seq = 0  # the last control taken
        self._paused_by = {"cmd": "start", "seq": 0} if start_paused else None  # the control the pause came from
        self._times = RoundTimes()  # the rounds' start and end stamps, for the health events
        self._starts, self._ends, self._tmask = self._times.starts, self._times.ends, self._times.mask
        self._health_due = 0.0

    # ------------------------------------------------------------------ telemetry

    def _log_record(self, record: dict) -> None:
        self._log_packed(record["k"], wire.pack_record(record))

    def _log_packed(self, k: int, item) -> None:
        """Round k's record into the telemetry batch: its bytes, or the round's values
        ``(plant_k, leader_k, meas, controls, faults, answered)``, packed at the flush."""
        if not self._pending:
            self._pending_first_k = k
        self._pending.append(item)
        self._pending_last_k = k
        if len(self._pending) >= self.batch_rounds or time.monotonic() - self._last_flush >= TELEMETRY_MAX_AGE_S:
            self._flush()

    def _log_done(self) -> None:
        if self._done is not None:
            self._log_packed(int(self._done[0].round), (*self._done, self._done_answered))
            self._done = None

    def _flush(self) -> None:
        """The batch out: its rounds packed here, one after the other — wire.pack_round =
        pack_record(make_record(...)) (+ who answered, in a drift/restart run), compiled —
        rather than one in each round, where a process woken once per round runs it with
        cold caches at several times the cost (benchmarks/README.md, phase D).  What waits
        is immutable (new arrays each round, read-only views) and bounded by the batch's
        size and age."""
        self._last_flush = time.monotonic()
        if not self._pending:
            return
        pack = wire.pack_round
        records = [item if type(item) is bytes else pack(*item[:5], answered=item[5]) for item in self._pending]
        self.telemetry.send(wire.encode_telemetry(records, self._pending_first_k, self._pending_last_k,
                                                  self._seq, self.run_id))
        self._seq += 1
        self._pending = []

    # ------------------------------------------------------------------ liveliness

    def _on_leave(self, name: str) -> None:
        if self.running and name in self.watched:
            if self.tolerant and name.startswith("agent-") and int(name[6:]) in self.out:
                return  # already lost: its process leaving is no news
            self.lost.append(name)
            self.inbox.wake()

    def _on_join(self, name: str) -> None:
        """A liveliness token declared: a lost follower's new process (taken back at the
        next round boundary, ``_take_back``)."""
        if self.running and self.tolerant and name.startswith("agent-") and name in self.watched \
                and int(name[6:]) in self.out:
            self._joins.append(int(name[6:]))

    # ------------------------------------------------------------------ lost followers

    def _lose(self, i: int, k: int, why: str) -> None:
        """Follower i is lost from round k (from k + 1 if its answer for k is in)."""
        if i in self.out:
            return
        r = self._round
        with self._take_lock:
            self.out.add(i)
            answered = r is not None and r.k == k and r.blocks[i - 1] is not None
            if r is not None and r.k == k and not answered:
                r.blocks[i - 1] = self._lost_block(i)
                self._answered[i - 1] = False
                r.missing -= 1
        start = k + 1 if answered else k
        last = next((o for o in reversed(self.outages) if o["follower"] == i), None)
        if last is not None and last["to_round"] == start:  # taken back, never answered: the same outage
            last["to_round"] = None
            outage = last
        else:
            outage = {"follower": i, "from_round": start, "to_round": None}
            self.outages.append(outage)
        self._open_late()
        self.log.warning(f"agent-{i} lost from round {start}: {why}; runtime.on_follower_loss = "
                         f"{self.sc.runtime.on_follower_loss!r}: it drifts with u = 0", stats={"outage": dict(outage)})
        try:  # a frozen process that wakes up must leave, not answer rounds it no longer has
            self.meas_pubs[i - 1].put(wire.encode_event("stop", f"agent-{i} lost from round {start}: {why}",
                                                        run=self.run_id, sender="plant", k=k, level="error"))
        except zenoh.ZError:
            pass

    def _open_late(self) -> None:
        """Admit at the ctrl gate the answers for the rounds the lost followers were lost in
        (a frozen one woken up sends one): ``_on_ctrl`` drops and counts them."""
        self._late_prefixes = wire.header_prefixes("ctrl", self.run_id, sorted({o["from_round"] for o in self.outages
                                                                                if o["to_round"] is None}))

    def _lost_block(self, i: int) -> bytes:
        prev = self._rows[i - 1] if self._rows is not None else None
        return lost_row(prev, self.dims_width, self.dims.p).astype("<f8").tobytes()

    def _fill_lost(self, r: "_Round") -> None:
        """The rows of the followers lost before round r.k (right after ``_open_round``)."""
        answered = self._answered = np.ones(self.n, dtype=bool)
        if self.out:
            with self._take_lock:
                for i in self.out:
                    r.blocks[i - 1] = self._lost_block(i)
                    answered[i - 1] = False
                    r.missing -= 1
            if not r.missing:
                self.inbox.wake()

    def _take_back(self, k: int) -> None:
        """Lost followers whose process came back answer again from round k."""
        while self._joins:
            i = self._joins.pop(0)
            if i not in self.out:
                continue
            self.out.discard(i)
            outage = next(o for o in reversed(self.outages) if o["follower"] == i)
            outage["to_round"] = k
            self._open_late()
            self.log.info(f"agent-{i} rejoined: it answers from round {k} with a fresh controller",
                          stats={"rejoin": {"follower": i, "round": k}})

    def wake(self) -> None:
        """The watchdog's deadline passed: wake the round loop — and if it is stuck in a
        put, say so on stderr (a put to Zenoh would block the same way)."""
        putting = self._putting
        if putting is not None:
            since, what = putting
            print(f"{time.strftime('%H:%M:%S')} [plant] error: blocked for {time.monotonic() - since:.1f} s in a put "
                  f"on {what}: a subscriber that stopped reading holds up Zenoh's lowlatency transport, which has "
                  "no send timeout", file=sys.stderr, flush=True)
        self.inbox.wake()

    # ------------------------------------------------------------------ receiving

    def _ask_leader(self, up_to_round: int) -> None:
        """Ask for batches of leader states until every round ≤ ``up_to_round`` (and ≤ the
        run's last, ``rounds``) has been asked for."""
        last = self.sc.rounds
        while self._leader_asked <= min(up_to_round, last):
            first = self._leader_asked
            count = min(self.leader_batch, last + 1 - first)
            self._leader_pending.append((first, count))
            self._open_leader()  # before the request: the answer may come right after it
            self._putting = (time.monotonic(), self.keys.leader_req)
            self.req_pub.put(wire.encode_leader_request(first, self.run_id, count))
            self._putting = None
            self._leader_asked = first + count

    def _open_leader(self) -> None:
        """Admit leader batches for the rounds asked for, and for those taken lately (to
        spot a second, different batch for them)."""
        rounds = [f for f, _ in self._leader_pending] + list(self._leader_taken)
        self.leader_gate.prefixes = self._leader_prefixes.of(rounds)
        self.leader_gate.seen = {(self.keys.leader_state, p) for p in self._leader_taken.values()}

    def _take_leader(self, payload: bytes) -> None:
        """A leader/state message: the batch asked for first, or rejected."""
        if not self._leader_pending:
            self._second_leader(payload, wire.WireError("leader states that were not asked for"))
            return
        first, count = self._leader_pending[0]
        try:
            states = wire.decode_leader_states(payload, run=self.run_id, dims=self.dims, round=first, count=count,
                                               digest=self.digest)
        except wire.DigestMismatch as exc:
            raise Abort(f"the leader cannot take part in this run: {exc}", "leader", first) from None
        except wire.WireError as exc:
            self._second_leader(payload, exc)
            return
        self._leader_pending.popleft()
        for st in states:
            self._leader[st.round] = st
        self._leader_taken[first] = payload
        if len(self._leader_taken) > CONFLICT_WINDOW:
            del self._leader_taken[next(iter(self._leader_taken))]
        self._open_leader()

    def _second_leader(self, payload: bytes, exc: wire.WireError) -> None:
        """A leader batch that is not the one wanted: a conflict if it is a valid, different
        batch for rounds already taken; else rejected with ``exc``."""
        key = self.keys.leader_state
        try:
            msg = wire.unpack(payload)
            first = msg["k"]
            taken = self._leader_taken.get(first)
            if taken is None:
                raise exc
            if taken == payload:
                raise wire.WireError("an exact copy of a message already taken (a replay)")
            wire.decode_leader_states(msg, run=self.run_id, dims=self.dims, round=first, digest=self.digest)
        except wire.WireError as why:
            self.log.reject(key, str(why), payload)
            return
        raise Abort(f"two different leader batches for rounds from {first} on {key}: a process other than the "
                    "leader publishes on its key (with --security off nothing authenticates the sender); the run's "
                    "numbers cannot be trusted", None, self.k)

    def _open_round(self, k: int) -> None:
        """Admit answers of round k (and of the last CONFLICT_WINDOW rounds, to spot a
        second, different one: the gate's window follows, ``_refresh_ctrl``); forget what
        was taken before."""
        old = self._ctrl_taken.pop(k - CONFLICT_WINDOW - 1, None)
        if old is not None:
            seen = self.ctrl_gate.seen
            for key, payload in zip(self.ctrl_index, old):
                seen.discard((key, payload))
        self._ctrl_taken[k] = taken = [None] * self.n
        self._round = _Round(k, self.n, taken)  # last: from here on the answer thread fills it in

    def _refresh_ctrl(self) -> None:
        """The ctrl gate's window (``ctrl_window``, ``prefixes``) brought up to the open round
        and the lost followers' rounds, before the gate's checks of an answer its fast hook
        left (``Gate.refresh``): rebuilt only when one comes, not every round — the expected
        answers are taken without them.  Run in the ctrl subscription's callback thread; the
        round it reads is opened by whichever thread runs the round, before that round's
        measurements go out, so before any of its answers can come."""
        r, late = self._round, self._late_prefixes
        k = None if r is None else r.k
        if k == self._window_k and late is self._window_late:
            return
        window = [] if k is None else [j for j in range(k, k - CONFLICT_WINDOW - 1, -1) if j >= 0]  # waited for first
        self.ctrl_window = window
        self.ctrl_gate.prefixes = self._ctrl_prefixes.of(window) + late if window else ()
        self._window_k, self._window_late = k, late

    def _explain_ctrl(self, data: bytes) -> str:
        return wire.explain_header(data, "ctrl", self.run_id, self.ctrl_window,
                                   none_open="an answer while no round is open (waiting for the leader's round 0)")

    def _post_abort(self, abort: "Abort") -> None:
        """From the answer thread: the round loop raises ``abort`` when it next wakes."""
        if self._abort is None:
            self._abort = abort
            self.inbox.wake()

    def _on_ctrl(self, key: str, payload: bytes) -> None:
        """A follower's answer, in the callback thread of the ``ctrl/*`` subscription (it
        passed its gate: zflock/net/inbox.py): validated and stored in the open round, whose
        last answer wakes the round loop.  Answers are the per-round hot path: worked on
        where they arrive, the round loop wakes once per round, not once per answer."""
        if self._abort is not None:
            return
        r = self._round
        i = self.ctrl_index.get(key)
        if i is None:
            self.log.reject(key, f"no follower {key.rsplit('/', 1)[-1]!r} in this run (followers 1..{self.n})", payload)
            return
        if i in self.out:
            self.late[i - 1] += 1  # a late answer of a lost follower: dropped
            return
        if r is None:
            self.log.reject(key, "an answer while no round is open (waiting for the leader's round 0)", payload)
            return
        k = r.k
        try:
            block = self.ctrl_codec.decode_block(payload, i, k)  # wire.decode_output_block, compiled
        except wire.DigestMismatch as exc:
            self._post_abort(Abort(f"agent-{i} cannot take part in this run: {exc}", f"agent-{i}", k))
            return
        except wire.WireError as exc:
            abort = self._second_ctrl(i, key, payload, exc, k)
            if abort is not None:
                self._post_abort(abort)
            return
        taken = r.taken
        if taken[i - 1] is not None:
            abort = self._conflict_ctrl(i, key, payload, taken[i - 1], k)
            if abort is not None:
                self._post_abort(abort)
            return
        self._take_ctrl(r, i, key, payload, block)

    def _ctrl_expected(self, key: str, payload: bytes) -> bool:
        """The ``ctrl/*`` gate's fast path (zflock/net/inbox.py ``Gate.fast``): a follower's
        first answer for the open round, in the compiled codec's layout and passing its every
        check (``CtrlDecoder.parse_block``: the whole header of round k from that follower),
        taken as ``_on_ctrl`` takes it; anything else — another layout, a second message, a
        lost follower's, one to reject — is left to the gate's checks and ``_on_ctrl``."""
        r = self._round
        if r is None or self._abort is not None:
            return False
        i = self.ctrl_index.get(key)
        if i is None or i in self.out or r.taken[i - 1] is not None:
            return False
        block = self.ctrl_codec.parse_block(payload, i, r.k)
        if block is None:
            return False
        self._take_ctrl(r, i, key, payload, block)
        return True

    def _take_ctrl(self, r: "_Round", i: int, key: str, payload: bytes, block: bytes) -> None:
        """Agent-i's valid answer for round r.k, taken; the round's last one moves it on."""
        with self._take_lock:
            if i in self.out:  # lost while this answer was being checked
                self.late[i - 1] += 1
                return
            r.taken[i - 1] = payload
            self.ctrl_gate.seen.add((key, payload))
            r.blocks[i - 1] = block
            r.missing -= 1
        if not r.missing:
            self._round_complete(r)

    # ------------------------------------------------------------------ the round loop

    def _round_complete(self, r: "_Round") -> None:
        """Round r's last answer, in the answer thread: apply the controls and start the
        next round right here — no hand-off to the main thread, whose wake-up (a condition
        variable, the GIL handed over) sat on every round's serial path.  Only a round that
        can simply go on is run here (every answer in, the next leader state at hand, no lost
        process, no abort pending, not the last round, the lock free); anything else wakes
        the main thread, which decides as it always did (``_step``)."""
        lock = self._lock
        if not self._closing and lock.acquire(blocking=False):
            try:
                if self._round is r and r.k + 1 < self.sc.rounds and self._can_go_on(r):
                    self.rounds_from_answer_thread += 1
                    self._advance()
                    return
            except Exception as exc:  # noqa: BLE001 - the main thread ends the run with it
                self.inbox.put("error", exc)
                return
            finally:
                lock.release()
        self.inbox.wake()

    def _can_go_on(self, r: "_Round") -> bool:
        return (not r.missing and r.k + 1 in self._leader and self._abort is None and not self.lost
                and (not self._held or self.pacer.due(r.k + 1)))

    def _drive(self) -> None:
        """The main thread during the rounds: take leader batches, events and wake-ups from
        the inbox and, under ``_lock``, act on the round under way (``_step``) — which
        usually the answer thread has already moved on (``_round_complete``)."""
        get, log, leader_gate, control_gate, lock = self.inbox.get, self.log, self.leader_gate, self.control_gate, \
            self._lock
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
                    self._take_leader(payload)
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
                if now >= self._health_due:
                    self._health(now)
                # until the next health event, or the round waited for is due (never a busy loop:
                # a wait of 0 is a round that starts right after the next wake-up's _step)
                timeout = self._health_due - now
                w = self._waiting
                if w is not None:
                    due_in = self.pacer.wait_s(w)
                    if due_in is not None and due_in < timeout:
                        timeout = due_in

    def _step(self) -> None:
        """Round k's state seen from the main thread: an abort posted, a lost process, the
        round's deadline passed (``_check``), or the round complete and the next leader
        state in — then the main thread runs the round on itself."""
        if self._abort is not None:
            raise self._abort
        w = self._waiting
        if w is not None:  # no round in flight: the pace or a pause holds the next one
            if self.lost:
                self._check(w, None, self._leader.get(w))  # a lost process still ends the run (or is lost)
            if self.pacer.due(w):
                self._go(w)
            return
        r = self._round
        k, have = r.k, self._leader
        if self.lost or r.missing or k + 1 not in have:
            self._check(k, r.blocks, have.get(k + 1))  # a lost process, or the round's deadline passed
            if r.missing or k + 1 not in have:
                return
        self._advance()

    def _advance(self) -> None:
        """Round k's controls applied; round k + 1 started — or, when the pacer says not yet,
        waited for (``_wait_at``) — or the loop ends.  Under ``_lock``."""
        r = self._round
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
        """The start of round k (design.md "Round k"): sense, the N measurements out, the
        leader asked ahead, round k − 1 logged while the followers compute.  ``t``: its
        start stamp, if the caller has taken one."""
        self._starts[k & self._tmask] = perf_counter() if t is None else t
        if self._held:
            self.pacer.started(k)
        log = self.log
        self.k = log.k = k
        if k == WARMUP_ROUNDS:
            self._t_warm = time.perf_counter()
        self.watchdog.arm(self.timeout_s)  # the round's bound covers its puts too
        if self._joins:
            self._take_back(k)
        self._open_round(k)  # before the measurements: the answers may come right after them
        if self.tolerant:
            self._fill_lost(self._round)
        meas = self._next_meas
        if meas is not None and meas.round == k:  # sensed with the step (``_tail``): perfect links, no limit
            self._next_meas, faults = None, None
        else:
            meas, self._sensing, faults = sense(self._plant, self._leader_now, self._sensing, self._params)
        payloads = self._meas_codec.encode_all(meas)  # N wire.encode_measurement in one compiled call
        self._meas, self._faults = meas, faults
        self._putting = (time.monotonic(), self._meas_key)
        out = self.out
        for i0, (p, m) in enumerate(zip(self.meas_pubs, payloads)):
            if out and i0 + 1 in out:
                continue  # a lost follower: no measurement (its body is still sensed by the others)
            p.put(m)
        self._putting = None
        self._ask_leader(k + self.leader_batch)
        self._log_done()  # log round k−1 while the followers compute round k
        self._loop_gc.tick(k)
        log.tick()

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
                self._log_done()
                self._flush()

    def _halt(self, k: int) -> None:
        """Paused before round k: what the plant holds of the telemetry goes out (the live
        view shows the paused state), and it says so (once per pause)."""
        if self._announced == k:
            return
        self._log_done()
        self._flush()
        self._announced = k
        by = self._paused_by
        how = ("started paused (--start-paused)" if by is not None and by["cmd"] == "start"
               else f"control {by['seq']} ({by['cmd']})" if by is not None else "paused")
        self.log.info(f"paused at round {k} of {self.sc.rounds} (t = {k * self.sc.dt_s:g} s; {how}): no round in "
                      "flight, the round timeout does not run", stats={"paused": True, "k": k, "control": by})

    def _next_round(self) -> int:
        """The round a control acts from: the one waited for, or the one after the round
        under way (0 before round 0)."""
        if self._waiting is not None:
            return self._waiting
        return 0 if self._round is None else self.k + 1

    def _on_control(self, payload: bytes) -> None:
        """A control from the orchestrator (zflock/net/wire.py "control"): pause, resume,
        step or pace; one not newer than the last taken (a replay) is rejected and counted."""
        key = self.keys.control
        try:
            c = wire.decode_control(payload, run=self.run_id)
        except wire.WireError as exc:
            self.log.reject(key, str(exc), payload)
            return
        if c.seq <= self._control_seq:
            self.log.reject(key, f"control {c.seq} ({c.cmd}) is not newer than the last one taken ({self._control_seq}):"
                                 " a replayed or reordered control", payload)
            return
        self._control_seq = c.seq
        by = {"cmd": c.cmd, "seq": c.seq}
        pacer, at, w = self.pacer, self._next_round(), self._waiting
        if c.cmd == "pause":
            if pacer.pause():
                self._paused_by = by
            if w is not None:  # waiting for the pace: paused now (else at the end of the round under way)
                self._halt(w)
        elif c.cmd == "resume":
            if pacer.resume(at) and self._announced is not None:
                self._announced = None
                self.log.info(f"resumed at round {at} (control {c.seq}), {pace_text(pacer.pace)}",
                              stats={"paused": False, "k": at, "control": by})
        elif c.cmd == "step":
            halted = pacer.halted
            pacer.step(c.rounds, at)
            self._paused_by = by
            if halted:
                self.log.info(f"{c.rounds} round{'s' if c.rounds > 1 else ''} from round {at} (control {c.seq}), "
                              "then paused again", stats={"paused": True, "k": at, "step": c.rounds, "control": by})
        else:
            pacer.set_pace(c.pace, at)
            self.log.info(f"pace {pace_text(c.pace)} from round {at} (control {c.seq})",
                          stats={"pace": c.pace, "k": at, "control": by})
        self._held = not pacer.free

    def _health(self, now: float) -> None:
        """The once-a-second "health" event (wire.HEALTH_FIELDS).  Main thread, under ``_lock``."""
        self._health_due = now + HEALTH_S
        w = self._waiting
        if w is not None:
            last_ended = last_started = w - 1
        elif self._finished:
            last_ended = last_started = self.sc.rounds - 1
        else:
            last_started = self.k
            last_ended = self.k - 1
        rate, p50, p99 = self._times.read(last_ended, perf_counter())
        k = max(last_started, 0)
        self.log.health({"k": k, "t": k * self.sc.dt_s, "rounds_per_s": rate, "round_ms_p50": p50,
                         "round_ms_p99": p99, "paused": self.pacer.paused, "pace": self.pacer.pace,
                         "telemetry_waiting": self.telemetry.waiting, "rejected": self.log.rejected,
                         "cpu_s": cpu_s(), "rss_mb": rss_mb()})

    def _tail(self, r: "_Round") -> None:
        """The end of round k: the answers stacked, the round kept for the log, the plant stepped."""
        k, have = r.k, self._leader
        leader_next = have[k + 1]
        have.pop(k - 1, None)  # rounds arrive in order and each round drops the one before
        controls = Controls.from_blocks(r.blocks, self.dims.p, self.dims.n_params)
        if self.tolerant:
            self._rows, self._done_answered = controls.flat, self._answered
        self._done = (self._plant, self._leader_now, self._meas, controls, self._faults)
        both = plant_step_and_measure(self._plant, controls.u, leader_next, self._params)
        if both is not None:  # the step and round k + 1's sensing in one compiled call (the same values)
            self._plant, self._next_meas = both
        else:
            self._plant = plant_step(self._plant, controls.u, self._params)
        self._leader_now = leader_next

    def _wait_first_leader_state(self):
        """Wait for the leader's state of round 0 (before any measurement goes out; every
        later round is moved on by ``_round_complete`` or ``_drive``) and return it.
        Raises Abort on timeout, a lost process, a stop request or an error."""
        have, get, log, leader_gate = self._leader, self.inbox.get, self.log, self.leader_gate
        while True:
            if self._abort is not None:
                raise self._abort
            if self.lost:
                self._check(0, None, have.get(0))
            if 0 in have:
                break
            try:
                gate, what, payload = get(timeout=1.0)
            except queue.Empty:
                log.tick()
                continue
            if gate is leader_gate:
                self._take_leader(payload)
            elif gate is self.control_gate:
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

    def _second_ctrl(self, i: int, key: str, payload: bytes, exc: wire.WireError, k: int) -> "Abort | None":
        """An answer of agent-i that is not one for round k: a conflict if it is a valid,
        different answer for a round already taken; else rejected with ``exc``."""
        try:
            msg = wire.unpack(payload)
            kk = msg["k"]
            taken = self._ctrl_taken.get(kk) if kk < k else None
            if taken is None or taken[i - 1] is None:
                raise exc
            prev = taken[i - 1]
        except wire.WireError as why:
            self.log.reject(key, str(why), payload)
            self._rejected[i] = (k, str(why))  # named if the round then times out waiting for agent-i
            return None
        return self._conflict_ctrl(i, key, payload, prev, kk, msg)

    def _conflict_ctrl(self, i: int, key: str, payload: bytes, prev: bytes, kk: int,
                       msg: dict | None = None) -> "Abort | None":
        if payload == prev:
            self.log.reject(key, "an exact copy of a message already taken (a replay)", payload)
            return None
        try:
            wire.decode_output_block(payload if msg is None else msg, run=self.run_id, follower_id=i, dims=self.dims,
                                     round=kk, digest=self.digest)
        except wire.WireError as why:
            self.log.reject(key, str(why), payload)
            return None
        return Abort(f"two different answers on {key} for round {kk}: a process other than agent-{i} publishes on "
                     "its key (with --security off nothing authenticates the sender); the run's numbers cannot be "
                     "trusted", None, kk)

    def _on_event(self, payload: bytes, k: int) -> None:
        """An event on the orchestrator's key: a ``stop`` ends the run."""
        key = self.keys.event("orchestrator")
        try:
            ev = wire.decode_event(payload, run=self.run_id, sender="orchestrator")
        except wire.WireError as exc:
            self.log.reject(key, str(exc), payload)
            return
        if ev.kind != "stop":
            self.log.reject(key, f"a '{ev.kind}' event where only 'stop' is acted on", payload)
            return
        raise Abort(f"stopped by the orchestrator during round {k}: {ev.text}", None, k)

    def _check(self, k: int, answers, leader) -> None:
        if self.lost and self.tolerant:
            for who in [w for w in self.lost if w.startswith("agent-")]:
                self.lost.remove(who)
                self._lose(int(who[6:]), k, "its process exited (its liveliness token vanished)")
        if self.lost:
            who = self.lost[0]
            raise Abort(f"{who} exited (its liveliness token vanished) during round {k}", who, k)
        if self.watchdog.expired():
            late = [f"agent-{i + 1}" for i, a in enumerate(answers) if a is None] if answers is not None else []
            if self.tolerant and late and leader is not None:
                for who in late:
                    self._lose(int(who[6:]), k, f"it did not answer round {k} within {self.timeout_s:g} s "
                                                f"(runtime.round_timeout_s){self._refused_note(who, k)}")
                return
            refused = self._refused_note(late[0], k) if late else ""
            if leader is None:
                late.append("leader")
            names = _some(late)
            raise Abort(f"{names} did not answer round {k} within {self.timeout_s:g} s "
                        f"(runtime.round_timeout_s){refused}", late[0] if late else None, k)

    def _refused_note(self, who: str, k: int) -> str:
        """Why no answer of ``who`` was taken in round k, if one on its key was refused: a law
        that diverged (a non-finite u) shows here, not only as a rejection in events.log."""
        if not who.startswith("agent-"):
            return ""
        i = int(who[6:])
        k_refused, why = self._rejected.get(i, (None, ""))
        if k_refused != k:
            return ""
        return f"; an answer on its key for round {k} was refused: {why}"

    # ------------------------------------------------------------------ the run

    def run(self) -> int:
        sc, keys = self.sc, self.keys
        params = plant_params_from_scenario(sc)
        R = sc.sensing_radius_m
        n = self.n
        tel_opts = collector_options(self.opts) if self.collector else None
        tel_session = open_session(tel_opts) if tel_opts is not None else None
        with open_session(self.opts) as session:
            self.log = log = ProcessLog("plant", self.run_id, session, keys)
            lim = wire.Limits.of(sc, self.run_id)
            self.inbox = Inbox(log.rejects)
            self.ctrl_index = {keys.ctrl(i): i for i in range(1, n + 1)}
            self.ctrl_window: list[int] = []
            self._window_k = self._window_late = None  # what ctrl_window is of (``_refresh_ctrl``)
            self.ctrl_gate = Gate("ctrl", max_bytes=lim.ctrl, explain=self._explain_ctrl, handler=self._on_ctrl,
                                  fast=self._ctrl_expected, refresh=self._refresh_ctrl)
            self.leader_gate = Gate("leader", key=keys.leader_state, max_bytes=lim.leader_state, capacity=16,
                                    explain=lambda d: wire.explain_header(
                                        d, "leader_state", self.run_id,
                                        [f for f, _ in self._leader_pending] + list(self._leader_taken),
                                        none_open="leader states that were not asked for"))
            stop_gate = Gate("stop", key=keys.event("orchestrator"), max_bytes=lim.event, capacity=16,
                             prefixes=(wire.header_prefix("event", self.run_id),),
                             explain=lambda d: wire.explain_header(d, "event", self.run_id))
            self.control_gate = Gate("control", key=keys.control, max_bytes=lim.control, capacity=16,
                                     prefixes=(wire.header_prefix("control", self.run_id),),
                                     explain=lambda d: wire.explain_header(d, "control", self.run_id))
            self.inbox.subscribe(session, session.declare_keyexpr(keys.prefix + "/ctrl/*"), self.ctrl_gate)
            self.inbox.subscribe(session, keys.leader_state, self.leader_gate)
            self.inbox.subscribe(session, keys.event("orchestrator"), stop_gate)
            self.inbox.subscribe(session, keys.control, self.control_gate)
            self.watchdog = Watchdog(self)
            ready = Readiness(session, keys, on_leave=self._on_leave, on_join=self._on_join)
            pub = lambda key, s=session: ready.watch(s.declare_publisher(  # noqa: E731
                s.declare_keyexpr(key), congestion_control=BLOCK, express=True, allowed_destination=REMOTE))
            # (declared key expressions: both ends, and access control, look up a resource id, not the key text)
            self.meas_pubs = meas_pubs = [pub(keys.meas(i)) for i in range(1, n + 1)]
            self.dims_width = 4 * self.dims.p + self.dims.n_params + n + 2  # types.output_floats
            self.req_pub = req_pub = pub(keys.leader_req)
            self.tel_pub = pub(keys.telemetry, tel_session or session)
            self.telemetry = TelemetrySender(self.tel_pub)
            token = None
            k = 0
            locked = False
            status = EXIT_OK
            loop_gc = RoundLoopGC()
            loop_s = 0.0
            try:
                required = [*meas_pubs, req_pub] + ([self.tel_pub] if self.collector else [])
                missing = ready.wait_for_names(self.watched, self.startup_s, required)
                if missing:
                    shown = _some(missing)
                    raise Abort(f"not ready after {self.startup_s:g} s (runtime.startup_timeout_s): "
                                f"missing {shown}", None, 0)
                self.running = True
                token = session.liveliness().declare_token(keys.alive("plant"))
                log.event("ready", f"all {n + 2 + int(self.collector)} processes ready; starting {sc.rounds} rounds"
                          + (f" at {self.pacer.pace:g} × real time" if self.pacer.pace is not None else "")
                          + (", paused at round 0" if self.pacer.paused else ""),
                          stats={"pace": self.pacer.pace, "paused": self.pacer.paused})
                self._meas_codec = wire.MeasEncoder(self.run_id, self.digest)
                self._meas_key = keys.prefix + "/meas"
                self._params, self._loop_gc = params, loop_gc
                self.watchdog.arm(self.timeout_s)
                self._ask_leader(0)
                self._leader_now = self._wait_first_leader_state()
                self._plant = plant_init(sc)
                self._sensing = sensing_init(params)
                loop_gc.start()
                t0 = time.perf_counter()
                cpu0 = cpu_s()
                if sc.rounds:
                    with self._lock:
                        self._times = RoundTimes()  # (its first second counts from here)
                        self._starts, self._ends = self._times.starts, self._times.ends
                        self._health_due = time.monotonic() + HEALTH_S
                        self.pacer.reanchor(0)  # round 0 is due now, the rounds after it at the pace
                        if self._held and not self.pacer.due(0):
                            self._wait_at(0)  # --start-paused
                        else:
                            self._head(0)
                    self._drive()  # the rounds: run by the answer thread, or by this one when it cannot
                    self._health(time.monotonic())  # the last one: how the rounds ended
                plant, leader = self._plant, self._leader_now
                t_end = time.perf_counter()
                loop_s = t_end - t0
                warm_loop_s = None if self._t_warm is None else t_end - self._t_warm
                self._closing = True
                k = sc.rounds
                self.k = log.k = k
                self._log_done()
                self._log_record(make_final_record(plant, leader, R))
                self._flush()
                self.running = False
                tel_done = self.telemetry.close(TELEMETRY_CLOSE_S)
                stats = {"rounds": sc.rounds, "loop_s": loop_s, "warm_loop_s": warm_loop_s,
                         "warmup_rounds": WARMUP_ROUNDS, "batches": self._seq,
                         "rejected": log.rejected, "peak_rss_mb": peak_rss_mb(), "cpu_s": cpu_s(),
                         "loop_cpu_s": cpu_s() - cpu0, **self.telemetry.stats()}
                if self.tolerant:
                    stats.update(outages=self.outages[:MAX_OUTAGES_SENT], outages_total=len(self.outages),
                                 late_answers=self.late)
                if not tel_done:
                    log.error(f"{self.telemetry.waiting} telemetry batches not sent after {TELEMETRY_CLOSE_S:g} s: "
                              f"the telemetry sender is blocked in a put (a reader that stopped reading)")
                stats["rounds_from_answer_thread"] = self.rounds_from_answer_thread
                log.event("finished", f"{sc.rounds} rounds in {loop_s:.3f} s ({self.rounds_from_answer_thread} "
                                      "started from the answer thread)", stats=stats)
                self._stop_all(meas_pubs, req_pub, "run finished", "info")
            except Exception as exc:  # noqa: BLE001 - every failure ends the run the same clean way
                self._closing = True  # the answer thread starts no round from here on
                ignore_stop_signals()
                self.running = False
                # the round state is the answer thread's while it runs a round; one stuck in a
                # put (a subscriber that stopped reading) is not waited for
                locked = self._lock.acquire(timeout=CLOSE_LOCK_S)
                k = self.k
                if isinstance(exc, Stopped):
                    exc = Abort(f"plant stopped by {exc} during round {k}", None, k)
                elif not isinstance(exc, Abort):
                    traceback.print_exc()
                    exc = Abort(f"plant failed during round {k}: {type(exc).__name__}: {exc}", "plant", k)
                self.watchdog.disarm()
                stats = {"rounds": exc.k, "batches": self._seq, "rejected": log.rejected,
                         "peak_rss_mb": peak_rss_mb()}
                if self.tolerant:
                    stats.update(outages=self.outages[:MAX_OUTAGES_SENT], outages_total=len(self.outages),
                                 late_answers=self.late)
                if self.telemetry is not None:
                    try:
                        self._log_done()
                        self._flush()
                    except zenoh.ZError:
                        pass
                    self.telemetry.close(TELEMETRY_CLOSE_S / 2)
                    # counted after the flush above: the orchestrator drains as many batches as
                    # this says, and a count taken before it let the last one (the rounds since the
                    # last flush) arrive after the run was written, under load
                    stats.update(self.telemetry.stats(), batches=self._seq)
                log.event("abort", exc.text, level="error", who=exc.who, stats=stats)
                self._stop_all(meas_pubs, req_pub, exc.text, "error")
                status = EXIT_ABORTED
            finally:
                if locked:
                    self._lock.release()
                loop_gc.stop()
                self.running = False
                self.watchdog.close()
                self.inbox.close()  # callbacks must not touch a closing session
                ready.close()
                if token is not None:
                    token.undeclare()
                log.close()
        if tel_session is not None and (self.telemetry is None or self.telemetry.put_since is None):
            tel_session.close()  # (a sender stuck in a put would keep close waiting: the exit ends it)
        return status

    def _stop_all(self, meas_pubs, req_pub, text: str, level: str) -> None:
        msg = wire.encode_event("stop", text, run=self.run_id, sender="plant", k=self.k, level=level)
        for p in [*meas_pubs, req_pub]:
            try:
                p.put(msg)
            except zenoh.ZError:
                pass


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
