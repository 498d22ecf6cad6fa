"""``zflock bench``: rounds per second for N followers — distributed, in-process, and the
bare Zenoh floor (orchestrator/bench/floor.py: the same fan-out/fan-in between the same number
of processes, no math) — measured in one invocation, on one machine state.

    zflock bench [--followers 4 16 64 256] [--rounds R] [--repeat K] [--security on|off|both] [--json FILE]
                 [--modes ... placed --cluster ADDRESS [--place ROLE=HOST ...]]

The scenario for N followers is ``scaled_scenario(N)``: swarm-16's settings (law C, the
paper's sinusoidal leader and gains) with the followers on a square grid 110 m apart
(the diagonal is inside R = 200 m, two steps are not: up to 8 neighbours each) and the
leader above the top row.  Rates:

* distributed: rounds / the plant's own timing of its round loop (from round 0 to the
  last round; process start-up and readiness excluded), all processes as in ``zflock run``
  (telemetry collected and validated, log written);
* inproc: ``orchestrator.run.inproc.iter_rounds`` in a fresh process, every record packed
  as for the log (no disk);
* zenoh-floor: the floor's hub timing of its loop, with payloads of the size of this
  scenario's real measurement, control and leader-batch messages, and its leader batch;
* placed: the distributed run placed on a Dask cluster's workers (``zflock run --cluster
  ADDRESS``, ``--place`` as there; docs/cluster.md), timed as the distributed run.

The distributed and placed rows also give their start-up: from the orchestrator's start to
the plant's "ready" (credentials, the processes started, every link made).

Security: like ``zflock run``, the distributed run and the floor are secured by default
(each with its own CA, mutual TLS on tls/ endpoints, per-role access control);
``--security off`` measures them on plain tcp, ``--security both`` measures every row both
ways in turn and prints what mutual TLS + access control cost per round.

Peak memory is the largest ``VmHWM`` among the processes of that measurement.  The floor's
processes and the run's are started the same way: forked from a fork server
(orchestrator/run/forkserver.py), or with ``--no-forkserver`` as fresh interpreters.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DEFAULT_FOLLOWERS = (4, 16, 64, 256)
"""256: the largest flock the runtime is sized for on a 2-core machine (start-up under 5 s); a row of its own."""
SPACING_M = 110.0


def default_rounds(n: int) -> int:
    return max(200, 4000 // n)


def scaled_scenario(n: int, rounds: int, base: str = "swarm-16"):
    """``base``'s settings with ``n`` followers on a 110 m grid and ``rounds`` rounds."""
    from zflock.core.scenario import load_scenario, scenario_from_dict

    raw = load_scenario(base).raw
    side = math.ceil(math.sqrt(n))
    half = (side - 1) / 2.0
    followers = []
    for i in range(1, n + 1):
        r, c = divmod(i - 1, side)
        followers.append({
            "id": i,
            "q0_m": [(c - half) * SPACING_M, (half - r) * SPACING_M, 0.0],
            "theta": [30.0 + 5.0 * i],
        })
    raw["followers"] = followers
    raw["leader"]["q0_m"] = [SPACING_M / 2, half * SPACING_M + 90.0, 40.0]
    raw["scenario"]["name"] = f"bench-{n}"
    raw["scenario"]["description"] = f"zflock bench: {n} followers on a {side}x{side} grid, {base}'s law"
    raw["scenario"]["duration_s"] = rounds * raw["scenario"]["dt_s"]
    return scenario_from_dict(raw)


def message_sizes(sc) -> dict:
    """Encoded sizes [bytes] of this scenario's messages: the mean round-0 measurement,
    follower 1's control message of round 1, and a leader batch of ``runtime.leader_batch_rounds`` states."""
    from agent.law import agent_init, agent_params_from_scenario, agent_step
    from leader.trajectories import leader_params_from_scenario, leader_state
    from plant.dynamics import measure, plant_init
    from zflock.net import wire

    lp = leader_params_from_scenario(sc)
    meas = measure(plant_init(sc), leader_state(lp, 0), sc.sensing_radius_m)
    m_bytes = [len(wire.encode_measurement(m, "bench-run")) for m in meas]
    p1 = agent_params_from_scenario(sc, 1)
    st, _ = agent_step(agent_init(p1), meas[0], p1)
    _, out = agent_step(st, meas[0]._replace(round=1), p1)  # round 1: α of the neighbours moved (sparse α, wire v3)
    batch = sc.runtime.leader_batch_rounds
    leader_bytes = len(wire.encode_leader_states([leader_state(lp, k) for k in range(1, batch + 1)], "bench-run"))
    return {"meas_bytes": int(sum(m_bytes) / len(m_bytes)), "ctrl_bytes": len(wire.encode_output(out, "bench-run")),
            "leader_bytes": leader_bytes, "leader_batch": batch}


def _inproc_child(n: int, rounds: int) -> None:
    """Run in a fresh process: print {"rounds_per_s", "peak_rss_mb"}."""
    from orchestrator.run.inproc import iter_rounds
    from zflock.net.roleproc import peak_rss_mb
    from zflock.net.wire import pack_record

    sc = scaled_scenario(n, rounds)
    it = iter_rounds(sc)
    pack_record(next(it))  # round 0 outside the timing, as the distributed plant's warm-up
    t0 = time.perf_counter()
    done = 1
    for rec in it:
        pack_record(rec)
        done += 0 if rec["final"] else 1
    wall = time.perf_counter() - t0
    print(json.dumps({"rounds_per_s": (done - 1) / wall, "peak_rss_mb": peak_rss_mb()}))


def bench_inproc(n: int, rounds: int) -> dict:
    from zflock.net.transport import child_env, ZenohOptions

    out = subprocess.run([sys.executable, "-m", "orchestrator.bench", "--inproc-child", str(n), str(rounds)],
                         capture_output=True, text=True, env=child_env(ZenohOptions(tuned=False)), timeout=1800)
    if out.returncode != 0:
        raise RuntimeError(f"in-process bench failed: {out.stderr.strip()[-300:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def bench_distributed(n: int, rounds: int, opts=None, forkserver: bool = True, security: bool = True,
                      cluster: str | None = None, place=()) -> dict:
    """``zflock run`` of the scaled scenario in a fresh orchestrator process (so its memory
    is the orchestrator's own), timed by the plant's round loop over ``rounds`` rounds after
    ``plant.process.WARMUP_ROUNDS`` first ones (run too, not timed: the floor is timed after
    the same warm-up); secured (``--security on``: its own CA, mutual TLS, access control)
    unless ``security`` is False; placed on the Dask cluster at ``cluster`` (``place``: its
    ``--place`` values) when given."""
    from plant.process import WARMUP_ROUNDS
    from zflock.core.scenario import write_scenario
    from zflock.net.transport import ZenohOptions, child_env

    opts = opts or ZenohOptions()
    sc = scaled_scenario(n, rounds + WARMUP_ROUNDS)
    run_id = f"bench-{n}-{int(time.time() * 1000) % 10**9}"
    with tempfile.TemporaryDirectory(prefix="zflock-bench-") as tmp:
        path = Path(tmp) / f"bench-{n}.toml"
        write_scenario(sc, path)
        run_dir = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "orchestrator", "run", str(path), "--rerun", "off", "--quiet", "--no-figures",
               "--out", str(run_dir), "--run-id", run_id,
               "--security", "on" if security else "off"] + opts.tuning_args()
        if not forkserver:
            cmd.append("--no-forkserver")
        if cluster:
            cmd += ["--cluster", cluster, *[a for p in place for a in ("--place", p)]]
        env = {**child_env(ZenohOptions(tuned=False)), **{k: v for k, v in os.environ.items() if k.startswith("DASK_")}}
        out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=1800)
        if out.returncode != 0:
            what = "placed" if cluster else "distributed"
            raise RuntimeError(f"{what} bench with {n} followers failed: {out.stderr.strip()[-400:]}")
        report = json.loads((run_dir / "logs" / "distributed.json").read_text())
    loop = report.get("warm_loop_s")
    if not loop:  # (a plant that does not report it: the whole loop, warm-up included)
        loop = (report["loop_s"] or report["wall_s"]) * rounds / (rounds + WARMUP_ROUNDS)
    return {"rounds_per_s": rounds / loop, "peak_rss_mb": max(report["peak_rss_mb"].values()),
            "startup_s": report["startup_s"], "loop_s": loop, "cpu_s": report["cpu_s"],
            "credentials_s": report["security"]["credentials_s"]}


def bench_floor(n: int, rounds: int, opts=None, forkserver: bool = True, security: bool = True, **floor_kw) -> dict:
    """``run_floor`` with the real message sizes of the scaled scenario for ``n``
    followers, secured as the runtime is unless ``security`` is False; ``floor_kw`` goes
    to ``run_floor`` (e.g. synthetic work)."""
    from orchestrator.bench.floor import run_floor

    sizes = message_sizes(scaled_scenario(n, 10))
    return {**run_floor(n, rounds, opts=opts, forkserver=forkserver, security=security, **sizes, **floor_kw),
            **sizes}


def run_bench(followers=DEFAULT_FOLLOWERS, rounds: int | None = None, modes=("zenoh-floor", "distributed", "inproc"),
              opts=None, log=print, repeat: int = 1, forkserver: bool = True, security=("on",),
              samples: dict | None = None, cluster: str | None = None, place=()) -> list[dict]:
    """One row per (N, mode, security): ``security`` lists "on" (mutual TLS and access
    control, as ``zflock run`` by default) and/or "off" (plain tcp); the in-process run
    has no network, so one row (security None).  With ``repeat`` > 1 the modes are
    measured in turn that many times (floor, distributed, in-process, floor, ..., each
    secured and not in turn) and each row keeps the fastest: on a shared machine noise
    only ever slows a run down.  ``samples``, if given, receives every measurement's rate
    under (N, mode, security), in the order measured (``security_cost`` pairs them).
    Mode "placed" needs ``cluster`` (a Dask scheduler's address; ``place`` as ``--place``)."""
    if "placed" in modes and not cluster:
        raise ValueError("mode 'placed' needs a cluster (--cluster ADDRESS)")
    rows = []
    settings = [(mode, sec) for mode in modes for sec in ((None,) if mode == "inproc" else security)]
    for n in followers:
        r = rounds or default_rounds(n)
        best: dict[tuple, dict] = {}
        for rep in range(max(1, int(repeat))):
            for mode, sec in settings:
                log(f"bench: {n} followers, {mode}" + (f", security {sec}" if sec else "") + f", {r} rounds"
                    + (f" ({rep + 1}/{repeat})" if repeat > 1 else "") + " ...")
                if mode == "zenoh-floor":
                    res = bench_floor(n, max(r, 200), opts, forkserver, security=sec == "on")
                elif mode == "distributed":
                    res = bench_distributed(n, r, opts, forkserver, security=sec == "on")
                elif mode == "placed":
                    res = bench_distributed(n, r, opts, forkserver, security=sec == "on", cluster=cluster, place=place)
                elif mode == "inproc":
                    res = bench_inproc(n, r)
                else:
                    raise ValueError(f"unknown bench mode {mode!r}")
                row = {"followers": n, "mode": mode, "security": sec, "rounds_per_s": float(res["rounds_per_s"]),
                       "peak_rss_mb": float(res["peak_rss_mb"]), "startup_s": res.get("startup_s")}
                if (mode, sec) not in best or row["rounds_per_s"] > best[mode, sec]["rounds_per_s"]:
                    best[mode, sec] = row
                if samples is not None:
                    samples.setdefault((n, mode, sec), []).append(row["rounds_per_s"])
        rows.extend(best[key] for key in settings)
    return rows


def security_cost(rows: list[dict], samples: dict | None = None) -> dict[tuple[int, str], float]:
    """(N, mode) → the extra round time of mutual TLS + access control, as a fraction of
    the round time with security off, from one invocation: the median over the repeats of
    each secured measurement against the plain one taken right after it (``samples`` of
    ``run_bench``: the pair shares the machine's state, which on a shared machine swings
    more than the cost), or without ``samples`` the fastest of each."""
    import statistics

    if samples:
        return {(n, mode): statistics.median(off / on - 1.0 for on, off in zip(rates, samples[n, mode, "off"]))
                for (n, mode, sec), rates in samples.items() if sec == "on" and (n, mode, "off") in samples}
    rate = {(r["followers"], r["mode"], r["security"]): r["rounds_per_s"] for r in rows}
    return {(n, mode): rate[n, mode, "off"] / rate[n, mode, "on"] - 1.0
            for (n, mode, sec) in rate if sec == "on" and (n, mode, "off") in rate}


def print_table(rows: list[dict], samples: dict | None = None) -> None:
    from rich.console import Console
    from rich.table import Table

    floor = {(r["followers"], r["security"]): r["rounds_per_s"] for r in rows if r["mode"] == "zenoh-floor"}
    cost = security_cost(rows, samples)
    t = Table(title="zflock bench (rounds per second)")
    cols = [("followers", "right"), ("mode", "left"), ("security", "left"), ("rounds/s", "right"),
            (r"round \[ms]", "right"), ("× floor round time", "right"), ("peak RSS [MB]", "right"),
            (r"start-up \[s]", "right")]
    if cost:
        cols.append(("mTLS + ACL cost per round" + (" (median of pairs)" if samples else ""), "right"))
    for col, just in cols:
        t.add_column(col, justify=just)
    for r in rows:
        ratio = ""
        ref = floor.get((r["followers"], r["security"] or "on"))  # in-process: against the default floor
        if r["mode"] != "zenoh-floor" and ref:
            x = ref / r["rounds_per_s"]
            ratio = f"{x:.2f}" + (" [red](> 1.5)" if r["mode"] == "distributed" and x > 1.5 else "")
        up = r.get("startup_s")
        cells = [str(r["followers"]), r["mode"], r["security"] or "—", f"{r['rounds_per_s']:.0f}",
                 f"{1000 / r['rounds_per_s']:.2f}", ratio, f"{r['peak_rss_mb']:.0f}",
                 f"{up:.2f}" if isinstance(up, (int, float)) else ""]
        if cost:
            c = cost.get((r["followers"], r["mode"])) if r["security"] == "on" else None
            cells.append(f"{100 * c:+.1f} %" if c is not None else "")
        t.add_row(*cells)
    Console(width=None if sys.stdout.isatty() else 140).print(t)  # a pipe or a file gets the whole table


def add_bench_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--followers", type=int, nargs="+", default=list(DEFAULT_FOLLOWERS), metavar="N")
    p.add_argument("--rounds", type=int, default=None, help="rounds per measurement (default: max(200, 4000/N))")
    p.add_argument("--modes", nargs="+", default=["zenoh-floor", "distributed", "inproc"],
                   choices=["zenoh-floor", "distributed", "inproc", "placed"],
                   help="placed: the distributed run placed on the cluster of --cluster")
    p.add_argument("--cluster", metavar="ADDRESS", default=None,
                   help="the Dask scheduler of mode placed (tls:// or tcp://, as `zflock run --cluster`)")
    p.add_argument("--place", action="append", default=[], metavar="ROLE=WORKER_OR_HOST",
                   help="with --cluster: where a process runs, as `zflock run --place` (repeatable)")
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the rows as JSON")
    p.add_argument("--no-forkserver", dest="forkserver", action="store_false",
                   help="start the floor's and the run's processes as fresh interpreters (both alike)")
    p.add_argument("--repeat", type=int, default=1, metavar="K",
                   help="measure every mode K times, in turn, and keep the fastest of each (default 1)")
    p.add_argument("--zenoh-plain", action="store_true", help="measure without zflock's Zenoh tuning")
    p.add_argument("--security", choices=("on", "off", "both"), default="on",
                   help="on (default, as `zflock run`): mutual TLS + access control, floor and runtime alike; "
                        "off: plain tcp; both: each row both ways, in turn, and the cost of security per round")
    p.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE")


def main_from_args(args) -> int:
    from zflock.net.transport import ZenohOptions

    opts = ZenohOptions(tuned=not args.zenoh_plain,
                        config_file=Path(args.zenoh_config).resolve() if args.zenoh_config else None)
    if args.repeat < 1:
        print(f"zflock bench: --repeat must be at least 1, got {args.repeat}", file=sys.stderr)
        return 2
    if "placed" in args.modes and not args.cluster:
        print("zflock bench: --modes placed needs --cluster ADDRESS (a Dask scheduler)", file=sys.stderr)
        return 2
    if (args.cluster or args.place) and "placed" not in args.modes:
        print("zflock bench: --cluster/--place are for mode placed: add it to --modes", file=sys.stderr)
        return 2
    samples: dict = {}
    rows = run_bench(args.followers, args.rounds, args.modes, opts,
                     log=lambda s: print(s, file=sys.stderr, flush=True), repeat=args.repeat,
                     forkserver=args.forkserver,
                     security=("on", "off") if args.security == "both" else (args.security,),
                     samples=samples, cluster=args.cluster, place=args.place)
    print_table(rows, samples)
    if args.json is not None:
        out = {"rows": rows}
        cost, fastest = security_cost(rows, samples), security_cost(rows)
        if cost:
            out["security_cost"] = [
                {"followers": n, "mode": mode, "extra_round_time": c, "extra_round_time_of_fastest": fastest[n, mode],
                 "rounds_per_s_on": samples[n, mode, "on"], "rounds_per_s_off": samples[n, mode, "off"]}
                for (n, mode), c in cost.items()]
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


def main(argv=None) -> int:
    if argv is None:
        argv = sys.argv[1:]
    if argv[:1] == ["--inproc-child"]:
        _inproc_child(int(argv[1]), int(argv[2]))
        return 0
    ap = argparse.ArgumentParser(prog="python -m orchestrator.bench", description=__doc__.splitlines()[0])
    add_bench_arguments(ap)
    return main_from_args(ap.parse_args(argv))

