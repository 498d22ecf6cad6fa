"""Live monitoring in Rerun: the flock, its proximity graph, and every follower's
estimator, gains and parameter estimates.

This is the only module of the project that imports ``rerun`` (and only when a
``Monitor`` is opened in a mode other than ``off``, so ``--rerun off`` pays nothing).
It reads nothing from inside the plant: its input is the per-round log record
(docs/design.md, "Log record") as it arrives in telemetry batches on Zenoh, or as a
finished run's store replays it (``orchestrator/replay.py``).

Symbols (SPEC.md):
    q_0, q̇_0          leader position / velocity              (p,)      [m], [m/s]
    q_i, q̇_i          follower i's true state, i = 1..n        (n, p)
    a_ij              proximity adjacency, 1 iff ||q_i − q_j|| < R; j = 0 is the leader
    H = L_F + Λ       L_F the followers' Laplacian, Λ = diag(a_10 … a_n0)
    θ̂_i, θ_i          parameter estimate / true parameters       (n, pθ)
    α_ij, β_i         adaptive gains of law C                    (n, n+1), (n,)

What is logged (entity paths; "round" is a sequence timeline, "sim_time" a duration
timeline in seconds; every temporal row carries both):

    /world/leader                Points3D, one row per round (label "leader")
    /world/followers             Points3D, n points per round (labels "F1" … "Fn")
    /world/velocities            Arrows3D, n+1 arrows per round, length q̇ · arrow_time_s
    /world/sensing               Ellipsoids3D, wire spheres of radius R, n+1 per round
    /world/edges/leader          LineStrips3D, leader edges present at t = 0, per round
    /world/edges/follower        LineStrips3D, follower edges present at t = 0, per round
    /world/edges/added           LineStrips3D, edges absent at t = 0 (either kind), per round
    /world/tracks                LineStrips3D, n+1 tracks (leader first), on "track ticks"
    /series/velocity_error       Scalars, n per row: ||q̇_i − q̇_0|| [m/s] (series "F<i>")
    /series/theta_hat            Scalars, n·pθ per row: θ̂_i (series "θ̂_i <par>")
    /series/theta_true           Scalars, n·pθ: θ_i (from meta), beside θ̂_i; a constant, so
                                 written every ``CONSTANT_EVERY``-th round only
    /series/alpha                Scalars, n·n per row: α_ij for i = 1..n, j = 0..n, j ≠ i
    /series/beta                 Scalars, n per row: β_i
    /series/min_distance         Scalars min_{0≤i<j≤n} ||q_i − q_j|| [m]
    /series/collision_bound      Scalars, the scenario's collision bound [m] (a constant:
                                 every ``CONSTANT_EVERY``-th round and the final one)
    /series/lambda_min_H         Scalars λmin(H(t_k))
    /series/lyapunov             Scalars V, only for records carrying "lyapunov"
    /series/faults/dropped       Scalars, n per row: relative measurements follower i lost
                                 that round (runs with ``[network]`` impairments)
    /series/lambda_min_H_delivered  Scalars λmin(H) of the graph the followers used (same)
    /series/faults/saturated     Scalars, n per row: 1 when follower i's u was beyond
                                 ``plant.u_max_N`` (runs with a limit)
    /series/faults/lost          Scalars, n per row: 1 while follower i is lost (it drifts
                                 with u = 0; runs with ``runtime.on_follower_loss`` drift or
                                 restart)
    /events                      TextLog: graph at t = 0, edges added / lost, the run's
                                 end, a link's measurement lost or a follower's input
                                 saturated (the start of each run of such rounds, at most
                                 ``FAULT_EVENTS_PER_BATCH`` of each a batch, then one line
                                 with the rest's count), and whatever ``Monitor.event`` is told

Each per-follower quantity is one entity carrying a series per follower (not one entity
per follower): a row costs a row id and two time stamps whatever it carries, so this
keeps the recording small and the number of ``send_columns`` calls per batch constant in
n.  A constant line drawn through a point every 64 rounds looks the same as one drawn
through every round.
The fault series are one entity each, n series per row, from the records' optional fault
keys (zflock/core/record.py): three more calls per batch, and nothing at all for a run
without impairments.

Tracks: rerun 0.41's Python blueprint has no per-entity visible time range (which would
draw trails from per-round segments), and re-sending the whole path every round costs
O(K²), so a track row is written only
on "track ticks" (every round up to 128, then every 2nd, 4th, ... round: about 64 rows per
doubling of the run), each holding at most ``TRACK_MAX_POINTS`` points of the path so far
(every d-th round, d a power of two, and the tick's own).  The monitor keeps only those
points (``TrackHistory``: at most 2·``TRACK_MAX_POINTS`` per agent), so its memory does not
grow with the run.  The ticks and points depend on k alone, so a recording's rows do not
depend on how it was batched.

The 3-D scene's rows: every round, except in ``save`` mode (no viewer: only the .rrd),
where they are written every ``world_every``-th round (``SAVE_WORLD_HZ`` per simulated
second), on each round the graph changes and on the final one (``Monitor``); every
time series keeps every round.

Derived series are vectorised per batch: distances and velocity errors with the
functions the run's summary and figures use (``orchestrator.metrics``), adjacency and
λmin(H) here.  A record may carry
its own ``velocity_error`` (n,), ``min_distance``, ``lambda_min_H`` or ``lyapunov``
(e.g. from ``orchestrator.metrics``); a carried value wins over the one computed here.
"""
from __future__ import annotations

import functools
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence
from urllib.parse import quote, urlsplit

import numpy as np

from orchestrator.metrics import agent_positions, min_pair_distance, pair_distances_of, velocity_errors
from orchestrator.procgroup import stop_groups

log = logging.getLogger(__name__)

MODES = ("save", "spawn", "serve", "connect", "off")
"""``--rerun MODE``: save a .rrd only; also stream to a spawned native viewer, to a web
viewer served on loopback, or to an already running viewer (``connect URL``); or nothing."""

APP_ID = "zflock"
TIMELINE_ROUND = "round"
TIMELINE_TIME = "sim_time"
TRACK_MAX_POINTS = 200
FAULT_EVENTS_PER_BATCH = 8
LIVE_FLUSH_S = 0.2  # the worker sends what is queued this often with a viewer attached
SAVE_FLUSH_S = 1.0  # ... and this often when only the .rrd is written (larger chunks, smaller file)
SAVE_WORLD_HZ = 25.0  # save mode: 3-D scene rows per simulated second (see world_every)
CONSTANT_EVERY = 64  # rounds between the points of a constant series (θ_i, the collision bound)
DEFAULT_SPAWN_PORT = 9876

LEADER_COLOR = (255, 196, 0)
EDGE_COLORS = {
    "leader": (255, 196, 0, 220),
    "follower": (150, 185, 230, 200),
    "added": (255, 40, 200, 255),
}
_FOLLOWER_PALETTE = [
    (31, 119, 255), (44, 200, 44), (240, 50, 50), (170, 100, 230), (255, 127, 14),
    (23, 210, 220), (227, 119, 194), (188, 189, 34), (140, 86, 75), (127, 127, 127),
]
_LEVELS = {"debug": "DEBUG", "info": "INFO", "warn": "WARN", "warning": "WARN",
           "error": "ERROR", "critical": "CRITICAL", "trace": "TRACE"}

_STATE_KEYS = ("q", "qd", "q0", "qd0")
_AGENT_KEYS = ("theta_hat", "alpha", "beta")


VIEWER_STOP = ((signal.SIGINT, 5.0), (signal.SIGTERM, 5.0), (signal.SIGKILL, 10.0))
"""How a Rerun server is stopped: SIGINT is its clean shutdown (it removes its temporary
files), then harder."""


MAX_PENDING_ROUNDS = 4000
MAX_PENDING_BYTES = 32 << 20
"""Records queued for the worker at most (``MAX_PENDING_ROUNDS``, fewer for large flocks:
about ``MAX_PENDING_BYTES`` of records): beyond, ``log_records`` sends them itself (the
caller waits), so a monitor slower than the run holds its caller back instead of growing."""


class MonitorError(RuntimeError):
    """The monitor cannot run in the requested mode (no display, no viewer at the URL,
    bad meta ...).  The message is one line naming the reason."""


# --------------------------------------------------------------------------- meta


@dataclass(frozen=True)
class MonitorMeta:
    """The run's constants the monitor needs (from the ``meta`` dict of the contract)."""

    run_id: str
    scenario: str
    n_followers: int
    sensing_radius_m: float
    collision_bound_m: float | None
    theta_true: np.ndarray | None  # (n, pθ)
    param_names: tuple[str, ...]
    dt_s: float | None
    arrow_time_s: float | None  # velocity arrow length = q̇ · arrow_time_s [m]
    links_impaired: bool = False  # the scenario's [network] impairs the links
    saturation: bool = False  # the scenario sets plant.u_max_N
    outages: bool = False  # runtime.on_follower_loss is drift or restart: records say who answered

    @classmethod
    def from_dict(cls, meta: dict) -> MonitorMeta:
        missing = [k for k in ("run_id", "n_followers", "sensing_radius_m") if k not in meta]
        if missing:
            raise MonitorError(f"monitor meta lacks {', '.join(missing)} (has {sorted(meta)})")
        n = int(meta["n_followers"])
        if n < 1:
            raise MonitorError(f"monitor meta: n_followers = {n}, need >= 1")
        R = float(meta["sensing_radius_m"])
        if not np.isfinite(R) or R <= 0:
            raise MonitorError(f"monitor meta: sensing_radius_m = {R}, need > 0")
        theta = meta.get("theta_true")
        theta_arr = None
        if theta is not None:
            theta_arr = np.asarray(theta, dtype=float)
            if theta_arr.ndim == 1:
                theta_arr = theta_arr[:, None]
            if theta_arr.shape[0] != n:
                raise MonitorError(
                    f"monitor meta: theta_true has shape {theta_arr.shape}, need ({n}, pθ)")
        names = meta.get("param_names")
        p_theta = theta_arr.shape[1] if theta_arr is not None else None
        if names is None:
            names = [f"theta{c}" for c in range(p_theta or 1)]
        names = tuple(str(x) for x in names)
        if p_theta is not None and len(names) != p_theta:
            raise MonitorError(
                f"monitor meta: {len(names)} param_names for pθ = {p_theta}: {names}")
        cb = meta.get("collision_bound_m")
        dt = meta.get("dt_s")
        at = meta.get("arrow_time_s")
        return cls(
            run_id=str(meta["run_id"]),
            scenario=str(meta.get("scenario", "?")),
            n_followers=n,
            sensing_radius_m=R,
            collision_bound_m=None if cb is None else float(cb),
            theta_true=theta_arr,
            param_names=names,
            dt_s=None if dt is None else float(dt),
            arrow_time_s=None if at is None else float(at),
            links_impaired=bool((meta.get("impairments") or {}).get("network", False)),
            saturation=(meta.get("impairments") or {}).get("u_max_N") is not None,
            outages=(meta.get("impairments") or {}).get("on_follower_loss") in ("drift", "restart"),
        )


# --------------------------------------------------------------------------- derived series
# Pure numpy, vectorised over the K rounds of a batch.  Agent index a = 0 is the leader,
# a = i is follower i, so P[:, a] is agent a's position.


def to_3d(x: np.ndarray) -> np.ndarray:
    """Coordinates for the 3D view: the first three generalised coordinates, zero-padded
    when p < 3 (a planar double integrator draws in the z = 0 plane)."""
    p = x.shape[-1]
    if p == 3:
        return x
    if p > 3:
        return x[..., :3]
    pad = np.zeros(x.shape[:-1] + (3 - p,), dtype=x.dtype)
    return np.concatenate([x, pad], axis=-1)


def adjacency_from_positions(D: np.ndarray, R: float) -> np.ndarray:
    """a_ij = ||q_i − q_j|| < R for followers i = 1..n, j = 0..n, j ≠ i:
    (K, n+1, n+1) distances -> (K, n, n+1) bool (row i−1 is follower i)."""
    A = D[:, 1:, :] < R
    n = A.shape[1]
    A[:, np.arange(n), np.arange(1, n + 1)] = False
    return A


def adjacency_from_neighbours(neighbours: Sequence[Sequence[Sequence[int]]], n: int) -> np.ndarray:
    """Per record, per follower, the neighbour ids (0 = leader) -> (K, n, n+1) bool."""
    K = len(neighbours)
    A = np.zeros((K, n, n + 1), dtype=bool)
    rows, fols, cols = [], [], []
    for k, per_rec in enumerate(neighbours):
        if len(per_rec) != n:
            raise MonitorError(f"neighbours has {len(per_rec)} lists, need n = {n}")
        for i, ids in enumerate(per_rec):
            ids = list(ids)
            rows.extend([k] * len(ids))
            fols.extend([i] * len(ids))
            cols.extend(int(j) for j in ids)
    if rows:
        cols_a = np.asarray(cols)
        if cols_a.min() < 0 or cols_a.max() > n:
            raise MonitorError(f"neighbour id out of 0..{n}: {sorted(set(cols))}")
        A[np.asarray(rows), np.asarray(fols), cols_a] = True
    return A


def h_matrix(A: np.ndarray) -> np.ndarray:
    """H = L_F + diag(a_10 … a_n0): (K, n, n+1) adjacency -> (K, n, n).  The follower
    block is symmetrised (the proximity graph is undirected among followers)."""
    AF = A[:, :, 1:].astype(float)
    AF = np.maximum(AF, np.swapaxes(AF, 1, 2))
    n = AF.shape[1]
    L = -AF
    L[:, np.arange(n), np.arange(n)] = AF.sum(axis=2)
    L[:, np.arange(n), np.arange(n)] += A[:, :, 0]
    return L


def lambda_min_h(A: np.ndarray) -> np.ndarray:
    """λmin(H(t_k)) for each round: (K, n, n+1) -> (K,)."""
    return np.linalg.eigvalsh(h_matrix(A))[:, 0]


def edge_pairs(n: int) -> np.ndarray:
    """Every possible undirected edge, leader edges (i, 0) first, then (i, j), 1<=i<j<=n:
    (n + n(n−1)/2, 2) agent indices."""
    leader = [(i, 0) for i in range(1, n + 1)]
    foll = [(i, j) for i in range(1, n + 1) for j in range(i + 1, n + 1)]
    return np.asarray(leader + foll, dtype=np.int64).reshape(-1, 2)


def edge_mask(A: np.ndarray) -> np.ndarray:
    """(K, n, n+1) adjacency -> (K, E) bool over ``edge_pairs(n)``; a follower pair is an
    edge when either side lists the other."""
    n = A.shape[1]
    pairs = edge_pairs(n)
    i, j = pairs[:, 0], pairs[:, 1]
    m = A[:, i - 1, j]
    fol = j > 0
    m[:, fol] |= A[:, j[fol] - 1, i[fol]]
    return m


def is_track_tick(k: np.ndarray) -> np.ndarray:
    """Rounds that get a track row: every round below 128, then every 2^b-th round with
    b = bit_length(k // 128) (≈ 64 rows per doubling of k)."""
    k = np.asarray(k, dtype=np.int64)
    b = np.frexp((k // 128).astype(float))[1].astype(np.int64)  # bit_length, exact below 2**53
    return (k % (np.int64(1) << b)) == 0


class TrackHistory:
    """Agents' positions at every ``stride``-th round (a power of two, doubled whenever more
    than ``2 * max_points`` rounds are kept): what the track rows are drawn from."""

    def __init__(self, n_agents: int, max_points: int = TRACK_MAX_POINTS):
        self.max_points = max_points
        self.stride = 1
        self.k = np.zeros(0, dtype=np.int64)
        self.P = np.zeros((0, n_agents, 3))

    def add(self, k: np.ndarray, P: np.ndarray) -> None:
        keep = (k % self.stride) == 0
        self.k = np.concatenate([self.k, k[keep]])
        self.P = np.concatenate([self.P, P[keep]])
        while len(self.k) > 2 * self.max_points:
            self.stride *= 2
            keep = (self.k % self.stride) == 0
            self.k, self.P = self.k[keep], self.P[keep]

    def points(self, kk: int, P_kk: np.ndarray) -> np.ndarray:
        """The track up to round ``kk``: at most ``max_points`` kept rounds, then ``kk``'s own
        positions ``P_kk`` (n_agents, 3) -> (s, n_agents, 3)."""
        need = -(-(kk + 1) // self.max_points)
        d = max(self.stride, 1 << max(0, (need - 1).bit_length()))
        sel = (self.k <= kk) & (self.k % d == 0) & (self.k != kk)
        return np.concatenate([self.P[sel], P_kk[None]])


def agent_label(a: int) -> str:
    return "leader" if a == 0 else f"F{a}"


def _of(a: int) -> str:
    return "the leader" if a == 0 else f"F{a}"


def edge_label(a: int, b: int) -> str:
    """'leader–F2', 'F1–F3': lower index first."""
    return f"{agent_label(min(a, b))}–{agent_label(max(a, b))}"


def follower_colors(n: int) -> np.ndarray:
    """(n, 3) uint8, a fixed palette, golden-ratio hues beyond it."""
    out = []
    for i in range(n):
        if i < len(_FOLLOWER_PALETTE):
            out.append(_FOLLOWER_PALETTE[i])
        else:
            import colorsys

            h = (i * 0.618033988749895) % 1.0
            r, g, b = colorsys.hsv_to_rgb(h, 0.75, 0.95)
            out.append((int(255 * r), int(255 * g), int(255 * b)))
    return np.asarray(out, dtype=np.uint8)


# --------------------------------------------------------------------------- batches


@dataclass
class _Batch:
    """One batch of records as stacked arrays (sorted by k)."""

    k: np.ndarray  # (K,) int64, rounds with the true state
    t: np.ndarray  # (K,)
    q: np.ndarray  # (K, n, p)
    qd: np.ndarray
    q0: np.ndarray  # (K, p)
    qd0: np.ndarray
    nb_rows: np.ndarray  # rows whose record lists its neighbours
    A_nb: np.ndarray  # (len(nb_rows), n, n+1) bool adjacency from those lists
    final: np.ndarray  # (K,) bool
    # agent part: rows of the records carrying theta_hat/alpha/beta (a subset of k)
    ka: np.ndarray
    ta: np.ndarray
    theta_hat: np.ndarray  # (Ka, n, pθ)
    alpha: np.ndarray  # (Ka, n, n+1)
    beta: np.ndarray  # (Ka, n)
    carried: dict[str, tuple[np.ndarray, np.ndarray]]  # key -> (row index into k, values)
    # fault part (records' optional keys): rows carrying dropped/delivered, rows carrying saturated
    f_rows: np.ndarray
    dropped: np.ndarray  # (Kf, n, n+1) bool
    delivered: np.ndarray  # (Kf, n, n+1) bool
    s_rows: np.ndarray
    saturated: np.ndarray  # (Ks, n) bool
    o_rows: np.ndarray  # rows carrying "answered" (runs with a drift/restart policy)
    answered: np.ndarray  # (Ko, n) bool


_FAULT_SHAPES = {"dropped": lambda n: (n, n + 1), "delivered": lambda n: (n, n + 1), "saturated": lambda n: (n,),
                 "answered": lambda n: (n,)}


def record_problem(r: dict, n: int) -> str | None:
    """Why the monitor cannot log record ``r`` (n followers), or None."""
    miss = [key for key in ("k", "t", *_STATE_KEYS) if r.get(key) is None]
    if miss:
        return f"record k={r.get('k')} lacks {', '.join(miss)}"
    q, q0 = np.shape(r["q"]), np.shape(r["q0"])
    if len(q) != 2 or q[0] != n or np.shape(r["qd"]) != q or q0 != (q[1],) or np.shape(r["qd0"]) != q0:
        return (f"record k={r['k']}: q {q}, qd {np.shape(r['qd'])}, q0 {q0}, qd0 {np.shape(r['qd0'])}; "
                f"need ({n}, p), ({n}, p), (p,), (p,)")
    for key, shape in _FAULT_SHAPES.items():
        if r.get(key) is not None and np.shape(r[key]) != shape(n):
            return f"record k={r['k']}: {key} {np.shape(r[key])}, need {shape(n)}"
    if (r.get("dropped") is None) != (r.get("delivered") is None):
        return f"record k={r['k']}: dropped and delivered come together"
    return None


def _stack(records: list[dict], n: int) -> _Batch:
    """The batch's arrays, from records that passed ``record_problem``."""
    recs = sorted(records, key=lambda r: int(r["k"]))
    K = len(recs)
    k = np.fromiter((int(r["k"]) for r in recs), dtype=np.int64, count=K)
    t = np.fromiter((float(r["t"]) for r in recs), dtype=float, count=K)
    q = np.stack([np.asarray(r["q"], dtype=float) for r in recs])
    qd = np.stack([np.asarray(r["qd"], dtype=float) for r in recs])
    q0 = np.stack([np.asarray(r["q0"], dtype=float).reshape(-1) for r in recs])
    qd0 = np.stack([np.asarray(r["qd0"], dtype=float).reshape(-1) for r in recs])
    final = np.fromiter((bool(r.get("final", False)) for r in recs), dtype=bool, count=K)

    nb_rows = np.asarray([i for i, r in enumerate(recs) if r.get("neighbours") is not None], dtype=np.int64)
    A_nb = adjacency_from_neighbours([recs[i]["neighbours"] for i in nb_rows], n)
    has_agent = np.array([all(key in r and r[key] is not None for key in _AGENT_KEYS) for r in recs])
    ag = [r for r, h in zip(recs, has_agent) if h]
    if ag:
        theta_hat = np.stack([np.asarray(r["theta_hat"], dtype=float).reshape(n, -1) for r in ag])
        alpha = np.stack([np.asarray(r["alpha"], dtype=float).reshape(n, n + 1) for r in ag])
        beta = np.stack([np.asarray(r["beta"], dtype=float).reshape(n) for r in ag])
    else:
        theta_hat = np.zeros((0, n, 1))
        alpha = np.zeros((0, n, n + 1))
        beta = np.zeros((0, n))
    carried: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for key in ("velocity_error", "min_distance", "lambda_min_H", "lyapunov"):
        idx = [i for i, r in enumerate(recs) if r.get(key) is not None]
        if idx:
            vals = np.stack([np.asarray(recs[i][key], dtype=float) for i in idx])
            carried[key] = (np.asarray(idx, dtype=np.int64), vals)
    f_rows = np.asarray([i for i, r in enumerate(recs) if r.get("dropped") is not None], dtype=np.int64)
    s_rows = np.asarray([i for i, r in enumerate(recs) if r.get("saturated") is not None], dtype=np.int64)
    o_rows = np.asarray([i for i, r in enumerate(recs) if r.get("answered") is not None], dtype=np.int64)
    bools = lambda key, rows, shape: (np.stack([np.asarray(recs[i][key], dtype=bool) for i in rows])  # noqa: E731
                                      if rows.size else np.zeros((0,) + shape, dtype=bool))
    return _Batch(k=k, t=t, q=q, qd=qd, q0=q0, qd0=qd0, nb_rows=nb_rows, A_nb=A_nb, final=final,
                  ka=k[has_agent], ta=t[has_agent], theta_hat=theta_hat, alpha=alpha,
                  beta=beta, carried=carried,
                  f_rows=f_rows, dropped=bools("dropped", f_rows, (n, n + 1)),
                  delivered=bools("delivered", f_rows, (n, n + 1)),
                  s_rows=s_rows, saturated=bools("saturated", s_rows, (n,)),
                  o_rows=o_rows, answered=bools("answered", o_rows, (n,)))


# --------------------------------------------------------------------------- sinks helpers


def _rr():
    import rerun as rr

    return rr


def rerun_executable() -> str | None:
    """The rerun binary itself (rerun-sdk ships it inside ``rerun_cli``), so a process we
    start is the viewer, not a pyenv shim and a Python wrapper around it; else PATH."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).with_name("rerun.exe" if sys.platform == "win32" else "rerun")
        if exe.is_file() and os.access(exe, os.X_OK):
            return str(exe)
    except ImportError:
        pass
    return shutil.which("rerun")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _port_open(host: str, port: int, timeout: float = 0.5) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def display_problem() -> str | None:
    """Why a native viewer window cannot open here, or None if a display looks usable."""
    if sys.platform in ("darwin", "win32"):
        return None
    wl = os.environ.get("WAYLAND_DISPLAY")
    if wl:
        sock = Path(wl) if wl.startswith("/") else Path(os.environ.get("XDG_RUNTIME_DIR", "/nonexistent")) / wl
        if sock.exists():
            return None
    disp = os.environ.get("DISPLAY")
    if not disp:
        return "no display (neither DISPLAY nor WAYLAND_DISPLAY is set); use --rerun save or serve"
    host, _, rest = disp.rpartition(":")
    num = rest.split(".")[0]
    if host in ("", "unix") and num.isdigit():
        if not Path(f"/tmp/.X11-unix/X{num}").exists():
            return f"DISPLAY={disp} but no X server socket /tmp/.X11-unix/X{num}; use --rerun save or serve"
    return None


def normalise_url(url: str | None) -> str:
    """A viewer's gRPC URL: ``rerun+http://HOST:PORT/proxy``; a bare port or HOST:PORT is
    expanded.  Raises MonitorError for anything else."""
    if url is None or not str(url).strip():
        raise MonitorError("--rerun connect needs the viewer's URL, e.g. rerun+http://127.0.0.1:9876/proxy")
    url = str(url).strip()
    if url.isdigit():
        url = f"rerun+http://127.0.0.1:{url}/proxy"
    elif "://" not in url:
        url = f"rerun+http://{url}/proxy"
    parts = urlsplit(url)
    if parts.scheme not in ("rerun", "rerun+http", "rerun+https") or parts.path != "/proxy":
        raise MonitorError(
            f"viewer URL {url!r}: need rerun://, rerun+http:// or rerun+https:// and path /proxy")
    return url


# --------------------------------------------------------------------------- the monitor


class Monitor:
    """Feeds one run's telemetry into Rerun.

    ``Monitor(mode, run_dir, meta, url=None)``; ``mode`` is one of ``MODES``:

    - ``save``: write ``run_dir / rrd_name`` (default ``monitor.rrd``); no viewer needed.
    - ``spawn``: also stream to a native viewer started on ``DEFAULT_SPAWN_PORT`` (or the
      port of ``url``); an already running viewer on that port is reused.
    - ``serve``: also stream to a ``rerun --serve-web`` started here, bound to 127.0.0.1;
      ``address`` is the web viewer's http URL.  ``close`` stops it.
    - ``connect``: also stream to the viewer at ``url`` (checked to be listening).
    - ``off``: every method is a no-op.

    Every mode but ``off`` writes the .rrd, so a live run can be looked at again.  With a
    viewer attached the .rrd holds what the viewer got; in ``save`` mode (no viewer) the
    3-D scene (/world: points, arrows, spheres, edges) is written every ``world_every``-th
    round (default: about ``SAVE_WORLD_HZ`` rows per simulated second), on every round the
    graph changes, and on the final one; the time series every round.  The numbers are
    all in the run's store; ``zflock view`` replays every round of it.

    Cost off the caller's path: ``log_records`` only queues (microseconds); a worker
    thread sends what is queued every ``flush_interval_s`` (default ``LIVE_FLUSH_S`` with a
    viewer, ``SAVE_FLUSH_S`` in save mode; ≈ 7 ms per send for n = 4, 25 ms for n = 32).  ``flush_interval_s = 0`` sends synchronously inside each call
    instead (replay, tests).  ``event``, ``flush`` and ``close`` send what is queued first.
    Thread-safe: telemetry callbacks may call ``log_records`` while the main thread calls
    ``event``.  A record the worker cannot log is dropped with a logged error and kept in
    ``errors``; the run goes on (synchronously, ``log_records`` raises MonitorError).
    Batches should come in round order (telemetry does).

    ``serve``: ``close`` stops the server; a CLI that keeps the web viewer up after the
    run calls ``flush()`` then ``serve_until_interrupted()`` before ``close()``.
    """

    def __init__(
        self,
        mode: str,
        run_dir: Path,
        meta: dict,
        url: str | None = None,
        *,
        rrd_name: str = "monitor.rrd",
        recording_id: str | None = None,
        flush_interval_s: float | None = None,
        world_every: int | None = None,
    ) -> None:
        if mode not in MODES:
            raise MonitorError(f"unknown --rerun mode {mode!r}; one of {', '.join(MODES)}")
        self.mode = mode
        self.run_dir = Path(run_dir)
        self.address: str | None = None
        self.rrd_path: Path | None = None
        self._rec = None
        self._server: subprocess.Popen | None = None
        self._closed = False
        self._lock = threading.Lock()  # guards _pending and _closed
        self._send_lock = threading.RLock()  # serialises everything sent to rerun
        self._pending: list[dict] = []
        if flush_interval_s is None:  # no viewer waiting in save mode: fewer, larger chunks
            flush_interval_s = SAVE_FLUSH_S if mode == "save" else LIVE_FLUSH_S
        self._flush_interval = float(flush_interval_s)
        self._world_every_arg = world_every
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self.errors: list[Exception] = []
        if mode == "off":
            return
        self.meta = MonitorMeta.from_dict(meta)
        self._init_state()
        live_sink = self._open_live(mode, url)  # fails fast, before rerun is imported
        try:
            rr = _rr()
            self.run_dir.mkdir(parents=True, exist_ok=True)
            self.rrd_path = self.run_dir / rrd_name
            rec = rr.RecordingStream(APP_ID, recording_id=recording_id or self.meta.run_id)
            sinks = [rr.FileSink(str(self.rrd_path))]
            if live_sink is not None:
                sinks.append(rr.GrpcSink(live_sink))
            rec.set_sinks(*sinks, default_blueprint=self.blueprint())
            rec.send_recording_name(f"{self.meta.scenario} {self.meta.run_id}")
            self._rec = rec
            self._log_static()
        except BaseException:
            self._stop_server()
            raise
        if self._flush_interval > 0:
            self._worker = threading.Thread(target=self._run_worker, name="zflock-monitor", daemon=True)
            self._worker.start()

    # ----------------------------------------------------------------- modes

    def _open_live(self, mode: str, url: str | None) -> str | None:
        if mode == "save":
            return None
        if mode == "connect":
            url = normalise_url(url)
            parts = urlsplit(url)
            if parts.port is not None and not _port_open(parts.hostname or "127.0.0.1", parts.port, 2.0):
                raise MonitorError(f"no Rerun viewer is listening at {url}")
            self.address = url
            return url
        if mode == "spawn":
            why = display_problem()
            if why:
                raise MonitorError(f"--rerun spawn: {why}")
            exe = rerun_executable()
            if exe is None:
                raise MonitorError("--rerun spawn: no `rerun` executable (pip install rerun-sdk)")
            port = DEFAULT_SPAWN_PORT if url is None else int(urlsplit(normalise_url(url)).port or DEFAULT_SPAWN_PORT)
            rr = _rr()
            if not _port_open("127.0.0.1", port):
                try:
                    rr.spawn(port=port, connect=False, hide_welcome_screen=True, detach_process=True,
                             executable_path=exe)
                except Exception as err:
                    raise MonitorError(f"--rerun spawn: {err}") from None
            if not _port_open("127.0.0.1", port, 2.0):
                raise MonitorError(f"--rerun spawn: the viewer did not come up on port {port}")
            self.address = f"rerun+http://127.0.0.1:{port}/proxy"
            return self.address
        if mode == "serve":
            return self._start_server()
        raise AssertionError(mode)

    def _start_server(self, timeout_s: float = 15.0) -> str:
        exe = rerun_executable()
        if exe is None:
            raise MonitorError("--rerun serve: no `rerun` executable (pip install rerun-sdk)")
        grpc_port, web_port = _free_port(), _free_port()
        self.run_dir.mkdir(parents=True, exist_ok=True)
        logf = open(self.run_dir / "rerun-serve.log", "wb")
        cmd = [exe, "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc_port),
               "--web-viewer-port", str(web_port)]
        self._server = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT,
                                        stdin=subprocess.DEVNULL, start_new_session=True)
        logf.close()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._server.poll() is not None:
                lines = (self.run_dir / "rerun-serve.log").read_text(errors="replace").strip().splitlines()
                self._server = None
                raise MonitorError(f"--rerun serve: rerun exited ({lines[-1] if lines else 'no output'})")
            if _port_open("127.0.0.1", grpc_port) and _port_open("127.0.0.1", web_port):
                grpc = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
                self.address = f"http://127.0.0.1:{web_port}/?url={quote(grpc, safe='')}"
                log.info("Rerun web viewer at %s", self.address)
                return grpc
            time.sleep(0.05)
        self._stop_server()
        raise MonitorError(f"--rerun serve: rerun did not listen within {timeout_s:.0f} s")

    def _stop_server(self) -> None:
        srv, self._server = self._server, None
        if srv is not None:
            stop_groups([srv], VIEWER_STOP)

    def serve_until_interrupted(self) -> None:
        """``serve`` mode: block until Ctrl-C or the server exits (for a CLI that keeps the
        web viewer up after the run).  Returns at once in other modes."""
        srv = self._server
        if srv is None:
            return
        try:
            srv.wait()
        except KeyboardInterrupt:
            pass

    # ----------------------------------------------------------------- layout

    def blueprint(self):
        """Spatial 3D view and events on the left, a grid of time series on the right."""
        import rerun.blueprint as rrb
        import rerun.encodings as rre

        whole_run = rrb.TimeAxis(view_range=rre.TimeRange(
            start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite()))
        TimeSeries = functools.partial(rrb.TimeSeriesView, axis_x=whole_run)
        series = [
            TimeSeries(origin="/series/velocity_error", name="‖q̇_i − q̇_0‖ [m/s]"),
            TimeSeries(origin="/series", name="θ̂_i and θ_i",
                       contents=["/series/theta_hat", "/series/theta_true"]),
            TimeSeries(origin="/series/alpha", name="α_ij"),
            TimeSeries(origin="/series/beta", name="β_i"),
            TimeSeries(origin="/series", name="min pair distance [m]",
                       contents=["/series/min_distance", "/series/collision_bound"]),
            TimeSeries(origin="/series/lambda_min_H", name="λmin(H)") if not self.meta.links_impaired else
            TimeSeries(origin="/series", name="λmin(H): Ḡ(t) and the graph used",
                       contents=["/series/lambda_min_H", "/series/lambda_min_H_delivered"]),
            TimeSeries(origin="/series/lyapunov", name="V"),
        ]
        if self.meta.links_impaired:
            series.append(TimeSeries(origin="/series/faults/dropped", name="measurements lost per round"))
        if self.meta.saturation:
            series.append(TimeSeries(origin="/series/faults/saturated", name="u saturated (1 = yes)"))
        if self.meta.outages:
            series.append(TimeSeries(origin="/series/faults/lost", name="follower lost: drifts with u = 0 (1 = yes)"))
        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(
                    rrb.Spatial3DView(origin="/world", name="flock"),
                    rrb.TextLogView(origin="/events", name="events"),
                    row_shares=[3, 1],
                ),
                rrb.Grid(*series, grid_columns=2),
                column_shares=[3, 2],
            ),
            rrb.BlueprintPanel(state="collapsed"),
            rrb.SelectionPanel(state="collapsed"),
            rrb.TimePanel(timeline=TIMELINE_TIME),
        )

    def _init_state(self) -> None:
        n = self.meta.n_followers
        self._colors = follower_colors(n)
        self._pairs = edge_pairs(n)
        self._edge0: np.ndarray | None = None  # (E,) edges at the reference round
        self._last_edges: np.ndarray | None = None
        self._last_k: int | None = None
        self._tracks = TrackHistory(n + 1)
        # the 3-D scene every round with a viewer; every world_every-th round when only the
        # .rrd is written (about SAVE_WORLD_HZ frames per simulated second)
        every = self._world_every_arg
        if every is None:
            dt = self.meta.dt_s
            every = max(1, int(round(1.0 / (SAVE_WORLD_HZ * dt)))) if self.mode == "save" and dt else 1
        self.world_every = int(every)
        record_bytes = 8 * (n * (n + 1) + 24 * n + 16)  # α and the (n, p) blocks dominate
        self._max_pending = max(100, min(MAX_PENDING_ROUNDS, MAX_PENDING_BYTES // record_bytes))
        self._arrow_time: float | None = self.meta.arrow_time_s
        self._ended = False
        self._t_of_last = 0.0
        self._last_dropped: np.ndarray | None = None  # (n, n+1) of the last round logged
        self._last_saturated: np.ndarray | None = None  # (n,)

    def _log_static(self) -> None:
        rr = _rr()
        rec, m = self._rec, self.meta
        n, R = m.n_followers, m.sensing_radius_m
        agent_colors = np.vstack([np.asarray(LEADER_COLOR, dtype=np.uint8)[None], self._colors])
        pt_r = 0.04 * R
        rec.log("/world/leader", rr.Points3D.from_fields(
            colors=[LEADER_COLOR], radii=[pt_r], labels=["leader"], show_labels=True), static=True)
        rec.log("/world/followers", rr.Points3D.from_fields(
            colors=self._colors, radii=[pt_r], labels=[f"F{i}" for i in range(1, n + 1)], show_labels=True),
            static=True)
        rec.log("/world/velocities", rr.Arrows3D.from_fields(
            colors=agent_colors, radii=rr.components.Radius.ui_points([1.5])), static=True)
        sphere_colors = np.hstack([agent_colors, np.full((n + 1, 1), 50, dtype=np.uint8)])
        rec.log("/world/sensing", rr.Ellipsoids3D.from_fields(
            half_sizes=[[R, R, R]], colors=sphere_colors, fill_mode=rr.components.FillMode.MajorWireframe,
            line_radii=rr.components.Radius.ui_points([0.5])), static=True)
        for kind, col in EDGE_COLORS.items():
            rec.log(f"/world/edges/{kind}", rr.LineStrips3D.from_fields(
                colors=[col], radii=rr.components.Radius.ui_points([2.0 if kind == "added" else 1.5])),
                static=True)
        rec.log("/world/tracks", rr.LineStrips3D.from_fields(
            colors=agent_colors, radii=rr.components.Radius.ui_points([1.0])), static=True)
        cols = [c for c in self._colors]
        light = [(c.astype(int) + 255) // 2 for c in self._colors]
        ids = range(1, n + 1)
        rec.log("/series/velocity_error", rr.SeriesLines(colors=cols, names=[f"F{i}" for i in ids]), static=True)
        rec.log("/series/beta", rr.SeriesLines(colors=cols, names=[f"β_{i}" for i in ids]), static=True)
        rec.log("/series/alpha", rr.SeriesLines(
            names=[f"α_{i}{j}" for i in ids for j in range(n + 1) if j != i],
            colors=[cols[i - 1] for i in ids for j in range(n)]), static=True)
        rec.log("/series/theta_hat", rr.SeriesLines(
            colors=[cols[i - 1] for i in ids for _ in m.param_names],
            names=[f"θ̂_{i} {par}" for i in ids for par in m.param_names], widths=[2.0]), static=True)
        if m.theta_true is not None:
            rec.log("/series/theta_true", rr.SeriesLines(
                colors=[light[i - 1] for i in ids for _ in m.param_names],
                names=[f"θ_{i} {par} (true)" for i in ids for par in m.param_names], widths=[1.0]), static=True)
        rec.log("/series/min_distance", rr.SeriesLines(colors=[[240, 240, 240]], names=["min ‖q_i − q_j‖"]),
                static=True)
        rec.log("/series/collision_bound", rr.SeriesLines(colors=[[255, 60, 60]], names=["collision bound"]),
                static=True)
        rec.log("/series/lambda_min_H", rr.SeriesLines(colors=[[120, 220, 120]], names=["λmin(H)"]), static=True)
        rec.log("/series/lyapunov", rr.SeriesLines(colors=[[230, 180, 90]], names=["V"]), static=True)
        names = [f"F{i}" for i in range(1, n + 1)]
        if m.links_impaired:
            rec.log("/series/faults/dropped", rr.SeriesLines(colors=self._colors, names=names), static=True)
            rec.log("/series/lambda_min_H_delivered", rr.SeriesLines(
                colors=[[220, 120, 220]], names=["λmin(H) of the graph used"]), static=True)
        if m.saturation:
            rec.log("/series/faults/saturated", rr.SeriesLines(colors=self._colors, names=names), static=True)
        if m.outages:
            rec.log("/series/faults/lost", rr.SeriesLines(colors=self._colors, names=names), static=True)

    # ----------------------------------------------------------------- public API

    def log_records(self, records: Iterable[dict]) -> None:
        """Queue a batch of per-round log records (sent by the worker, or now if
        ``flush_interval_s`` is 0)."""
        if self._rec is None:
            return
        with self._lock:
            if self._closed:
                return
            self._pending.extend(records)
            backlog = len(self._pending) > self._max_pending
        if self._worker is None or backlog:
            self.flush()

    def event(self, text: str, level: str = "info", *, k: int | None = None, t: float | None = None) -> None:
        """A text event on /events, at round ``k`` / time ``t`` (default: the last round
        logged).  ``level``: debug, info, warn, error, critical."""
        if self._rec is None or self._closed:
            return
        with self._send_lock:
            self.flush()
            if k is None:
                kk, tt = (self._last_k or 0), (self._t_of_last if t is None else float(t))
            else:
                kk = int(k)
                tt = float(t) if t is not None else kk * (self.meta.dt_s or 0.0)
            self._send_events([kk], [tt], [str(text)], [_LEVELS.get(str(level).lower(), "INFO")])

    def flush(self) -> None:
        """Send every queued record now."""
        if self._rec is None:
            return
        with self._send_lock:
            with self._lock:
                pending, self._pending = self._pending, []
            n = self.meta.n_followers
            whys = [record_problem(r, n) for r in pending]
            if self._worker is None:  # called by the caller: a bad record is its error
                why = next(filter(None, whys), None)
                if why:
                    raise MonitorError(why)
            else:  # drop what cannot be logged, keep the rest
                for why in filter(None, whys):
                    self.errors.append(MonitorError(why))
                    log.error("monitor dropped a record: %s", why)
                pending = [r for r, why in zip(pending, whys) if why is None]
            if pending:
                self._log_batch(pending)

    def _run_worker(self) -> None:
        while not self._stop.wait(self._flush_interval):
            try:
                self.flush()
            except Exception as err:  # keep the run going; the records are in the store
                self.errors.append(err)
                log.error("monitor dropped a batch: %s", err, exc_info=len(self.errors) == 1)

    def close(self) -> None:
        """Send what is queued, finalise the .rrd (footer), stop a server this monitor
        started.  Idempotent."""
        with self._lock:
            if self._rec is None or self._closed:
                self._closed = True
                return
            self._closed = True
        self._stop.set()
        if self._worker is not None:
            self._worker.join()
        try:
            self.flush()
        finally:
            try:
                self._rec.flush(timeout_sec=10.0)
            except RuntimeError as err:  # a live sink whose viewer went away
                log.warning("rerun: %s", err)
            try:
                self._rec.disconnect()  # writes the .rrd footer
            finally:
                self._stop_server()

    def __enter__(self) -> Monitor:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ----------------------------------------------------------------- logging

    def _send_events(self, ks: Sequence[int], ts: Sequence[float], texts: Sequence[str],
                     levels: Sequence[str]) -> None:
        if not texts:
            return
        rr = _rr()
        self._rec.send_columns(
            "/events",
            indexes=self._index(np.asarray(ks, dtype=np.int64), np.asarray(ts, dtype=float)),
            columns=rr.TextLog.columns(text=list(texts), level=list(levels)),
        )

    @staticmethod
    def _index(k: np.ndarray, t: np.ndarray) -> list:
        rr = _rr()
        return [rr.TimeColumn(TIMELINE_ROUND, sequence=k), rr.TimeColumn(TIMELINE_TIME, duration=t)]

    def _scalars(self, path: str, k: np.ndarray, t: np.ndarray, values: np.ndarray) -> None:
        rr = _rr()
        values = np.asarray(values, dtype=float)
        col = rr.Scalars.columns(scalars=values.reshape(-1))
        if values.ndim == 2 and values.shape[1] > 1:
            col = col.partition(np.full(values.shape[0], values.shape[1]))
        self._rec.send_columns(path, indexes=self._index(k, t), columns=col)

    def _log_batch(self, records: list[dict]) -> None:
        rr = _rr()
        rec, m = self._rec, self.meta
        n, R = m.n_followers, m.sensing_radius_m
        b = _stack(records, n)
        K = b.k.size
        idx = self._index(b.k, b.t)
        Q = agent_positions(b.q0, b.q)  # (K, n+1, p)
        P = to_3d(Q)  # (K, n+1, 3)
        V = to_3d(agent_positions(b.qd0, b.qd))
        D = pair_distances_of(Q)
        A = adjacency_from_positions(D, R)  # a record's own neighbour lists win
        A[b.nb_rows] = b.A_nb
        lam = lambda_min_h(A)  # (K,)

        # --- the 3-D scene's rows: every round, or every world_every-th (and every change of
        # the graph, and the final record) when only the .rrd is written
        E = edge_mask(A)
        prev = np.vstack([(self._last_edges if self._last_edges is not None else E[0])[None], E[:-1]])
        changed = (E != prev).any(axis=1)
        w = (b.k % self.world_every == 0) | b.final | changed
        if self._last_k is None:
            w[0] = True
        Kw = int(w.sum())
        Pw = P[w]
        idx_w = self._index(b.k[w], b.t[w])

        # --- 3D: agents, velocity arrows, sensing spheres
        rec.send_columns("/world/leader", indexes=idx_w, columns=rr.Points3D.columns(positions=Pw[:, 0]))
        rec.send_columns("/world/followers", indexes=idx_w,
                         columns=rr.Points3D.columns(positions=Pw[:, 1:].reshape(-1, 3)).partition(np.full(Kw, n)))
        if self._arrow_time is None:  # fixed by the first batch that moves
            vmax = float(np.max(np.linalg.norm(V, axis=2)))
            if vmax > 1e-12:
                self._arrow_time = 0.3 * R / vmax
        scale = 1.0 if self._arrow_time is None else self._arrow_time
        rec.send_columns("/world/velocities", indexes=idx_w, columns=rr.Arrows3D.columns(
            origins=Pw.reshape(-1, 3), vectors=(V[w] * scale).reshape(-1, 3)).partition(np.full(Kw, n + 1)))
        rec.send_columns("/world/sensing", indexes=idx_w, columns=rr.Ellipsoids3D.columns(
            centers=Pw.reshape(-1, 3)).partition(np.full(Kw, n + 1)))

        # --- graph: edges by class, and events for changes
        texts: list[str] = []
        ev_k: list[int] = []
        ev_t: list[float] = []
        ev_lv: list[str] = []
        if self._edge0 is None:
            self._edge0 = E[0].copy()
            lam0 = float(lam[0])
            names = [edge_label(a, c) for a, c in self._pairs[E[0]]]
            ref = "t = 0" if b.k[0] == 0 else f"round {b.k[0]} (monitor joined late)"
            texts.append(f"graph at {ref}: {len(names)} edges {', '.join(names) or '(none)'}; "
                         f"λmin(H) = {lam0:.4g}")
            ev_k.append(int(b.k[0]))
            ev_t.append(float(b.t[0]))
            ev_lv.append("INFO" if lam0 > 1e-9 else "WARN")
        e0 = self._edge0
        is_leader_edge = self._pairs[:, 1] == 0
        for kind, mask in (("leader", E & e0 & is_leader_edge), ("follower", E & e0 & ~is_leader_edge),
                           ("added", E & ~e0)):
            mask = mask[w]
            rows, cols = np.nonzero(mask)
            a, c = self._pairs[cols, 0], self._pairs[cols, 1]
            strips = np.stack([Pw[rows, a], Pw[rows, c]], axis=1) if rows.size else np.zeros((0, 2, 3))
            rec.send_columns(f"/world/edges/{kind}", indexes=idx_w,
                             columns=rr.LineStrips3D.columns(strips=strips).partition(mask.sum(axis=1)))
        rows, cols = np.nonzero(E != prev)
        for r, c in zip(rows, cols):
            a, j = self._pairs[c]
            added = bool(E[r, c])
            texts.append(f"edge {edge_label(a, j)} {'added' if added else 'lost'} "
                         f"(d = {D[r, a, j]:.1f} m, R = {R:g} m)")
            ev_k.append(int(b.k[r]))
            ev_t.append(float(b.t[r]))
            ev_lv.append("INFO" if added else "WARN")
        self._last_edges = E[-1].copy()

        # --- tracks on ticks
        tick = is_track_tick(b.k) | b.final
        done = 0
        if tick.any():
            strips, lens = [], []
            for r in np.flatnonzero(tick):  # the history holds the rounds up to each tick, no later
                self._tracks.add(b.k[done:r + 1], P[done:r + 1])
                done = r + 1
                h = self._tracks.points(int(b.k[r]), P[r])  # (s, n+1, 3)
                for a in range(n + 1):
                    strips.append(h[:, a])
                lens.append(n + 1)
            rec.send_columns("/world/tracks", indexes=self._index(b.k[tick], b.t[tick]),
                             columns=rr.LineStrips3D.columns(strips=strips).partition(lens))
        self._tracks.add(b.k[done:], P[done:])

        # --- derived series
        verr = velocity_errors(b.qd, b.qd0)
        dmin = min_pair_distance(D)
        for key, arr in (("velocity_error", verr), ("min_distance", dmin), ("lambda_min_H", lam)):
            if key in b.carried:
                rows_c, vals = b.carried[key]
                arr[rows_c] = vals.reshape(arr[rows_c].shape)
        self._scalars("/series/velocity_error", b.k, b.t, verr)
        self._scalars("/series/min_distance", b.k, b.t, dmin)
        const = (b.k % CONSTANT_EVERY == 0) | b.final  # a constant: a point every CONSTANT_EVERY rounds
        if m.collision_bound_m is not None and const.any():
            self._scalars("/series/collision_bound", b.k[const], b.t[const], np.full(int(const.sum()), m.collision_bound_m))
        self._scalars("/series/lambda_min_H", b.k, b.t, lam)
        if "lyapunov" in b.carried:
            rows_c, vals = b.carried["lyapunov"]
            self._scalars("/series/lyapunov", b.k[rows_c], b.t[rows_c], vals.reshape(-1))

        # --- estimator and gains
        if b.ka.size:
            Ka = b.ka.size
            self._scalars("/series/theta_hat", b.ka, b.ta, b.theta_hat.reshape(Ka, -1))
            const = b.ka % CONSTANT_EVERY == 0
            if m.theta_true is not None and m.theta_true.shape == b.theta_hat.shape[1:] and const.any():
                self._scalars("/series/theta_true", b.ka[const], b.ta[const],
                              np.broadcast_to(m.theta_true.reshape(1, -1), (int(const.sum()), m.theta_true.size)))
            off = ~np.eye(n, n + 1, k=1, dtype=bool)  # α_ij, j ≠ i, row by row
            self._scalars("/series/alpha", b.ka, b.ta, b.alpha[:, off])
            self._scalars("/series/beta", b.ka, b.ta, b.beta)

        # --- modelled impairments
        self._log_faults(b, texts, ev_k, ev_t, ev_lv)

        # --- the run's end
        for r in np.nonzero(b.final)[0]:
            if not self._ended:
                self._ended = True
                texts.append(f"run ended at round {b.k[r]}, t = {b.t[r]:g} s")
                ev_k.append(int(b.k[r]))
                ev_t.append(float(b.t[r]))
                ev_lv.append("INFO")
        if texts:
            order = np.argsort(np.asarray(ev_k), kind="stable")
            self._send_events([ev_k[o] for o in order], [ev_t[o] for o in order],
                              [texts[o] for o in order], [ev_lv[o] for o in order])
        self._last_k = int(b.k[-1])
        self._t_of_last = float(b.t[-1])

    def _log_faults(self, b: _Batch, texts: list, ev_k: list, ev_t: list, ev_lv: list) -> None:
        """The fault series and events of a batch (records carrying the fault keys)."""
        n = self.meta.n_followers

        def starts(now, last):  # [row, index...] where a run of faulty rounds begins
            prev = np.concatenate([(last if last is not None else np.zeros_like(now[0]))[None], now[:-1]])
            return np.argwhere(now & ~prev)

        def events(hits, label):
            for hit in hits[:FAULT_EVENTS_PER_BATCH]:
                r = int(hit[0])
                texts.append(label(hit))
                ev_k.append(int(b.k[r]))
                ev_t.append(float(b.t[r]))
                ev_lv.append("WARN")
            if len(hits) > FAULT_EVENTS_PER_BATCH:
                r0, r1 = int(hits[FAULT_EVENTS_PER_BATCH][0]), int(hits[-1][0])
                texts.append(f"… and {len(hits) - FAULT_EVENTS_PER_BATCH} more in rounds {b.k[r0]}–{b.k[r1]}")
                ev_k.append(int(b.k[r1]))
                ev_t.append(float(b.t[r1]))
                ev_lv.append("WARN")

        if b.f_rows.size:
            fk, ft = b.k[b.f_rows], b.t[b.f_rows]
            self._scalars("/series/faults/dropped", fk, ft, b.dropped.sum(axis=2).astype(float))
            self._scalars("/series/lambda_min_H_delivered", fk, ft, lambda_min_h(b.delivered))
            hits = starts(b.dropped, self._last_dropped)
            hits[:, 0] = b.f_rows[hits[:, 0]]
            events(hits, lambda h: f"F{h[1] + 1} lost its measurement of {_of(int(h[2]))}")
            self._last_dropped = b.dropped[-1].copy()
        if b.s_rows.size:
            sk, st = b.k[b.s_rows], b.t[b.s_rows]
            self._scalars("/series/faults/saturated", sk, st, b.saturated.astype(float).reshape(-1, n))
            hits = starts(b.saturated, self._last_saturated)
            hits[:, 0] = b.s_rows[hits[:, 0]]
            events(hits, lambda h: f"F{h[1] + 1}'s input saturated (plant.u_max_N)")
            self._last_saturated = b.saturated[-1].copy()
        if b.o_rows.size:  # (the plant's own events say when a follower is lost and taken back)
            self._scalars("/series/faults/lost", b.k[b.o_rows], b.t[b.o_rows], (~b.answered).astype(float))
