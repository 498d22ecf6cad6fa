"""What the live view costs, per round, apart from the run: the Monitor's CPU (its own
thread and Rerun's encoder threads, as process CPU time) and the bytes of ``monitor.rrd``.

    python benchmarks/monitor_cost.py [--followers 4 16 64] [--rounds 1000] [--batch 50]
                                      [--module orchestrator.monitor] [--world-every 1]

The records are those of ``zflock bench``'s scenario for N followers (law C on a 110 m
grid, orchestrator/bench/), made in-process first (with V attached, as the live run
does) and then fed to a ``save``-mode Monitor synchronously in telemetry-sized batches;
the monitor's start-up (importing rerun, the blueprint) is not counted.  ``--module``
names another module with a ``Monitor`` of the same interface (an older tree's, to
compare in one invocation).  The run's own effect — ``--rerun save`` against ``off``
— is measured end to end by ``zflock bench``-like runs (benchmarks/README.md).
"""
from __future__ import annotations

import argparse
import importlib
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def measure(n: int, rounds: int, batch: int, module: str, world_every: int | None = None) -> dict:
    from orchestrator.bench import scaled_scenario
    from orchestrator.run.inproc import iter_rounds
    from zflock.analysis.metrics import LyapunovTracker
    from orchestrator.run.runner import make_meta

    Monitor = importlib.import_module(module).Monitor
    sc = scaled_scenario(n, rounds)
    recs = LyapunovTracker(sc).annotate(list(iter_rounds(sc)))
    out = Path(tempfile.mkdtemp(prefix="zflock-monitor-cost-"))
    try:
        kw = {} if world_every is None else {"world_every": world_every}
        mon = Monitor("save", out, make_meta(sc, "inproc", f"cost-{n}"), flush_interval_s=0, **kw)
        cpu0, wall0 = time.process_time(), time.perf_counter()
        for i in range(0, len(recs), batch):
            mon.log_records(recs[i:i + batch])
        mon.close()
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
        size = mon.rrd_path.stat().st_size
    finally:
        shutil.rmtree(out, ignore_errors=True)
    return {"followers": n, "rounds": rounds, "cpu_ms_per_round": 1e3 * cpu / rounds,
            "wall_ms_per_round": 1e3 * wall / rounds, "rrd_kB_per_round": size / rounds / 1e3}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--followers", type=int, nargs="+", default=[4, 16, 64])
    ap.add_argument("--rounds", type=int, default=1000)
    ap.add_argument("--batch", type=int, default=50, help="records per log_records call (a telemetry batch)")
    ap.add_argument("--module", default="orchestrator.monitor")
    ap.add_argument("--world-every", type=int, default=None,
                    help="the 3-D scene every this many rounds (1: as with a viewer attached; default: save mode's)")
    args = ap.parse_args(argv)
    print(f"{'followers':>9} {'CPU ms/round':>13} {'wall ms/round':>14} {'monitor.rrd kB/round':>21}")
    for n in args.followers:
        r = measure(n, args.rounds, args.batch, args.module, args.world_every)
        print(f"{n:>9} {r['cpu_ms_per_round']:>13.3f} {r['wall_ms_per_round']:>14.3f} {r['rrd_kB_per_round']:>21.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
