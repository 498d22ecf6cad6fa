"""The live view's screenshots in docs/monitor.md, made as a person would see them: a
distributed run at N = 4, 16 and 64 with the monitor saving, its ``monitor.rrd`` opened
in a headless native Rerun viewer (software Vulkan), the time cursor on the last round,
the whole window saved.

    python docs/screenshots.py [--sizes 4 16 64] [--out docs/figures] [--keep DIR]

    N = 4    paper-case-3, 120 s (law C, the paper's case 3)
    N = 16   swarm-16, 60 s, 20 % of the measurements lost (network.drop_probability = 0.2)
    N = 64   zflock bench's 8 × 8 grid (law C), 30 s

Needs what tests/test_viewer.py needs (``.ci/install-viewer-deps.sh``).  Takes about a
minute per size on 2 cores.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def scenario(n: int):
    import zflock
    from orchestrator.bench import scaled_scenario

    if n == 4:
        return zflock.load("paper-case-3", duration_s=120.0)
    if n == 16:
        return zflock.load("swarm-16", duration_s=60.0, overrides={"network.drop_probability": 0.2, "network.seed": 1})
    return scaled_scenario(n, 3000)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 16, 64])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "figures")
    ap.add_argument("--keep", type=Path, help="keep the runs here (default: a temporary directory)")
    args = ap.parse_args(argv)
    import zflock
    from orchestrator.monitor import HeadlessViewer

    work = args.keep or Path(tempfile.mkdtemp(prefix="zflock-shots-"))
    try:
        runs = {}
        for n in args.sizes:
            run_dir = work / f"n{n}"
            with zflock.run(scenario(n), mode="distributed", out=run_dir, rerun="save", figures=False,
                            progress=True, overwrite=True) as result:
                print(f"N = {n}: {'ok' if result.ok else result.error}, "
                      f"{result.summary.get('rounds_per_s', 0):.0f} rounds/s")
            runs[n] = run_dir / "monitor.rrd"
        args.out.mkdir(parents=True, exist_ok=True)
        with HeadlessViewer() as viewer:
            for n, rrd in runs.items():
                viewer.show(rrd)
                path = viewer.screenshot(args.out / f"monitor-n{n}.png", settle_s=4.0)
                print(f"N = {n}: {path}")
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
