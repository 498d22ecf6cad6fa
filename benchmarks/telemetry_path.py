"""The orchestrator's per-round telemetry path, piece by piece, in one process (no network).

    python benchmarks/telemetry_path.py [--followers 4 16 64] [--rounds 3000] [--tree DIR ...]

For N followers it packs the records of ``zflock bench``'s scenario (orchestrator/bench/)
as the plant does (``wire.pack_record``: the bytes ``pack_round`` sends), batches them as
the plant's telemetry (``runtime.telemetry_batch_rounds`` records a batch), then times, in
µs per round (smallest of ``--repeat``):

* ``part``: ``decode_telemetry_part`` + ``TelemetryAssembler.feed``, per record;
* ``unpack``: ``wire.unpack_record`` of every record (decode + validation);
* ``store``: ``RunLogWriter.write_many`` of every batch (``write`` of each record where
  the tree has no ``write_many``), with the writer's once-a-second
  flush replaced by one every ``rate`` records (``--rate``, default the rounds/s of a
  distributed run of that size on 2 cores) so that the flush's share is as in a run;
* ``total``: the three.

Times are CPU time of the process (``time.process_time``: on a shared machine the wall
clock counts the others' work too).  Each tree given runs in its own interpreter
(PYTHONPATH = that tree), in turn.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
RATE = {4: 900, 16: 500, 64: 120, 256: 20}  # rounds/s of a distributed run on 2 cores, about


def measure(n: int, rounds: int, rate: int, repeat: int) -> dict:
    from orchestrator.bench import scaled_scenario
    from orchestrator.run.inproc import iter_rounds
    from zflock.store import RunLogWriter
    from zflock.net import wire

    import numcodecs  # imported once per run in the orchestrator: outside the timing

    numcodecs.get_codec({"id": "blosc"}).encode(b"x" * 64)
    sc = scaled_scenario(n, rounds)
    dims = wire.Dims.of(sc)
    packed = [wire.pack_record(rec) for rec in iter_rounds(sc)]
    packed = packed[:-1]  # the final record: once a run, not per round
    B = int(sc.runtime.telemetry_batch_rounds)
    parts = []
    for seq, i in enumerate(range(0, len(packed), B)):
        parts += wire.encode_telemetry(packed[i:i + B], i, min(i + B, len(packed)) - 1, seq, run="bench")
    best = {"part": float("inf"), "unpack": float("inf"), "store": float("inf")}
    meta = {"run_id": "bench", "n_followers": n, "log_every": 1}
    for _ in range(repeat):
        asm = wire.TelemetryAssembler()
        t0 = time.process_time()
        batches = []
        for p in parts:
            batches += asm.feed(wire.decode_telemetry_part(p, run="bench"))
        t1 = time.process_time()
        assert sum(len(b) for _s, b in batches) == len(packed)
        recs = [[wire.unpack_record(d, dims) for d in b] for _s, b in batches]
        t2 = time.process_time()
        with tempfile.TemporaryDirectory(prefix="zflock-telpath-") as tmp:
            w = RunLogWriter(Path(tmp), meta, flush_s=float("inf"))
            many = getattr(w, "write_many", None)  # a batch at once where the writer can
            done, next_flush = 0, rate
            t3 = time.process_time()
            for batch in recs:
                if many is not None:
                    many(batch)
                else:
                    for rec in batch:
                        w.write(rec)
                done += len(batch)
                if done >= next_flush:
                    w.flush()
                    next_flush += rate
            t4 = time.process_time()
            w.close()
        best["part"] = min(best["part"], (t1 - t0) / len(packed) * 1e6)
        best["unpack"] = min(best["unpack"], (t2 - t1) / len(packed) * 1e6)
        best["store"] = min(best["store"], (t4 - t3) / len(packed) * 1e6)
    best["total"] = best["part"] + best["unpack"] + best["store"]
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--followers", type=int, nargs="+", default=[4, 16, 64])
    ap.add_argument("--rounds", type=int, default=3000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--rate", type=int, default=None, help="records between flushes (default: by N)")
    ap.add_argument("--tree", type=Path, nargs="+", default=[HERE])
    ap.add_argument("--child", nargs=4, type=int, help=argparse.SUPPRESS)
    ns = ap.parse_args(argv)
    if ns.child:
        n, rounds, rate, repeat = ns.child
        print(json.dumps(measure(n, rounds, rate, repeat)))
        return 0
    print(f"load: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"{'N':>4}  {'tree':<36} {'part':>7} {'unpack':>7} {'store':>7} {'total':>7}  µs/round")
    for n in ns.followers:
        rate = ns.rate or RATE.get(n, 100)
        rounds = ns.rounds if n <= 16 else max(500, ns.rounds * 16 // n)
        for tree in ns.tree:
            env = dict(os.environ, PYTHONPATH=str(tree.resolve()))
            out = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", str(n), str(rounds),
                                  str(rate), str(ns.repeat)], cwd=tree, env=env, capture_output=True, text=True)
            if out.returncode:
                print(out.stderr[-600:], file=sys.stderr)
                return 1
            r = json.loads(out.stdout.strip().splitlines()[-1])
            print(f"{n:>4}  {str(tree.resolve()):<36} {r['part']:>7.1f} {r['unpack']:>7.1f} {r['store']:>7.1f} "
                  f"{r['total']:>7.1f}  (flush every {rate}, {rounds} rounds)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
