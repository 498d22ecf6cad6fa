"""Start-up time of a distributed run: launch to "every process ready", with and without
the fork server (orchestrator/forkserver.py).

    python benchmarks/startup.py [--followers 4 16 64] [--repeat 2]

Each figure is the orchestrator's ``startup_s`` (logs/distributed.json) of a run of
``zflock bench``'s scenario for N followers, smallest of ``--repeat`` runs.
"""
from __future__ import annotations

import argparse
import sys


def startup_s(n: int, forkserver: bool) -> float:
    from orchestrator.bench import bench_distributed

    return float(bench_distributed(n, 20, forkserver=forkserver)["startup_s"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--followers", type=int, nargs="+", default=[4, 16, 64])
    ap.add_argument("--repeat", type=int, default=2)
    ns = ap.parse_args(argv)
    from rich.console import Console
    from rich.table import Table

    t = Table(title="start-up (s): launch to every process ready")
    for col in ("followers", "fork server", "fresh interpreters"):
        t.add_column(col, justify="right")
    for n in ns.followers:
        print(f"startup: {n} followers ...", file=sys.stderr, flush=True)
        fs = min(startup_s(n, True) for _ in range(ns.repeat))
        fresh = min(startup_s(n, False) for _ in range(ns.repeat))
        t.add_row(str(n), f"{fs:.2f}", f"{fresh:.2f}")
    Console().print(t)
    return 0


if __name__ == "__main__":
    sys.exit(main())
