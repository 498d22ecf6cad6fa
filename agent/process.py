"""Follower i as its own OS process: receive the measurement, step, answer.

    python -m agent --id 3 --run RUN_ID --scenario runs/RUN_ID/scenario.toml \\
                    --connect tcp/PLANT_HOST:PORT [--connect tcp/ORCH_HOST:PORT]

Loop (design.md "Round k", step 3): for k = 0, 1, ...
    meas/<i>  →  decode (run, sender "plant", follower i, round k, shapes, finite)
              →  (state, out) = agent_step_flat(state, k, ids, block, params)
              →  ctrl/<i>
(the flat blocks of zflock/net/wire/rounds.py: the measurement's float block goes to the law as
it came, the law's answer block to the encoder; the compiled codec parses and writes the
canonical layout, anything else takes the general decoder, which accepts it or says why)
A message that fails decoding is counted with the reason and dropped; the loop waits for
the real one (zflock/net/roleproc.py ``answer_plant``: checks before queueing, replays,
a second different measurement for a round).  The plant ends the run with a ``stop``
event on ``meas/<i>`` and then leaves; if the plant's liveliness token vanishes without
a stop, the follower exits with status 3.

Rejoining (``--rejoin``: a follower restarted under ``runtime.on_follower_loss`` =
"restart", or started by hand for a lost one): the first measurement it gets may be of any
round k₂; its controller is fresh (``agent_init``: v0, θ̂0, α0, β0 of the scenario) and
counts its own rounds from there — the measurement of round k is stepped as its round
k − k₂, so its first one fixes the pair families (zflock/core/outages.py); its answers
carry the run's round k.

Readiness: the follower declares its liveliness token ``alive/agent/<i>`` only once its
subscriber exists and its ``ctrl/<i>`` publisher is matched by the plant's subscriber,
so the plant may start round 0 as soon as it sees every token.
"""
from __future__ import annotations

import sys

from agent.law import AgentError, agent_init, agent_params_from_scenario, agent_step_flat
from zflock.net import wire
from zflock.net.cliargs import add_rejoin_argument, add_role_arguments
from zflock.net.roleproc import RoleProtocol, RoleSetupError, answer_plant, load_role_inputs, role_main


def run_agent(sc, keys, opts, follower_id: int, startup_timeout_s: float | None = None, rejoin: bool = False) -> int:
    if not 1 <= follower_id <= sc.n_followers:
        raise RoleSetupError(f"--id {follower_id}: the scenario has followers 1..{sc.n_followers}")
    dims = wire.Dims.of(sc)
    params = agent_params_from_scenario(sc, follower_id)
    state = agent_init(params)
    codec = wire.FollowerCodec(keys.run_id, sc.digest, dims, follower_id)

    def validate(msg: dict, k: int):
        return codec.decode(msg, k)

    first = None  # the round this controller started at (0, or the round it rejoined at)

    def step(k: int, ids, block) -> bytes:
        nonlocal state, first
        if first is None:
            first = k
        # a rejoined controller counts its own rounds (module docstring); its answer keeps the run's round k
        state, out = agent_step_flat(state, k - first, ids, block, params)
        return codec.encode(k, out)

    def answer(msg: dict, k: int) -> bytes:
        return step(k, *codec.decode(msg, k))

    fused = getattr(params.implementation, "step_wire", None) if codec.compiled else None

    def answer_fast(payload: bytes, k: int) -> bytes | None:
        """None: not the compiled codec's layout, or to reject (``answer`` then says why)."""
        nonlocal state, first
        if first is None and k == 0:
            first = 0
        if fused is not None and first == 0:  # the built-in compiled law: decode, step and encode in one compiled call
            meas_head, ctrl_head = codec.heads(k)
            try:
                got = fused(state, k, payload, meas_head, ctrl_head, wire.MAX_MESSAGE_BYTES)
            except AgentError:
                raise
            except ValueError as exc:  # the frame limit
                raise wire.WireError(str(exc)) from None
            if got is None:
                return None
            state, reply = got
            return reply
        got = codec.parse(payload, k)  # a rejoined controller (or a plugged-in law): its own round count in step
        return None if got is None else step(k, *got)

    role = RoleProtocol(name=f"agent-{follower_id}", alive_key=keys.alive("agent", follower_id),
                        in_key=keys.meas(follower_id), out_key=keys.ctrl(follower_id), request_type="meas",
                        max_bytes=wire.Limits.of(sc, keys.run_id).meas, answer=answer, validate=validate,
                        expected=lambda k: k, answer_fast=answer_fast, unit="rounds")
    return answer_plant(sc, keys, opts, role, startup_timeout_s=startup_timeout_s, rejoin=rejoin)


def build_parser(ap) -> None:
    add_role_arguments(ap, "agent")
    add_rejoin_argument(ap)


def _run(ns) -> int:
    sc, keys, opts = load_role_inputs(ns)
    return run_agent(sc, keys, opts, ns.id, ns.startup_timeout, rejoin=getattr(ns, "rejoin", False))


def main(argv: list[str] | None = None, prog: str = "python -m agent") -> int:
    return role_main(build_parser, _run, argv, prog)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
