"""What the compiled compute path costs per round, role by role, against the Python forms.

    python benchmarks/compute.py [--followers 16 64 256] [--repeat 5]
                                 [--base DIR] [--sections follower plant search inproc]

All in one invocation, so the ratios are measured on one machine state (the machine is
shared: every figure is the best of ``--repeat``; cold figures are medians).

* ``follower``: one follower's round at N = 4, 16, 64 — the law step alone (the compiled
  kernel on flat buffers; ``CompiledLaw.step`` with its Measurement/AgentOutput adapter;
  ``PythonLaw.step``, today's float implementation) and the whole round a follower
  process does (wire decode + step + encode).  Hot: a tight loop.  Cold: one call right
  after a 2 ms sleep (a follower process wakes once per round, its caches cold), the
  median of 200, in CPU µs of this process.
* ``plant``: the plant's serial path for the bench scenario (orchestrator/bench/
  ``scaled_scenario``: N followers on a 110 m grid) at each ``--followers``: ``measure``
  and ``plant_step`` compiled and on numpy, the record, and — unchanged by this work,
  for the whole picture — the N measurement encodings and N answer decodings.
* ``search``: the neighbour search alone (the compiled every-pair and cell searches,
  numpy's pairwise distances, scipy's cKDTree) at N = 16 … 1024, with the edges found:
  how the cost grows with N.
* ``inproc``: the in-process run's rounds/s (``zflock bench``'s in-process row: every
  record packed as for the log) for this tree, with the Python forms
  (``ZFLOCK_KERNELS=python``), and for the source tree ``--base DIR`` (e.g. a checkout
  of the commit before the compiled path), measured in turn, best of ``--repeat``.
* ``growth`` (not by default): each piece of a distributed round (the plant's, one
  follower's, the orchestrator's record decoding), hot, at N = 64 and 200, for this tree
  and ``--base``: which grow faster than N.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
import timeit
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def hot_us(f, number: int = 200, repeat: int = 5) -> float:
    return min(timeit.repeat(f, number=number, repeat=repeat)) / number * 1e6


def cold_us(f, samples: int = 200, sleep_s: float = 0.002) -> float:
    """Median CPU µs of one call right after a ``sleep_s`` sleep."""
    out = []
    for _ in range(samples):
        time.sleep(sleep_s)
        t = time.thread_time_ns()
        f()
        out.append(time.thread_time_ns() - t)
    return statistics.median(out) / 1e3


def table(title: str, cols: list[str], rows: list[list]) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=title)
    for i, c in enumerate(cols):
        t.add_column(c, justify="left" if i == 0 else "right")
    for r in rows:
        t.add_row(*[x if isinstance(x, str) else f"{x:.1f}" if x < 10 else f"{x:.0f}" for x in r])
    Console().print(t)


# ----------------------------------------------------------------------------- follower


def follower_section(repeat: int) -> None:
    from agent.law import CompiledLaw, PythonLaw, agent_params_from_scenario, flat_measurement
    from leader.trajectories import leader_params_from_scenario, leader_state
    from orchestrator.bench import scaled_scenario
    from plant.dynamics import measure, plant_init
    from zflock.net import wire

    rows = []
    for n in (4, 16, 64):
        sc = scaled_scenario(n, 100)
        i = min(n, 6)  # an inner follower: several neighbours
        params = agent_params_from_scenario(sc, i)
        meas = measure(plant_init(sc), leader_state(leader_params_from_scenario(sc), 0), sc.sensing_radius_m)[i - 1]
        dims, run = wire.Dims.of(sc), "bench"
        payload = wire.encode_measurement(meas._replace(round=1), run)
        laws = {"python": PythonLaw(params), "compiled": CompiledLaw(params)}
        states = {name: law.step(law.initial_state(), meas)[0] for name, law in laws.items()}
        d1 = wire.decode_measurement(payload, run=run, follower_id=i, dims=dims, round=1)
        ids, block = flat_measurement(meas._replace(round=1))
        ids, block = ids.tolist(), block.tobytes()  # as phase B's wire blocks will hand them over
        kern, st_c = laws["compiled"].kernel, states["compiled"].buf

        def step(name):
            law, st = laws[name], states[name]
            return lambda: law.step(st, d1)

        def whole(name):
            law, st = laws[name], states[name]

            def f():
                m = wire.decode_measurement(payload, run=run, follower_id=i, dims=dims, round=1)
                wire.encode_output(law.step(st, m)[1], run)
            return f

        cases = [("FollowerKernel.step (flat block)", lambda: kern.step(1, i, ids, block, st_c)),
                 ("CompiledLaw.step (wire tuples)", step("compiled")),
                 ("PythonLaw.step (wire tuples, today's)", step("python")),
                 ("round: decode + compiled + encode", whole("compiled")),
                 ("round: decode + Python + encode", whole("python"))]
        for label, f in cases:
            h = min(hot_us(f) for _ in range(repeat))
            c = cold_us(f)
            rows.append([f"N={n} {label}", h, c])
    table("One follower's round [CPU µs]: hot (best) / cold (median after a 2 ms sleep)",
          ["", "hot", "cold"], rows)


# ----------------------------------------------------------------------------- plant


def plant_section(followers: list[int], repeat: int) -> None:
    from agent.law import FollowerGroup, agent_params_from_scenario
    from leader.trajectories import leader_params_from_scenario, leader_state
    from orchestrator.bench import scaled_scenario
    from plant.dynamics import (integrate_numpy, measure, measure_numpy, plant_init, plant_params_from_scenario,
                                plant_step)
    from zflock.core.record import make_record
    from zflock.net import wire

    rows = []
    for n in followers:
        sc = scaled_scenario(n, 100)
        pp = plant_params_from_scenario(sc)
        plant, leader, R = plant_init(sc), leader_state(leader_params_from_scenario(sc), 0), sc.sensing_radius_m
        meas = measure(plant, leader, R)
        group = FollowerGroup([agent_params_from_scenario(sc, i) for i in range(1, n + 1)])
        _, controls = group.step(group.initial_states(), meas)
        u = controls.u
        h = pp.dt_s / pp.substeps
        dims, run = wire.Dims.of(sc), "bench"
        answers = [wire.encode_output(o, run) for o in _outputs(controls, n)]
        states = group.initial_states()
        number = max(20, 4000 // n)
        parts = {
            "measure, compiled": lambda: measure(plant, leader, R),
            "measure, numpy": lambda: measure_numpy(plant, leader, R),
            "plant_step, compiled": lambda: plant_step(plant, u, pp),
            "RK4 on numpy": lambda: integrate_numpy(pp.model, plant.q, plant.qd, u, pp.theta, h, pp.substeps),
            "make_record": lambda: make_record(plant, leader, meas, controls),
            "N encode_measurement": lambda: [wire.encode_measurement(m, run) for m in meas],
            "N decode_output_block": lambda: [wire.decode_output_block(b, run=run, follower_id=i, dims=dims, round=0)
                                              for i, b in enumerate(answers, start=1)],
            "followers, one batched call": lambda: group.step(states, meas),
        }
        for label, f in parts.items():
            hot = min(hot_us(f, number=number) for _ in range(repeat))
            cold = cold_us(f, samples=100)
            rows.append([f"N={n} {label}", hot, cold])
        rows.append([f"N={n} (edges in range)", float(meas.cols.shape[0]), float("nan")])
    table("The plant's serial path [CPU µs per round]: hot (best) / cold (median after a 2 ms sleep)",
          ["", "hot", "cold"], rows)


def _outputs(controls, n):
    from agent.law import output_from_flat

    return [output_from_flat(controls.flat[i], 0, i + 1, controls.p, controls.n_params) for i in range(n)]


# ----------------------------------------------------------------------------- search


def _grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    from orchestrator.bench import scaled_scenario

    sc = scaled_scenario(n, 10)
    return np.vstack([f.q0_m for f in sc.followers]).astype(float), np.asarray(sc.leader.q0_m, dtype=float)


def search_section(repeat: int) -> None:
    from scipy.spatial import cKDTree

    from zflock.core import kernels
    from zflock.core.graph import adjacency_numpy

    rows = []
    for n in (16, 64, 256, 1024, 4096):
        q, q0 = _grid(n)
        qd, z = np.zeros_like(q), np.zeros(3)
        pts = np.vstack([q0[None, :], q])
        number = max(5, 20000 // n)
        E = kernels._ext.neighbour_csr(q, qd, q0, z, 200.0, True)[0][-1]
        cases = {
            "compiled, every pair": lambda: kernels._ext.neighbour_csr(q, qd, q0, z, 200.0, False),
            "compiled, cells of side R": lambda: kernels._ext.neighbour_csr(q, qd, q0, z, 200.0, True),
            "cKDTree.query_pairs": lambda: cKDTree(pts).query_pairs(200.0, output_type="ndarray"),
        }
        if n <= 1024:
            cases["numpy pairwise / cKDTree (graph.adjacency_numpy)"] = lambda: adjacency_numpy(q, q0, 200.0)
        for label, f in cases.items():
            rows.append([f"N={n} {label}", min(hot_us(f, number=number) for _ in range(repeat)), float(E)])
    table("Neighbour search, hot [µs]; the bench grid (≤ 8 neighbours each)", ["", "µs", "edges"], rows)


# ----------------------------------------------------------------------------- inproc


def _inproc_rate(tree: Path, n: int, rounds: int, env_extra: dict | None = None) -> float:
    env = {**os.environ, "PYTHONPATH": str(tree), **(env_extra or {})}
    out = subprocess.run([sys.executable, "-m", "orchestrator.bench", "--inproc-child", str(n), str(rounds)],
                         capture_output=True, text=True, env=env, cwd=tree, timeout=1800)
    if out.returncode != 0:
        raise RuntimeError(f"in-process bench in {tree} failed: {out.stderr.strip()[-300:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])["rounds_per_s"]


def inproc_section(followers: list[int], repeat: int, base: Path | None) -> None:
    variants = {"this tree (compiled)": (ROOT, None),
                "this tree, ZFLOCK_KERNELS=python": (ROOT, {"ZFLOCK_KERNELS": "python"})}
    if base is not None:
        variants[f"base {base}"] = (base, None)
    rows = []
    for n in followers:
        rounds = max(400, 20000 // n)
        best = {k: 0.0 for k in variants}
        for _ in range(repeat):
            for name, (tree, env) in variants.items():
                r = rounds if "compiled" in name else max(200, rounds // 8)
                best[name] = max(best[name], _inproc_rate(tree, n, r, env))
        ref = best.get(f"base {base}") if base is not None else best["this tree, ZFLOCK_KERNELS=python"]
        for name, v in best.items():
            rows.append([f"N={n} {name}", v, v / ref])
    table("In-process run [rounds/s], best of the repeats, and × the base (or the Python forms)",
          ["", "rounds/s", "× base"], rows)


# ----------------------------------------------------------------------------- growth

_GROWTH_CHILD = r'''
import json, sys, timeit
from agent.law import agent_init, agent_params_from_scenario, agent_step
from leader.trajectories import leader_params_from_scenario, leader_state
from orchestrator.bench import scaled_scenario
from plant.dynamics import measure, plant_init, plant_params_from_scenario, plant_step
from zflock.net import wire
from zflock.core.record import make_record
from zflock.core.types import Controls
n, repeat = int(sys.argv[1]), int(sys.argv[2])
sc = scaled_scenario(n, 100)
pp = plant_params_from_scenario(sc)
aps = [agent_params_from_scenario(sc, i) for i in range(1, n + 1)]
agents = [agent_init(p) for p in aps]
plant, leader, R = plant_init(sc), leader_state(leader_params_from_scenario(sc), 0), sc.sensing_radius_m
dims, run = wire.Dims.of(sc), "bench"
meas = measure(plant, leader, R)
outs = [agent_step(a, m, p)[1] for a, m, p in zip(agents, meas, aps)]
answers = [wire.encode_output(o, run) for o in outs]
blocks = [wire.decode_output_block(b, run=run, follower_id=i, dims=dims, round=0) for i, b in enumerate(answers, 1)]
controls = Controls.from_blocks(blocks, dims.p, dims.n_params)
rec = wire.pack_record(make_record(plant, leader, meas, controls))
payload = wire.encode_measurement(meas[5], run)
def t(f, number):
    return min(min(timeit.repeat(f, number=number, repeat=3)) for _ in range(repeat)) / number * 1e6
num = max(10, 2000 // n)
print(json.dumps({
    "plant: measure": t(lambda: measure(plant, leader, R), num),
    "plant: N encode_measurement": t(lambda: [wire.encode_measurement(m, run) for m in meas], num),
    "plant: N decode_output_block": t(lambda: [wire.decode_output_block(b, run=run, follower_id=i, dims=dims, round=0)
                                              for i, b in enumerate(answers, 1)], num),
    "plant: plant_step": t(lambda: plant_step(plant, controls.u, pp), num),
    "plant: make_record + pack_record": t(lambda: wire.pack_record(make_record(plant, leader, meas, controls)), num),
    "orchestrator: unpack_record": t(lambda: wire.unpack_record(rec, dims), num),
    "follower: decode + agent_step + encode": t(lambda: wire.encode_output(agent_step(
        agents[5], wire.decode_measurement(payload, run=run, follower_id=6, dims=dims, round=0), aps[5])[1], run), 200),
    "ctrl message bytes": float(len(answers[0])), "record bytes": float(len(rec)),
}))
'''


def growth_section(repeat: int, base: Path | None) -> None:
    """Hot µs of each per-round piece of a distributed round at N = 64 and 200, for this
    tree and the base: which pieces grow faster than N."""
    trees = {"this tree": ROOT} | ({"base": base} if base is not None else {})
    rows = []
    res = {}
    for name, tree in trees.items():
        for n in (64, 200):
            env = {**os.environ, "PYTHONPATH": str(tree)}
            out = subprocess.run([sys.executable, "-c", _GROWTH_CHILD, str(n), str(repeat)], capture_output=True,
                                 text=True, env=env, cwd=tree, timeout=1800)
            if out.returncode != 0:
                raise RuntimeError(f"{name}: {out.stderr.strip()[-400:]}")
            res[(name, n)] = json.loads(out.stdout.strip().splitlines()[-1])
    for name in trees:
        for part in res[(name, 64)]:
            a, b = res[(name, 64)][part], res[(name, 200)][part]
            rows.append([f"{name}: {part}", a, b, b / a])
    table("Per-round pieces, hot [µs], N = 64 and 200 (N grows 3.1×): the growth of each",
          ["", "N=64", "N=200", "ratio"], rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--followers", type=int, nargs="+", default=[16, 64, 256])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--base", type=Path, default=None, help="another source tree to time the in-process run of")
    ap.add_argument("--sections", nargs="*", default=["follower", "plant", "search", "inproc"],
                    choices=["follower", "plant", "search", "inproc", "growth"])
    ns = ap.parse_args(argv)
    from zflock.core import kernels

    print(f"kernels: {kernels.STATUS}", file=sys.stderr)
    if not kernels.AVAILABLE:
        print("the compiled kernels are not in use: nothing to compare", file=sys.stderr)
        return 1
    if "follower" in ns.sections:
        follower_section(ns.repeat)
    if "plant" in ns.sections:
        plant_section(ns.followers, ns.repeat)
    if "search" in ns.sections:
        search_section(ns.repeat)
    if "inproc" in ns.sections:
        inproc_section(ns.followers, ns.repeat, ns.base.resolve() if ns.base else None)
    if "growth" in ns.sections:
        growth_section(ns.repeat, ns.base.resolve() if ns.base else None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
