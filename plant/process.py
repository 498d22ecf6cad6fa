"""The plant as its own OS process: the hub of a distributed run.

    python -m plant --run RUN_ID --scenario runs/RUN_ID/scenario.toml \\
                    --listen tcp/0.0.0.0:7447 [--connect tcp/ORCH_HOST:PORT]

The plant listens; the leader, the followers and the orchestrator connect to it.  It holds
the true state and true parameters and runs the lock-step rounds (design.md "Round k"):

    before round 0   leader/req [0, B) → leader/state of rounds 0 .. B−1
    round k          measure(plant_k, leader_k, R)  →  meas/<i> for every follower i
                     leader/req for the next B rounds once fewer than B are asked for
                     (B = runtime.leader_batch_rounds: the leader answers a batch ahead)
                     wait for ctrl/<i> of round k from every follower and leader state k+1
                     record = make_record(plant_k, leader_k, meas, controls)  → telemetry batch
                     plant_{k+1} = plant_step(plant_k, stack(u_i), params)
    after the last   make_final_record → telemetry; "finished" event; "stop" to everyone

Receiving: one FIFO subscriber on the run's whole prefix (its own publishers are
``allowed_destination = REMOTE``, so it never hears itself), dispatching on the key.  Every
message is validated (zflock/net/wire.py) against the key it came on, the round and the
scenario's shapes; a failure is logged with its reason and dropped, as is a second answer
from the same follower in one round.

Failures (``Abort``): a follower or the leader that does not answer within
``runtime.round_timeout_s`` (a watchdog thread wakes the receive loop with a local
message), a process whose liveliness token vanishes (reported by Zenoh in milliseconds for a
killed process), a ``stop`` event from the orchestrator, or SIGINT/SIGTERM.  The plant then
publishes every record it has, an ``abort`` event naming the process and the round, and
``stop`` to the others, and exits with status 1.

Readiness: the plant waits until every follower, the leader and (unless
``--no-collector``) the orchestrator have declared their liveliness tokens and every
one of its publishers is matched, then declares ``alive/plant/0`` and starts round 0.
"""
from __future__ import annotations

import sys
import time
import traceback
from collections import deque

import zenoh

from plant.dynamics import plant_init, plant_params_from_scenario, plant_step, sense, sensing_init
from zflock.net import wire
from zflock.core.record import make_final_record, make_record
from zflock.core.types import Controls
from zflock.net.roleproc import (
    EXIT_ABORTED, EXIT_OK, ProcessLog, RoundLoopGC, Stopped, cpu_s, ignore_stop_signals, load_role_inputs, peak_rss_mb,
    role_main,
)
from zflock.net.cliargs import add_role_arguments
from zflock.net.transport import Readiness, Waker, Watchdog, open_session

BLOCK = zenoh.CongestionControl.BLOCK
REMOTE = zenoh.Locality.REMOTE
TELEMETRY_MAX_AGE_S = 0.2


def _some(names: list[str], shown: int = 8) -> str:
    """"a, b, c" — or the first ``shown`` names and "and K more"."""
    return ", ".join(names[:shown]) + (f" and {len(names) - shown} more" if len(names) > shown else "")


class Abort(Exception):
    """The run cannot go on; ``who`` is the process to blame (or None), ``k`` the round."""

    def __init__(self, text: str, who: str | None, k: int):
        super().__init__(text)
        self.text, self.who, self.k = text, who, k


class Plant:
    def __init__(self, sc, keys, opts, *, collector: bool = True, startup_timeout_s: float | None = None):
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
        self._pending: list[bytes] = []
        self._pending_first_k = 0
        self._pending_last_k = 0
        self._last_flush = time.monotonic()
        self._seq = 0
        self._done = None  # (plant_k, leader_k, meas, controls) of the last completed round, not yet logged
        # leader states, asked for in batches of B rounds, a batch ahead
        self.leader_batch = int(sc.runtime.leader_batch_rounds)
        self._leader: dict[int, object] = {}  # round -> LeaderState, received, not yet used
        self._leader_asked = 0  # rounds 0 .. _leader_asked−1 have been asked for
        self._leader_pending: deque[tuple[int, int]] = deque()  # (first, count) asked, not yet received

    # ------------------------------------------------------------------ telemetry

    def _log_record(self, record: dict) -> None:
        if not self._pending:
            self._pending_first_k = record["k"]
        self._pending.append(wire.pack_record(record))
        self._pending_last_k = record["k"]
        if len(self._pending) >= self.batch_rounds or time.monotonic() - self._last_flush >= TELEMETRY_MAX_AGE_S:
            self._flush()

    def _log_done(self) -> None:
        if self._done is not None:
            self._log_record(make_record(*self._done))
            self._done = None

    def _flush(self) -> None:
        self._last_flush = time.monotonic()
        if not self._pending:
            return
        for part in wire.encode_telemetry(self._pending, self._pending_first_k, self._pending_last_k,
                                          self._seq, self.run_id):
            self.tel_pub.put(part)
        self._seq += 1
        self._pending = []

    # ------------------------------------------------------------------ liveliness

    def _on_leave(self, name: str) -> None:
        if self.running and name in self.watched:
            self.lost.append(name)
            self.waker.wake()

    # ------------------------------------------------------------------ receiving

    def _ask_leader(self, up_to_round: int) -> None:
        """Ask for batches of leader states until every round ≤ ``up_to_round`` (and ≤ the
        run's last, ``rounds``) has been asked for."""
        last = self.sc.rounds
        while self._leader_asked <= min(up_to_round, last):
            first = self._leader_asked
            count = min(self.leader_batch, last + 1 - first)
            self.req_pub.put(wire.encode_leader_request(first, self.run_id, count))
            self._leader_pending.append((first, count))
            self._leader_asked = first + count

    def _take_leader(self, payload: bytes) -> None:
        """A leader/state message: the batch asked for first, or rejected."""
        key = self.keys.leader_state
        if not self._leader_pending:
            self.log.reject(key, "leader states that were not asked for", payload)
            return
        first, count = self._leader_pending[0]
        try:
            states = wire.decode_leader_states(payload, run=self.run_id, dims=self.dims, round=first, count=count,
                                               digest=self.digest)
        except wire.DigestMismatch as exc:
            raise Abort(f"the leader cannot take part in this run: {exc}", "leader", first) from None
        except wire.WireError as exc:
            self.log.reject(key, str(exc), payload)
            return
        self._leader_pending.popleft()
        for st in states:
            self._leader[st.round] = st

    def _wait(self, k: int, want_ctrl: bool, leader_round: int):
        """Collect round k's answers (if ``want_ctrl``: each follower's validated float
        block) until the leader state of ``leader_round`` is in too; returns (blocks, that
        state).  Raises Abort on timeout, a lost process or a stop request."""
        n = self.n
        blocks: list = [None] * n
        missing = n if want_ctrl else 0
        have = self._leader
        sub, log = self.sub, self.log
        ctrl_head, n_prefix, index_of = self.ctrl_head, len(self.keys.prefix) + 1, self.keys.index_of
        leader_key, wake_key, stop_key = self.keys.leader_state, self.waker.key, self.keys.event("orchestrator")
        event_head = self.keys.prefix + "/event/"
        run_id, dims, digest = self.run_id, self.dims, self.digest
        self.watchdog.arm(self.timeout_s)
        while missing or leader_round not in have:
            sample = sub.recv()
            key = str(sample.key_expr)
            payload = sample.payload.to_bytes()
            if key.startswith(ctrl_head):
                i = index_of(key[n_prefix:], "ctrl") or 0
                if not 1 <= i <= n:
                    log.reject(key, f"no follower {key[len(ctrl_head):]!r} in this run (followers 1..{n})", payload)
                    continue
                try:
                    block = wire.decode_output_block(payload, run=run_id, follower_id=i, dims=dims, round=k,
                                                   digest=digest)
                except wire.DigestMismatch as exc:
                    raise Abort(f"agent-{i} cannot take part in this run: {exc}", f"agent-{i}", k) from None
                except wire.WireError as exc:
                    log.reject(key, str(exc), payload)
                    continue
                if not want_ctrl:
                    log.reject(key, f"an answer while no round is open (waiting for the leader's round {leader_round})")
                    continue
                if blocks[i - 1] is not None:
                    log.reject(key, f"duplicate answer from agent-{i} for round {k}", payload)
                    continue
                blocks[i - 1] = block
                missing -= 1
            elif key == leader_key:
                self._take_leader(payload)
            elif key == wake_key:
                if self.waker.is_wake(payload):
                    self._check(k, blocks if want_ctrl else None, have.get(leader_round))
                else:
                    log.reject(key, "a wake-up that this process did not send", payload)
            elif key == stop_key:
                self._on_event(payload, k)
            elif key.startswith(event_head):
                continue  # the other processes' events are for the orchestrator
            else:
                log.reject(key, "nothing is addressed to the plant on this key", payload)
        self.watchdog.disarm()
        have.pop(leader_round - 2, None)  # rounds arrive in order and each round drops the one before
        return blocks, have[leader_round]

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
        if self.lost:
            who = self.lost[0]
            raise Abort(f"{who} exited (its liveliness token vanished) during round {k}", who, k)
        if self.watchdog.expired():
            late = [f"agent-{i + 1}" for i, a in enumerate(answers) if a is None] if answers is not None else []
            if leader is None:
                late.append("leader")
            names = _some(late)
            raise Abort(f"{names} did not answer round {k} within {self.timeout_s:g} s "
                        f"(runtime.round_timeout_s)", late[0] if late else None, k)

    # ------------------------------------------------------------------ the run

    def run(self) -> int:
        sc, keys = self.sc, self.keys
        params = plant_params_from_scenario(sc)
        R = sc.sensing_radius_m
        n = self.n
        with open_session(self.opts) as session:
            self.log = log = ProcessLog("plant", self.run_id, session, keys)
            self.sub = session.declare_subscriber(keys.everything)
            self.ctrl_head = keys.prefix + "/ctrl/"
            self.waker = Waker(session, keys.wake("plant"))
            self.watchdog = Watchdog(self.waker)
            ready = Readiness(session, keys, on_leave=self._on_leave)
            pub = lambda key: ready.watch(session.declare_publisher(  # noqa: E731
                key, congestion_control=BLOCK, express=True, allowed_destination=REMOTE))
            meas_pubs = [pub(keys.meas(i)) for i in range(1, n + 1)]
            self.req_pub = req_pub = pub(keys.leader_req)
            self.tel_pub = pub(keys.telemetry)
            token = None
            k = 0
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
                log.event("ready", f"all {n + 2 + int(self.collector)} processes ready; starting {sc.rounds} rounds")
                run_id, digest = self.run_id, self.digest
                self._ask_leader(0)
                _, leader = self._wait(0, False, 0)
                plant = plant_init(sc)
                sensing = sensing_init(params)
                loop_gc.start()
                t0 = time.perf_counter()
                cpu0 = cpu_s()
                for k in range(sc.rounds):
                    self.k = log.k = k
                    loop_gc.tick(k)
                    meas, sensing, faults = sense(plant, leader, sensing, params)
                    for p, m in zip(meas_pubs, meas):
                        p.put(wire.encode_measurement(m, run_id, digest))
                    self._ask_leader(k + self.leader_batch)
                    self._log_done()  # log round k−1 while the followers compute round k
                    blocks, leader_next = self._wait(k, True, k + 1)
                    controls = Controls.from_blocks(blocks, self.dims.p, self.dims.n_params)
                    self._done = (plant, leader, meas, controls, faults)
                    plant = plant_step(plant, controls.u, params)
                    leader = leader_next
                loop_s = time.perf_counter() - t0
                k = sc.rounds
                self.k = log.k = k
                self._log_done()
                self._log_record(make_final_record(plant, leader, R))
                self._flush()
                self.running = False
                stats = {"rounds": sc.rounds, "loop_s": loop_s, "batches": self._seq,
                         "rejected": log.rejected, "peak_rss_mb": peak_rss_mb(), "cpu_s": cpu_s(),
                         "loop_cpu_s": cpu_s() - cpu0}
                log.event("finished", f"{sc.rounds} rounds in {loop_s:.3f} s", stats=stats)
                self._stop_all(meas_pubs, req_pub, "run finished", "info")
            except Exception as exc:  # noqa: BLE001 - every failure ends the run the same clean way
                ignore_stop_signals()
                self.running = False
                if isinstance(exc, Stopped):
                    exc = Abort(f"plant stopped by {exc} during round {k}", None, k)
                elif not isinstance(exc, Abort):
                    traceback.print_exc()
                    exc = Abort(f"plant failed during round {k}: {type(exc).__name__}: {exc}", "plant", k)
                self.watchdog.disarm()
                try:
                    self._log_done()
                    self._flush()
                except zenoh.ZError:
                    pass
                stats = {"rounds": exc.k, "batches": self._seq, "rejected": log.rejected,
                         "peak_rss_mb": peak_rss_mb()}
                log.event("abort", exc.text, level="error", who=exc.who, stats=stats)
                self._stop_all(meas_pubs, req_pub, exc.text, "error")
                status = EXIT_ABORTED
            finally:
                loop_gc.stop()
                self.running = False
                self.watchdog.close()
                self.waker.close()  # callbacks must not touch a closing session
                ready.close()
                if token is not None:
                    token.undeclare()
                log.close()
        return status

    def _stop_all(self, meas_pubs, req_pub, text: str, level: str) -> None:
        msg = wire.encode_event("stop", text, run=self.run_id, sender="plant", k=self.k, level=level)
        for p in [*meas_pubs, req_pub]:
            try:
                p.put(msg)
            except zenoh.ZError:
                pass


def run_plant(sc, keys, opts, *, collector: bool = True, startup_timeout_s: float | None = None) -> int:
    return Plant(sc, keys, opts, collector=collector, startup_timeout_s=startup_timeout_s).run()


def build_parser(ap) -> None:
    add_role_arguments(ap, "plant")


def _run(ns) -> int:
    sc, keys, opts = load_role_inputs(ns)
    return run_plant(sc, keys, opts, collector=ns.collector, startup_timeout_s=ns.startup_timeout)


def main(argv: list[str] | None = None, prog: str = "python -m plant") -> int:
    return role_main(build_parser, _run, argv, prog)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
