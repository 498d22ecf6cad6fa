"""The bare Zenoh floor: the distributed run's message pattern with no math.

Same processes and topology as ``orchestrator/run/distributed.py`` — a hub in the plant's
place (listening), a leader echo and N follower echoes, each connected to the hub and to
the calling (orchestrator) process — the same keys, the same Zenoh configuration and
publisher settings, the same readiness (liveliness + matching, no sleeps) and the same
receive style (one FIFO subscriber on the run's prefix at the hub, one per echo).  Every
round the hub puts a fixed payload of the size of a real measurement on ``meas/<i>`` and
waits for N fixed answers of the size of a real ``ctrl`` message; like the plant it asks
the leader echo for batches of ``--leader-batch`` rounds a batch ahead (answers of the
size of a real batch) and needs round k+1's batch in before it closes round k.  Nothing
is encoded, decoded, validated or computed, so its round rate bounds what the runtime
can reach on this machine.  Its processes are secured like the runtime's (their own CA,
mutual TLS, the runtime's access control under the runtime's process names) unless
``--security off``, so the floor and the runtime pay the same for it.

    python -m orchestrator.bench.floor --followers 16 --rounds 2000
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from collections import deque
from pathlib import Path

import zenoh

from zflock.net.cliargs import add_zenoh_arguments
from zflock.net.keys import RunKeys
from zflock.net.roleproc import cpu_s, peak_rss_mb
from zflock.net.security import Identity, RunCredentials
from zflock.net.transport import (
    Readiness, TransportError, ZenohOptions, child_env, free_port, loopback, open_session, options_from_args,
)

BLOCK = zenoh.CongestionControl.BLOCK
REMOTE = zenoh.Locality.REMOTE
STOP = b"stop"


def _spin(us: float) -> None:
    """Busy work: ``us`` µs of this thread's CPU time (benchmarks/budget.py: how much work
    the speed target leaves per round)."""
    if us > 0:
        end = time.thread_time() + us * 1e-6
        while time.thread_time() < end:
            pass


def _hub(ns, opts: ZenohOptions) -> int:
    keys = RunKeys(ns.run)
    n = ns.followers
    meas_payload = b"m" * ns.meas_bytes
    req_payload = b"r" * 60
    with open_session(opts) as s:
        sub = s.declare_subscriber(keys.everything)
        ready = Readiness(s, keys)
        pubs = [ready.watch(s.declare_publisher(s.declare_keyexpr(keys.meas(i)), congestion_control=BLOCK,
                                                express=ns.express, allowed_destination=REMOTE))
                for i in range(1, n + 1)]
        req = ready.watch(s.declare_publisher(s.declare_keyexpr(keys.leader_req), congestion_control=BLOCK,
                                              express=ns.express, allowed_destination=REMOTE))
        names = ["leader"] + [f"agent-{i}" for i in range(1, n + 1)]
        missing = ready.wait_for_names(names, 60.0, pubs + [req])
        if missing:
            print(json.dumps({"error": f"not ready: {', '.join(missing[:5])}"}), flush=True)
            return 2
        token = s.liveliness().declare_token(keys.alive("plant"))
        ctrl_head = keys.prefix + "/ctrl/"
        leader_key = keys.leader_state
        total = ns.rounds + ns.warmup
        batch = ns.leader_batch
        asked = 0  # leader rounds asked for (the plant's _ask_leader)
        pending: deque[int] = deque()
        covered = 0  # leader rounds answered

        def ask(up_to: int) -> None:
            nonlocal asked
            while asked <= min(up_to, total):
                count = min(batch, total + 1 - asked)
                req.put(req_payload)
                pending.append(count)
                asked += count

        def wait(want: int, leader_round: int) -> None:
            nonlocal covered
            got = 0
            while got < want or covered <= leader_round:
                sample = sub.recv()
                key = str(sample.key_expr)
                payload = sample.payload.to_bytes()
                if key.startswith(ctrl_head):
                    got += 1
                elif key == leader_key:
                    covered += pending.popleft()
                del payload

        ask(0)
        wait(0, 0)
        t0 = time.perf_counter()
        for k in range(total):
            if k == ns.warmup:
                t0 = time.perf_counter()
                cpu0 = cpu_s()
            _spin(ns.hub_work_us)
            for p in pubs:
                p.put(meas_payload)
            ask(k + batch)
            wait(n, k + 1)
        wall = time.perf_counter() - t0
        hub_cpu = cpu_s() - cpu0
        for p in pubs:
            p.put(STOP)
        req.put(STOP)
        print(json.dumps({"rounds": ns.rounds, "wall_s": wall, "rounds_per_s": ns.rounds / wall,
                          "hub_loop_cpu_s": hub_cpu, "peak_rss_mb": peak_rss_mb()}), flush=True)
        token.undeclare()
        ready.close()
    return 0


def _echo(ns, opts: ZenohOptions) -> int:
    keys = RunKeys(ns.run)
    if ns.id == 0:
        in_key, out_key, role, ident = keys.leader_req, keys.leader_state, "leader", 0
        answer = b"l" * ns.leader_bytes
        work_us = 0.0
    else:
        work_us = ns.echo_work_us
        in_key, out_key, role, ident = keys.meas(ns.id), keys.ctrl(ns.id), "agent", ns.id
        answer = b"c" * ns.ctrl_bytes
    with open_session(opts) as s:
        sub = s.declare_subscriber(s.declare_keyexpr(in_key))  # declared, as the runtime's
        ready = Readiness(s, keys)
        pub = ready.watch(s.declare_publisher(s.declare_keyexpr(out_key), congestion_control=BLOCK, express=ns.express))
        if ready.wait_for_names((), 60.0, [pub]):
            return 2
        token = s.liveliness().declare_token(keys.alive(role, ident))
        while True:
            payload = sub.recv().payload.to_bytes()
            if payload == STOP:
                break
            _spin(work_us)
            pub.put(answer)
        sys.stdout.write(json.dumps({"peak_rss_mb": peak_rss_mb(), "cpu_s": cpu_s(), "id": ns.id}) + "\n")
        token.undeclare()
        ready.close()
    return 0


@contextlib.contextmanager
def _floor_session(opts: ZenohOptions, run_id: str, followers: int, port: int, security: bool):
    """(the caller's session, a temp dir, the children's options): with ``security`` the
    floor's processes get certificates of their own CA and the runtime's access control,
    under the runtime's process names (hub = plant, echo 0 = leader, echo i = agent-i)."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="zflock-floor-") as tmp:
        creds = None
        try:
            if security:
                names = ["plant", "leader", *(f"agent-{i}" for i in range(1, followers + 1)), "orchestrator"]
                creds = RunCredentials(run_id, names, cert_dir=Path(tmp) / "certs")
                opts = dataclasses.replace(opts, tls_dir=creds.key_dir)
            mine = dataclasses.replace(opts.with_endpoints(listen=[loopback(port, opts.scheme)]),
                                       identity=Identity("orchestrator", run_id, followers))
            with open_session(mine) as s:
                yield s, tmp, opts
        finally:
            if creds is not None:
                creds.close()


def run_floor(followers: int, rounds: int = 1000, *, warmup: int = 50, meas_bytes: int = 700,
              ctrl_bytes: int = 900, leader_batch: int = 16, leader_bytes: int = 2000,
              opts: ZenohOptions | None = None, express: bool = True, forkserver: bool = True,
              timeout_s: float = 300.0, echo_work_us: float = 0.0,
              hub_work_us: float = 0.0, security: bool = True) -> dict:
    """Launch hub + leader echo + ``followers`` echoes, return the hub's measurement:
    ``{"rounds_per_s", "wall_s", "peak_rss_mb"}`` (peak RSS of the largest process).
    The processes are started as the runtime's are: forked from a fork server
    (orchestrator/run/forkserver.py) unless ``forkserver`` is False, and secured as the
    runtime's are (mutual TLS and access control) unless ``security`` is False."""
    from orchestrator.run.procgroup import signal_groups

    opts = opts or ZenohOptions()
    run_id = f"floor-{followers}-{int(time.time() * 1000) % 10**9}"
    keys = RunKeys(run_id)
    o_port = free_port()
    env = child_env(opts)
    server = None
    with _floor_session(opts, run_id, followers, o_port, security) as (s, tmp, opts):
        ready = Readiness(s, keys)
        p_port = free_port()
        scheme = opts.scheme
        args = ["--run", run_id, "--followers", str(followers), "--meas-bytes", str(meas_bytes),
                "--ctrl-bytes", str(ctrl_bytes), "--leader-batch", str(leader_batch),
                "--leader-bytes", str(leader_bytes),
                "--echo-work-us", repr(float(echo_work_us)), "--hub-work-us", repr(float(hub_work_us))]
        if not express:
            args.append("--no-express")
        settings = opts.cli_args(endpoints=False)
        argvs = [("hub", args + ["hub", "--rounds", str(rounds), "--warmup", str(warmup),
                                 "--listen", loopback(p_port, scheme),
                                 "--connect", loopback(o_port, scheme)] + settings)]
        for i in range(0, followers + 1):
            argvs.append((f"echo-{i}", args + ["echo", "--id", str(i), "--connect", loopback(p_port, scheme),
                                               "--connect", loopback(o_port, scheme)] + settings))
        outs = {name: Path(tmp) / f"{name}.out" for name, _ in argvs}
        procs = []
        try:
            if forkserver and hasattr(os, "fork"):
                from orchestrator.run.forkserver import ForkServer

                server = ForkServer(run_id, env, sys.executable, Path(tmp) / "forkserver.err")
                for name, argv in argvs:
                    procs.append(server.spawn(name, "orchestrator.bench.floor", argv, outs[name],
                                              outs[name] if name == "hub" else None))
            else:
                for name, argv in argvs:
                    with open(outs[name], "wb") as f:
                        procs.append(subprocess.Popen([sys.executable, "-m", "orchestrator.bench.floor"] + argv,
                                                      stdout=f, stderr=f if name == "hub" else subprocess.DEVNULL,
                                                      env=env, start_new_session=True))
            procs[0].wait(timeout=timeout_s)
            for p in procs[1:]:
                p.wait(timeout=30)
        finally:
            signal_groups(procs, signal.SIGKILL, 5.0)
            if server is not None:
                server.close()
            ready.close()
        hub_out = outs["hub"].read_text(errors="replace")
        rss, cpus = [], {}
        for name, _ in argvs[1:]:
            for line in outs[name].read_text(errors="replace").splitlines():
                try:
                    d = json.loads(line)
                    rss.append(float(d["peak_rss_mb"]))
                    cpus[d["id"]] = d["cpu_s"]
                except (ValueError, KeyError):
                    pass
    lines = [ln for ln in hub_out.splitlines() if ln.startswith("{")]
    if procs[0].returncode != 0 or not lines:
        raise RuntimeError(f"floor hub failed (exit {procs[0].returncode}): {hub_out.strip()[-400:]}")
    res = json.loads(lines[-1])
    if "error" in res:
        raise RuntimeError(f"floor: {res['error']}")
    res["peak_rss_mb"] = max(rss + [res["peak_rss_mb"]])
    res["echo_cpu_s"] = cpus
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m orchestrator.bench.floor", description=__doc__.splitlines()[0])
    ap.add_argument("--run", default=None)
    ap.add_argument("--followers", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=1000)
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--meas-bytes", type=int, default=700)
    ap.add_argument("--ctrl-bytes", type=int, default=900)
    ap.add_argument("--leader-batch", type=int, default=16,
                    help="leader rounds per request (runtime.leader_batch_rounds)")
    ap.add_argument("--leader-bytes", type=int, default=2000, help="size of one leader answer")
    ap.add_argument("--echo-work-us", type=float, default=0.0,
                    help="busy work per round in each follower echo [µs] (benchmarks/budget.py)")
    ap.add_argument("--hub-work-us", type=float, default=0.0,
                    help="busy work per round in the hub, before it publishes [µs] (benchmarks/budget.py)")
    ap.add_argument("--no-express", dest="express", action="store_false")
    ap.add_argument("role", nargs="?", choices=("hub", "echo", "bench"), default="bench")
    ap.add_argument("--id", type=int, default=0)
    add_zenoh_arguments(ap)
    ns = ap.parse_args(argv)
    try:
        identity = None
        if ns.role in ("hub", "echo"):  # under the runtime's process names, for their certificates
            name = "plant" if ns.role == "hub" else ("leader" if ns.id == 0 else f"agent-{ns.id}")
            identity = Identity(name, ns.run, ns.followers)
        opts = options_from_args(ns, identity)
        if ns.role == "hub":
            return _hub(ns, opts)
        if ns.role == "echo":
            return _echo(ns, opts)
        res = run_floor(ns.followers, ns.rounds, warmup=ns.warmup, meas_bytes=ns.meas_bytes,
                        ctrl_bytes=ns.ctrl_bytes, leader_batch=ns.leader_batch, leader_bytes=ns.leader_bytes,
                        echo_work_us=ns.echo_work_us, hub_work_us=ns.hub_work_us,
                        opts=opts, express=ns.express, security=ns.security == "on")
        print(json.dumps(res))
        return 0
    except TransportError as exc:
        print(f"zflock floor: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
