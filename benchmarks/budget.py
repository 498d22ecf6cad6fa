"""How much per-round work the 1.5× target leaves, beside what the runtime's work costs.

    python benchmarks/budget.py [--followers 4 16 64] [--rounds 1000] [--repeat 2]

Two measurements for each N, printed side by side:

1. **The budget.**  The bare Zenoh floor (orchestrator/bench/floor.py) is run with synthetic
   CPU work added — ``--echo-work-us W`` busy-spins W µs in every follower echo before it
   answers, ``--hub-work-us H`` spins H µs in the hub before it publishes (the plant's
   serial path: measure, encode, … physics).  Round time ÷ the plain floor's round time
   is printed for a few W with H = 0 and a few H with W = 0, and the W (resp. H) at which
   the ratio reaches 1.5 is interpolated.  Spinning is the most favourable kind of work
   (it misses no cache), so these are upper bounds on what real code may spend.
2. **The cost.**  The same round's real work for the bench scenario with N followers,
   called in a tight loop in this process (hot caches, no transport): the plant's
   ``measure``, N ``encode_measurement``, N ``decode_output_block``, ``plant_step``,
   ``make_record`` + ``pack_record``; one follower's ``decode_measurement`` +
   ``agent_step`` + ``encode_output``.  Inside a distributed run the same code costs
   2–4× more (cold caches after every wake-up; benchmarks/cpu_per_round.py).

Each ratio uses the best (largest) round rate of ``--repeat`` runs; the machine is
shared and noise only ever slows a run down.
"""
from __future__ import annotations

import argparse
import sys
import timeit

ECHO_WORK_US = (10.0, 25.0, 50.0, 100.0)
HUB_WORK_US = (50.0, 100.0, 200.0, 400.0, 800.0)
TARGET = 1.5


def floor_rate(n: int, rounds: int, repeat: int, echo_us: float = 0.0, hub_us: float = 0.0) -> float:
    from orchestrator.bench import bench_floor

    return max(bench_floor(n, rounds, echo_work_us=echo_us, hub_work_us=hub_us)["rounds_per_s"]
               for _ in range(max(1, repeat)))


def crossing(points: list[tuple[float, float]], target: float = TARGET) -> float | None:
    """Linear interpolation of the work at which the ratio first reaches ``target``;
    None if no measured point does (``points``: (work, ratio), work ascending)."""
    for (w0, r0), (w1, r1) in zip(points, points[1:]):
        if r0 < target <= r1:
            return w0 + (target - r0) * (w1 - w0) / (r1 - r0)
    if points and points[0][1] >= target:
        return points[0][0]
    return None


def hot_costs(n: int) -> dict:
    """µs per call, best of 5, of each piece of a round's real work (bench scenario)."""
    from agent.law import agent_init, agent_params_from_scenario, agent_step
    from leader.trajectories import leader_params_from_scenario, leader_state
    from orchestrator.bench import scaled_scenario
    from plant.dynamics import measure, plant_init, plant_params_from_scenario, plant_step
    from zflock.net import wire
    from zflock.core.record import make_record
    from zflock.core.types import Controls

    sc = scaled_scenario(n, 100)
    pp = plant_params_from_scenario(sc)
    aps = [agent_params_from_scenario(sc, i) for i in range(1, n + 1)]
    agents = [agent_init(p) for p in aps]
    plant, leader, R = plant_init(sc), leader_state(leader_params_from_scenario(sc), 0), sc.sensing_radius_m
    dims, run, dg = wire.Dims.of(sc), "budget", sc.digest
    meas = measure(plant, leader, R)
    outs = [agent_step(a, m, p)[1] for a, m, p in zip(agents, meas, aps)]
    answers = [wire.encode_output(o, run, dg) for o in outs]
    blocks = [wire.decode_output_block(b, run=run, follower_id=i, dims=dims, round=0, digest=dg)
              for i, b in enumerate(answers, start=1)]
    controls = Controls.from_blocks(blocks, dims.p, dims.n_params)
    m1 = wire.encode_measurement(meas[0], run, dg)
    d1 = wire.decode_measurement(m1, run=run, follower_id=1, dims=dims, round=0, digest=dg)

    def t(f, number: int = 500) -> float:
        return min(timeit.repeat(f, number=number, repeat=5)) / number * 1e6

    plant_parts = {
        "measure": t(lambda: measure(plant, leader, R)),
        "encode ×N": t(lambda: [wire.encode_measurement(m, run, dg) for m in meas]),
        "decode ×N": t(lambda: [wire.decode_output_block(b, run=run, follower_id=i, dims=dims, round=0, digest=dg)
                               for i, b in enumerate(answers, start=1)]),
        "plant_step": t(lambda: plant_step(plant, controls.u, pp)),
        "record": t(lambda: wire.pack_record(make_record(plant, leader, meas, controls))),
    }
    follower = (t(lambda: wire.decode_measurement(m1, run=run, follower_id=1, dims=dims, round=0, digest=dg))
                + t(lambda: agent_step(agents[0], d1, aps[0])) + t(lambda: wire.encode_output(outs[0], run, dg)))
    return {"plant_parts": plant_parts, "plant": sum(plant_parts.values()), "follower": follower}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--followers", type=int, nargs="+", default=[4, 16, 64])
    ap.add_argument("--rounds", type=int, default=1000, help="rounds per floor run (÷ 4 at N ≥ 64)")
    ap.add_argument("--repeat", type=int, default=2, help="floor runs per figure; the fastest is used")
    ns = ap.parse_args(argv)
    from rich.console import Console
    from rich.table import Table

    console = Console()
    summary = Table(title=f"What the {TARGET}× target leaves per round, and what the work costs hot [µs]")
    for col in ("followers", "floor round [ms]", "follower budget", "follower cost (hot)",
                "plant budget", "plant cost (hot)"):
        summary.add_column(col, justify="right")
    for n in ns.followers:
        rounds = ns.rounds if n < 64 else max(100, ns.rounds // 4)
        print(f"budget: {n} followers ...", file=sys.stderr, flush=True)
        base = floor_rate(n, rounds, ns.repeat)
        echo_pts = [(0.0, 1.0)] + [(w, base / floor_rate(n, rounds, ns.repeat, echo_us=w)) for w in ECHO_WORK_US]
        hub_pts = [(0.0, 1.0)] + [(h, base / floor_rate(n, rounds, ns.repeat, hub_us=h)) for h in HUB_WORK_US]
        cost = hot_costs(n)
        detail = Table(title=f"N = {n}: floor round-time ratio with synthetic work (floor {1e3 / base:.3f} ms)")
        detail.add_column("work spent in")
        detail.add_column("work [µs]", justify="right")
        detail.add_column("round time ÷ floor's", justify="right")
        for where, pts in (("every follower echo", echo_pts), ("the hub", hub_pts)):
            for w, r in pts[1:]:
                detail.add_row(where, f"{w:g}", f"{r:.2f}×")
        console.print(detail)
        parts = ", ".join(f"{k} {v:.0f}" for k, v in cost["plant_parts"].items())
        console.print(f"N = {n}: plant's work hot: {parts}")

        def fmt(x: float | None, top: float) -> str:
            return f"{x:.0f}" if x is not None else f"> {top:g}"

        summary.add_row(str(n), f"{1e3 / base:.3f}", fmt(crossing(echo_pts), ECHO_WORK_US[-1]),
                        f"{cost['follower']:.0f}", fmt(crossing(hub_pts), HUB_WORK_US[-1]), f"{cost['plant']:.0f}")
    console.print(summary)
    console.print("Budgets are each for one side alone (the other doing no work); spinning misses no cache, "
                  "so real code fits less.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
