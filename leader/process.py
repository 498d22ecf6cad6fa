"""The leader as its own OS process: answer each round's request with its state.

    python -m leader --run RUN_ID --scenario runs/RUN_ID/scenario.toml \\
                     --connect tcp/PLANT_HOST:PORT [--connect tcp/ORCH_HOST:PORT]

Loop (design.md "Round k", steps 1 and 4): ``leader/req`` for rounds k .. k+n−1 →
decode (run, sender "plant", and k the first round not sent yet: the plant asks for
consecutive batches in order, ``runtime.leader_batch_rounds`` at a time, one batch ahead)
→ ``leader_states(params, k, n)`` (``leader_state`` of each round, at once) → one ``leader/state`` message.
Rejected messages are counted and
dropped; a ``stop`` event on ``leader/req`` ends the process once the plant has left; a
vanished plant ends it with status 3 (zflock/net/roleproc.py ``answer_plant``).
The liveliness token ``alive/leader/0`` is declared once the ``leader/state``
publisher is matched by the plant.
"""
from __future__ import annotations

import sys

from leader.trajectories import leader_params_from_scenario, leader_states
from zflock.net import wire
from zflock.net.cliargs import add_role_arguments
from zflock.net.roleproc import RoleProtocol, answer_plant, load_role_inputs, role_main


def run_leader(sc, keys, opts, startup_timeout_s: float | None = None) -> int:
    params = leader_params_from_scenario(sc)
    next_round = 0

    def validate(msg: dict, first_round: int) -> tuple[int, int]:
        first, count = wire.decode_leader_request(msg, run=keys.run_id, round=first_round)
        if first + count > sc.rounds + 1 or count > sc.runtime.leader_batch_rounds:
            raise wire.WireError(f"rounds {first}..{first + count - 1} asked for; the run has rounds 0..{sc.rounds} "
                                 f"in batches of at most {sc.runtime.leader_batch_rounds}")
        return first, count

    def answer(msg: dict, _requests: int) -> bytes:
        nonlocal next_round
        first, count = validate(msg, next_round)
        reply = wire.encode_leader_states(leader_states(params, first, count), keys.run_id, sc.digest)
        next_round = first + count
        return reply

    role = RoleProtocol(name="leader", alive_key=keys.alive("leader"), in_key=keys.leader_req,
                        out_key=keys.leader_state, request_type="leader_req",
                        max_bytes=wire.Limits.of(sc, keys.run_id).leader_req, answer=answer, validate=validate,
                        expected=lambda _: next_round, unit="requests")
    return answer_plant(sc, keys, opts, role, startup_timeout_s=startup_timeout_s)


def build_parser(ap) -> None:
    add_role_arguments(ap, "leader")


def _run(ns) -> int:
    sc, keys, opts = load_role_inputs(ns)
    return run_leader(sc, keys, opts, ns.startup_timeout)


def main(argv: list[str] | None = None, prog: str = "python -m leader") -> int:
    return role_main(build_parser, _run, argv, prog)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
