"""Start-up time of a distributed run: launch to "every process ready", with and without
the fork server (orchestrator/forkserver.py), secured (the default) and with --security off,
and what the run's certificates cost to make.

    python benchmarks/startup.py [--followers 4 16 64] [--repeat 2]

Each figure is the orchestrator's ``startup_s`` (logs/distributed.json) of a run of
``zflock bench``'s scenario for N followers, smallest of ``--repeat`` runs; the
certificates column is its ``security.credentials_s`` (the run's CA and N + 3
certificates, written; the ``cryptography`` import included).
"""
from __future__ import annotations

import argparse
import sys


def startup(n: int, forkserver: bool, security: bool = True) -> tuple[float, float | None]:
    """(start-up [s], certificates [s] or None)."""
    from orchestrator.bench import bench_distributed

    res = bench_distributed(n, 20, forkserver=forkserver, security=security)
    return float(res["startup_s"]), res["credentials_s"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--followers", type=int, nargs="+", default=[4, 16, 64])
    ap.add_argument("--repeat", type=int, default=2)
    ns = ap.parse_args(argv)
    from rich.console import Console
    from rich.table import Table

    t = Table(title="start-up (s): launch to every process ready")
    for col in ("followers", "fork server", "fork server, --security off", "fresh interpreters",
                "certificates [ms]"):
        t.add_column(col, justify="right")
    for n in ns.followers:
        print(f"startup: {n} followers ...", file=sys.stderr, flush=True)
        fs, off, fresh = [], [], []
        for _ in range(ns.repeat):  # in turn, so that the machine's state is shared alike
            fs.append(startup(n, True))
            off.append(startup(n, True, security=False))
            fresh.append(startup(n, False))
        t.add_row(str(n), f"{min(x for x, _ in fs):.2f}", f"{min(x for x, _ in off):.2f}",
                  f"{min(x for x, _ in fresh):.2f}", f"{1000 * min(c for _, c in fs):.0f}")
    Console().print(t)
    return 0


if __name__ == "__main__":
    sys.exit(main())
