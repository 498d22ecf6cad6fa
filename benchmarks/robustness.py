"""The impairment study of docs/robustness.md: paper-case-3 and swarm-16 under lost, late
and noisy relative measurements and under thrust saturation.

    python benchmarks/robustness.py                 # the study of docs/robustness.md
    python benchmarks/robustness.py --quick         # 1 seed, 30 s horizons: a smoke test
    python benchmarks/robustness.py --cases paper-case-3 --families drop,delay --seeds 5

Every run is ``zflock.run(zflock.load(case, overrides=...))`` in-process (the distributed
run gives the same numbers bit for bit), so the table is a function of the arguments:
the same ``--seed`` gives the same table, byte for byte (timings are printed, never
tabulated).  Runs go to a process pool of ``--workers`` processes.

Impairments (the scenario fields of zflock/core/faults.py), one family at a time, each
against the same case's unimpaired run:

    drop    network.drop_probability 0.1 / 0.3 / 0.5, independent per link and round;
            "burst": 0.3 in Gilbert–Elliott bursts of network.burst_mean_rounds = 100
            (1 s at dt = 0.01 s) mean length                                  [seeds]
    delay   network.delay_rounds 1 / 5 / 20 (no jitter: deterministic)
    noise   network.noise_position_m 0.1 / 1 m, with network.noise_velocity_m_s =
            NOISE_VELOCITY_PER_M × σ_q (1 mm/s per 0.1 m)                       [seeds]
    u_max   plant.u_max_N 2× / 1× / 0.5× the largest |u_c| (per axis: the largest
            component magnitude over every follower and round) of the unimpaired run, with
            plant.u_saturation = "axis" (each component clipped: the same measure)

Families marked [seeds] draw random numbers; each of their levels runs with network.seed
= seed, seed + 1, ..., seed + seeds − 1.

Figures of merit per run (``run_metrics``): the velocity error max_i ||q̇_i − q̇_0|| at
the end and its largest value over the last leader period (the end value alone depends
on where the 60 s sinusoid is, docs/sweeps.md); the minimum distance between any two
agents (leader included) and whether it is within the scenario's collision distance;
edges lost against the unimpaired run's proximity graph (``edges_lost_against``); the
Lyapunov function V of zflock/analysis/metrics.py (without law C's V3): V_end / V(0) and its
largest rise; the adaptive gains at the end; the fault counts.
"""
from __future__ import annotations

import argparse
import csv
import math
import os
import sys
import tempfile
import time
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # run as a script from anywhere: this tree's zflock
    sys.path.insert(0, str(ROOT))

CASES = ("paper-case-3", "swarm-16")
FAMILIES = ("drop", "delay", "noise", "u_max")
DROP_LEVELS = (0.1, 0.3, 0.5)
BURST = (0.3, 100)  # (drop probability, mean burst length [rounds]) of the one bursty row
DELAY_LEVELS = (1, 5, 20)
NOISE_LEVELS = (0.1, 1.0)
NOISE_VELOCITY_PER_M = 0.01  # σ_v [m/s] per σ_q [m]
U_MAX_FACTORS = (2.0, 1.0, 0.5)
CASE_DURATION_S = {"swarm-16": 900.0}
"""Horizons other than the scenario's own: swarm-16's 300 s ends before its unimpaired
velocities match (0.11 m/s over the last leader period; 3.5 mm/s at 900 s)."""
EDGE_ROUNDS_LOST_NOTE = "edge-rounds lost: Σ_k |E_base(k) \\ E(k)| / Σ_k |E_base(k)|"

COLUMNS = ("case", "family", "level", "setting", "seed", "status", "vel_err_end_m_s", "vel_err_last_period_m_s",
           "min_distance_m", "collision", "max_initial_edge_distance_m", "edges_lost_end", "edges_gained_end",
           "edge_rounds_lost", "V_end_over_V0", "V_max_rise", "alpha_max_end", "beta_max_end", "drop_rate",
           "delayed_frac", "saturated_frac")


# ----------------------------------------------------------------------------- the grid


@dataclass(frozen=True)
class Point:
    """One run of the study: a case, an impairment family and level, its overrides."""

    case: str
    family: str  # "none" for the unimpaired run, else one of FAMILIES
    level: float  # the family's x axis: p, rounds, σ_q [m], or the u_max factor (0: none)
    setting: str  # how the row is labelled in the table
    overrides: dict = field(default_factory=dict)
    seed: int | None = None


def baseline_point(case: str) -> Point:
    return Point(case, "none", 0.0, "unimpaired")


def study_points(case: str, families, seeds: int, seed: int, u_abs_max: float | None) -> list[Point]:
    """Every impaired point of one case (``u_abs_max``: the unimpaired run's largest |u_c|,
    needed only for the u_max family)."""
    pts: list[Point] = []
    seed_list = [seed + r for r in range(seeds)]
    if "drop" in families:
        for p in DROP_LEVELS:
            for s in seed_list:
                pts.append(Point(case, "drop", p, f"p = {p:g}",
                                 {"network.drop_probability": p, "network.seed": s}, s))
        p, b = BURST
        for s in seed_list:
            pts.append(Point(case, "burst", p, f"p = {p:g}, bursts of {b} rounds",
                             {"network.drop_probability": p, "network.burst_mean_rounds": b, "network.seed": s}, s))
    if "delay" in families:
        for d in DELAY_LEVELS:
            pts.append(Point(case, "delay", float(d), f"{d} rounds", {"network.delay_rounds": d}))
    if "noise" in families:
        for sq in NOISE_LEVELS:
            sv = NOISE_VELOCITY_PER_M * sq
            for s in seed_list:
                pts.append(Point(case, "noise", sq, f"σ = {sq:g} m, {sv * 1e3:g} mm/s",
                                 {"network.noise_position_m": sq, "network.noise_velocity_m_s": sv,
                                  "network.seed": s}, s))
    if "u_max" in families:
        if u_abs_max is None:
            raise ValueError("the u_max family needs the unimpaired run's largest |u|")
        for f in U_MAX_FACTORS:
            u_max = f * u_abs_max
            pts.append(Point(case, "u_max", f, f"{f:g}× = {u_max:.4g} N",
                             {"plant.u_max_N": u_max, "plant.u_saturation": "axis"}))
    return pts


# ----------------------------------------------------------------------------- metrics


def undirected_edges(adjacency: np.ndarray) -> np.ndarray:
    """(K, n, n+1) bool adjacency rows (row i−1 = follower i, column j = agent j, 0 = the
    leader; symmetric between followers) → (K, n + n(n−1)/2) bool: the undirected edges,
    the n leader edges (0, i) first, then the follower pairs (j, i), j < i, in row-major
    order of the upper triangle."""
    A = np.asarray(adjacency, dtype=bool)
    if A.ndim == 2:
        A = A[None]
    n = A.shape[1]
    lead = A[:, :, 0]
    iu = np.triu_indices(n, k=1)  # (a, b), a < b: followers a+1 and b+1
    foll = A[:, iu[1], iu[0] + 1]  # follower b+1 hears follower a+1 (row b, column a+1)
    return np.concatenate([lead, foll], axis=1)


def edges_lost_against(base_adjacency: np.ndarray, adjacency: np.ndarray) -> dict:
    """Edges of the unimpaired run's proximity graph that the impaired run does not have.

    Both are (K, n, n+1) true adjacency rows of the same rounds (the record's
    ``adjacency``: Ḡ(t_k), not the measurements that were delivered).  Returns

        end          |E_base(K−1) \\ E(K−1)|: edges the unimpaired flock has at the end
                     and this one does not
        gained_end   |E(K−1) \\ E_base(K−1)|
        edge_rounds  Σ_k |E_base(k) \\ E(k)| / Σ_k |E_base(k)|: the fraction of the
                     unimpaired run's edge-rounds missing (0 when the graphs agree)
    """
    base, run = undirected_edges(base_adjacency), undirected_edges(adjacency)
    if base.shape != run.shape:
        raise ValueError(f"adjacency shapes differ: {base.shape} and {run.shape}")
    missing = base & ~run
    total = int(base.sum())
    return {"end": int(missing[-1].sum()), "gained_end": int((run[-1] & ~base[-1]).sum()),
            "edge_rounds": (int(missing.sum()) / total) if total else 0.0}


def edge_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Agent ids (a, b) of the columns of ``undirected_edges``: (0, i) for i = 1..n, then
    the follower pairs (a, b), a < b."""
    iu = np.triu_indices(n, k=1)
    return (np.concatenate([np.zeros(n, dtype=np.int64), iu[0] + 1]),
            np.concatenate([np.arange(1, n + 1), iu[1] + 1]))


def separation_series(q: np.ndarray, q0: np.ndarray, initial_edges: np.ndarray,
                      chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """Per round: the smallest distance between any two agents (leader included) and the
    largest distance of a pair of Ḡ(0) (``initial_edges``, a row of ``undirected_edges``):
    the margins to a collision and to R.  (K, n, p), (K, p) → (K,), (K,), in chunks of
    rounds so that memory stays small for long runs."""
    n = q.shape[1]
    a, b = edge_pairs(n)
    sel = np.asarray(initial_edges, dtype=bool)
    dmin, dmax = np.empty(q.shape[0]), np.empty(q.shape[0])
    for s in range(0, q.shape[0], chunk):
        P = np.concatenate([q0[s:s + chunk, None, :], q[s:s + chunk]], axis=1)  # (k, n+1, p)
        d = np.linalg.norm(P[:, a] - P[:, b], axis=-1)  # (k, pairs)
        dmin[s:s + chunk] = d.min(axis=1)
        dmax[s:s + chunk] = d[:, sel].max(axis=1) if sel.any() else np.nan
    return dmin, dmax


def velocity_error_series(qd: np.ndarray, qd0: np.ndarray) -> np.ndarray:
    """max_i ||q̇_i − q̇_0|| per round: (K, n, p), (K, p) → (K,)."""
    return np.linalg.norm(qd - qd0[:, None, :], axis=-1).max(axis=1)


def window_reduce(x: np.ndarray, every: int, how) -> np.ndarray:
    """``how`` (np.max / np.min) over consecutive windows of ``every`` rounds (the last
    may be shorter): a series short enough to plot that keeps its extremes."""
    K = x.shape[0]
    edges = np.arange(0, K, every)
    return how.reduceat(x, edges) if K else x


def run_metrics(result, base_adjacency: np.ndarray | None, period_s: float) -> dict:
    """The row and the plotted series of one finished run (a ``zflock.RunResult``)."""
    s, a = result.summary, result.arrays
    t, qd, qd0 = a["t"], a["qd"], a["qd0"]
    ve = velocity_error_series(qd, qd0)
    last = t >= t[-1] - period_s
    faults = s.get("faults", {})
    totals = faults.get("totals", {})
    n, K = a["q"].shape[1], a["q"].shape[0]
    row = {
        "status": s["status"],
        "vel_err_end_m_s": s.get("final_velocity_error", math.nan),
        "vel_err_last_period_m_s": float(ve[last].max()) if ve.size else math.nan,
        "min_distance_m": s.get("min_distance", math.nan),
        "collision": bool(s.get("collision", False)),
        "V_end_over_V0": (s["lyapunov_final"] / s["lyapunov_initial"]) if s.get("lyapunov_initial") else math.nan,
        "V_max_rise": s.get("lyapunov_max_increase", math.nan),
        "alpha_max_end": s.get("alpha_max_final", math.nan),
        "beta_max_end": max(s["beta_final"]) if s.get("beta_final") else math.nan,
        "drop_rate": faults.get("drop_rate", 0.0),
        "delayed_frac": (totals.get("delayed", 0) / faults["measurements_delivered"])
        if faults.get("measurements_delivered") else 0.0,
        "saturated_frac": totals.get("saturated_rounds", 0) / (n * K),
    }
    if base_adjacency is not None:
        lost = edges_lost_against(base_adjacency, a["adjacency"])
        row.update(edges_lost_end=lost["end"], edges_gained_end=lost["gained_end"],
                   edge_rounds_lost=lost["edge_rounds"])
    else:
        row.update(edges_lost_end=0, edges_gained_end=0, edge_rounds_lost=0.0)
    every = max(1, int(round(1.0 / result.scenario.dt_s)))  # one point per simulated second
    e0 = undirected_edges(np.asarray(a["adjacency"][:1]))[0]
    dmin, dmax = separation_series(np.asarray(a["q"]), np.asarray(a["q0"]), e0)
    row["max_initial_edge_distance_m"] = float(dmax.max())
    series = {"t": t[::every].copy(), "vel_err": window_reduce(ve, every, np.maximum),
              "min_distance": window_reduce(dmin, every, np.minimum),
              "max_initial_edge_distance": window_reduce(dmax, every, np.maximum)}
    return {"row": row, "series": series, "wall_s": s.get("wall_s", math.nan)}


# ----------------------------------------------------------------------------- running


class SerialExecutor(Executor):
    """``--workers 1``: every run in this process, in submission order."""

    def submit(self, fn, /, *args, **kwargs):
        f = Future()
        try:
            f.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # noqa: BLE001 - handed to the caller by .result()
            f.set_exception(exc)
        return f


def _load(point: Point, duration_s: float | None):
    import zflock

    return zflock.load(point.case, duration_s=duration_s, overrides=point.overrides)


def run_baseline(point: Point, duration_s: float | None, adjacency_path: str) -> dict:
    """The unimpaired run: its metrics, its largest |u_c| and its adjacency (saved to
    ``adjacency_path`` for the impaired runs' edges-lost)."""
    import zflock

    sc = _load(point, duration_s)
    with zflock.run(sc) as result:
        if not result.ok:
            raise RuntimeError(f"{point.case}: the unimpaired run failed: {result.error}")
        np.save(adjacency_path, np.asarray(result.arrays["adjacency"], dtype=bool))
        out = run_metrics(result, None, sc.leader.period_s or sc.duration_s)
        u = np.asarray(result.arrays["u"])
        out["u_abs_max"] = float(np.abs(u).max())
        out["u_norm_max"] = float(np.linalg.norm(u, axis=-1).max())
        out["collision_distance_m"] = sc.collision_distance_m
        out["sensing_radius_m"] = sc.sensing_radius_m
        out["duration_s"] = sc.duration_s
        out["d_bar_m"] = getattr(sc.potential, "d_bar_m", None)
    return out


def run_point(point: Point, duration_s: float | None, adjacency_path: str) -> dict:
    import zflock

    sc = _load(point, duration_s)
    with zflock.run(sc) as result:
        return run_metrics(result, np.load(adjacency_path), sc.leader.period_s or sc.duration_s)


def _row(point: Point, metrics: dict) -> dict:
    row = {"case": point.case, "family": point.family, "level": point.level, "setting": point.setting,
           "seed": "" if point.seed is None else point.seed}
    row.update(metrics["row"])
    return {c: row[c] for c in COLUMNS}


def study(cases=CASES, families=FAMILIES, seeds: int = 3, seed: int = 0, duration_s: float | None = None,
          workers: int = 2, echo=print) -> tuple[list[dict], dict, dict]:
    """Run the study: (table rows, per-case baseline facts, plotted series by (case, family,
    level, seed)).  The rows are in a fixed order (case, then the grid's order)."""
    families = tuple(families)
    unknown = set(families) - set(FAMILIES)
    if unknown:
        raise ValueError(f"unknown families {sorted(unknown)}; known: {', '.join(FAMILIES)}")
    rows: list[dict] = []
    series: dict = {}
    base: dict = {}
    with tempfile.TemporaryDirectory(prefix="zflock-robustness-") as tmp, \
            (ProcessPoolExecutor(max_workers=workers) if workers > 1 else SerialExecutor()) as pool:
        adj = {c: os.path.join(tmp, f"{c}-adjacency.npy") for c in cases}
        t0 = time.perf_counter()
        horizon = {c: duration_s if duration_s is not None else CASE_DURATION_S.get(c) for c in cases}
        futs = {c: pool.submit(run_baseline, baseline_point(c), horizon[c], adj[c]) for c in cases}
        for c in cases:
            base[c] = futs[c].result()
            echo(f"{c}: unimpaired run of {base[c]['duration_s']:g} s in {base[c]['wall_s']:.1f} s; "
                 f"largest |u_c| = {base[c]['u_abs_max']:.4g} N (largest ||u|| = {base[c]['u_norm_max']:.4g} N)")
        points = [(c, p) for c in cases for p in study_points(c, families, seeds, seed, base[c]["u_abs_max"])]
        echo(f"{len(points)} impaired runs on {workers} worker(s) ...")
        futs2 = [pool.submit(run_point, p, horizon[c], adj[c]) for c, p in points]
        results = []
        for (c, p), f in zip(points, futs2):
            m = f.result()
            results.append((p, m))
            r = m["row"]
            echo(f"  {c:13s} {p.family:6s} {p.setting:34s} seed {'-' if p.seed is None else p.seed:>2}: "
                 f"|Δq̇| {r['vel_err_last_period_m_s']:.3g} m/s, d_min {r['min_distance_m']:.3g} m, "
                 f"{m['wall_s']:.1f} s")
        echo(f"study done in {time.perf_counter() - t0:.0f} s of wall time")
    for c in cases:
        rows.append(_row(baseline_point(c), base[c]))
        series[(c, "none", 0.0, None)] = base[c]["series"]
        for p, m in results:
            if p.case == c:
                rows.append(_row(p, m))
                series[(c, p.family, p.level, p.seed)] = m["series"]
    facts = {c: {k: base[c][k] for k in ("u_abs_max", "u_norm_max", "collision_distance_m", "sensing_radius_m",
                                         "d_bar_m", "duration_s")}
             for c in cases}
    return rows, facts, series


# ----------------------------------------------------------------------------- output


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        return f"{v:.4g}"
    return str(v)


def write_csv(rows: list[dict], path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow({k: repr(v) if isinstance(v, float) else v for k, v in r.items()})


def aggregate(rows: list[dict]) -> list[dict]:
    """One row per (case, family, level): the mean over seeds, with the spread (min–max)
    of the velocity error and the smallest minimum distance."""
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["case"], r["family"], r["level"], r["setting"]), []).append(r)
    out = []
    for (case, fam, _level, setting), rs in groups.items():
        ve = [r["vel_err_last_period_m_s"] for r in rs]
        out.append({
            "case": case, "family": fam, "setting": setting, "runs": len(rs),
            "ok": sum(r["status"] == "ok" for r in rs),
            "vel_err_last_period_m_s": float(np.mean(ve)), "vel_err_lo": min(ve), "vel_err_hi": max(ve),
            "vel_err_end_m_s": float(np.mean([r["vel_err_end_m_s"] for r in rs])),
            "min_distance_m": min(r["min_distance_m"] for r in rs),
            "collisions": sum(r["collision"] for r in rs),
            "max_initial_edge_distance_m": max(r["max_initial_edge_distance_m"] for r in rs),
            "edges_lost_end": float(np.mean([r["edges_lost_end"] for r in rs])),
            "edge_rounds_lost": float(np.mean([r["edge_rounds_lost"] for r in rs])),
            "V_end_over_V0": float(np.mean([r["V_end_over_V0"] for r in rs])),
            "V_max_rise": max(r["V_max_rise"] for r in rs),
            "alpha_max_end": float(np.mean([r["alpha_max_end"] for r in rs])),
            "beta_max_end": float(np.mean([r["beta_max_end"] for r in rs])),
            "saturated_frac": float(np.mean([r["saturated_frac"] for r in rs])),
        })
    return out


def markdown_table(rows: list[dict]) -> str:
    """The aggregated table as GitHub markdown (velocities in mm/s)."""
    head = ("| case | impairment | runs | max ‖q̇_i − q̇_0‖, last period [mm/s] (seeds' range) | at the end [mm/s] "
            "| min distance [m] | collisions | largest distance of a Ḡ(0) pair [m] | edges lost at the end "
            "| edge-rounds lost | V_end / V(0) "
            "| largest rise of V | max α_ij at the end | max β_i at the end | saturated rounds |")
    lines = [head, "|" + "|".join(["---"] * 2 + ["---:"] * 13) + "|"]
    for r in aggregate(rows):
        fam = "none" if r["family"] == "none" else f"{r['family']}: {r['setting']}"
        if r["family"] == "none":
            fam = "unimpaired"
        spread = (f" ({r['vel_err_lo'] * 1e3:.3g}–{r['vel_err_hi'] * 1e3:.3g})" if r["runs"] > 1 else "")
        failed = "" if r["ok"] == r["runs"] else f" ({r['runs'] - r['ok']} failed)"
        lines.append(
            f"| {r['case']} | {fam} | {r['runs']}{failed} | {r['vel_err_last_period_m_s'] * 1e3:.3g}{spread} "
            f"| {r['vel_err_end_m_s'] * 1e3:.3g} | {r['min_distance_m']:.4g} | {r['collisions']} "
            f"| {r['max_initial_edge_distance_m']:.4g} "
            f"| {r['edges_lost_end']:.3g} | {r['edge_rounds_lost']:.3g} | {r['V_end_over_V0']:.4g} "
            f"| {_fmt(r['V_max_rise'])} | {r['alpha_max_end']:.3g} | {r['beta_max_end']:.3g} "
            f"| {r['saturated_frac']:.3g} |")
    return "\n".join(lines) + "\n"


FAMILY_AXES = {
    "drop": ("drop probability p", "linear"),
    "delay": ("delay [rounds]", "symlog"),
    "noise": ("σ_q [m]  (σ_v = 0.01 s⁻¹ · σ_q)", "symlog"),
    "u_max": ("u_max / largest |u_c| of the unimpaired run", "log"),
}


def figures(rows: list[dict], facts: dict, series: dict, out_dir: Path, families=FAMILIES) -> list[Path]:
    """docs/figures/robustness-*.png; returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    cases = list(dict.fromkeys(r["case"] for r in rows))
    fams = [f for f in FAMILIES if f in families]
    written = []
    colours = {"paper-case-3": "tab:blue", "swarm-16": "tab:orange"}
    unimpaired_x = {"drop": 0.0, "delay": 0.0, "noise": 0.0, "u_max": None}

    def level_panel(ax, fam, metric, scale_y):
        for case in cases:
            base = next(r for r in rows if r["case"] == case and r["family"] == "none")
            sel = [r for r in rows if r["case"] == case and r["family"] == fam]
            xs0 = unimpaired_x[fam]
            xs = sorted({r["level"] for r in sel})
            means = []
            for x in xs:
                ys = [scale_y(r[metric]) for r in sel if r["level"] == x]
                ax.scatter([x] * len(ys), ys, s=14, color=colours.get(case), alpha=0.5, zorder=3)
                means.append(np.mean(ys))
            if xs0 is not None:
                xs, means = [xs0] + xs, [scale_y(base[metric])] + means
            ax.plot(xs, means, "-o", ms=4, color=colours.get(case), label=case)
            ax.axhline(scale_y(base[metric]), color=colours.get(case), ls=":", lw=1)
            if fam == "drop":
                burst = [scale_y(r[metric]) for r in rows if r["case"] == case and r["family"] == "burst"]
                if burst:
                    ax.scatter([BURST[0]] * len(burst), burst, marker="x", s=40, color=colours.get(case),
                               zorder=4, label=f"{case}: bursts of {BURST[1]} rounds")
        label, xscale = FAMILY_AXES[fam]
        ax.set_xlabel(label)
        if xscale == "symlog":
            ax.set_xscale("symlog", linthresh=0.1 if fam == "noise" else 1)
        elif xscale == "log":
            ax.set_xscale("log", base=2)
            ax.invert_xaxis()  # tighter limits to the right, as the other panels grow worse to the right
        ax.grid(True, alpha=0.3)

    # 1. velocity error against the level
    fig, axes = plt.subplots(1, len(fams), figsize=(4.2 * len(fams), 3.8), sharey=True, squeeze=False)
    for ax, fam in zip(axes[0], fams):
        level_panel(ax, fam, "vel_err_last_period_m_s", lambda v: v * 1e3)
        ax.set_yscale("log")
        ax.set_title(fam)
    axes[0][0].set_ylabel("max ‖q̇_i − q̇_0‖ over the last leader period [mm/s]")
    axes[0][0].legend(fontsize=7, loc="upper left")
    fig.suptitle("Velocity matching under impairments (dots: seeds; dotted: unimpaired)")
    fig.tight_layout()
    p = out_dir / "robustness-velocity-error.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(p)

    # 2. the margins: the smallest distance (to a collision) and the largest distance of a
    #    pair of Ḡ(0) (to R, where an initial edge would be lost), against the level
    fig, axes = plt.subplots(2, len(fams), figsize=(4.2 * len(fams), 6.6), sharey="row", squeeze=False)
    d_col = min(f["collision_distance_m"] for f in facts.values())
    R = min(f["sensing_radius_m"] for f in facts.values())
    for ax, fam in zip(axes[0], fams):
        level_panel(ax, fam, "min_distance_m", lambda v: v)
        ax.axhline(d_col, color="red", lw=1.5, label=f"collision distance {d_col:g} m")
        ax.set_ylim(bottom=0)
        ax.set_title(fam)
    for ax, fam in zip(axes[1], fams):
        level_panel(ax, fam, "max_initial_edge_distance_m", lambda v: v)
        ax.axhline(R, color="red", lw=1.5, label=f"R = {R:g} m: an edge of Ḡ(0) lost")
        ax.set_ylim(0, 1.05 * R)
    axes[0][0].set_ylabel("smallest distance between two agents [m]")
    axes[1][0].set_ylabel("largest distance of a pair of Ḡ(0) [m]")
    axes[0][0].legend(fontsize=7, loc="lower left")
    axes[1][0].legend(fontsize=7, loc="lower left")
    fig.suptitle("Separation margins under impairments (red: collision, top; an initial edge lost, bottom)")
    fig.tight_layout()
    p = out_dir / "robustness-min-distance.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(p)

    # 3. the velocity error over time: unimpaired against each family's levels (first seed)
    fig, axes = plt.subplots(len(cases), len(fams), figsize=(4.2 * len(fams), 3.2 * len(cases)),
                             sharey="row", squeeze=False)
    for row_ax, case in zip(axes, cases):
        b = series[(case, "none", 0.0, None)]
        for ax, fam in zip(row_ax, fams):
            ax.plot(b["t"], b["vel_err"] * 1e3, color="black", lw=1.2, label="unimpaired")
            keys = sorted({(k[2]) for k in series if k[0] == case and k[1] == fam})
            cmap = plt.get_cmap("viridis")
            for idx, lvl in enumerate(keys):
                seed0 = min((k[3] for k in series if k[:3] == (case, fam, lvl)), key=lambda s: -1 if s is None else s)
                s = series[(case, fam, lvl, seed0)]
                setting = next(r["setting"] for r in rows if r["case"] == case and r["family"] == fam
                               and r["level"] == lvl)
                ax.plot(s["t"], s["vel_err"] * 1e3, lw=1, color=cmap(0.15 + 0.7 * idx / max(1, len(keys) - 1)),
                        label=setting)
            ax.set_yscale("log")
            ax.set_title(f"{case}: {fam}", fontsize=9)
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=6, loc="upper right")
        row_ax[0].set_ylabel("max ‖q̇_i − q̇_0‖ [mm/s]")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.tight_layout()
    p = out_dir / "robustness-time.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(p)
    return written


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true",
                    help="a smoke test: 1 seed and a 30 s horizon (unless --seeds / --duration say otherwise)")
    ap.add_argument("--cases", nargs="+", default=list(CASES), help="scenario names (default: %(default)s)")
    ap.add_argument("--families", default=",".join(FAMILIES), help="comma-separated subset of %(default)s")
    ap.add_argument("--seeds", type=int, default=None, help="seeds per random level (default 3, --quick 1)")
    ap.add_argument("--seed", type=int, default=0, help="the first network.seed (default 0)")
    ap.add_argument("--duration", type=float, default=None,
                    help="horizon [s] of every run (default: each scenario's own; --quick 30)")
    ap.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    ap.add_argument("--csv", type=Path, default=ROOT / "benchmarks" / "robustness-2core.csv",
                    help="every run's row (default %(default)s; --quick: none unless given)")
    ap.add_argument("--markdown", type=Path, default=None, help="the aggregated table as markdown")
    ap.add_argument("--figures", type=Path, default=ROOT / "docs" / "figures",
                    help="directory of robustness-*.png (default %(default)s; --quick: none unless given)")
    ap.add_argument("--no-figures", action="store_true")
    args = ap.parse_args(argv)
    given = set(a.split("=")[0] for a in (argv if argv is not None else sys.argv[1:]))
    seeds = args.seeds if args.seeds is not None else (1 if args.quick else 3)
    duration = args.duration if args.duration is not None else (30.0 if args.quick else None)
    families = tuple(f.strip() for f in args.families.split(",") if f.strip())
    if seeds < 1:
        ap.error("--seeds must be at least 1")
    try:
        rows, facts, series = study(args.cases, families, seeds=seeds, seed=args.seed, duration_s=duration,
                                    workers=args.workers)
    except ValueError as exc:
        print(f"robustness: {exc}", file=sys.stderr)
        return 2
    table = markdown_table(rows)
    print()
    print(table)
    if not args.quick or "--csv" in given:
        write_csv(rows, args.csv)
        print(f"wrote {args.csv}")
    if args.markdown is not None:
        args.markdown.write_text(table)
        print(f"wrote {args.markdown}")
    if not args.no_figures and (not args.quick or "--figures" in given):
        for p in figures(rows, facts, series, args.figures, families):
            print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
