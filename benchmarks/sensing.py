"""What the modelled impairments cost the plant per round, hot, in one process.

    python benchmarks/sensing.py [--followers 16 64 256] [--rounds 400] [--rng]

The plant's serial path sets the round rate (README "Speed"), so this times, in a tight
loop, the sensing step on the bench's grid scenario (orchestrator/bench/
``scaled_scenario``: swarm-16's law, N followers 110 m apart) with each ``[network]``
impairment alone and all together, against today's ``measure``; and ``plant_step`` with
and without ``plant.u_max_N``.  The link state is warm (the delay history full, the
Gilbert–Elliott chains running) before timing.  Figures are µs per round, the fastest of
``--repeat`` loops of ``--rounds`` rounds, the configurations timed in turn in every
repeat (so a change of the machine's load hits them all alike).

``--rng`` also times the choice behind the random streams (zflock/core/faults.py): the
counter-based hash drawing one uniform per link for all n(n+1) links and for only the
candidates (≈ 10 per follower here), against numpy's Philox drawing the same full block
from a generator keyed per round (a prefix-stable layout would be needed for per-link
streams); and 2p normals per link, for the candidates (hash + Box–Muller) against a
Philox block of 2p(n+1)² normals.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CONFIGS = {  # name -> --set overrides
    "measure (today)": None,
    "sense, no [network]": [],
    "drop 0.1": ["network.seed=1", "network.drop_probability=0.1"],
    "drop 0.1, bursts of 5": ["network.seed=1", "network.drop_probability=0.1", "network.burst_mean_rounds=5"],
    "delay 5": ["network.delay_rounds=5"],
    "delay 5 + jitter 3": ["network.seed=1", "network.delay_rounds=5", "network.delay_jitter_rounds=3"],
    "noise": ["network.seed=1", "network.noise_position_m=0.1", "network.noise_velocity_m_s=0.001"],
    "all of them": ["network.seed=1", "network.drop_probability=0.1", "network.burst_mean_rounds=5",
                    "network.delay_rounds=5", "network.delay_jitter_rounds=3", "network.noise_position_m=0.1",
                    "network.noise_velocity_m_s=0.001"],
}


def _scenario(n: int, overrides):
    from orchestrator.bench import scaled_scenario
    from zflock.core.scenario import apply_overrides, scenario_from_dict

    sc = scaled_scenario(n, 100)
    return scenario_from_dict(apply_overrides(sc.raw, overrides or []))


class SensingLoop:
    """One configuration's sensing step, timed ``rounds`` rounds at a time (``measure``
    when ``overrides`` is None); the link state carries on from one call to the next."""

    def __init__(self, n: int, overrides, rounds: int, repeat: int):
        from leader.trajectories import leader_params_from_scenario, leader_state
        from plant.dynamics import plant_init, plant_params_from_scenario, sensing_init
        from zflock.core.types import LeaderState, PlantState

        sc = _scenario(n, overrides)
        self.pp = plant_params_from_scenario(sc)
        self.perfect = overrides is None
        self.R = sc.sensing_radius_m
        p0 = plant_init(sc)
        l0 = leader_state(leader_params_from_scenario(sc), 0)
        total = rounds * (repeat + 1)
        self.plants = [PlantState(k, k * sc.dt_s, p0.q, p0.qd) for k in range(total)]
        self.leaders = [LeaderState(k, k * sc.dt_s, l0.q, l0.qd, l0.qdd) for k in range(total)]
        self.sensing = sensing_init(self.pp)
        self.rounds, self.next, self.links = rounds, 0, 0
        self.time()  # warm the link state up (the delay history full, the chains running)

    def time(self) -> float:
        """µs per round of the next ``rounds`` rounds."""
        from plant.dynamics import measure, sense

        lo, plants, leaders, pp, R = self.next, self.plants, self.leaders, self.pp, self.R
        self.next += self.rounds
        sensing = self.sensing
        t0 = time.perf_counter()
        if self.perfect:
            for k in range(lo, lo + self.rounds):
                meas = measure(plants[k], leaders[k], R)
        else:
            for k in range(lo, lo + self.rounds):
                meas, sensing, _ = sense(plants[k], leaders[k], sensing, pp)
        us = (time.perf_counter() - t0) / self.rounds * 1e6
        self.sensing = sensing
        self.links = sum(len(m.neighbour_ids) for m in meas)
        return us


def step_cost(n: int, u_max: float | None, rounds: int, repeat: int) -> float:
    from plant.dynamics import plant_init, plant_params_from_scenario, plant_step

    sc = _scenario(n, [] if u_max is None else [f"plant.u_max_N={u_max}"])
    pp = plant_params_from_scenario(sc)
    state = plant_init(sc)
    u = np.random.default_rng(0).normal(scale=0.05, size=state.q.shape)  # about half beyond 0.05
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(rounds):
            plant_step(state, u, pp)
        best = min(best, (time.perf_counter() - t0) / rounds * 1e6)
    return best


def rng_costs(n: int, repeat: int) -> dict[str, float]:
    """µs per round of each way to draw a round's random numbers (see the docstring)."""
    import timeit

    from zflock.core import faults

    keys = faults.link_keys(1, faults.LOSS, n)
    rng = np.random.default_rng(0)
    cand = np.sort(rng.choice(n * (n + 1), size=min(n * (n + 1), 10 * n), replace=False))
    rows, cols = np.unravel_index(cand, keys.shape)
    p = 3

    def philox(size, normal=False):
        g = np.random.Generator(np.random.Philox(key=1, counter=[0, 12345, 1, 0]))
        return g.standard_normal(size) if normal else g.random(size)

    t = lambda f: min(timeit.repeat(f, number=200, repeat=repeat)) / 200 * 1e6  # noqa: E731
    return {
        "uniforms, all n(n+1) links: hash": t(lambda: faults.uniforms(keys.ravel(), 12345)),
        "uniforms, all n(n+1) links: Philox block": t(lambda: philox((n + 1) ** 2)),
        "uniforms, 10 n candidates: hash": t(lambda: faults.uniforms(keys[rows, cols], 12345)),
        "2p normals, 10 n candidates: hash + Box–Muller": t(lambda: faults.normal_pairs(keys[rows, cols], 1, p)),
        "2p normals: Philox block of 2p(n+1)²": t(lambda: philox(2 * p * (n + 1) ** 2, normal=True)),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--followers", type=int, nargs="+", default=[16, 64])
    ap.add_argument("--rounds", type=int, default=400)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--rng", action="store_true", help="also time the random streams against numpy's Philox")
    ns = ap.parse_args(argv)
    from rich.console import Console
    from rich.table import Table

    table = Table(title="The plant's sensing step and physics per round, hot [µs]")
    table.add_column("")
    for n in ns.followers:
        table.add_column(f"N = {n}", justify="right")
    rows: dict[str, list[str]] = {}
    for n in ns.followers:
        rounds = ns.rounds if n <= 64 else max(50, ns.rounds // 8)
        print(f"sensing: {n} followers ...", file=sys.stderr, flush=True)
        loops = {name: SensingLoop(n, ov, rounds, ns.repeat) for name, ov in CONFIGS.items()}
        best = {name: float("inf") for name in loops}
        for _ in range(ns.repeat):  # every configuration in turn, the fastest of each kept
            for name, loop in loops.items():
                best[name] = min(best[name], loop.time())
        for name, loop in loops.items():
            rows.setdefault(name, []).append(f"{best[name]:.0f}  ({loop.links} links)")
        rows.setdefault("plant_step", []).append(f"{step_cost(n, None, rounds, ns.repeat):.0f}")
        rows.setdefault("plant_step, u_max (half saturate)", []).append(f"{step_cost(n, 0.05, rounds, ns.repeat):.0f}")
    from rich.markup import escape

    for name, cells in rows.items():
        table.add_row(escape(name), *cells)
    Console().print(table)
    if ns.rng:
        rt = Table(title="Random numbers for one round [µs]")
        rt.add_column("")
        costs = {n: rng_costs(n, ns.repeat) for n in ns.followers}
        for n in ns.followers:
            rt.add_column(f"N = {n}", justify="right")
        for name in costs[ns.followers[0]]:
            rt.add_row(name, *[f"{costs[n][name]:.0f}" for n in ns.followers])
        Console().print(rt)
    return 0


if __name__ == "__main__":
    sys.exit(main())
