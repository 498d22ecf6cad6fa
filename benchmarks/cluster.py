"""Start-up and rounds/s of a run placed on a Dask cluster's workers against the same run
started by the orchestrator on its own host (docs/cluster.md, "What it costs").

    python benchmarks/cluster.py [--followers 4 16] [--rounds 1000] [--repeat 2] [--workers 2]

For each N: the bench scenario (orchestrator/bench ``scaled_scenario``) run distributed
with the fork server on this host ("local tcp/off", "local tls/on"), then placed on a ``distributed.LocalCluster``
of ``--workers`` worker processes on loopback, plain tcp with ``--security off``
("placed tcp/off") and tls with the run's certificates shipped through Dask's own TLS
("placed tls/on", a test CA for Dask).  On loopback the figures isolate what placing
costs (the Dask tasks, fresh interpreters instead of forks, the bundles sent) from what a
real network adds.  Start-up is the orchestrator's: from the run's start to the plant's
"ready"; rounds/s from the plant's own timing of its round loop after the warm-up.  Best
of ``--repeat`` (the machine is shared: noise only slows a run down).  Not a test.
"""
from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]


def _one(sc, run_id: str, **kw) -> tuple[float, float]:
    from distributed_helpers import distributed_run

    with tempfile.TemporaryDirectory() as tmp:
        res = distributed_run(sc, Path(tmp) / "run", run_id, **kw)
    if res.error:
        raise SystemExit(f"{run_id}: {res.error}")
    loop = res.warm_loop_s or res.loop_s
    warm_rounds = sc.rounds - 50 if res.warm_loop_s else sc.rounds  # plant.process.WARMUP_ROUNDS
    return res.startup_s, warm_rounds / loop


def main(argv=None) -> int:
    import dask
    from distributed import LocalCluster

    from cluster_helpers import dask_client_config, dask_security, dask_tls_files
    from orchestrator.bench import scaled_scenario

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--followers", type=int, nargs="+", default=[4, 16])
    ap.add_argument("--rounds", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="zflock-bench-cluster-"))
    files = dask_tls_files(tmp / "dask")
    quiet = dict(threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address="127.0.0.1:0",
                 silence_logs=logging.ERROR, n_workers=args.workers)
    t0 = time.perf_counter()
    tcp = LocalCluster(**quiet)
    tls = LocalCluster(protocol="tls://", security=dask_security(files), **quiet)
    print(f"two LocalClusters of {args.workers} workers up in {time.perf_counter() - t0:.1f} s")
    rows = []
    try:
        for n in args.followers:
            sc = scaled_scenario(n, args.rounds)
            cases = [("local tcp/off", {"security": False}, None), ("local tls/on", {}, None),
                     ("placed tcp/off", {"cluster": tcp.scheduler_address, "security": False}, None),
                     ("placed tls/on", {"cluster": tls.scheduler_address}, dask_client_config(files))]
            for label, kw, cfg in cases:
                best = None
                for k in range(args.repeat):
                    with dask.config.set(cfg or {}):
                        st, rate = _one(sc, f"bench-cl-{n}-{k}-{int(time.time() * 1000) % 100000}", **kw)
                    best = (st, rate) if best is None else (min(best[0], st), max(best[1], rate))
                rows.append((n, label, *best))
                print(f"N={n:4d}  {label:20s}  start-up {best[0]:6.2f} s   {best[1]:7.0f} rounds/s", flush=True)
    finally:
        tcp.close()
        tls.close()
    print("\n| N | run | start-up [s] | rounds/s |\n|---|---|---|---|")
    for n, label, st, rate in rows:
        print(f"| {n} | {label} | {st:.2f} | {rate:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
