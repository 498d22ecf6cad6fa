"""The in-process run: every role's step function called in one process, in the round
order of docs/design.md.  This is the reference the distributed run must equal bit for bit;
the transport is the only difference between the two.  Modelled impairments (the
scenario's ``[network]``, ``plant.u_max_N``) are inside the step functions (``sense``,
``plant_step``), so they are the same here as there.  The followers are stepped together
(``agent.law.FollowerGroup``): with the compiled laws in one call of the kernel that every
follower process calls for itself, which gives the same numbers (tests/test_kernels.py).
"""
from __future__ import annotations

from typing import Callable, Iterator

from agent.law import FollowerGroup, agent_params_from_scenario
from leader.trajectories import leader_params_from_scenario, leader_state
from plant.dynamics import plant_init, plant_params_from_scenario, plant_step, sense, sensing_init
from zflock.core.record import make_final_record, make_record
from zflock.core.scenario import Scenario


def iter_rounds(sc: Scenario, rounds: int | None = None) -> Iterator[dict]:
    """Yield the log record of every round, then the final record."""
    rounds = sc.rounds if rounds is None else rounds
    plant_params = plant_params_from_scenario(sc)
    leader_params = leader_params_from_scenario(sc)
    followers = FollowerGroup([agent_params_from_scenario(sc, i) for i in range(1, sc.n_followers + 1)])
    agents = followers.initial_states()
    plant = plant_init(sc)
    sensing = sensing_init(plant_params)
    leader = leader_state(leader_params, 0)
    R = sc.sensing_radius_m
    for k in range(rounds):
        meas, sensing, faults = sense(plant, leader, sensing, plant_params)
        agents, controls = followers.step(agents, meas)  # each follower's agent_step (agent/law.py)
        leader_next = leader_state(leader_params, k + 1)
        yield make_record(plant, leader, meas, controls, faults)
        plant = plant_step(plant, controls.u, plant_params)
        leader = leader_next
    yield make_final_record(plant, leader, R)


def run_inproc(sc: Scenario, sink: Callable[[dict], None], rounds: int | None = None,
               on_round: Callable[[int], None] | None = None) -> int:
    """Run the scenario in-process, handing every record to ``sink``; returns rounds run."""
    done = 0
    for rec in iter_rounds(sc, rounds):
        sink(rec)
        if not rec["final"]:
            done += 1
            if on_round is not None:
                on_round(done)
    return done
