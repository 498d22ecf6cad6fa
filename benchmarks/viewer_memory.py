"""A long live run streamed into a viewer with a memory limit: the viewer's memory over
the run (it must level off at the limit, dropping the oldest data, not grow with the run).

    python benchmarks/viewer_memory.py [--followers 64] [--rounds 30000] [--limit 600MB]

A headless native viewer (orchestrator/monitor/viewers.py ``HeadlessViewer``, the same
one the tests use) with ``--memory-limit LIMIT`` receives a distributed ``zflock run`` of
``zflock bench``'s scenario with ``--rerun connect`` (the 3-D scene every round, as with
any viewer attached).  The viewer's resident memory is sampled every second; the table
gives it at each tenth of the run and its peak.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def rss_mb(pid: int) -> float:
    """The resident memory of ``pid`` and its children (the viewer may fork helpers)."""
    import psutil

    try:
        p = psutil.Process(pid)
        return sum(q.memory_info().rss for q in [p, *p.children(recursive=True)]) / 1e6
    except psutil.Error:
        return float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--followers", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=30000)
    ap.add_argument("--limit", default="600MB", help="the viewer's --memory-limit")
    args = ap.parse_args(argv)
    from orchestrator.bench import scaled_scenario
    from orchestrator.monitor import HeadlessViewer
    from zflock.core.scenario import write_scenario

    work = Path(tempfile.mkdtemp(prefix="zflock-viewer-memory-"))
    toml = work / "scenario.toml"
    write_scenario(scaled_scenario(args.followers, args.rounds), toml)
    samples: list[tuple[float, float]] = []
    with HeadlessViewer(memory_limit=args.limit) as viewer:
        t0 = time.monotonic()
        run = subprocess.Popen([sys.executable, "-m", "orchestrator", "run", str(toml), "--quiet", "--no-figures",
                                "--rerun", "connect", viewer.url, "--out", str(work / "run")],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        while run.poll() is None:
            samples.append((time.monotonic() - t0, rss_mb(viewer.proc.pid)))
            time.sleep(1.0)
        samples.append((time.monotonic() - t0, rss_mb(viewer.proc.pid)))
        err = run.stderr.read()
        vlog = viewer.log_path.read_text(errors="replace") if viewer.log_path else ""
    purges = [line for line in vlog.splitlines() if "memory" in line.lower() or "purg" in line.lower()]
    if purges:
        print(f"the viewer said about its memory ({len(purges)} lines), the last: {purges[-1][-200:]}")
    if run.returncode != 0:
        print(f"the run failed ({run.returncode}): {err[-500:]}")
    print(f"{args.followers} followers, {args.rounds} rounds, viewer --memory-limit {args.limit}, "
          f"{samples[-1][0]:.0f} s")
    print(f"{'elapsed [s]':>12} {'viewer RSS [MB]':>16}")
    step = max(1, len(samples) // 10)
    for t, mb in samples[::step] + [samples[-1]]:
        print(f"{t:>12.0f} {mb:>16.0f}")
    print(f"peak {max(mb for _, mb in samples):.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
