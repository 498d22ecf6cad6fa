"""Scaffolding shared by the role processes (plant, leader, agent): command-line flags,
stop signals, and a log that goes both to stderr and, as ``event`` messages, to the
orchestrator — so a run spread over several machines still gathers every process's log
lines into its run directory.

Exit statuses of a role process:
    0   the run finished (or the process was told to stop after it did)
    1   the run was aborted (a peer failed, a timeout, a stop request)
    2   usage error: bad scenario, bad flags, Zenoh could not be configured or opened
    3   a process it depends on vanished (the plant, for a follower or the leader)
    130 / 143  interrupted by SIGINT / SIGTERM
"""
from __future__ import annotations

import argparse
import gc
import resource
import signal
import sys
import threading
import time
import traceback

import zenoh

from zflock.net import wire
from zflock.net.keys import KeyExprError, RunKeys, check_run_id
from zflock.net.transport import Readiness, TransportError, Waker, open_session, options_from_args, role_identity

EXIT_OK = 0
EXIT_ABORTED = 1
EXIT_USAGE = 2
EXIT_PEER_LOST = 3
EXIT_SIGINT = 130
EXIT_SIGTERM = 143

_REJECT_EVENTS_FULL = 20  # first rejections published one by one, then every 100th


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


class RoleSetupError(Exception):
    """Printed as one line; the process exits with status 2."""


def load_role_inputs(ns: argparse.Namespace):
    """(scenario, run keys, Zenoh options) from a role's parsed flags, or RoleSetupError."""
    from zflock.core.scenario import ScenarioError, load_scenario

    try:
        check_run_id(ns.run_id)
        sc = load_scenario(ns.scenario, ns.overrides)
        opts = options_from_args(ns, role_identity(ns, sc.n_followers))
    except (ScenarioError, KeyExprError, TransportError) as exc:
        raise RoleSetupError(str(exc)) from None
    return sc, RunKeys(ns.run_id), opts


class ProcessLog:
    """Log lines of one process: to stderr (its logs/<name>.err in a launched run) and
    as ``event`` messages to the orchestrator."""

    def __init__(self, name: str, run_id: str, session: zenoh.Session | None = None, keys: RunKeys | None = None):
        self.name = name
        self.run_id = run_id
        self._pub = None
        self.rejected = 0
        self.k = 0
        if session is not None and keys is not None:
            self._pub = session.declare_publisher(keys.event(name), congestion_control=zenoh.CongestionControl.BLOCK)

    def _emit(self, kind: str, level: str, text: str, who: str | None = None, stats: dict | None = None,
              publish: bool = True) -> None:
        stamp = time.strftime("%H:%M:%S")
        print(f"{stamp} [{self.name}] {level}: {text}", file=sys.stderr, flush=True)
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

    def reject(self, key: str, reason: str, payload: bytes | None = None) -> None:
        """A message that failed validation: logged with the reason, never acted on."""
        self.rejected += 1
        n = self.rejected
        sender = wire.sender_of(payload) if payload is not None else None
        text = f"rejected a message on {key}" + (f" (claims to be from {sender!r})" if sender else "") + f": {reason}"
        publish = n <= _REJECT_EVENTS_FULL or n % 100 == 0
        if n == _REJECT_EVENTS_FULL + 1:
            text += " (further rejections are counted; every 100th is reported)"
        self._emit("rejected", "warning", text, publish=publish, stats={"rejected": n})

    def close(self) -> None:
        if self._pub is not None:
            try:
                self._pub.undeclare()
            except zenoh.ZError:
                pass
            self._pub = None


def role_main(build: callable, run: callable, argv: list[str] | None, prog: str) -> int:
    """Parse flags with ``build(parser)``, then ``run(ns)``; one-line errors, no traceback."""
    ap = argparse.ArgumentParser(prog=prog)
    build(ap)
    return role_run(run, ap.parse_args(argv), prog)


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


def answer_plant(sc, keys, opts, *, name: str, alive_key: str, in_key: str, out_key: str, answer,
                 startup_timeout_s: float | None = None, unit: str = "rounds") -> int:
    """The loop of a process that answers the plant, one message per round (the followers
    and the leader): ``answer(msg, k) -> bytes`` decodes the k-th request (raising
    ``wire.WireError`` for one to reject), calls the role's step function and encodes the
    reply, which is published on ``out_key``.

    Readiness: the liveliness token ``alive_key`` is declared only once the subscriber on
    ``in_key`` exists and the ``out_key`` publisher is matched by the plant.  A ``stop``
    event from the plant ends the loop (status 0, or 1 for an abort); a vanished plant ends
    it with status 3; SIGINT / SIGTERM with 130 / 143.  A rejected message is logged with its
    reason and dropped, and the loop waits for the real one — except a scenario-digest
    mismatch, which no later message can repair: it is logged as an error and the process
    exits with status 2 (the plant then names it).
    """
    run_id = keys.run_id
    startup = sc.runtime.startup_timeout_s if startup_timeout_s is None else startup_timeout_s
    with open_session(opts.connecting_only()) as session:
        log = ProcessLog(name, run_id, session, keys)
        sub = session.declare_subscriber(in_key)
        waker = Waker(session, in_key)
        plant_gone = threading.Event()

        def on_leave(who: str) -> None:
            if who == "plant":
                plant_gone.set()
                waker.wake()

        ready = Readiness(session, keys, on_leave=on_leave)
        pub = ready.watch(session.declare_publisher(out_key, congestion_control=zenoh.CongestionControl.BLOCK, express=True))
        token = None
        k = 0
        loop_gc = RoundLoopGC()
        try:
            if ready.wait_for_names((), startup, [pub]):
                log.error(f"not ready after {startup:g} s: no plant subscribed to {out_key}")
                return EXIT_ABORTED
            token = session.liveliness().declare_token(alive_key)
            loop_gc.start()
            while True:
                payload = sub.recv().payload.to_bytes()
                if waker.is_wake(payload):
                    if plant_gone.is_set():
                        log.error(f"the plant vanished (liveliness lost) while waiting for {unit[:-1]} {k}")
                        return EXIT_PEER_LOST
                    continue
                try:
                    msg = wire.unpack(payload)
                    if msg["type"] == "event":
                        ev = wire.decode_event(msg, run=run_id, sender="plant")
                        if ev.kind == "stop":
                            (log.info if ev.level == "info" else log.warning)(
                                f"stopping after {k} {unit}: {ev.text}",
                                stats={"peak_rss_mb": peak_rss_mb(), "cpu_s": cpu_s(), "rounds": k, "rejected": log.rejected})
                            return EXIT_OK if ev.level == "info" else EXIT_ABORTED
                        raise wire.WireError(f"unexpected '{ev.kind}' event")
                    reply = answer(msg, k)
                except wire.DigestMismatch as exc:
                    log.error(f"cannot take part in this run: {exc}")
                    return EXIT_USAGE
                except wire.WireError as exc:
                    log.reject(in_key, str(exc), payload)
                    continue
                pub.put(reply)
                k += 1
                log.k = k
                loop_gc.tick(k)
        except Stopped as exc:
            ignore_stop_signals()
            log.warning(f"stopped by {exc} at {unit[:-1]} {k}")
            return exc.exit_status
        except Exception as exc:  # noqa: BLE001 - a bug must still leave a line in the run's log
            traceback.print_exc()
            log.error(f"failed at round {k}: {type(exc).__name__}: {exc}")
            return EXIT_ABORTED
        finally:
            loop_gc.stop()
            waker.close()  # before anything else: callbacks must not touch a closing session
            ready.close()
            if token is not None:
                token.undeclare()
            log.close()

