"""The leader as its own OS process: answer each round's request with its state.

    python -m leader --run RUN_ID --scenario runs/RUN_ID/scenario.toml \\
                     --connect tcp/PLANT_HOST:PORT [--connect tcp/ORCH_HOST:PORT]

Loop (design.md "Round k", steps 1 and 4): ``leader/req`` for round k → decode (run,
sender "plant", round k: the plant asks for 0, 1, 2, ... in order) →
``leader_state(params, k)`` → ``leader/state``.  Rejected messages are logged and
dropped; a ``stop`` event on ``leader/req`` ends the process; a vanished plant ends it with
status 3.  The liveliness token ``alive/leader/0`` is declared once the ``leader/state``
publisher is matched by the plant.
"""
from __future__ import annotations

import sys
import threading
import traceback

import zenoh

from leader.trajectories import leader_params_from_scenario, leader_state
from zflock import wire
from zflock.roleproc import (
    EXIT_ABORTED, EXIT_OK, EXIT_PEER_LOST, ProcessLog, Stopped, cpu_s, ignore_stop_signals, load_role_inputs,
    peak_rss_mb, role_main,
)
from zflock.cliargs import add_role_arguments
from zflock.transport import Readiness, Waker, open_session


def run_leader(sc, keys, opts, startup_timeout_s: float | None = None) -> int:
    name = "leader"
    run_id = keys.run_id
    digest = sc.digest
    params = leader_params_from_scenario(sc)
    startup = sc.runtime.startup_timeout_s if startup_timeout_s is None else startup_timeout_s
    req_key = keys.leader_req

    with open_session(opts.connecting_only()) as session:
        log = ProcessLog(name, run_id, session, keys)
        sub = session.declare_subscriber(req_key)
        waker = Waker(session, req_key)
        plant_gone = threading.Event()

        def on_leave(who: str) -> None:
            if who == "plant":
                plant_gone.set()
                waker.wake()

        ready = Readiness(session, keys, on_leave=on_leave)
        pub = ready.watch(session.declare_publisher(
            keys.leader_state, congestion_control=zenoh.CongestionControl.BLOCK, express=True))
        token = None
        k = 0
        try:
            if ready.wait_for_names((), startup, [pub]):
                log.error(f"not ready after {startup:g} s: no plant subscribed to {keys.leader_state}")
                return EXIT_ABORTED
            token = session.liveliness().declare_token(keys.alive("leader"))
            while True:
                payload = sub.recv().payload.to_bytes()
                if waker.is_wake(payload):
                    if plant_gone.is_set():
                        log.error(f"the plant vanished (liveliness lost) while waiting for request {k}")
                        return EXIT_PEER_LOST
                    continue
                try:
                    msg = wire.unpack(payload)
                    if msg["type"] == "event":
                        ev = wire.decode_event(msg, run=run_id, sender="plant")
                        if ev.kind == "stop":
                            (log.info if ev.level == "info" else log.warning)(f"stopping after {k} requests: {ev.text}",
                                     stats={"peak_rss_mb": peak_rss_mb(), "cpu_s": cpu_s(), "rounds": k, "rejected": log.rejected})
                            return EXIT_OK if ev.level == "info" else EXIT_ABORTED
                        raise wire.WireError(f"unexpected '{ev.kind}' event")
                    want = wire.decode_leader_request(msg, run=run_id, round=k)
                except wire.WireError as exc:
                    log.reject(req_key, str(exc), payload)
                    continue
                pub.put(wire.encode_leader_state(leader_state(params, want), run_id, digest))
                k += 1
                log.k = k
        except Stopped as exc:
            ignore_stop_signals()
            log.warning(f"stopped by {exc} at request {k}")
            return exc.exit_status
        except Exception as exc:  # noqa: BLE001 - a bug must still leave a line in the run's log
            traceback.print_exc()
            log.error(f"failed at round {k}: {type(exc).__name__}: {exc}")
            return EXIT_ABORTED
        finally:
            waker.close()  # before anything else: callbacks must not touch a closing session
            ready.close()
            if token is not None:
                token.undeclare()
            log.close()


def build_parser(ap) -> None:
    add_role_arguments(ap, "leader")


def _run(ns) -> int:
    sc, keys, opts = load_role_inputs(ns)
    return run_leader(sc, keys, opts, ns.startup_timeout)


def main(argv: list[str] | None = None, prog: str = "python -m leader") -> int:
    return role_main(build_parser, _run, argv, prog)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
