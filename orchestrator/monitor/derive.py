"""What the live view shows, computed from a batch of per-round log records: pure numpy,
no Rerun (tests check it against plain loops).

Agent index a = 0 is the leader, a = i follower i, so ``P[:, a]`` is agent a's position.
Symbols (the paper's): q_0, q̇_0 the leader's position and velocity; q_i, q̇_i follower
i's; a_ij the proximity adjacency (``||q_i − q_j|| < R``, j = 0 the leader);
H = L_F + Λ (zflock/core/graph.py); θ̂_i, θ_i the parameter estimate and the true
parameters; α_ij, β_i the adaptive gains of law C; u_i the control input [N].
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from zflock.analysis.metrics import agent_positions, min_pair_distance, velocity_errors
from zflock.core.graph import lambda_min_H_rows
from zflock.errors import RunError


class MonitorError(RunError):
    """The monitor cannot run as asked (no display, no viewer at the URL, bad meta ...).
    The message is one line naming the reason."""


LINES_MAX = 8
"""Up to this many followers a per-follower quantity is drawn as one line per follower;
beyond, as its band across followers (max, median, min) with the lines in pages."""
PAGE_SERIES = 16
"""At most this many series in one time-series view."""


# --------------------------------------------------------------------------- meta


@dataclass(frozen=True)
class MonitorMeta:
    """The run's constants the monitor needs (from the run's meta.json)."""

    run_id: str
    scenario: str
    n_followers: int
    sensing_radius_m: float
    collision_bound_m: float | None
    theta_true: np.ndarray | None  # (n, pθ)
    param_names: tuple[str, ...]
    dt_s: float | None
    arrow_time_s: float | None = None  # velocity arrow length = q̇ · arrow_time_s [m]
    links_impaired: bool = False  # the scenario's [network] impairs the links
    u_max_N: float | None = None  # plant.u_max_N
    outages: bool = False  # runtime.on_follower_loss is drift or restart: records say who answered
    loss_policy: str = "abort"  # runtime.on_follower_loss
    law: str = "?"
    d_bar_m: float | None = None  # the potential's minimum
    rounds_planned: int | None = None
    duration_s: float | None = None
    mode: str = "?"
    initial_positions_m: np.ndarray | None = None  # (n+1, p): the leader, then the followers, at t = 0
    kernels: str | None = None  # "compiled" or "python"
    pace: float | None = None  # × real time (None: as fast as it goes)

    @property
    def saturation(self) -> bool:
        return self.u_max_N is not None

    @property
    def gains(self) -> bool:
        """α_ij and β_i adapt (law C, or a plugged-in law): the gains views are shown."""
        return self.law not in ("A", "B")

    @property
    def faults(self) -> bool:
        return self.links_impaired or self.saturation or self.outages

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
                raise MonitorError(f"monitor meta: theta_true has shape {theta_arr.shape}, need ({n}, pθ)")
        names = meta.get("param_names")
        p_theta = theta_arr.shape[1] if theta_arr is not None else None
        if names is None:
            names = [f"theta{c}" for c in range(p_theta or 1)]
        names = tuple(str(x) for x in names)
        if p_theta is not None and len(names) != p_theta:
            raise MonitorError(f"monitor meta: {len(names)} param_names for pθ = {p_theta}: {names}")
        imp = meta.get("impairments") or {}
        init = meta.get("initial_positions_m")
        init_arr = None
        if init is not None:
            init_arr = np.asarray(init, dtype=float)
            if init_arr.ndim != 2 or init_arr.shape[0] != n + 1 or not np.isfinite(init_arr).all():
                raise MonitorError(f"monitor meta: initial_positions_m has shape {init_arr.shape}, "
                                   f"need ({n + 1}, p) finite")

        def num(key):
            v = meta.get(key)
            return None if v is None else float(v)

        u_max = imp.get("u_max_N")
        policy = str(imp.get("on_follower_loss") or "abort")
        return cls(
            run_id=str(meta["run_id"]), scenario=str(meta.get("scenario", "?")), n_followers=n,
            sensing_radius_m=R, collision_bound_m=num("collision_bound_m"), theta_true=theta_arr,
            param_names=names, dt_s=num("dt_s"), arrow_time_s=num("arrow_time_s"),
            links_impaired=bool(imp.get("network", False)),
            u_max_N=None if u_max is None else float(u_max),
            outages=policy in ("drift", "restart"), loss_policy=policy, law=str(meta.get("law", "?")),
            d_bar_m=num("d_bar_m"),
            rounds_planned=None if meta.get("rounds_planned") is None else int(meta["rounds_planned"]),
            duration_s=num("duration_s"), mode=str(meta.get("mode", "?")), initial_positions_m=init_arr,
            kernels=None if meta.get("kernels") is None else str(meta["kernels"]),
            pace=num("pace"),
        )


# --------------------------------------------------------------------------- geometry and graph


def to_3d(x: np.ndarray) -> np.ndarray:
    """Coordinates for the 3-D view: the first three generalised coordinates, zero-padded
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
    from itertools import chain

    K = len(neighbours)
    A = np.zeros((K, n, n + 1), dtype=bool)
    if not K:
        return A
    lens = []
    for per_rec in neighbours:
        if len(per_rec) != n:
            raise MonitorError(f"neighbours has {len(per_rec)} lists, need n = {n}")
        lens.extend(len(ids) for ids in per_rec)
    total = sum(lens)
    if total:
        cols = np.fromiter(chain.from_iterable(chain.from_iterable(neighbours)), dtype=np.int64, count=total)
        if cols.min() < 0 or cols.max() > n:
            raise MonitorError(f"neighbour id out of 0..{n}: {sorted(set(cols.tolist()))}")
        rowcol = np.repeat(np.arange(K * n), np.asarray(lens, dtype=np.int64))
        A.reshape(K * n, n + 1)[rowcol, cols] = True
    return A


def lambda_min_h(A: np.ndarray, cache: dict | None = None) -> np.ndarray:
    """λmin(H(t_k)) for each round: (K, n, n+1) -> (K,) (zflock/core/graph.py), one
    eigenvalue problem per distinct graph (the graph changes rarely; ``cache`` keeps the
    values of graphs seen before, a few hundred at most)."""
    K = A.shape[0]
    out = np.empty(K)
    if not K:
        return out
    flat = np.packbits(A.reshape(K, -1), axis=1)
    keys = [row.tobytes() for row in flat]
    cache = {} if cache is None else cache
    todo = {}
    for r, key in enumerate(keys):
        if key not in cache and key not in todo:
            todo[key] = r
    fresh = {}
    if todo:
        rows = np.fromiter(todo.values(), dtype=np.int64, count=len(todo))
        fresh = dict(zip(todo, lambda_min_H_rows(A[rows]).tolist()))
    for r, key in enumerate(keys):
        out[r] = fresh[key] if key in fresh else cache[key]
    if len(cache) + len(fresh) > 512:  # graphs that change every round (lost measurements): keep the newest
        for key in list(cache)[:max(0, len(cache) + len(fresh) - 256)]:
            del cache[key]
    cache.update(fresh)
    return out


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


def dropped_edge_mask(dropped: np.ndarray) -> np.ndarray:
    """(K, n, n+1) lost measurements (follower i did not get its measurement of j) ->
    (K, E) over ``edge_pairs(n)``: an edge whose measurement either side lost."""
    return edge_mask(dropped)


def pair_distances(Q: np.ndarray) -> np.ndarray:
    """(K, m, p) positions -> (K, m, m) distances, through each round's Gram matrix about
    its centroid (a batched matrix product, about 5× faster than the differences at
    m = 65; relative error ≈ 1e-16 · (flock radius / distance)², far below a pixel)."""
    Qc = Q - Q.mean(axis=1, keepdims=True)
    G = np.matmul(Qc, np.swapaxes(Qc, 1, 2))
    sq = np.einsum("kii->ki", G)
    D2 = sq[:, :, None] + sq[:, None, :] - 2.0 * G
    np.maximum(D2, 0.0, out=D2)
    m = Q.shape[1]
    D2[:, np.arange(m), np.arange(m)] = 0.0
    return np.sqrt(D2, out=D2)


def nearest_distances(D: np.ndarray) -> np.ndarray:
    """Each follower's distance to its nearest other agent (the leader included):
    (K, n+1, n+1) -> (K, n) [m]."""
    F = D[:, 1:, :].copy()
    n = F.shape[1]
    F[:, np.arange(n), np.arange(1, n + 1)] = np.inf
    return F.min(axis=2)


def band(x: np.ndarray) -> np.ndarray:
    """Across followers: (K, n) -> (K, 3) max, median, min (NaN-aware: a row of NaN gives NaN)."""
    x = np.asarray(x, dtype=float)
    if x.shape[1] == 0:
        return np.full((x.shape[0], 3), np.nan)
    if not np.isnan(x).any():  # the usual case, without NaN-aware reductions (several times faster)
        return np.stack([x.max(axis=1), np.median(x, axis=1), x.min(axis=1)], axis=1)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows
            return np.stack([np.nanmax(x, axis=1), np.nanmedian(x, axis=1), np.nanmin(x, axis=1)], axis=1)


def pages(count: int, per_page: int = PAGE_SERIES) -> list[tuple[int, int]]:
    """Followers 1..count in pages of at most ``per_page``: [(first, last), ...] (1-based, inclusive)."""
    per_page = max(1, int(per_page))
    return [(a, min(a + per_page - 1, count)) for a in range(1, count + 1, per_page)]


def theta_errors(theta_hat: np.ndarray, theta_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(θ̂_ic − θ_ic)/θ_ic in per cent where θ_ic ≠ 0, else θ̂_ic − θ_ic (the parameter's own
    unit): (K, n, pθ), (n, pθ) -> ((K, n, pθ), relative (n, pθ) bool)."""
    rel = theta_true != 0
    scale = np.where(rel, np.abs(theta_true) / 100.0, 1.0)
    return (theta_hat - theta_true[None]) / scale[None], rel


def follower_colors(n: int) -> np.ndarray:
    """(n, 3) uint8: a fixed palette, golden-ratio hues beyond it."""
    import colorsys

    out = []
    for i in range(n):
        if i < len(FOLLOWER_PALETTE):
            out.append(FOLLOWER_PALETTE[i])
        else:
            h = (i * 0.618033988749895) % 1.0
            r, g, b = colorsys.hsv_to_rgb(h, 0.65, 0.95)
            out.append((int(255 * r), int(255 * g), int(255 * b)))
    return np.asarray(out, dtype=np.uint8)


FOLLOWER_PALETTE = [
    (31, 119, 255), (44, 200, 44), (240, 50, 50), (170, 100, 230), (255, 127, 14),
    (23, 210, 220), (227, 119, 194), (188, 189, 34), (140, 86, 75), (127, 127, 127),
]


def agent_label(a: int) -> str:
    return "leader" if a == 0 else f"F{a}"


def edge_label(a: int, b: int) -> str:
    """'leader–F2', 'F1–F3': lower index first."""
    return f"{agent_label(min(a, b))}–{agent_label(max(a, b))}"


# --------------------------------------------------------------------------- batches


@dataclass
class Batch:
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
    a_rows: np.ndarray
    theta_hat: np.ndarray  # (Ka, n, pθ)
    alpha: np.ndarray  # (Ka, n, n+1)
    beta: np.ndarray  # (Ka, n)
    u_rows: np.ndarray  # rows carrying u
    u: np.ndarray  # (Ku, n, p) commanded
    carried: dict[str, tuple[np.ndarray, np.ndarray]]  # key -> (row index into k, values)
    # fault part (records' optional keys)
    f_rows: np.ndarray
    dropped: np.ndarray  # (Kf, n, n+1) bool
    delivered: np.ndarray  # (Kf, n, n+1) bool
    s_rows: np.ndarray
    saturated: np.ndarray  # (Ks, n) bool
    o_rows: np.ndarray  # rows carrying "answered" (runs with a drift/restart policy)
    answered: np.ndarray  # (Ko, n) bool

    @property
    def ka(self) -> np.ndarray:
        return self.k[self.a_rows]

    @property
    def ta(self) -> np.ndarray:
        return self.t[self.a_rows]


_STATE_KEYS = ("q", "qd", "q0", "qd0")
_AGENT_KEYS = ("theta_hat", "alpha", "beta")
_FAULT_SHAPES = {"dropped": lambda n: (n, n + 1), "delivered": lambda n: (n, n + 1), "saturated": lambda n: (n,),
                 "answered": lambda n: (n,)}
CARRIED = ("velocity_error", "min_distance", "lambda_min_H", "lyapunov")
"""Values a record may carry itself (e.g. from zflock.analysis.metrics); a carried value wins
over the one computed here."""


def record_problem(r: dict, n: int) -> str | None:
    """Why the monitor cannot log record ``r`` (n followers), or None."""
    miss = [key for key in ("k", "t", *_STATE_KEYS) if r.get(key) is None]
    if miss:
        return f"record k={r.get('k')} lacks {', '.join(miss)}"
    q, q0 = np.shape(r["q"]), np.shape(r["q0"])
    if len(q) != 2 or q[0] != n or np.shape(r["qd"]) != q or q0 != (q[1],) or np.shape(r["qd0"]) != q0:
        return (f"record k={r['k']}: q {q}, qd {np.shape(r['qd'])}, q0 {q0}, qd0 {np.shape(r['qd0'])}; "
                f"need ({n}, p), ({n}, p), (p,), (p,)")
    if r.get("u") is not None and np.shape(r["u"]) != q:
        return f"record k={r['k']}: u {np.shape(r['u'])}, need {q}"
    for key, shape in _FAULT_SHAPES.items():
        if r.get(key) is not None and np.shape(r[key]) != shape(n):
            return f"record k={r['k']}: {key} {np.shape(r[key])}, need {shape(n)}"
    if (r.get("dropped") is None) != (r.get("delivered") is None):
        return f"record k={r['k']}: dropped and delivered come together"
    return None


def stack(records: list[dict], n: int) -> Batch:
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

    def rows(pred) -> np.ndarray:
        return np.asarray([i for i, r in enumerate(recs) if pred(r)], dtype=np.int64)

    nb_rows = rows(lambda r: r.get("neighbours") is not None)
    A_nb = adjacency_from_neighbours([recs[i]["neighbours"] for i in nb_rows], n)
    a_rows = rows(lambda r: all(r.get(key) is not None for key in _AGENT_KEYS))
    if a_rows.size:
        theta_hat = np.stack([np.asarray(recs[i]["theta_hat"], dtype=float).reshape(n, -1) for i in a_rows])
        alpha = np.stack([np.asarray(recs[i]["alpha"], dtype=float).reshape(n, n + 1) for i in a_rows])
        beta = np.stack([np.asarray(recs[i]["beta"], dtype=float).reshape(n) for i in a_rows])
    else:
        theta_hat, alpha, beta = np.zeros((0, n, 1)), np.zeros((0, n, n + 1)), np.zeros((0, n))
    u_rows = rows(lambda r: r.get("u") is not None)
    u = (np.stack([np.asarray(recs[i]["u"], dtype=float) for i in u_rows]) if u_rows.size
         else np.zeros((0,) + q.shape[1:]))
    carried: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for key in CARRIED:
        idx = rows(lambda r, key=key: r.get(key) is not None)
        if idx.size:
            carried[key] = (idx, np.stack([np.asarray(recs[i][key], dtype=float) for i in idx]))
    f_rows = rows(lambda r: r.get("dropped") is not None)
    s_rows = rows(lambda r: r.get("saturated") is not None)
    o_rows = rows(lambda r: r.get("answered") is not None)

    def bools(key, rws, shape):
        return (np.stack([np.asarray(recs[i][key], dtype=bool) for i in rws]) if rws.size
                else np.zeros((0,) + shape, dtype=bool))

    return Batch(k=k, t=t, q=q, qd=qd, q0=q0, qd0=qd0, nb_rows=nb_rows, A_nb=A_nb, final=final,
                 a_rows=a_rows, theta_hat=theta_hat, alpha=alpha, beta=beta, u_rows=u_rows, u=u,
                 carried=carried,
                 f_rows=f_rows, dropped=bools("dropped", f_rows, (n, n + 1)),
                 delivered=bools("delivered", f_rows, (n, n + 1)),
                 s_rows=s_rows, saturated=bools("saturated", s_rows, (n,)),
                 o_rows=o_rows, answered=bools("answered", o_rows, (n,)))


@dataclass
class Derived:
    """A batch's derived per-round quantities (K rows unless said)."""

    P: np.ndarray  # (K, n+1, 3) positions for the 3-D view
    V: np.ndarray  # (K, n+1, 3) velocities
    D: np.ndarray  # (K, n+1, n+1) pair distances
    A: np.ndarray  # (K, n, n+1) adjacency (a record's own neighbour lists win)
    E: np.ndarray  # (K, E) edge mask over edge_pairs(n)
    lam: np.ndarray  # (K,) λmin(H)
    verr: np.ndarray  # (K, n) ||q̇_i − q̇_0||
    dmin: np.ndarray  # (K,) min pair distance
    nearest: np.ndarray  # (K, n) each follower's nearest-agent distance
    lyapunov: tuple[np.ndarray, np.ndarray] | None  # (rows, V) where carried


def derive(b: Batch, R: float, lam_cache: dict | None = None) -> Derived:
    Q = agent_positions(b.q0, b.q)
    P = to_3d(Q)
    V = to_3d(agent_positions(b.qd0, b.qd))
    D = pair_distances(Q)
    A = adjacency_from_positions(D, R)
    if b.nb_rows.size:
        A[b.nb_rows] = b.A_nb
    lam = lambda_min_h(A, lam_cache)
    verr = velocity_errors(b.qd, b.qd0)
    dmin = min_pair_distance(D)
    for key, arr in (("velocity_error", verr), ("min_distance", dmin), ("lambda_min_H", lam)):
        if key in b.carried:
            rows_c, vals = b.carried[key]
            arr[rows_c] = vals.reshape(arr[rows_c].shape)
    lyap = None
    if "lyapunov" in b.carried:
        rows_c, vals = b.carried["lyapunov"]
        lyap = (rows_c, vals.reshape(-1))
    return Derived(P=P, V=V, D=D, A=A, E=edge_mask(A), lam=lam, verr=verr, dmin=dmin,
                   nearest=nearest_distances(D), lyapunov=lyap)


def alpha_summary(alpha: np.ndarray, ever: np.ndarray) -> np.ndarray:
    """max and mean of α_ij over the pairs (i, j) that have ever been neighbours (``ever``
    (n, n+1) bool): (Ka, n, n+1) -> (Ka, 2); NaN while there is none."""
    if not ever.any():
        return np.full((alpha.shape[0], 2), np.nan)
    vals = alpha[:, ever]
    return np.stack([vals.max(axis=1), vals.mean(axis=1)], axis=1)


def alpha_heat(alpha_row: np.ndarray) -> np.ndarray:
    """One round's α (n, n+1) as the heat map's (n+1, n+1) matrix: row i = follower i,
    column j = agent j (0 = the leader); row 0 (the leader adapts nothing) and the
    diagonal (no self-gain) are NaN."""
    n = alpha_row.shape[0]
    M = np.full((n + 1, n + 1), np.nan, dtype=np.float32)
    M[1:, :] = alpha_row
    M[np.arange(1, n + 1), np.arange(1, n + 1)] = np.nan
    return M


def run_starts(now: np.ndarray, last: np.ndarray | None) -> np.ndarray:
    """Where a run of True begins, row by row: (K, ...) bool and the row before the batch
    -> argwhere indices [row, index...]."""
    prev = np.concatenate([(last if last is not None else np.zeros_like(now[0]))[None], now[:-1]])
    return np.argwhere(now & ~prev)
