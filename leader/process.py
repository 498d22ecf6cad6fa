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

from leader.trajectories import leader_params_from_scenario, leader_state
from zflock import wire
from zflock.cliargs import add_role_arguments
from zflock.roleproc import answer_plant, load_role_inputs, role_main


def run_leader(sc, keys, opts, startup_timeout_s: float | None = None) -> int:
    params = leader_params_from_scenario(sc)

    def answer(msg: dict, k: int) -> bytes:
        want = wire.decode_leader_request(msg, run=keys.run_id, round=k)
        return wire.encode_leader_state(leader_state(params, want), keys.run_id, sc.digest)

    return answer_plant(sc, keys, opts, name="leader", alive_key=keys.alive("leader"), in_key=keys.leader_req,
                        out_key=keys.leader_state, answer=answer, startup_timeout_s=startup_timeout_s, unit="requests")


def build_parser(ap) -> None:
    add_role_arguments(ap, "leader")


def _run(ns) -> int:
    sc, keys, opts = load_role_inputs(ns)
    return run_leader(sc, keys, opts, ns.startup_timeout)


def main(argv: list[str] | None = None, prog: str = "python -m leader") -> int:
    return role_main(build_parser, _run, argv, prog)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
