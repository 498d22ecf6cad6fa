"""Start-up time of a distributed run: launch to "every process ready", with and without
the fork server (orchestrator/run/forkserver.py), secured (the default) and with --security off,
and what the run's certificates cost to make.

    python benchmarks/startup.py [--followers 4 16 64] [--repeat 2]
    python benchmarks/startup.py --followers 256 --repeat 4 --tree /tmp/base --tree .

Each figure is the orchestrator's ``startup_s`` (logs/distributed.json) of a run of
``zflock bench``'s scenario for N followers, smallest of ``--repeat`` runs (every run is
listed with ``--all``); the certificates column is its ``security.credentials_s`` (the
run's CA and N + 3 certificates, written; the ``cryptography`` import included).

``--tree DIR`` (repeatable) measures the source tree DIR instead of this one — each
measurement in a fresh interpreter of that tree, the trees in turn within each repeat, so
that an A/B comparison shares the machine's state alike (say the load: ``uptime``).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

_MEASURE = ("import json, sys; from orchestrator.bench import bench_distributed; "
            "r = bench_distributed(int(sys.argv[1]), 20, forkserver=sys.argv[2] == '1', security=sys.argv[3] == '1'); "
            "print(json.dumps([r['startup_s'], r['credentials_s']]))")


def startup(n: int, forkserver: bool, security: bool = True, tree: Path | None = None) -> tuple[float, float | None]:
    """(start-up [s], certificates [s] or None), of this tree or of ``tree``."""
    if tree is None:
        from orchestrator.bench import bench_distributed

        res = bench_distributed(n, 20, forkserver=forkserver, security=security)
        return float(res["startup_s"]), res["credentials_s"]
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run([sys.executable, "-c", _MEASURE, str(n), str(int(forkserver)), str(int(security))],
                         cwd=tree, env=env, capture_output=True, text=True, timeout=1800)
    if out.returncode != 0:
        raise RuntimeError(f"{tree}: {out.stderr.strip()[-400:]}")
    s, c = json.loads(out.stdout.strip().splitlines()[-1])
    return float(s), c


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--followers", type=int, nargs="+", default=[4, 16, 64])
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--tree", action="append", type=Path, default=None, metavar="DIR",
                    help="measure this source tree (repeatable: the trees in turn)")
    ap.add_argument("--no-fresh", action="store_true", help="skip the fresh-interpreter column")
    ap.add_argument("--all", action="store_true", help="print every measurement, not only the smallest")
    ns = ap.parse_args(argv)
    from rich.console import Console
    from rich.table import Table

    trees = [t.resolve() for t in ns.tree] if ns.tree else [None]
    t = Table(title="start-up (s): launch to every process ready, smallest of "
                    f"{ns.repeat}" + (f" (load {os.getloadavg()[0]:.1f} at the start)"
                                      if hasattr(os, "getloadavg") else ""))
    for col in (["tree"] if ns.tree else []) + ["followers", "fork server", "fork server, --security off"] + \
            ([] if ns.no_fresh else ["fresh interpreters"]) + ["certificates [ms]"]:
        t.add_column(col, justify="right")
    for n in ns.followers:
        print(f"startup: {n} followers ...", file=sys.stderr, flush=True)
        got = {tree: ([], [], []) for tree in trees}
        for _ in range(ns.repeat):  # in turn, so that the machine's state is shared alike
            for tree in trees:
                fs, off, fresh = got[tree]
                fs.append(startup(n, True, tree=tree))
                off.append(startup(n, True, security=False, tree=tree))
                if not ns.no_fresh:
                    fresh.append(startup(n, False, tree=tree))
                if ns.all:
                    print(f"  {tree or '.'}: secured {fs[-1][0]:.2f}, off {off[-1][0]:.2f}"
                          + ("" if ns.no_fresh else f", fresh {fresh[-1][0]:.2f}") + " s", file=sys.stderr, flush=True)
        for tree in trees:
            fs, off, fresh = got[tree]
            t.add_row(*([str(tree)] if ns.tree else []), str(n), f"{min(x for x, _ in fs):.2f}",
                      f"{min(x for x, _ in off):.2f}", *([] if ns.no_fresh else [f"{min(x for x, _ in fresh):.2f}"]),
                      f"{1000 * min(c for _, c in fs):.0f}")
    Console().print(t)
    return 0


if __name__ == "__main__":
    sys.exit(main())
