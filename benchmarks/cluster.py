"""Start-up and rounds/s of a run placed on a Dask cluster's workers against the same run
started by the orchestrator on its own host (docs/cluster.md, "What it costs").

    python benchmarks/cluster.py [--followers 4 16] [--rounds 1000] [--repeat 2] [--workers 2]
    python benchmarks/cluster.py --netns [--followers 4 16 64] [--rounds 1000] [--repeat 2]

``--netns`` (root): three hosts on one switch (network namespaces and veth links,
tests/cluster_helpers.py ``three_host_lab``) — the orchestrator on h0, a TLS Dask scheduler
and a worker on h1, a second worker on h2 — and ``zflock bench --modes distributed placed``
run on h0: the same run on one host (h0's loopback) against the run placed round-robin
across h1 and h2 (secured), rounds/s and start-up; and the round trip the veth links add
(a TCP echo of 64 bytes, median of 2000, h0 → h1 against h0's loopback).  Every "host" is
this machine's cores: the figures are what the network and the placing add, not what more
machines would give.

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


_ECHO = """
import socket, sys
s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.bind((sys.argv[1], int(sys.argv[2]))); s.listen(1); print("up", flush=True)
c, _ = s.accept(); c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
while True:
    b = c.recv(64)
    if not b:
        break
    c.sendall(b)
"""

_PING = """
import socket, statistics, sys, time
c = socket.create_connection((sys.argv[1], int(sys.argv[2]))); c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
msg, out = b"x" * 64, []
for _ in range(2200):
    t = time.perf_counter(); c.sendall(msg); got = 0
    while got < 64:
        got += len(c.recv(64 - got))
    out.append(time.perf_counter() - t)
print(statistics.median(out[200:]) * 1e6)
"""


def _rtt_us(client_ns: str, server_ns: str, host: str, port: int) -> float:
    """The median round trip of 64 bytes over TCP from ``client_ns`` to ``host`` in ``server_ns``."""
    import subprocess

    from cluster_helpers import lab_in

    server = subprocess.Popen(lab_in(server_ns, sys.executable, "-c", _ECHO, host, str(port)), stdout=subprocess.PIPE,
                              text=True)
    try:
        assert server.stdout.readline().strip() == "up"
        out = subprocess.run(lab_in(client_ns, sys.executable, "-c", _PING, host, str(port)), capture_output=True,
                             text=True, timeout=60, check=True)
        return float(out.stdout.strip())
    finally:
        server.kill()
        server.wait()


def main_netns(args) -> int:
    import json
    import subprocess

    from cluster_helpers import lab_in, three_host_lab

    hosts = ("10.233.0.1", "10.233.0.2", "10.233.0.3")
    tmp = Path(tempfile.mkdtemp(prefix="zflock-bench-netns-"))
    t0 = time.perf_counter()
    with three_host_lab(hosts, tmp) as lab:
        print(f"three hosts and a TLS Dask cluster of two workers up in {time.perf_counter() - t0:.1f} s", flush=True)
        loop = _rtt_us(lab.h0, lab.h0, "127.0.0.1", 7611)
        veth = _rtt_us(lab.h0, lab.h1, hosts[1], 7612)
        print(f"TCP round trip of 64 bytes: loopback {loop:.0f} µs, h0 → h1 over the veth links {veth:.0f} µs "
              f"(+{veth - loop:.0f} µs)", flush=True)
        out = tmp / "bench.json"
        cmd = lab_in(lab.h0, sys.executable, "-m", "orchestrator", "bench", "--followers",
                     *map(str, args.followers), "--modes", "distributed", "placed", "--cluster", lab.address,
                     "--repeat", str(args.repeat), "--json", str(out))
        if args.rounds:
            cmd += ["--rounds", str(args.rounds)]
        subprocess.run(cmd, cwd=ROOT, env=lab.env, check=True)
        rows = json.loads(out.read_text())["rows"]
    print("\n| N | run | start-up [s] | rounds/s |\n|---|---|---|---|")
    for r in rows:
        label = "one host (h0)" if r["mode"] == "distributed" else "placed on h1 + h2"
        print(f"| {r['followers']} | {label} | {r['startup_s']:.2f} | {r['rounds_per_s']:.0f} |")
    print(f"\nveth round trip: +{veth - loop:.0f} µs over loopback's {loop:.0f} µs")
    return 0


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
    ap.add_argument("--netns", action="store_true", help="three hosts in network namespaces (root)")
    args = ap.parse_args(argv)
    if args.netns:
        return main_netns(args)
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
