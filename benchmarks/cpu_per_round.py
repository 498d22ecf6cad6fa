"""CPU time per round of every process of a distributed run, beside the bare floor's.

    python benchmarks/cpu_per_round.py [--followers 4 16] [--rounds 1000] [--repeat 3] [--security on|off|both]

For each N it runs ``zflock bench``'s scenario for N followers (orchestrator/bench.py)
twice, for R and for 3R rounds, and prints (CPU seconds at 3R − CPU seconds at R) / 2R
for the plant, the leader and the mean follower: the start-up (imports, Zenoh session,
readiness) cancels out.  The floor (orchestrator/floor.py) is measured the same way for
its hub and its echoes.  CPU time is what 2 cores have to share, so on this machine it,
not the message latency, sets the round rate: total CPU per round / 2 is a lower bound
on the round time.  With ``--repeat K`` every figure is the smallest of K measurements
(the machine is shared: noise only ever adds time).  Both are secured (mutual TLS + access
control) as by default; ``--security both`` measures each also with ``--security off``, in
turn, and shows what security costs in CPU per round.
"""
from __future__ import annotations

import argparse
import sys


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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--followers", type=int, nargs="+", default=[4, 16])
    ap.add_argument("--rounds", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=3, help="measurements per figure; the smallest is shown")
    ap.add_argument("--security", choices=("on", "off", "both"), default="on")
    ns = ap.parse_args(argv)
    secs = ("on", "off") if ns.security == "both" else (ns.security,)
    from rich.console import Console
    from rich.table import Table

    t = Table(title="CPU per round [µs] (2 cores share the total)")
    cols = ["followers", "mode", "security", "plant / hub", "leader", "mean follower", "total", "round [ms]"]
    if len(secs) == 2:
        cols.append("security: extra total CPU")
    for col in cols:
        t.add_column(col, justify="left" if col in ("mode", "security") else "right")
    for n in ns.followers:
        for mode, fn in (("zenoh-floor", floor_cpu), ("distributed", distributed_cpu)):
            print(f"cpu: {n} followers, {mode} ...", file=sys.stderr, flush=True)
            runs = {sec: [] for sec in secs}
            for _ in range(max(1, ns.repeat)):  # secured and not in turn: the same machine state
                for sec in secs:
                    runs[sec].append(fn(n, ns.rounds, security=sec == "on"))
            best = {sec: {key: min(x[key] for x in v) for key in v[0]} for sec, v in runs.items()}
            for sec, r in best.items():
                row = [str(n), mode, sec, f"{r['plant']:.0f}", f"{r['leader']:.0f}", f"{r['follower']:.0f}",
                       f"{r['total']:.0f}", f"{r['round_ms']:.2f}"]
                if len(secs) == 2:
                    row.append(f"{100 * (r['total'] / best['off']['total'] - 1):+.0f} %" if sec == "on" else "")
                t.add_row(*row)
    Console(width=None if sys.stdout.isatty() else 140).print(t)
    return 0


if __name__ == "__main__":
    sys.exit(main())
