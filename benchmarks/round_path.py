"""What the per-round wire path costs per role: the messages' codec and the
step, hot and cold, for this tree and — with ``--base DIR`` — another source tree.

    python benchmarks/round_path.py [--followers 16 64 256] [--repeat 3] [--base DIR] [--trials K] [--json FILE]

* follower (N = 4, 16, 64; an inner follower, 8 neighbours at N ≥ 16): the whole round a
  follower process does on a measurement message — decode, step, encode:
  - "general": ``wire.decode_measurement`` (tuples) + ``agent_step`` + ``wire.encode_output``,
    the API every tree has (phase A's path);
  - "flat": ``FollowerCodec.parse`` (the compiled codec) + ``agent_step_flat`` on the
    float block + ``FollowerCodec.encode`` (a plugged-in law's path in this tree);
  - "one compiled call": ``CompiledLaw.step_wire`` — parse, the law and encode in one
    compiled call (the built-in laws' path in this tree).
* plant (``--followers``): the serial work of a round besides the physics: N measurement
  encodings ("general": ``encode_measurement`` one by one; "flat": ``MeasEncoder.encode_all``),
  N answer decodings ("general": ``decode_output_block``; "flat": ``CtrlDecoder``), the
  stacking of the answers (``Controls.from_blocks``), the log record packed
  (``make_record`` + ``pack_record``; the plant's compiled packer ``pack_round``) and its
  bytes, and the orchestrator's decoding of a telemetry batch of such records
  (``unpack_records``: the compiled batch decoder).

Hot: the best of ``--repeat`` tight loops; cold: the median CPU time of one call right
after a 2 ms sleep (a role process wakes once per round with cold caches).  The figures
of ``--base`` come from a child process with that tree first on ``sys.path``, measured
right after this tree's, row by row in turn, so both see the same machine state.  With
``--trials K`` each row is measured K times per tree, the trees alternating (this, base,
base, this, ...): the hot figure is the smallest of the K, the cold one their median;
the last column is this tree's hot figure over the base's (on the shared VM one trial of
the same code in both trees differs by up to 2× in a row, and the median of 5 by up to
1.7×, so a before/after wants K ≥ 5 and the smallest).
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
import timeit
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def hot_us(f, number: int, repeat: int) -> float:
    return min(timeit.repeat(f, number=number, repeat=repeat)) / number * 1e6


def cold_us(f, samples: int = 100, sleep_s: float = 0.002) -> float:
    out = []
    for _ in range(samples):
        time.sleep(sleep_s)
        t0 = time.thread_time()
        f()
        out.append(time.thread_time() - t0)
    return statistics.median(out) * 1e6


def measure_case(role: str, n: int, repeat: int) -> dict:
    """{"label": (hot, cold)} of one role at N followers, in this process's tree."""
    import numpy as np

    from agent.law import agent_init, agent_params_from_scenario, agent_step
    from leader.trajectories import leader_params_from_scenario, leader_state
    from orchestrator.bench import scaled_scenario
    from plant.dynamics import measure, plant_init
    from zflock.core.record import make_record
    from zflock.core.types import Controls
    from zflock.net import wire

    sc = scaled_scenario(n, 100)
    run, digest = "bench", sc.digest
    dims = wire.Dims.of(sc)
    plant, leader = plant_init(sc), leader_state(leader_params_from_scenario(sc), 0)
    meas = measure(plant, leader, sc.sensing_radius_m)
    out: dict = {}
    if role == "follower":
        i = min(n, 6)
        params = agent_params_from_scenario(sc, i)
        m0 = meas[i - 1]
        state0 = agent_init(params)
        state1, _ = agent_step(state0, m0, params)  # past round 0 (its initial neighbours are set)
        payload = wire.encode_measurement(m0._replace(round=1), run, digest)

        def general():
            m = wire.decode_measurement(payload, run=run, follower_id=i, dims=dims, round=1, digest=digest)
            wire.encode_output(agent_step(state1, m, params)[1], run, digest)
        cases = {"general": general}
        if hasattr(wire, "FollowerCodec"):
            from agent.law import agent_step_flat

            codec = wire.FollowerCodec(run, digest, dims, i)

            def flat():
                ids, block = codec.parse(payload, 1)
                codec.encode(1, agent_step_flat(state1, 1, ids, block, params)[1])
            cases["flat"] = flat
            law = params.implementation
            if hasattr(law, "step_wire"):
                heads = codec.heads(1)
                cases["one compiled call"] = lambda: law.step_wire(state1, 1, payload, *heads, wire.MAX_MESSAGE_BYTES)
        for label, f in cases.items():
            out[f"round ({label})"] = (hot_us(f, 2000, repeat), cold_us(f, 200))
        return out
    from agent.law import FollowerGroup

    group = FollowerGroup([agent_params_from_scenario(sc, j) for j in range(1, n + 1)])
    _, controls = group.step(group.initial_states(), meas)
    from agent.law import output_from_flat

    outs = [output_from_flat(controls.flat[j], 1, j + 1, controls.p, controls.n_params) for j in range(n)]
    answers = [wire.encode_output(o, run, digest) for o in outs]
    blocks = [wire.decode_output_block(b, run=run, follower_id=j, dims=dims, round=1, digest=digest)
              for j, b in enumerate(answers, 1)]
    meas1 = type(meas)(1, meas.q, meas.qd, meas.offsets, meas.cols, meas.rel_q, meas.rel_qd)
    number = max(10, 4000 // n)
    cases = {
        "N meas encodings (general)": lambda: [wire.encode_measurement(m, run, digest) for m in meas1],
        "N ctrl decodings (general)": lambda: [wire.decode_output_block(b, run=run, follower_id=j, dims=dims, round=1,
                                                                        digest=digest)
                                               for j, b in enumerate(answers, 1)],
        "Controls.from_blocks": lambda: Controls.from_blocks(blocks, dims.p, dims.n_params),
        "make_record + pack_record": lambda: wire.pack_record(make_record(plant, leader, meas, controls)),
    }
    if hasattr(wire, "MeasEncoder"):
        enc, dec = wire.MeasEncoder(run, digest), wire.CtrlDecoder(run, digest, dims)
        cases["N meas encodings (flat)"] = lambda: enc.encode_all(meas1)
        cases["N ctrl decodings (flat)"] = lambda: [dec.decode_block(b, j, 1) for j, b in enumerate(answers, 1)]
    if hasattr(wire, "pack_round"):
        cases["pack_round (compiled record)"] = lambda: wire.pack_round(plant, leader, meas, controls)
    if hasattr(wire, "unpack_records"):
        batch = [wire.pack_record(make_record(plant, leader, meas, controls))] * int(sc.runtime.telemetry_batch_rounds)
        cases[f"unpack_records ({len(batch)} records)"] = lambda: wire.unpack_records(batch, dims, {})
    for label, f in cases.items():
        out[label] = (hot_us(f, number, repeat), cold_us(f, 60))
    rec = wire.pack_record(make_record(plant, leader, meas, controls))
    out["record bytes"] = (float(len(rec)), float("nan"))
    out["ctrl bytes (mean)"] = (float(np.mean([len(a) for a in answers])), float("nan"))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--followers", type=int, nargs="+", default=[16, 64, 256])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--base", type=Path, help="another source tree to measure beside this one")
    ap.add_argument("--trials", type=int, default=1, help="measurements per row and tree, trees alternating (median)")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--child", nargs=2, metavar=("ROLE", "N"), help=argparse.SUPPRESS)
    ns = ap.parse_args(argv)
    if ns.child:
        print(json.dumps(measure_case(ns.child[0], int(ns.child[1]), ns.repeat)))
        return 0
    sys.path.insert(0, str(ROOT))
    rows = []
    for role, n in [("follower", n) for n in (4, 16, 64)] + [("plant", n) for n in ns.followers]:
        print(f"round_path: {role}, N = {n} ...", file=sys.stderr, flush=True)
        trees = {"this": ROOT} | ({"base": ns.base.resolve()} if ns.base else {})
        got: dict = {name: [] for name in trees}
        for trial in range(max(1, ns.trials)):
            order = list(trees.items()) if trial % 2 == 0 else list(trees.items())[::-1]
            for name, tree in order:
                res = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", role, str(n),
                                      "--repeat", str(ns.repeat)], capture_output=True, text=True, cwd=tree,
                                     env={**__import__("os").environ, "PYTHONPATH": str(tree)}, check=True)
                got[name].append(json.loads(res.stdout.strip().splitlines()[-1]))
        for label in dict.fromkeys([*(got["base"][0] if ns.base else {}), *got["this"][0]]):
            row = {"role": role, "n": n, "part": label}
            for name in trees:
                vals = [g[label] for g in got[name] if label in g]
                hot = min(v[0] for v in vals) if vals else None  # the least disturbed of the K bests
                cold = statistics.median(v[1] for v in vals) if vals else None
                row[name] = {"hot_us": hot, "cold_us": cold, "trials": vals}
            rows.append(row)
    from rich.console import Console
    from rich.table import Table

    t = Table(title="Per-round wire path [CPU µs]: hot (best) / cold (median after a 2 ms sleep)")
    for col in ["role", "N", "part", "this: hot", "this: cold"] + (["base: hot", "base: cold", "hot: this / base"]
                                                                   if ns.base else []):
        t.add_column(col, justify="left" if col in ("role", "part") else "right")
    fmt = lambda x: "—" if x is None or x != x else f"{x:.1f}"  # noqa: E731
    for r in rows:
        cells = [r["role"], str(r["n"]), r["part"], fmt(r["this"]["hot_us"]), fmt(r["this"]["cold_us"])]
        if ns.base:
            h, hb = r["this"]["hot_us"], r["base"]["hot_us"]
            ratio = h / hb if h is not None and hb and h == h and hb == hb and "bytes" not in r["part"] else None
            cells += [fmt(r["base"]["hot_us"]), fmt(r["base"]["cold_us"]), "—" if ratio is None else f"{ratio:.2f}"]
        t.add_row(*cells)
    Console(width=None if sys.stdout.isatty() else 140).print(t)
    if ns.json:
        ns.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
