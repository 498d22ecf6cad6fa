"""Scaffolding shared by the role processes (plant, leader, agent):

* ``role_main`` / ``role_run``: a role's flags (``role_parser``), its scenario, run keys
  and Zenoh options (``load_role_inputs``, from what the fork server preloaded when it
  can), stop signals (SIGINT / SIGTERM raise ``Stopped``), one-line errors;
* ``ProcessLog``: a log that goes both to stderr and, as ``event`` messages, to the
  orchestrator — so a run spread over several machines still gathers every process's log
  lines into its run directory — with rejected messages counted per reason per second;
* ``RoundLoopGC``: the cyclic garbage collector held off while the rounds run;
* ``answer_plant`` / ``Responder``: the loop of a process that answers the plant (the
  followers and the leader), one reply per request, described by a ``RoleProtocol``:
  requests answered in Zenoh's callback thread (a compiled fast path for the one expected
  next, the general path for the rest), the plant's stop obeyed once the plant has left,
  replays dropped, a second different request for a round a conflict (docs/design.md,
  "Untrusted input").

Exit statuses of a role process:
    0   the run finished (or the process was told to stop after it did)
    1   the run was aborted (a peer failed, a timeout, a stop request)
    2   usage error: bad scenario, bad flags, Zenoh could not be configured or opened
    3   a process it depends on vanished (the plant, for a follower or the leader)
    130 / 143  interrupted by SIGINT / SIGTERM
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import gc
import hashlib
import queue
import resource
import signal
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Callable

import zenoh

from zflock.net import wire
from zflock.net.inbox import CONTROL, Gate, Inbox, RejectLog
from zflock.net.keys import KeyExprError, RunKeys, check_run_id
from zflock.net.transport import (Readiness, TransportError, open_session, options_from_args, role_identity,
                                  zenoh_defaults)
from zflock.errors import EXIT_FAILED as EXIT_ABORTED  # the exit statuses above: zflock/errors.py's table
from zflock.errors import EXIT_OK, EXIT_PEER_LOST, EXIT_SIGINT, EXIT_SIGTERM, EXIT_USAGE, UsageError

CONFLICT_WINDOW = 2
"""Rounds back a receiver keeps the messages it acted on, to tell a replayed copy (the
same bytes: dropped) from a second, different message for a round already taken (a
conflict: without authentication nothing says which of the two is genuine, so the run
must not be reported ok)."""


class Stopped(Exception):
    """Raised in the main thread by SIGINT / SIGTERM (interrupts a blocking ``recv``)."""

    def __init__(self, signum: int):
        self.signum = signum
        super().__init__(signal.Signals(signum).name)

    @property
    def exit_status(self) -> int:
        return EXIT_SIGINT if self.signum == signal.SIGINT else EXIT_SIGTERM


def install_stop_signals() -> None:
    """SIGINT and SIGTERM raise ``Stopped`` in the main thread (only there)."""
    if threading.current_thread() is not threading.main_thread():
        return

    def handler(signum, _frame):
        raise Stopped(signum)

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def ignore_stop_signals() -> None:
    """While cleaning up, a second signal must not cut the cleanup short."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)


def peak_rss_mb() -> float:
    """This process's peak resident memory [MiB]: ``VmHWM`` of /proc/self/status (the
    high-water mark of this program's own address space; ``ru_maxrss`` would also count a
    large parent's memory from before ``exec``), or ``ru_maxrss`` where /proc is absent."""
    try:
        with open("/proc/self/status", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


_PAGE_MB = resource.getpagesize() / 2**20


def rss_mb() -> float:
    """This process's resident memory now [MiB] (/proc/self/statm; the peak where /proc is absent)."""
    try:
        with open("/proc/self/statm", "rb") as f:
            return int(f.read().split()[1]) * _PAGE_MB
    except (OSError, ValueError, IndexError):
        return peak_rss_mb()


def cpu_s() -> float:
    """CPU seconds used by this process so far (all threads, user + system)."""
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


class RoundLoopGC:
    """Python's cyclic garbage collector held off while a process runs its rounds.

    A round allocates a few hundred short-lived objects (arrays, messages, dataclasses)
    and creates no reference cycles (tests/test_wire.py checks the agent's and the
    plant's paths), yet the collector would scan the young generation every ~700
    allocations — several times a round, on every process.  ``start`` moves everything
    built during set-up to the permanent generation and disables automatic collection;
    ``tick(k)`` collects the young generation every ``every`` rounds (bounding what a
    rare cycle, e.g. a rejected message's traceback, can hold); ``stop`` restores the
    collector.  Measured once on the 2-core VM (bench scenario, 4 followers): ~15 % less
    CPU per round in every process.
    """

    def __init__(self, every: int = 4096):
        self.every = int(every)
        self._was_enabled = False

    def start(self) -> None:
        self._was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()

    def tick(self, k: int) -> None:
        if k % self.every == 0:
            gc.collect(0)

    def stop(self) -> None:
        gc.unfreeze()
        if self._was_enabled:
            gc.enable()


class RoleSetupError(UsageError):
    """Printed as one line; the process exits with status 2."""


_PRELOADED: dict = {}
"""(scenario path, its bytes' SHA-256, overrides) -> Scenario, filled by ``preload_role_inputs``
in the fork server before it forks a role (orchestrator/run/forkserver.py)."""


def _scenario_key(path, overrides) -> tuple | None:
    try:
        data = Path(path).read_bytes()
    except (OSError, TypeError, ValueError):
        return None  # a built-in scenario's name, or a path that is not there: load_scenario says
    return (str(path), hashlib.sha256(data).hexdigest(), tuple(overrides or ()))


def _load_scenario(path, overrides):
    """``load_scenario(path, overrides)``, taken from what the fork server preloaded when
    the file's bytes are still the same."""
    from zflock.core.scenario import load_scenario

    key = _scenario_key(path, overrides) if _PRELOADED else None
    sc = _PRELOADED.get(key) if key is not None else None
    return sc if sc is not None else load_scenario(path, overrides or ())


def preload_role_inputs(build, argv: list[str]) -> None:
    """In the fork server, before it forks a role whose flags are ``argv`` (its parser
    built by ``build``): load its scenario and the wire limits once, so the children
    inherit them instead of each parsing and validating the scenario file again (≈ 30 ms
    of CPU each at 256 followers: 256 children spent ~8 s of CPU on it); build the role's
    flag parser (``role_parser``) and read the Zenoh defaults its session config needs
    (transport ``zenoh_defaults``) once, ≈ 3 ms of a child's CPU together.  Best effort:
    anything wrong is left for the child to report."""
    from zflock.core.scenario import load_scenario

    try:
        role_parser(build, default_prog(build))
        zenoh_defaults()
        ap = argparse.ArgumentParser(add_help=False)
        build(ap)
        ns, _ = ap.parse_known_args(argv)
        key = _scenario_key(ns.scenario, ns.overrides)
        if key is None or key in _PRELOADED:
            return
        sc = load_scenario(ns.scenario, ns.overrides)
        _PRELOADED.clear()
        _PRELOADED[key] = sc
        wire.Limits.of(sc, ns.run_id)
    except (Exception, SystemExit):  # noqa: BLE001 - the child reports it, in its own words
        return


def default_prog(build) -> str:
    """The ``prog`` of the role whose parser ``build`` makes, as ``python -m <role>``
    names it (``agent.process.build_parser`` → ``python -m agent``)."""
    return "python -m " + build.__module__.removesuffix(".process")


@functools.lru_cache(maxsize=16)
def role_parser(build, prog: str) -> argparse.ArgumentParser:
    """The flag parser of a role (``build(parser)`` adds its flags), made once per process
    and reused: parsing does not change it.  The fork server makes it before it forks, so
    a child parses its flags with the parser it inherits (building one cost a follower
    ≈ 2–3 ms of CPU on this VM, most of it copy-on-write faults of argparse's objects)."""
    ap = argparse.ArgumentParser(prog=prog)
    build(ap)
    return ap


def load_role_inputs(ns: argparse.Namespace):
    """(scenario, run keys, Zenoh options) from a role's parsed flags, or RoleSetupError."""
    from zflock.core.scenario import ScenarioError

    try:
        check_run_id(ns.run_id)
        sc = _load_scenario(ns.scenario, ns.overrides)
        opts = options_from_args(ns, role_identity(ns, sc.n_followers))
    except (ScenarioError, KeyExprError, TransportError) as exc:
        raise RoleSetupError(str(exc)) from None
    # a role waits as long for its links as for the others to be ready (≥ the usual 10 s):
    # 256 followers started at once on 2 loaded cores took more than 10 s to connect
    startup = ns.startup_timeout if getattr(ns, "startup_timeout", None) is not None else sc.runtime.startup_timeout_s
    wait_ms = max(opts.connect_timeout_ms, int(float(startup) * 1000))
    return sc, RunKeys(ns.run_id), dataclasses.replace(opts, connect_timeout_ms=wait_ms)


class ProcessLog:
    """Log lines of one process: to stderr (its logs/<name>.err in a launched run) and
    as ``event`` messages to the orchestrator.  Rejected messages go through a
    ``RejectLog``: a count per reason per second, the first examples kept (``tick`` from
    the main loop reports them, ``close`` whatever is left)."""

    def __init__(self, name: str, run_id: str, session: zenoh.Session | None = None, keys: RunKeys | None = None):
        self.name = name
        self.run_id = run_id
        self._pub = None
        self.k = 0
        self.rejects = RejectLog(self._report_rejects)
        if session is not None and keys is not None:
            # REMOTE: a process never hears its own events (a put of its own into its own
            # full inbound queue, read only by the thread making the put, would deadlock it)
            self._pub = session.declare_publisher(keys.event(name), congestion_control=zenoh.CongestionControl.BLOCK,
                                                  allowed_destination=zenoh.Locality.REMOTE)

    @property
    def rejected(self) -> int:
        return self.rejects.total

    def _emit(self, kind: str, level: str, text: str, who: str | None = None, stats: dict | None = None,
              publish: bool = True, quiet: bool = False) -> None:
        if not quiet:
            stamp = time.strftime("%H:%M:%S")
            print(f"{stamp} [{self.name}] {level}: {wire.printable(text)}", file=sys.stderr, flush=True)
        if publish and self._pub is not None:
            try:
                self._pub.put(wire.encode_event(kind, text, run=self.run_id, sender=self.name, k=self.k,
                                                level=level, who=who, stats=stats))
            except (zenoh.ZError, wire.WireError):
                pass

    def info(self, text: str, **kw) -> None:
        self._emit("log", "info", text, **kw)

    def warning(self, text: str, **kw) -> None:
        self._emit("log", "warning", text, **kw)

    def error(self, text: str, **kw) -> None:
        self._emit("log", "error", text, **kw)

    def event(self, kind: str, text: str, level: str = "info", **kw) -> None:
        self._emit(kind, level, text, **kw)

    def health(self, stats: dict) -> None:
        """A "health" event (wire.HEALTH_FIELDS) to the orchestrator; not printed: it comes
        once a second and is for the live view, not the process's log."""
        self._emit("health", "debug", "health", stats=stats, quiet=True)

    def reject(self, key: str, reason: str, payload: bytes | None = None) -> None:
        """A message that failed validation: counted with the reason, never acted on."""
        self.rejects.note(key, reason, payload)

    def _report_rejects(self, text: str, total: int) -> None:
        self._emit("rejected", "warning", text, stats={"rejected": total})

    def tick(self) -> None:
        """Report the rejections of the last period, if it is over (cheap when not)."""
        if self.rejects.due():
            self.rejects.flush()

    def close(self) -> None:
        self.rejects.flush(force=True)
        if self._pub is not None:
            try:
                self._pub.undeclare()
            except zenoh.ZError:
                pass
            self._pub = None


def role_main(build: callable, run: callable, argv: list[str] | None, prog: str) -> int:
    """Parse flags with ``build(parser)`` (``role_parser``), then ``run(ns)``; one-line
    errors, no traceback."""
    return role_run(run, role_parser(build, prog).parse_args(argv), prog)


def role_run(run: callable, ns: argparse.Namespace, prog: str) -> int:
    """``run(ns)`` with stop signals installed; one-line errors, no traceback."""
    install_stop_signals()
    try:
        return int(run(ns))
    except (RoleSetupError, TransportError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except Stopped as exc:
        return exc.exit_status
    except ModuleNotFoundError as exc:
        print(f"{prog}: missing dependency '{exc.name}'", file=sys.stderr)
        return EXIT_USAGE


STOP_IN_FLIGHT_S = 0.25
"""How long a process whose plant has left waits for the plant's stop still in flight."""


@dataclasses.dataclass(frozen=True)
class RoleProtocol:
    """What a process that answers the plant (a follower, the leader) exchanges with it:
    one reply on ``out_key`` per request on ``in_key``.

    ``name``, ``alive_key``: the process's name (its log's and events' sender) and its
    liveliness token.  Requests are ``request_type`` messages of at most ``max_bytes``;
    ``expected(k)`` is the round (header ``k``) of the k-th.  ``answer(msg, k) -> bytes``
    decodes the k-th request (raising ``wire.WireError`` for one to reject), calls the
    role's step function and encodes the reply; ``validate(msg, header_k)`` decodes a
    request without acting on it (is a second request a valid one: a conflict?).
    ``answer_fast(payload, header_k) -> bytes | None``, if given, is tried first on the raw
    payload: the reply to the request expected next if it is in the canonical layout and
    passes every check (the compiled codec), else None, and the general path decides.
    ``unit`` is what the role counts in its log lines ("rounds", "requests")."""

    name: str
    alive_key: str
    in_key: str
    out_key: str
    request_type: str
    max_bytes: int
    answer: Callable[[dict, int], bytes]
    validate: Callable[[dict, int], object]
    expected: Callable[[int], int]
    answer_fast: Callable[[bytes, int], bytes | None] | None = None
    unit: str = "rounds"


def answer_plant(sc, keys, opts, role: RoleProtocol, *, startup_timeout_s: float | None = None,
                 rejoin: bool = False) -> int:
    """The loop of a process that answers the plant (``Responder``), on a session of its
    own that connects only (the plant listens); its exit status.

    ``rejoin``: the process joins a run under way (a restarted follower, ``--rejoin``): the
    first request it answers may be of any round (header ``k``), and it counts from there
    (``answer(msg, k)`` with that round first; plant/process.py takes it back at a round
    boundary)."""
    startup = sc.runtime.startup_timeout_s if startup_timeout_s is None else startup_timeout_s
    with contextlib.ExitStack() as stack:
        session = stack.enter_context(open_session(opts.connecting_only()))
        log = ProcessLog(role.name, keys.run_id, session, keys)
        stack.callback(log.close)  # last, after the responder's own teardown
        responder = Responder(role, log, run_id=keys.run_id, stop_wait_s=max(float(sc.runtime.round_timeout_s), 2.0),
                              rejoin=rejoin)
        return responder.run(session, keys, startup)


class Responder:
    """One role's answers to the plant (``answer_plant``; docs/design.md "Untrusted input").

    Requests are answered in the Zenoh callback thread of the ``in_key`` subscription, as
    they pass its gate (zflock/net/inbox.py): the one expected next on the fast path
    (``on_expected``, ``Gate.fast``), anything else on the general path (``on_request``).
    The main thread (``run``) waits for the end: a lost plant (exit status 3), a stop, a
    signal (130 / 143), or what the answering thread posts in ``done`` (a conflict, a
    digest mismatch, a bug).

    * A ``stop`` event from the plant ends the loop (status 0, or 1 for an abort) once the
      plant has left too: the genuine plant exits right after its stop, while a stop that
      someone else forged is followed by the plant's next request — that stop is reported
      and ignored.  (A plant that neither leaves nor asks within ``stop_wait_s`` is obeyed
      anyway.)
    * A rejected message is counted with its reason and the loop waits for the real one;
      an exact copy of a request answered in the last ``CONFLICT_WINDOW`` is a replay.
    * A second, different valid request for a round already answered ends the loop with
      status 1, naming it: an answer may rest on a forged request.  A scenario-digest
      mismatch, which no later message can repair, ends it with status 2.

    The two threads share ``k``, ``stop``, ``done``, ``started``, ``joining`` and ``stale``
    (each written by one of them, read by the other).  Attributes are slots, and more than
    twenty: the fast path reads its callables and the shared state as one attribute each,
    once per request."""

    __slots__ = ("role", "log", "run_id", "stop_wait_s", "inbox", "gate", "window", "recent", "loop_gc", "pub",
                 "plant_gone", "_expected", "_answer_fast", "_prefixes", "_event_prefix", "_token",
                 "k", "stop", "done", "started", "joining", "stale")

    def __init__(self, role: RoleProtocol, log: ProcessLog, *, run_id: str, stop_wait_s: float, rejoin: bool = False):
        self.role, self.log, self.run_id = role, log, run_id
        self.stop_wait_s = stop_wait_s
        self._expected, self._answer_fast = role.expected, role.answer_fast
        self.inbox = Inbox(log.rejects)
        self.gate = Gate(role.in_key, key=role.in_key, max_bytes=max(role.max_bytes, wire.MAX_EVENT_BYTES),
                         explain=self.explain, handler=self.on_request)
        if role.answer_fast is not None:
            self.gate.fast, self.gate.refresh = self.on_expected, self.refresh
        self.window: list[int] = []  # the rounds the gate admits, the one expected first
        self.recent: dict[int, bytes] = {}  # header k -> the request answered for it, the last CONFLICT_WINDOW
        self.loop_gc = RoundLoopGC()
        self.pub = None  # the reply publisher (``run`` declares it; ``put(reply)`` is all this uses)
        self.plant_gone = threading.Event()
        self._prefixes = wire.HeaderPrefixes(role.request_type, run_id)
        self._event_prefix = wire.header_prefix("event", run_id)
        self._token = None
        # shared by the two threads
        self.k = 0  # requests answered
        # a stop from the plant, and until when to wait for its leaving
        self.stop: tuple[wire.Event, float] | None = None
        self.done: tuple[int, str] | None = None  # (exit status, error line) posted by the answering thread
        self.started = False  # the liveliness token is declared: requests may come
        self.joining = rejoin  # a rejoiner that has answered nothing yet: its first round is not known
        self.stale = False  # the gate's window is behind ``k`` (the fast path moved on): rebuilt when needed
        self._open_window(0)

    # ------------------------------------------------------------------ the answering thread

    def explain(self, data: bytes) -> str:
        """Why the gate turned ``data`` away."""
        return wire.explain_header(data, self.role.request_type, self.run_id, self.window)

    def _open_window(self, k: int) -> None:
        """The gate admits the k-th request, the last ones answered (a replay or a conflict
        is told apart by the general path) and the plant's events."""
        self.stale = False
        if self.joining:  # any round: the plant is where it is
            self.window = []
            self.gate.prefixes = (wire.header_prefix(self.role.request_type, self.run_id), self._event_prefix)
            return
        self.window = [self._expected(k), *self.recent]
        self.gate.prefixes = self._prefixes.of(self.window) + (self._event_prefix,)
        self.gate.seen = {(self.role.in_key, payload) for payload in self.recent.values()}

    def refresh(self) -> None:
        """``Gate.refresh``: the window brought up to ``k`` if the fast path moved on."""
        if self.stale:
            self._open_window(self.k)

    def _finish(self, status: int, text: str) -> None:
        """The answering thread ends the loop (the first status posted wins)."""
        if self.done is None:
            self.done = (status, text)
            self.inbox.put("done")

    def _answered(self, hk: int, payload: bytes, k: int) -> None:
        """The k-th request (header round hk) answered: kept for replays and conflicts."""
        recent = self.recent
        recent[hk] = payload
        if len(recent) > CONFLICT_WINDOW:
            del recent[next(iter(recent))]
        self.k = k + 1
        self.log.k = k + 1

    def on_expected(self, key: str, payload: bytes) -> bool:
        """The gate's fast path (``Gate.fast``): the request expected next, in the compiled
        codec's layout and passing its every check, answered as ``on_request`` answers it;
        anything else (another layout, an event, a replay, a request to reject, a stop
        pending, a rejoiner's first request) is left to the gate's checks and
        ``on_request``.  The gate's window is rebuilt only when the general path next needs
        it (``refresh``), not every round."""
        if self.done is not None or not self.started or self.stop is not None or self.joining:
            return False
        k = self.k
        hk = self._expected(k)
        try:
            reply = self._answer_fast(payload, hk)
        except wire.WireError:  # (the frame limit) on_request rejects it, saying why
            return False
        if reply is None:
            return False
        # the reply first: the next request is taken by this thread only after this returns,
        # so the bookkeeping below need not come before it
        self.pub.put(reply)
        self._answered(hk, payload, k)
        self.stale = True  # the gate's prefixes and seen are of round k: refresh() rebuilds them if asked
        self.loop_gc.tick(k + 1)
        self.log.tick()
        return True

    def on_request(self, key: str, payload: bytes) -> None:
        """A message that passed the gate (the general path): the plant's stop, a replay, a
        conflict, a request to reject, or the request to answer."""
        if self.done is not None or not self.started:
            return
        role = self.role
        k = self.k
        try:
            hk = self._expected(k)
            # a rejoiner learns its first round from the message itself: the slow path
            fast = self._answer_fast is not None and not self.joining
            reply = self._answer_fast(payload, hk) if fast else None
            msg = wire.unpack(payload) if reply is None else None
            if msg is not None and msg["type"] == "event":
                ev = wire.decode_event(msg, run=self.run_id, sender="plant")
                if ev.kind != "stop":
                    raise wire.WireError(f"unexpected '{ev.kind}' event")
                if self.stop is None:
                    self.stop = (ev, time.monotonic() + self.stop_wait_s)
                self.inbox.wake()
                return
            hk = msg["k"] if msg is not None else hk
            if msg is not None and hk in self.recent:
                if payload == self.recent[hk]:
                    raise wire.WireError("an exact copy of a message already taken (a replay)")
                role.validate(msg, hk)
                self._finish(EXIT_ABORTED, f"two different requests on {role.in_key} for round {hk}: a process other "
                                           "than the plant publishes on this key (with --security off nothing "
                                           "authenticates the sender); stopping, since an answer may rest on the "
                                           "forged one")
                return
            if reply is None:
                if self.joining:
                    k = hk if type(hk) is int and hk >= 0 else k
                reply = role.answer(msg, k)
            self.joining = False
        except wire.DigestMismatch as exc:
            self._finish(EXIT_USAGE, f"cannot take part in this run: {exc}")
            return
        except wire.WireError as exc:
            self.log.reject(key, str(exc), payload)
            return
        if self.stop is not None:
            self.log.warning(f"ignored a 'stop' on {role.in_key} that claimed to be the plant's "
                             f"({self.stop[0].text!r}): the plant went on with {role.unit[:-1]} {k} (forged?)")
            self.stop = None
        self._answered(hk, payload, k)
        self._open_window(k + 1)  # before the reply: the plant's next request may come right after it
        self.pub.put(reply)
        self.loop_gc.tick(k + 1)
        self.log.tick()

    def _on_leave(self, who: str) -> None:
        if who == "plant":
            self.plant_gone.set()
            self.inbox.wake()

    # ------------------------------------------------------------------ the main thread

    def run(self, session, keys: RunKeys, startup_s: float) -> int:
        """Subscribe, declare the reply publisher, wait for the plant, declare the
        liveliness token and wait for the end; the exit status.  What it opens is closed in
        one place, the ExitStack (last opened, first closed)."""
        role = self.role
        self.inbox.subscribe(session, session.declare_keyexpr(role.in_key), self.gate)
        ready = Readiness(session, keys, on_leave=self._on_leave)
        self.pub = ready.watch(session.declare_publisher(session.declare_keyexpr(role.out_key),
                                                         congestion_control=zenoh.CongestionControl.BLOCK,
                                                         express=True))
        with contextlib.ExitStack() as stack:
            # closed in this order: ``done`` set (the answering thread does nothing more), the
            # subscription (callbacks must not touch a closing session), the collector, liveliness, the token
            stack.callback(self._undeclare_token)
            stack.callback(ready.close)
            stack.callback(self.loop_gc.stop)
            stack.callback(self.inbox.close)
            stack.callback(self._end)
            try:
                return self._serve(session, ready, startup_s)
            except Stopped as exc:
                ignore_stop_signals()
                self.done = (exc.exit_status, "")
                self.log.warning(f"stopped by {exc} at {role.unit[:-1]} {self.k}")
                return exc.exit_status
            except Exception as exc:  # noqa: BLE001 - a bug must still leave a line in the run's log
                self.done = (EXIT_ABORTED, "")
                traceback.print_exc()
                self.log.error(f"failed at round {self.k}: {type(exc).__name__}: {exc}")
                return EXIT_ABORTED

    def _serve(self, session, ready, startup_s: float) -> int:
        role, log, inbox = self.role, self.log, self.inbox
        if ready.wait_for_names((), startup_s, [self.pub]):
            log.error(f"not ready after {startup_s:g} s: no plant subscribed to {role.out_key}")
            return EXIT_ABORTED
        self.loop_gc.start()
        self.started = True
        self._token = session.liveliness().declare_token(role.alive_key)  # the plant may ask from now on
        while True:
            stop = self.stop
            try:
                got, what, item = inbox.get(timeout=1.0 if stop is None else max(0.0, stop[1] - time.monotonic()))
            except queue.Empty:
                got = what = item = None
            if self.done is not None:
                status, text = self.done
                log.error(text)
                return status
            if got is CONTROL and what == "error":
                raise item
            stop = self.stop
            if self.plant_gone.is_set():
                # the plant's stop and its leaving travel apart (the departure may be
                # reported as its link closes): a stop may still be on its way
                deadline = time.monotonic() + STOP_IN_FLIGHT_S
                while self.stop is None and time.monotonic() < deadline:
                    try:
                        inbox.get(timeout=max(0.0, deadline - time.monotonic()))
                    except queue.Empty:
                        pass
                if self.stop is not None:
                    return self._stopping(self.stop[0])
                log.error(f"the plant vanished (liveliness lost) while waiting for {role.unit[:-1]} {self.k}")
                return EXIT_PEER_LOST
            if stop is not None and time.monotonic() >= stop[1]:
                return self._stopping(stop[0])
            log.tick()

    def _stopping(self, ev: wire.Event) -> int:
        (self.log.info if ev.level == "info" else self.log.warning)(
            f"stopping after {self.k} {self.role.unit}: {ev.text}",
            stats={"peak_rss_mb": peak_rss_mb(), "cpu_s": cpu_s(), "rounds": self.k, "rejected": self.log.rejected})
        return EXIT_OK if ev.level == "info" else EXIT_ABORTED

    def _end(self) -> None:
        """The loop is over: the answering thread does nothing more."""
        self.done = self.done or (EXIT_OK, "")

    def _undeclare_token(self) -> None:
        if self._token is not None:
            self._token.undeclare()
