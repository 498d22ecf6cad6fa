"""What mutual TLS + access control cost per round: the bare floor and the distributed run,
each measured secured (the default) and with ``--security off`` right after, K times.

    python benchmarks/security_cost.py [--followers 4 16 64] [--repeat 5] [--rounds R]

For every pair it takes the ratio secured / plain of (a) the round time (the plant's, or
the hub's, timing of its loop) and (b) the CPU time all the processes spent (the hub's
loop plus the echoes, resp. every process of the run; start-up included, the same both
ways but for the TLS handshakes), and prints the median of each over the K pairs.  On a
shared machine the state swings more between two measurements minutes apart than the
cost itself, so each secured measurement is set against the plain one taken right after
it; CPU time swings less than wall time under other users' load, and on 2 cores the CPU
the run needs is what sets its round rate.  ``zflock bench --security both`` reports (a)
beside its usual rows.
"""
from __future__ import annotations

import argparse
import statistics
import sys


def floor_pair(n: int, rounds: int) -> dict:
    from orchestrator.bench import bench_floor

    out = {}
    for sec in ("on", "off"):
        r = bench_floor(n, rounds, security=sec == "on")
        out[sec] = {"round_s": 1.0 / r["rounds_per_s"], "cpu_s": r["hub_loop_cpu_s"] + sum(r["echo_cpu_s"].values())}
    return out


def distributed_pair(n: int, rounds: int) -> dict:
    from orchestrator.bench import bench_distributed

    out = {}
    for sec in ("on", "off"):
        r = bench_distributed(n, rounds, security=sec == "on")
        out[sec] = {"round_s": r["loop_s"] / rounds, "cpu_s": sum(r["cpu_s"].values())}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--followers", type=int, nargs="+", default=[4, 16, 64])
    ap.add_argument("--repeat", type=int, default=5, help="pairs per figure (the median is shown)")
    ap.add_argument("--rounds", type=int, default=None, help="rounds per measurement (default: 8000 / N, at least 400)")
    ns = ap.parse_args(argv)
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"mTLS + access control: extra per round, median of {ns.repeat} pairs (secured vs --security off)")
    for col in ("followers", "mode", "round time", "CPU (all processes)", "round [ms] secured / off"):
        t.add_column(col, justify="left" if col == "mode" else "right")
    for n in ns.followers:
        rounds = ns.rounds or max(400, 8000 // n)
        for mode, fn in (("zenoh-floor", floor_pair), ("distributed", distributed_pair)):
            pairs = []
            for k in range(max(1, ns.repeat)):
                print(f"security cost: {n} followers, {mode}, {rounds} rounds ({k + 1}/{ns.repeat}) ...",
                      file=sys.stderr, flush=True)
                pairs.append(fn(n, rounds))
            wall = statistics.median(p["on"]["round_s"] / p["off"]["round_s"] - 1 for p in pairs)
            cpu = statistics.median(p["on"]["cpu_s"] / p["off"]["cpu_s"] - 1 for p in pairs)
            on = statistics.median(p["on"]["round_s"] for p in pairs) * 1e3
            off = statistics.median(p["off"]["round_s"] for p in pairs) * 1e3
            t.add_row(str(n), mode, f"{100 * wall:+.1f} %", f"{100 * cpu:+.1f} %", f"{on:.2f} / {off:.2f}")
    Console(width=None if sys.stdout.isatty() else 140).print(t)
    return 0


if __name__ == "__main__":
    sys.exit(main())
