"""Follower i as its own OS process: receive the measurement, step, answer.

    python -m agent --id 3 --run RUN_ID --scenario runs/RUN_ID/scenario.toml \\
                    --connect tcp/PLANT_HOST:PORT [--connect tcp/ORCH_HOST:PORT]

Loop (design.md "Round k", step 3): for k = 0, 1, ...
    meas/<i>  →  decode (run, sender "plant", follower i, round k, shapes, finite)
              →  (state, out) = agent_step(state, meas, params)
              →  ctrl/<i>
A message that fails decoding is logged with the reason and dropped; the loop waits for
the real one.  The plant ends the run with a ``stop`` event on ``meas/<i>``; if the
plant's liveliness token vanishes instead, the follower exits with status 3.

Readiness: the follower declares its liveliness token ``alive/agent/<i>`` only once its
subscriber exists and its ``ctrl/<i>`` publisher is matched by the plant's subscriber,
so the plant may start round 0 as soon as it sees every token.
"""
from __future__ import annotations

import sys
import threading
import traceback

import zenoh

from agent.law import agent_init, agent_params_from_scenario, agent_step
from zflock import wire
from zflock.roleproc import (
    EXIT_ABORTED, EXIT_OK, EXIT_PEER_LOST, ProcessLog, RoleSetupError, Stopped, cpu_s, ignore_stop_signals,
    load_role_inputs, peak_rss_mb, role_main,
)
from zflock.cliargs import add_role_arguments
from zflock.transport import Readiness, Waker, open_session


def run_agent(sc, keys, opts, follower_id: int, startup_timeout_s: float | None = None) -> int:
    if not 1 <= follower_id <= sc.n_followers:
        raise RoleSetupError(f"--id {follower_id}: the scenario has followers 1..{sc.n_followers}")
    name = f"agent-{follower_id}"
    run_id = keys.run_id
    dims = wire.Dims.of(sc)
    digest = sc.digest
    params = agent_params_from_scenario(sc, follower_id)
    state = agent_init(params)
    startup = sc.runtime.startup_timeout_s if startup_timeout_s is None else startup_timeout_s
    meas_key = keys.meas(follower_id)

    with open_session(opts.connecting_only()) as session:
        log = ProcessLog(name, run_id, session, keys)
        sub = session.declare_subscriber(meas_key)
        waker = Waker(session, meas_key)
        plant_gone = threading.Event()

        def on_leave(who: str) -> None:
            if who == "plant":
                plant_gone.set()
                waker.wake()

        ready = Readiness(session, keys, on_leave=on_leave)
        pub = ready.watch(session.declare_publisher(
            keys.ctrl(follower_id), congestion_control=zenoh.CongestionControl.BLOCK, express=True))
        token = None
        k = 0
        try:
            missing = ready.wait_for_names((), startup, [pub])
            if missing:
                log.error(f"not ready after {startup:g} s: no plant subscribed to {keys.ctrl(follower_id)}")
                return EXIT_ABORTED
            token = session.liveliness().declare_token(keys.alive("agent", follower_id))
            while True:
                sample = sub.recv()
                payload = sample.payload.to_bytes()
                if waker.is_wake(payload):
                    if plant_gone.is_set():
                        log.error(f"the plant vanished (liveliness lost) while waiting for round {k}")
                        return EXIT_PEER_LOST
                    continue
                try:
                    msg = wire.unpack(payload)
                    if msg["type"] == "event":
                        ev = wire.decode_event(msg, run=run_id, sender="plant")
                        if ev.kind == "stop":
                            (log.info if ev.level == "info" else log.warning)(f"stopping after {k} rounds: {ev.text}",
                                     stats={"peak_rss_mb": peak_rss_mb(), "cpu_s": cpu_s(), "rounds": k, "rejected": log.rejected})
                            return EXIT_OK if ev.level == "info" else EXIT_ABORTED
                        raise wire.WireError(f"unexpected '{ev.kind}' event")
                    meas = wire.decode_measurement(msg, run=run_id, follower_id=follower_id, dims=dims,
                                                   round=k, digest=digest)
                except wire.WireError as exc:
                    log.reject(meas_key, str(exc), payload)
                    continue
                state, out = agent_step(state, meas, params)
                pub.put(wire.encode_output(out, run_id, digest))
                k += 1
                log.k = k
        except Stopped as exc:
            ignore_stop_signals()
            log.warning(f"stopped by {exc} at round {k}")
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
    add_role_arguments(ap, "agent")


def _run(ns) -> int:
    sc, keys, opts = load_role_inputs(ns)
    return run_agent(sc, keys, opts, ns.id, ns.startup_timeout)


def main(argv: list[str] | None = None, prog: str = "python -m agent") -> int:
    return role_main(build_parser, _run, argv, prog)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
