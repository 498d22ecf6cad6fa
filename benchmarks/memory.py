"""Peak memory of every process of a run against its length and the flock's size, and what
the run costs on disk per round.

    python benchmarks/memory.py [--followers 16 64] [--rounds 3000 12000]
                                [--modes inproc distributed] [--rerun save|off] [--json FILE]

Each row is one ``zflock run`` of ``zflock bench``'s scenario for N followers (law C on a
110 m grid, orchestrator/bench/), as a user runs it (figures and summary included, the
monitor as ``--rerun`` says).  Peak memory is each process's own high-water mark (VmHWM):
the ``zflock`` process's (the in-process run, or the distributed run's orchestrator and
its monitor) as it exits, the plant's, the leader's and the largest follower's from
``logs/distributed.json``.  Disk: bytes per round of ``store.zarr`` and ``monitor.rrd``.
The last lines give each process's growth from the shortest to the longest run.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

WRAPPER = (
    "import atexit, sys\n"
    "def _hwm():\n"
    "    for line in open('/proc/self/status'):\n"
    "        if line.startswith('VmHWM:'):\n"
    "            print('ZFLOCK_VMHWM_KB', line.split()[1], file=sys.stderr, flush=True)\n"
    "atexit.register(_hwm)\n"
    "from orchestrator.cli import main\n"
    "sys.exit(main(sys.argv[1:]))\n"
)


def disk(path: Path) -> int:
    if not path.exists():
        return 0
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def measure(n: int, rounds: int, mode: str, rerun: str, tmp: Path) -> dict:
    from orchestrator.bench import scaled_scenario
    from zflock.core.scenario import write_scenario

    sc = scaled_scenario(n, rounds)
    toml = tmp / f"bench-{n}-{rounds}.toml"
    write_scenario(sc, toml)
    out = tmp / f"run-{mode}-{n}-{rounds}"
    cmd = [sys.executable, "-c", WRAPPER, "run", str(toml), "--quiet", "--rerun", rerun, "--out", str(out)]
    if mode == "inproc":
        cmd.append("--inproc")
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env={"HOME": str(tmp), "PATH": "/usr/bin:/bin"})
    if res.returncode != 0:
        raise RuntimeError(f"{mode} N={n} {rounds} rounds failed: {res.stderr[-800:]}")
    hwm = [int(ln.split()[1]) for ln in res.stderr.splitlines() if ln.startswith("ZFLOCK_VMHWM_KB")]
    row = {"mode": mode, "followers": n, "rounds": rounds, "rerun": rerun,
           "zflock_mb": hwm[-1] / 1024 if hwm else None,
           "store_bytes_per_round": disk(out / "store.zarr") / rounds,
           "rrd_bytes_per_round": disk(out / "monitor.rrd") / rounds,
           "run_dir_mb": disk(out) / 1e6}
    rep = out / "logs" / "distributed.json"
    if rep.exists():
        peaks = json.loads(rep.read_text()).get("peak_rss_mb", {})
        row["orchestrator_run_mb"] = peaks.get("orchestrator")  # its peak when the rounds ended (before the summary)
        row["plant_mb"] = peaks.get("plant")
        row["leader_mb"] = peaks.get("leader")
        agents = [v for k, v in peaks.items() if k.startswith("agent-")]
        row["follower_max_mb"] = max(agents) if agents else None
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--followers", type=int, nargs="+", default=[16, 64])
    ap.add_argument("--rounds", type=int, nargs="+", default=[3000, 12000])
    ap.add_argument("--modes", nargs="+", default=["inproc", "distributed"], choices=["inproc", "distributed"])
    ap.add_argument("--rerun", default="save", choices=["save", "off"])
    ap.add_argument("--json", type=Path)
    ns = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory(prefix="zflock-mem-") as td:
        for mode in ns.modes:
            for n in ns.followers:
                for k in ns.rounds:
                    print(f"{mode}: {n} followers, {k} rounds ...", file=sys.stderr, flush=True)
                    rows.append(measure(n, k, mode, ns.rerun, Path(td)))
                    print("   ", json.dumps(rows[-1]), file=sys.stderr, flush=True)
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"peak memory [MB] and disk [bytes/round], --rerun {ns.rerun}")
    cols = ("mode", "N", "rounds", "zflock (orchestrator + monitor / in-process)", "plant", "leader",
            "largest follower", "store.zarr", "monitor.rrd", "run dir [MB]")
    for c in cols:
        t.add_column(c, justify="left" if c == "mode" else "right")
    f = lambda v, p=0: "-" if v is None else f"{v:.{p}f}"  # noqa: E731
    for r in rows:
        t.add_row(r["mode"], str(r["followers"]), str(r["rounds"]), f(r["zflock_mb"]), f(r.get("plant_mb")),
                  f(r.get("leader_mb")), f(r.get("follower_max_mb")), f(r["store_bytes_per_round"]),
                  f(r["rrd_bytes_per_round"]), f(r["run_dir_mb"], 1))
    con = Console(width=180)
    con.print(t)
    for mode in ns.modes:
        for n in ns.followers:
            sel = sorted((r for r in rows if r["mode"] == mode and r["followers"] == n), key=lambda r: r["rounds"])
            if len(sel) < 2:
                continue
            a, b = sel[0], sel[-1]
            growth = {key: b[key] - a[key] for key in ("zflock_mb", "plant_mb", "leader_mb", "follower_max_mb")
                      if a.get(key) is not None and b.get(key) is not None}
            con.print(f"{mode}, N = {n}: growth from {a['rounds']} to {b['rounds']} rounds [MB]: "
                      + ", ".join(f"{k.removesuffix('_mb')} {v:+.1f}" for k, v in growth.items()))
    if ns.json:
        ns.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
