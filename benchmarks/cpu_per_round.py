"""CPU time per round of every process of a distributed run, beside the bare floor's.

    python benchmarks/cpu_per_round.py [--followers 4 16] [--rounds 1000] [--repeat 3] [--security on|off|both]
                                       [--base DIR]

For each N it runs ``zflock bench``'s scenario for N followers (orchestrator/bench/)
twice, for R and for 3R rounds, and prints (CPU seconds at 3R − CPU seconds at R) / 2R
for the plant, the leader and the mean follower: the start-up (imports, Zenoh session,
readiness) cancels out.  The floor (orchestrator/bench/floor.py) is measured the same way for
its hub and its echoes.  CPU time is what 2 cores have to share, so on this machine it,
not the message latency, sets the round rate: total CPU per round / 2 is a lower bound
on the round time.  With ``--repeat K`` every figure is the smallest of K measurements
(the machine is shared: noise only ever adds time).  Both are secured (mutual TLS + access
control) as by default; ``--security both`` measures each also with ``--security off``, in
turn, and shows what security costs in CPU per round.  ``--base DIR`` measures another
source tree too (e.g. ``git archive`` of main, its kernels built), each figure of both
trees in turn in one invocation, so the two see the same machine state (a child process
with that tree first on ``sys.path`` takes each of its measurements).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(os.environ.get("ZFLOCK_TREE") or Path(__file__).resolve().parents[1])
"""The tree measured: this one, or the one a ``--base`` child is started for."""
if str(ROOT) not in sys.path:  # run as a script from anywhere: this tree's zflock
    sys.path.insert(0, str(ROOT))


def distributed_cpu(n: int, rounds: int, security: bool = True) -> dict:
    from orchestrator.bench import bench_distributed

    a, b = bench_distributed(n, rounds, security=security), bench_distributed(n, 3 * rounds, security=security)
    per = {k: (b["cpu_s"][k] - a["cpu_s"][k]) / (2 * rounds) * 1e6 for k in a["cpu_s"]}
    agents = [v for k, v in per.items() if k.startswith("agent-")]
    return {"plant": per["plant"], "leader": per["leader"], "follower": sum(agents) / len(agents),
            "total": sum(per.values()), "round_ms": b["loop_s"] / (3 * rounds) * 1e3}


def floor_cpu(n: int, rounds: int, security: bool = True) -> dict:
    from orchestrator.bench import bench_floor

    a, b = bench_floor(n, rounds, security=security), bench_floor(n, 3 * rounds, security=security)
    echo = {k: (b["echo_cpu_s"][k] - a["echo_cpu_s"][k]) / (2 * rounds) * 1e6 for k in b["echo_cpu_s"]}
    followers = [v for k, v in echo.items() if k != 0]
    hub = b["hub_loop_cpu_s"] / (3 * rounds) * 1e6
    return {"plant": hub, "leader": echo[0], "follower": sum(followers) / len(followers),
            "total": hub + sum(echo.values()), "round_ms": 1e3 / b["rounds_per_s"]}


MODES = {"zenoh-floor": floor_cpu, "distributed": distributed_cpu}


def measure_in(tree: Path | None, mode: str, n: int, rounds: int, security: bool) -> dict:
    """One measurement of ``mode`` in this tree (``tree`` None) or, in a child process, in ``tree``."""
    if tree is None:
        return MODES[mode](n, rounds, security=security)
    env = dict(os.environ, ZFLOCK_TREE=str(tree), PYTHONPATH=str(tree))
    out = subprocess.run([sys.executable, __file__, "--child", mode, str(n), str(rounds), str(int(security))],
                         cwd=tree, env=env, capture_output=True, text=True, timeout=1800)
    if out.returncode != 0:
        raise RuntimeError(f"{mode} in {tree} failed: {out.stderr.strip()[-400:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:  # one measurement for a --base tree, as JSON
        mode, n, rounds, sec = argv[1], int(argv[2]), int(argv[3]), argv[4] == "1"
        print(json.dumps(MODES[mode](n, rounds, security=sec)))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--followers", type=int, nargs="+", default=[4, 16])
    ap.add_argument("--rounds", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=3, help="measurements per figure; the smallest is shown")
    ap.add_argument("--security", choices=("on", "off", "both"), default="on")
    ap.add_argument("--base", type=Path, default=None, help="another source tree to measure in turn (kernels built)")
    ns = ap.parse_args(argv)
    secs = ("on", "off") if ns.security == "both" else (ns.security,)
    trees = {"this": None} | ({"base": ns.base.resolve()} if ns.base else {})
    from rich.console import Console
    from rich.table import Table

    t = Table(title="CPU per round [µs] (2 cores share the total)")
    cols = ["followers", "mode"] + (["tree"] if len(trees) > 1 else []) + [
        "security", "plant / hub", "leader", "mean follower", "total", "round [ms]"]
    if len(secs) == 2:
        cols.append("security: extra total CPU")
    for col in cols:
        t.add_column(col, justify="left" if col in ("mode", "tree", "security") else "right")
    for n in ns.followers:
        for mode in MODES:
            print(f"cpu: {n} followers, {mode} ...", file=sys.stderr, flush=True)
            runs = {(tree, sec): [] for tree in trees for sec in secs}
            for _ in range(max(1, ns.repeat)):  # trees, and secured and not, in turn: the same machine state
                for tree, path in trees.items():
                    for sec in secs:
                        runs[tree, sec].append(measure_in(path, mode, n, ns.rounds, sec == "on"))
            best = {key: {f: min(x[f] for x in v) for f in v[0]} for key, v in runs.items()}
            for (tree, sec), r in best.items():
                row = [str(n), mode] + ([tree] if len(trees) > 1 else []) + [
                    sec, f"{r['plant']:.0f}", f"{r['leader']:.0f}", f"{r['follower']:.0f}", f"{r['total']:.0f}",
                    f"{r['round_ms']:.2f}"]
                if len(secs) == 2:
                    off = best[tree, "off"]["total"]
                    row.append(f"{100 * (r['total'] / off - 1):+.0f} %" if sec == "on" else "")
                t.add_row(*row)
    Console(width=None if sys.stdout.isatty() else 140).print(t)
    return 0


if __name__ == "__main__":
    sys.exit(main())
