"""A lost spacecraft: kill −9 of one follower's process at t ≈ 100 s on paper-case-3, under
``runtime.on_follower_loss`` = "drift" and "restart", against the run without a loss.

    python benchmarks/robustness_outage.py [--duration 400] [--kill-at 100] [--follower 2]
                                           [--out /tmp/zflock-outage] [--figures docs/figures]

Each faulted run is a real distributed run (plant, leader, one process per follower over
Zenoh, secured): the follower's process is killed with SIGKILL once the orchestrator has
logged t = ``--kill-at`` s (the plant is then a few telemetry batches ahead, so the loss
round it reports is a little later: it is printed and drawn as it happened).  The run
without a loss is the in-process run of the same scenario (equal to the distributed one bit
for bit).  For each run it prints the outage, the smallest distance between the lost
craft and any other agent after the loss, the smallest distance between any two agents,
whether anything came closer than ``graph.collision_distance_m``, each follower's final
velocity error ‖q̇_i − q̇_0‖, and for "restart" when the rejoined follower's velocity error
first falls below ``--match`` m/s; and it writes

    robustness-outage-drift.png, robustness-outage-restart.png   (into --figures)

each with the lost craft's distance to its nearest agent and every follower's velocity
error over time, the run without a loss dashed.  docs/robustness.md ("A lost spacecraft")
shows them and says what they mean.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def _run(sc, mode: str, out: Path, kill=None):
    import zflock

    kw = {}
    if kill is not None:
        kw["on_round"] = kill
    return zflock.run(sc, mode=mode, out=out, overwrite=True, figures=False, **kw)


def _killer(name: str, at_round: int) -> callable:
    done: dict = {}

    def on_round(run, rounds_logged: int) -> None:
        if rounds_logged >= at_round and not done:
            done["pid"], done["logged"], done["wall"] = run.children[name].pid, rounds_logged, time.monotonic()
            os.kill(done["pid"], signal.SIGKILL)

    on_round.done = done
    return on_round


def _series(result, follower: int) -> dict:
    a = result.arrays
    t, q, qd, q0, qd0 = (np.asarray(a[k]) for k in ("t", "q", "qd", "q0", "qd0"))
    K = len(t)
    i0 = follower - 1
    others = np.concatenate([q0[:, None, :], np.delete(q, i0, axis=1)], axis=1)  # the leader and the other followers
    d_lost = np.linalg.norm(others - q[:, i0:i0 + 1, :], axis=2).min(axis=1)
    allq = np.concatenate([q0[:, None, :], q], axis=1)
    diff = allq[:, :, None, :] - allq[:, None, :, :]
    d = np.linalg.norm(diff, axis=3)
    iu = np.triu_indices(allq.shape[1], 1)
    d_min = d[:, iu[0], iu[1]].min(axis=1)
    verr = np.linalg.norm(qd - qd0[:, None, :], axis=2)  # (K, n)
    return {"t": t[:K], "d_lost": d_lost, "d_min": d_min, "verr": verr}


def _first_below(t, x, level, after_t) -> float | None:
    idx = np.flatnonzero((t >= after_t) & (x < level))
    return float(t[idx[0]]) if idx.size else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=400.0, help="scenario.duration_s (paper: 600)")
    ap.add_argument("--kill-at", type=float, default=100.0, help="kill the follower once t = this is logged [s]")
    ap.add_argument("--follower", type=int, default=2)
    ap.add_argument("--match", type=float, default=0.01, help="velocity error counted as matched [m/s]")
    ap.add_argument("--out", type=Path, default=Path("/tmp/zflock-outage"))
    ap.add_argument("--figures", type=Path, default=Path(__file__).resolve().parent.parent / "docs" / "figures")
    args = ap.parse_args(argv)

    import zflock

    base = dict(duration_s=args.duration)
    sc0 = zflock.load("paper-case-3", **base)
    R_coll, d_bar = sc0.collision_distance_m, sc0.potential.d_bar_m
    k_kill = int(round(args.kill_at / sc0.dt_s))
    name = f"agent-{args.follower}"
    print(f"paper-case-3, {args.duration:g} s ({sc0.rounds} rounds of {sc0.dt_s:g} s), kill -9 of {name} "
          f"once t = {args.kill_at:g} s is logged; collision bound {R_coll:g} m, d̄ = {d_bar:g} m")
    results = {}
    ref = _run(sc0, "inproc", args.out / "none")
    results["none"] = (ref, None)
    for policy in ("drift", "restart"):
        sc = zflock.load("paper-case-3", **base, overrides={"runtime.on_follower_loss": policy})
        kill = _killer(name, k_kill)
        res = _run(sc, "distributed", args.out / policy, kill)
        results[policy] = (res, kill.done)
    report = {}
    s_ref = _series(ref, args.follower)
    for key, (res, _done) in results.items():
        s = _series(res, args.follower)
        outages = res.summary.get("faults", {}).get("outages", [])
        o = next((x for x in outages if x["follower"] == args.follower), None)
        t_loss = o["from_round"] * sc0.dt_s if o else None
        after = s["t"] >= (t_loss if t_loss is not None else args.kill_at)
        row = {
            "status": res.summary["status"], "outages": outages,
            "loss_t_s": t_loss, "rejoin_t_s": (o["to_round"] * sc0.dt_s if o and o["to_round"] is not None else None),
            "min_distance_to_lost_after_m": float(s["d_lost"][after].min()),
            "min_distance_any_pair_m": float(s["d_min"].min()),
            "collision": bool(s["d_min"].min() < R_coll),
            "final_velocity_error_m_s": [float(x) for x in s["verr"][-1]],
            "restarts": res.summary.get("faults", {}).get("restarts"),
        }
        if row["rejoin_t_s"] is not None:
            row["velocity_matched_t_s"] = _first_below(s["t"], s["verr"][:, args.follower - 1], args.match,
                                                       row["rejoin_t_s"])
        report[key] = row
        print(f"\n{key}: status {row['status']}, outage {o}")
        print(f"  lost craft's nearest agent after t = {args.kill_at:g} s: "
              f"{row['min_distance_to_lost_after_m']:.2f} m; "
              f"closest pair in the run: {row['min_distance_any_pair_m']:.2f} m (collision: {row['collision']})")
        print("  final velocity error per follower [m/s]: "
              + ", ".join(f"{x:.3g}" for x in row["final_velocity_error_m_s"]))
        if row["rejoin_t_s"] is not None:
            print(f"  rejoined at t = {row['rejoin_t_s']:.2f} s; velocity error of {name} below {args.match:g} m/s "
                  f"from t = {row['velocity_matched_t_s']} s")
        if key != "none":
            _figure(key, s, s_ref, row, args, R_coll, d_bar, sc0.n_followers)
    (args.out / "report.json").write_text(json.dumps(report, indent=2))
    print(f"\nreport: {args.out / 'report.json'}; figures: {args.figures}/robustness-outage-{{drift,restart}}.png")
    return 0


def _figure(policy, s, s_ref, row, args, R_coll, d_bar, n) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True, constrained_layout=True)
    t = s["t"]
    ax1.plot(t, s["d_lost"], color="C3", label=f"agent-{args.follower} to its nearest agent")
    ax1.plot(s_ref["t"], s_ref["d_lost"], color="C3", ls="--", lw=0.8, label="the same without a loss")
    ax1.plot(t, s["d_min"], color="0.3", lw=0.8, label="closest pair of the flock")
    ax1.axhline(R_coll, color="k", ls=":", lw=0.8, label=f"collision bound {R_coll:g} m")
    ax1.axhline(d_bar, color="C2", ls=":", lw=0.8, label=f"d̄ = {d_bar:g} m")
    ax1.set_ylabel("distance [m]")
    ax1.legend(fontsize=7, loc="upper right")
    for i in range(n):
        lw, c = (1.6, "C3") if i == args.follower - 1 else (0.8, f"C{i if i < 3 else i + 1}")
        ax2.semilogy(t, np.maximum(s["verr"][:, i], 1e-9), color=c, lw=lw, label=f"agent-{i + 1}")
        ax2.semilogy(s_ref["t"], np.maximum(s_ref["verr"][:, i], 1e-9), color=c, lw=0.5, ls="--")
    ax2.set_ylabel("‖q̇_i − q̇_0‖ [m/s]")
    ax2.set_xlabel("t [s]")
    ax2.legend(fontsize=7, ncol=4, loc="upper right")
    for ax in (ax1, ax2):
        if row["loss_t_s"] is not None:
            end = row["rejoin_t_s"] if row["rejoin_t_s"] is not None else t[-1]
            ax.axvspan(row["loss_t_s"], end, color="C3", alpha=0.08, lw=0)
    what = "drifts with u = 0 to the end" if row["rejoin_t_s"] is None else \
        f"restarted, rejoined at t = {row['rejoin_t_s']:.1f} s"
    fig.suptitle(f"paper-case-3, kill −9 of agent-{args.follower} at t = {row['loss_t_s']:.2f} s "
                 f"(on_follower_loss = {policy}): it {what}", fontsize=9)
    args.figures.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.figures / f"robustness-outage-{policy}.png", dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
