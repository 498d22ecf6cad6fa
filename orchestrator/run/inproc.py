"""The in-process run: every role's step function called in one process, in the round
order of docs/design.md.  This is the reference the distributed run must equal bit for bit;
the transport is the only difference between the two.  Modelled impairments (the
scenario's ``[network]``, ``plant.u_max_N``) are inside the step functions (``sense``,
``plant_step``), so they are the same here as there.  The followers are stepped together
(``agent.law.FollowerGroup``): with the compiled laws in one call of the kernel that every
follower process calls for itself, which gives the same numbers (tests/test_kernels.py).

A run with lost followers (``runtime.on_follower_loss`` "drift" / "restart") is replayed
from its outage schedule (zflock/core/outages.py; ``zflock run --inproc --outages RUN``):
a follower is not stepped during its outage and its row is ``outages.lost_row`` (u = 0,
which the plant integrates); at an outage's ``to_round`` k₂ a fresh controller starts
(``agent_init``) and is stepped on its measurements relabelled to its own rounds k − k₂,
exactly as a rejoined follower process does (agent/process.py).  The followers are then
stepped one by one (the same kernel, the same numbers as the batched call).
"""
from __future__ import annotations

from typing import Callable, Iterator

import numpy as np

from agent.law import FollowerGroup, agent_params_from_scenario
from leader.trajectories import leader_params_from_scenario, leader_state
from plant.dynamics import plant_init, plant_params_from_scenario, plant_step, sense, sensing_init
from zflock.core.outages import ANSWERED_KEY, OutageSchedule, lost_row, records_answered
from zflock.core.record import make_final_record, make_record
from zflock.core.scenario import Scenario
from zflock.core.types import Controls, output_floats


def iter_rounds(sc: Scenario, rounds: int | None = None, outages: OutageSchedule | None = None) -> Iterator[dict]:
    """Yield the log record of every round, then the final record; ``outages``: the
    schedule of lost followers to replay (see the module docstring)."""
    rounds = sc.rounds if rounds is None else rounds
    if outages:
        yield from _iter_rounds_with_outages(sc, rounds, outages)
        return
    answered = np.ones(sc.n_followers, dtype=bool) if records_answered(sc.runtime.on_follower_loss) else None
    for plant, leader, meas, controls, faults in iter_round_states(sc, rounds):
        if meas is None:
            yield make_final_record(plant, leader, sc.sensing_radius_m)
            return
        rec = make_record(plant, leader, meas, controls, faults)
        if answered is not None:
            rec[ANSWERED_KEY] = answered.copy()
        yield rec


def iter_round_states(sc: Scenario, rounds: int) -> Iterator[tuple]:
    """The run with no lost follower as the step functions leave it: each round's
    ``(plant, leader, meas, controls, faults)`` before the plant steps, then
    ``(plant, leader, None, None, None)`` after the last round (what ``iter_rounds`` makes
    its records of, and what a test packs as the plant packs them)."""
    plant_params = plant_params_from_scenario(sc)
    leader_params = leader_params_from_scenario(sc)
    followers = FollowerGroup([agent_params_from_scenario(sc, i) for i in range(1, sc.n_followers + 1)])
    agents = followers.initial_states()
    plant = plant_init(sc)
    sensing = sensing_init(plant_params)
    leader = leader_state(leader_params, 0)
    for k in range(rounds):
        meas, sensing, faults = sense(plant, leader, sensing, plant_params)
        agents, controls = followers.step(agents, meas)  # each follower's agent_step (agent/law.py)
        yield plant, leader, meas, controls, faults
        plant = plant_step(plant, controls.u, plant_params)
        leader = leader_state(leader_params, k + 1)
    yield plant, leader, None, None, None


def _iter_rounds_with_outages(sc: Scenario, rounds: int, outages: OutageSchedule) -> Iterator[dict]:
    """``iter_rounds`` replaying ``outages``: each follower stepped on its own, none during
    its outage, a fresh controller from each outage's end (module docstring)."""
    n = sc.n_followers
    plant_params = plant_params_from_scenario(sc)
    leader_params = leader_params_from_scenario(sc)
    params = [agent_params_from_scenario(sc, i) for i in range(1, n + 1)]
    laws = [agent_params.implementation for agent_params in params]
    states = [law.initial_state() for law in laws]
    first = [0] * n  # the round each follower's current controller started at (its round 0)
    up = np.ones(n, dtype=bool)
    plant = plant_init(sc)
    sensing = sensing_init(plant_params)
    leader = leader_state(leader_params, 0)
    R = sc.sensing_radius_m
    rows = None  # the last recorded control rows, (n, width)
    p = sc.dof
    width = 4 * p + sc.model.n_params + n + 2  # types.output_floats
    for k in range(rounds):
        for i in outages.lost_from(k):
            up[i - 1] = False
        for i in outages.back_at(k):
            up[i - 1] = True
            states[i - 1] = laws[i - 1].initial_state()
            first[i - 1] = k
        meas, sensing, faults = sense(plant, leader, sensing, plant_params)
        outs = []
        for i0, m in enumerate(meas):
            if up[i0]:
                states[i0], out = laws[i0].step(states[i0], m._replace(round=k - first[i0]))
                outs.append(output_floats(out))
            else:
                outs.append(None)
        flat = np.empty((n, width))
        for i0, o in enumerate(outs):
            flat[i0] = o if o is not None else lost_row(rows[i0] if rows is not None else None, width, p)
        rows = flat
        controls = Controls(flat, p, sc.model.n_params)
        leader_next = leader_state(leader_params, k + 1)
        rec = make_record(plant, leader, meas, controls, faults)
        rec[ANSWERED_KEY] = up.copy()
        yield rec
        plant = plant_step(plant, controls.u, plant_params)
        leader = leader_next
    yield make_final_record(plant, leader, R)


def run_inproc(sc: Scenario, sink: Callable[[dict], None], rounds: int | None = None,
               on_round: Callable[[int], None] | None = None, outages: OutageSchedule | None = None,
               before_round: Callable[[int], None] | None = None) -> int:
    """Run the scenario in-process, handing every record to ``sink``; returns rounds run;
    ``outages``: a schedule of lost followers to replay; ``before_round(k)``, if given, is
    called before round k is run (k = rounds: before the final record) — the pace and the
    pause wait there (zflock/api.py), which changes no number."""
    done = 0
    records = iter_rounds(sc, rounds, outages)
    if before_round is not None:
        records = _waiting(records, before_round, sc.rounds if rounds is None else rounds)
    for rec in records:
        sink(rec)
        if not rec["final"]:
            done += 1
            if on_round is not None:
                on_round(done)
    return done


def _waiting(records: Iterator[dict], before_round: Callable[[int], None], rounds: int) -> Iterator[dict]:
    """``records`` with ``before_round(k)`` called before each is made (k = 0 .. rounds)."""
    for k in range(rounds + 1):
        before_round(k)
        yield next(records)
