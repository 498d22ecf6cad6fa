"""The orchestrator's own CPU per round in a distributed run, for one or more source trees in turn.

    python benchmarks/orchestrator_cpu.py [--followers 4 16 64] [--rounds 8000] [--repeat 3]
                                          [--tree DIR ...] [--security on|off]

For each N and each tree (default: this one; give ``--tree /tmp/zflock-base`` to compare
A/B), ``zflock bench``'s scenario for N followers (orchestrator/bench/) runs as
``python -m orchestrator run`` from that tree, and the orchestrator process's CPU time
(user + system, every thread: ``os.times()``) is read each time it takes a telemetry
message (a wrapper around the progress display's ``update_rounds``, in both trees), so that
(CPU at 90 % of the rounds − CPU at 20 %) / the rounds between is the per-round work —
taking telemetry, decoding and checking records, writing the store, the flushes — with
start-up, the drain, the store's close and the summary outside.  The trees are measured in
turn within each repeat (the machine is shared: every figure is the smallest of
``--repeat``).  ``round [ms]`` is the plant's round time.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]

_WRAPPER = r"""
import atexit, json, os, runpy, sys
out = sys.argv.pop(1)
samples = []  # (rounds logged, CPU seconds of the process) at every telemetry message taken
def _report():
    with open(out, "w") as f:
        json.dump({"samples": samples}, f)
atexit.register(_report)
import orchestrator.run.progress as progress
_update = progress.RunProgress.update_rounds
def update_rounds(self, done, t_loop_start, final=False):
    t = os.times()
    samples.append((done, t.user + t.system))
    return _update(self, done, t_loop_start, final)
progress.RunProgress.update_rounds = update_rounds
sys.argv[0] = "orchestrator"
runpy.run_module("orchestrator", run_name="__main__", alter_sys=True)
"""


def orchestrator_run(tree: Path, n: int, rounds: int, security: bool) -> dict:
    """One run from ``tree``: (rounds logged, the orchestrator's CPU seconds) as it went,
    and the plant's loop time."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(tree)
    with tempfile.TemporaryDirectory(prefix="zflock-orccpu-") as tmp:
        gen = subprocess.run([sys.executable, "-c",
                              "import sys; from orchestrator.bench import scaled_scenario; "
                              "from zflock.core.scenario import write_scenario; "
                              "write_scenario(scaled_scenario(int(sys.argv[1]), int(sys.argv[2])), sys.argv[3])",
                              str(n), str(rounds), f"{tmp}/sc.toml"], cwd=tree, env=env, capture_output=True, text=True)
        if gen.returncode:
            raise RuntimeError(gen.stderr.strip()[-400:])
        cpu_file = Path(tmp) / "cpu.json"
        cmd = [sys.executable, "-c", _WRAPPER, str(cpu_file), "run", f"{tmp}/sc.toml", "--rerun", "off", "--quiet",
               "--no-figures", "--out", f"{tmp}/run", "--run-id", f"orccpu-{n}-{os.getpid()}-{rounds}",
               "--security", "on" if security else "off"]
        out = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, timeout=1800)
        if out.returncode:
            raise RuntimeError(f"{tree}: run with {n} followers failed: {out.stderr.strip()[-400:]}")
        report = json.loads((Path(tmp) / "run" / "logs" / "distributed.json").read_text())
        return {"samples": json.loads(cpu_file.read_text())["samples"], "loop_s": report["loop_s"] or report["wall_s"]}


def per_round(tree: Path, n: int, rounds: int, security: bool) -> dict:
    """CPU per round between 20 % and 90 % of the rounds (steady state: start-up, the
    first flushes, the drain and close outside)."""
    r = orchestrator_run(tree, n, rounds, security)
    samples = r["samples"]
    lo = next(s for s in samples if s[0] >= 0.2 * rounds)
    hi = next(s for s in samples if s[0] >= 0.9 * rounds)
    return {"us": (hi[1] - lo[1]) / (hi[0] - lo[0]) * 1e6, "round_ms": r["loop_s"] / rounds * 1e3}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--followers", type=int, nargs="+", default=[4, 16, 64])
    ap.add_argument("--rounds", type=int, default=8000,
                    help="rounds at N <= 16 (fewer above: 8000·16/N, at least 1500)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--tree", type=Path, nargs="+", default=[HERE])
    ap.add_argument("--security", choices=("on", "off"), default="on")
    ns = ap.parse_args(argv)
    trees = [t.resolve() for t in ns.tree]
    print(f"load: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f}", flush=True)
    print(f"{'N':>4}  {'tree':<40} {'orchestrator CPU [µs/round]':>28} {'round [ms]':>11}  (each of {ns.repeat})")
    for n in ns.followers:
        rounds = max(1500, ns.rounds * 16 // n) if n > 16 else ns.rounds
        got = {t: [] for t in trees}
        for _ in range(max(1, ns.repeat)):
            for t in trees:
                got[t].append(per_round(t, n, rounds, ns.security == "on"))
        for t in trees:
            us = [g["us"] for g in got[t]]
            ms = [g["round_ms"] for g in got[t]]
            print(f"{n:>4}  {str(t):<40} {min(us):>28.1f} {min(ms):>11.3f}  "
                  f"[{', '.join(f'{x:.0f}' for x in us)}] R={rounds}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
