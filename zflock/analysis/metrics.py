"""Figures of merit computed from a run's logged arrays (zflock/store/ layout).

* velocity error          e_i(t_k) = ||q̇_i − q̇_0||                         [m/s]
* minimum pair distance   min over all agent pairs (leader included)          [m]
* edges                   Ḡ(0), and edges added / lost relative to Ḡ(0), as [j, i]
                          pairs ("i hears j"; 0 = leader; follower pairs j < i)
* λmin(H(t_k))            H = L_F + Λ (zflock/core/graph.py)
* Lyapunov function       V = V1 + ½ Σ ṽ_iᵀ ṽ_i + V2       (lyp-fnc-cons-vel)
      V1 = ½ Σ s_iᵀ M_i s_i + ½ Σ θ̃_iᵀ Γ_i⁻¹ θ̃_i            (V-1-fnc)
      V2 = ½ Σ_{i,j≥1, j≠i} V_ij + Σ_i V_i0                   (V2-fnc)
  from true values: s_i = q̇_i − v_i, ṽ_i = v_i − q̇_0, θ̃_i = θ_i − θ̂_i, each pair's
  potential family fixed by its distance at t = 0.  For law C the proof adds V3 (gain
  errors against unknown bounds ᾱ, β̄); it is not included here.
"""
from __future__ import annotations

import numpy as np

from zflock.core.graph import edge_set, lambda_min_H, pair_distances
from zflock.core.scenario import Scenario


# Per-round series on stacked arrays (K rounds), shared with the live monitor.

def agent_positions(q0: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Stack leader and followers: (K, p), (K, n, p) -> (K, n+1, p), index = agent id."""
    return np.concatenate([q0[:, None, :], q], axis=1)


def pair_distances_of(P: np.ndarray) -> np.ndarray:
    """(K, m, p) -> (K, m, m) Euclidean distances between all agents."""
    d = P[:, :, None, :] - P[:, None, :, :]
    return np.sqrt(np.einsum("kijp,kijp->kij", d, d))


def min_pair_distance(D: np.ndarray) -> np.ndarray:
    """min over 0 <= a < b <= n of D[:, a, b]: (K, m, m) -> (K,)."""
    iu = np.triu_indices(D.shape[1], k=1)
    return D[:, iu[0], iu[1]].min(axis=1)


def velocity_errors(qd: np.ndarray, qd0: np.ndarray) -> np.ndarray:
    """||q̇_i − q̇_0||: (K, n, p), (K, p) -> (K, n)."""
    return np.linalg.norm(qd - qd0[:, None, :], axis=-1)


def velocity_error(arrays: dict) -> np.ndarray:
    """(K+1, n) ||q̇_i − q̇_0||."""
    return velocity_errors(arrays["qd"], arrays["qd0"])


def pair_distance_series(arrays: dict) -> np.ndarray:
    """(K+1, n+1, n+1) distances, node index = agent id (0 = leader)."""
    return pair_distances_of(agent_positions(arrays["q0"], arrays["q"]))


def min_distance_series(arrays: dict) -> np.ndarray:
    return min_pair_distance(pair_distance_series(arrays))


def edge_changes(adjacency: np.ndarray) -> tuple[list, list, list, list]:
    """(initial, added, lost, events) from adjacency (K+1, n, n+1).  ``events`` lists
    (round, "added"|"lost", [j, i]) in order."""
    e0 = edge_set(adjacency[0])
    added: set = set()
    lost: set = set()
    events = []
    prev = e0
    for k in range(1, adjacency.shape[0]):
        cur = edge_set(adjacency[k])
        if cur != prev:
            for e in sorted(cur - prev):
                events.append((k, "added", list(e)))
            for e in sorted(prev - cur):
                events.append((k, "lost", list(e)))
            added |= cur - e0
            lost |= e0 - cur
            prev = cur
    as_list = lambda es: [list(e) for e in sorted(es)]  # noqa: E731
    return as_list(e0), as_list(added), as_list(lost), events


def lambda_min_series(adjacency: np.ndarray) -> np.ndarray:
    # H changes only when the graph does: compute once per distinct graph
    out = np.empty(adjacency.shape[0])
    last_key, last_val = None, 0.0
    for k in range(adjacency.shape[0]):
        key = adjacency[k].tobytes()
        if key != last_key:
            last_key, last_val = key, lambda_min_H(adjacency[k])
        out[k] = last_val
    return out


def initial_pairs(q0_followers: np.ndarray, q0_leader: np.ndarray, R: float) -> np.ndarray:
    """(n+1, n+1) bool: which pairs were within R at t = 0 (fixes each pair's potential family)."""
    return pair_distances(q0_followers, q0_leader) < R


def lyapunov(q, qd, qd0, q0, v, theta_hat, sc: Scenario, initial: np.ndarray) -> np.ndarray:
    """V at K instants from arrays with a leading K axis (q (K,n,p), qd0 (K,p), ...)."""
    K = q.shape[0]
    theta = np.vstack([f.theta for f in sc.followers])  # (n, pθ)
    Gamma_inv = np.stack([np.linalg.inv(f.Gamma) for f in sc.followers])  # (n, pθ, pθ)
    s = qd - v
    M = sc.model.inertia(q, np.broadcast_to(theta, (K,) + theta.shape))  # (K, n, p, p)
    V1 = 0.5 * np.einsum("kni,knij,knj->k", s, M, s)
    tt = theta[None] - theta_hat
    V1 += 0.5 * np.einsum("kni,nij,knj->k", tt, Gamma_inv, tt)
    vt = v - qd0[:, None, :]
    Vv = 0.5 * np.einsum("kni,kni->k", vt, vt)
    d = pair_distance_series({"q": q, "q0": q0})
    n = q.shape[1]
    a, b = _v2_pairs(n)
    # V2 = Σ_i V_i0 + ½ Σ_i Σ_j V_ij: each pair once, leader pair of i then i's pairs j > i,
    # accumulated in that order (a running sum, as a loop over the pairs would)
    vals = sc.potential.value(d[:, a, b], initial[a, b])
    V2 = np.cumsum(vals, axis=1)[:, -1] if vals.shape[1] else np.zeros(K)
    return V1 + Vv + V2


def _v2_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Agent index pairs of V2 in the order they are summed: (i, 0), (i, i+1) … (i, n), i = 1..n."""
    a, b = [], []
    for i in range(1, n + 1):
        a.append(i)
        b.append(0)
        a.extend([i] * (n - i))
        b.extend(range(i + 1, n + 1))
    return np.asarray(a, dtype=np.int64), np.asarray(b, dtype=np.int64)


def lyapunov_rows(q, qd, qd0, q0, v, theta_hat, sc: Scenario, initial: np.ndarray) -> np.ndarray:
    """``lyapunov`` over K rows, ``distance_rows`` at a time (its pair distances take
    (K, n+1, n+1, p) floats): the same values in bounded memory."""
    step = distance_rows(q.shape[1], q.shape[2])
    if q.shape[0] <= step:
        return lyapunov(q, qd, qd0, q0, v, theta_hat, sc, initial)
    return np.concatenate([lyapunov(q[s:s + step], qd[s:s + step], qd0[s:s + step], q0[s:s + step],
                                    v[s:s + step], theta_hat[s:s + step], sc, initial)
                           for s in range(0, q.shape[0], step)])


def lyapunov_series(arrays: dict, sc: Scenario) -> np.ndarray:
    """V(t_k) for k = 0..K−1 (rounds with controller states), from true values."""
    K = arrays["u"].shape[0]
    initial = initial_pairs(arrays["q"][0], arrays["q0"][0], sc.sensing_radius_m)
    return lyapunov(arrays["q"][:K], arrays["qd"][:K], arrays["qd0"][:K], arrays["q0"][:K], arrays["v"][:K],
                    arrays["theta_hat"][:K], sc, initial)


class LyapunovTracker:
    """V for records as they stream in (the live monitor): the pair families come from
    the scenario's initial positions, so any batch can be evaluated on its own."""

    def __init__(self, sc: Scenario, every: int = 1):
        self.sc = sc
        self.every = max(1, int(every))
        self.initial = initial_pairs(np.vstack([f.q0_m for f in sc.followers]), sc.leader.q0_m, sc.sensing_radius_m)

    def annotate(self, records: list[dict]) -> list[dict]:
        """Add ``lyapunov`` to every record that carries controller states (to every
        ``every``-th round's: V costs O(n²) a round)."""
        rows = [r for r in records if not r.get("final") and int(r["k"]) % self.every == 0]
        if rows:
            st = lambda key: np.stack([np.asarray(r[key]) for r in rows])  # noqa: E731
            V = lyapunov(st("q"), st("qd"), st("qd0"), st("q0"), st("v"), st("theta_hat"), self.sc, self.initial)
            for r, value in zip(rows, V):
                r["lyapunov"] = float(value)
        return records


THEOREMS = {"A": "Theorem 1", "B": "Theorem 2", "C": "Theorem 3"}
"""The paper's theorem for each law (law A: constant-velocity leader; B: varying velocity,
gain α; C: fully distributed, adaptive gains)."""


def _some(items: list, shown: int = 4) -> str:
    """'a, b, c' or 'a, b, c, d and 7 more'."""
    items = [str(x) for x in items]
    if len(items) <= shown:
        return ", ".join(items)
    return f"{', '.join(items[:shown])} and {len(items) - shown} more"


def _agent(a: int) -> str:
    return "the leader" if a == 0 else f"follower {a}"


def distance_rows(n: int, p: int, target_bytes: int = 8 << 20) -> int:
    """Rows of positions whose pair distances (and their (K, m, m, p) differences) fit in
    about ``target_bytes``: how finely a block is cut before ``pair_distances_of``."""
    m = n + 1
    return max(1, target_bytes // (8 * m * m * (p + 1)))


MAX_EDGE_EVENTS = 200  # edge events listed in the summary (all are counted)

SUMMARY_ROW_KEYS = ("k", "q", "qd", "q0", "qd0", "adjacency")
SUMMARY_CONTROL_KEYS = ("v", "theta_hat", "alpha", "beta")


class GraphSummariser:
    """The graph's part of the summary, row after row of adjacency: Ḡ(0), the edges added
    and lost since, the edge events (the first ``MAX_EDGE_EVENTS``, all counted), and
    λmin(H) at t = 0 and its minimum (computed once per distinct graph)."""

    def __init__(self) -> None:
        self.e0: set | None = None  # the edges of the first row
        self.prev_edges: set | None = None
        self.prev_key: bytes | None = None  # the adjacency bytes of the last row whose edges were taken
        self.added: set = set()
        self.lost: set = set()
        self.events: list = []
        self.events_total = 0
        self.lam0 = None
        self.lam_min = np.inf
        self.lam_key: bytes | None = None  # the adjacency bytes λmin(H) = lam_val is of
        self.lam_val = 0.0

    def feed(self, ks: np.ndarray, adj: np.ndarray) -> None:
        """Rows of adjacency ``adj`` (K, n, n+1) at rounds ``ks``, in round order."""
        for r in range(len(ks)):
            key = adj[r].tobytes()
            if key != self.lam_key:
                self.lam_key, self.lam_val = key, lambda_min_H(adj[r])
            if self.lam0 is None:
                self.lam0 = self.lam_val
            self.lam_min = min(self.lam_min, self.lam_val)
            if self.e0 is None:
                self.e0 = self.prev_edges = edge_set(adj[r])
                self.prev_key = key
                continue
            if key == self.prev_key:
                continue
            self.prev_key = key
            cur = edge_set(adj[r])
            if cur != self.prev_edges:
                k = int(ks[r])
                for kind, es in (("added", sorted(cur - self.prev_edges)), ("lost", sorted(self.prev_edges - cur))):
                    for e in es:
                        self.events_total += 1
                        if len(self.events) < MAX_EDGE_EVENTS:
                            self.events.append([k, kind, list(e)])
                self.added |= cur - self.e0
                self.lost |= self.e0 - cur
                self.prev_edges = cur

    def result(self) -> dict:
        def as_list(es):
            return [list(e) for e in sorted(es)]

        return {
            "edges_initial": as_list(self.e0),
            "edges_added": as_list(self.added),
            "edges_lost": as_list(self.lost),
            "edge_events": list(self.events),
            "edge_events_total": self.events_total,
            "lambda_min_H0": float(self.lam0),
            "lambda_min_H_min": float(self.lam_min),
        }


class RunSummariser:
    """The summary's figures of merit from a run's rows as they stream by, block after
    block (``feed``), then the final record (``feed_final``): memory does not depend on
    the number of rounds.  The numbers are those of the full-array functions above on
    the same rows (velocity error, min distance, edge changes, λmin(H), V), with every
    "round" reported as the stored round k.

    Rows of state (t_k, k = 0..K, the final record included) feed the state metrics;
    rows with controller states (k < K) feed V and the final estimates.  ``initial``
    (which pairs were within R at t = 0, fixing each pair's potential family) comes from
    the first row, as ``lyapunov_series`` takes it.  The graph's figures are a
    ``GraphSummariser``'s."""

    def __init__(self, sc: Scenario):
        self.sc = sc
        self.rows = 0
        self.control_rows = 0
        self._ve_last = None
        self._dmin = np.inf
        self._dmin_k = None
        self._graph = GraphSummariser()
        self._initial = None
        self._V0 = None
        self._V_last = None
        self._V_runmin = np.inf
        self._V_max_increase = -np.inf
        self._last_controls: dict | None = None

    def feed(self, block: dict, controls: bool = True) -> None:
        """Rows of ``k, q, qd, q0, qd0, adjacency`` (and with ``controls`` also ``v,
        theta_hat, alpha, beta``), in round order."""
        K = len(block["k"])
        if K == 0:
            return
        q, qd, q0, qd0 = (np.asarray(block[x], dtype=float) for x in ("q", "qd", "q0", "qd0"))
        ks = np.asarray(block["k"], dtype=np.int64)
        adj = np.asarray(block["adjacency"], dtype=bool)
        if self._initial is None:
            self._initial = initial_pairs(q[0], q0[0], self.sc.sensing_radius_m)
        self._ve_last = velocity_errors(qd[-1:], qd0[-1:])[0]
        step = distance_rows(q.shape[1], q.shape[2])
        for s in range(0, K, step):
            dmin = min_pair_distance(pair_distances_of(agent_positions(q0[s:s + step], q[s:s + step])))
            i = int(np.argmin(dmin))
            if dmin[i] < self._dmin:  # strictly less: the first round of the minimum, as np.argmin
                self._dmin, self._dmin_k = float(dmin[i]), int(ks[s + i])
        self._graph.feed(ks, adj)
        self.rows += K
        if controls:
            self._feed_controls(block, q, qd, q0, qd0)

    def _feed_controls(self, block, q, qd, q0, qd0) -> None:
        v = np.asarray(block["v"], dtype=float)
        th = np.asarray(block["theta_hat"], dtype=float)
        V = lyapunov_rows(q, qd, qd0, q0, v, th, self.sc, self._initial)
        if self._V0 is None:
            self._V0 = float(V[0])
        self._V_last = float(V[-1])
        cm = np.minimum.accumulate(np.concatenate([[self._V_runmin], V]))[1:]
        self._V_runmin = float(cm[-1])
        self._V_max_increase = max(self._V_max_increase, float(np.max(V - cm)))
        self._last_controls = {x: np.asarray(block[x][-1]) for x in SUMMARY_CONTROL_KEYS}
        self.control_rows += len(V)

    def feed_final(self, final: dict) -> None:
        """The final record's state (one row: ``k, q, qd, q0, qd0, adjacency``)."""
        self.feed({x: np.asarray(final[x])[None] for x in SUMMARY_ROW_KEYS}, controls=False)

    def result(self) -> dict:
        """The summary's metrics (only those the rows fed allow)."""
        out: dict = {}
        if self.rows:
            out.update({
                "final_velocity_error": float(self._ve_last.max()),
                "final_velocity_error_per_follower": self._ve_last.tolist(),
                "min_distance": self._dmin,
                "min_distance_round": self._dmin_k,
                "collision": bool(self._dmin <= self.sc.collision_distance_m),
            })
            out.update(self._graph.result())
        if self.control_rows:
            last = self._last_controls
            out["lyapunov_initial"] = self._V0
            out["lyapunov_final"] = self._V_last
            out["lyapunov_max_increase"] = self._V_max_increase
            out["theta_hat_final"] = last["theta_hat"].tolist()
            if self.sc.law.kind == "C":
                out["beta_final"] = last["beta"].tolist()
                out["alpha_max_final"] = float(last["alpha"].max())
        return out


def graph_check(sc: Scenario) -> dict:
    """Ḡ(0), λmin(H(0)), leader reachability, the closest pair and Theorem 2's gain bound
    at t = 0, and (``assumptions``) which assumptions of the theorem for the scenario's law
    hold.  Theorem 2's bound is reported for law B only, the law whose gain α it bounds."""
    from leader.trajectories import leader_params_from_scenario, max_accel_norm
    from zflock.core.graph import adjacency, unreached_followers

    q = np.vstack([f.q0_m for f in sc.followers])
    A = adjacency(q, sc.leader.q0_m, sc.sensing_radius_m)
    lam = lambda_min_H(A)
    acc = max_accel_norm(leader_params_from_scenario(sc), sc.duration_s)
    sigma_l = float(np.sqrt(sc.n_followers) * acc)
    bound = max(sigma_l, sigma_l / np.sqrt(lam)) if lam > 1e-12 else float("inf")
    d = pair_distances(q, sc.leader.q0_m)
    iu = np.triu_indices(d.shape[0], 1)
    unreached = unreached_followers(A)
    close = [(int(a), int(b), float(d[a, b])) for a, b in zip(*iu) if d[a, b] <= sc.collision_distance_m]
    close.sort(key=lambda x: x[2])
    chk = {
        "edges_initial": [list(e) for e in sorted(edge_set(A))],
        "lambda_min_H0": lam,
        "leader_reaches_all": not unreached,
        "followers_unreached": unreached,
        "min_distance_m": float(d[iu].min()),
        "pairs_within_collision_distance": [[a, b, dist] for a, b, dist in close],
        "leader_max_accel_m_s2": acc,
        "sigma_l": sigma_l,
    }
    if sc.law.kind == "B":
        chk.update({"theorem2_alpha_bound": float(bound), "alpha": sc.law.alpha,
                    "alpha_satisfies_theorem2": bool(sc.law.alpha > bound)})
    chk["assumptions"] = _assumptions(sc, chk, acc)
    return chk


def _assumptions(sc: Scenario, chk: dict, leader_accel: float) -> dict:
    """``{"theorem", "holds": {name: bool}, "warnings": [one line per broken assumption]}``;
    a plugged-in law has no theorem of the paper (theorem None, nothing checked)."""
    if not sc.law.builtin:
        return {"theorem": None, "holds": {}, "warnings": []}
    theorem = f"{THEOREMS[sc.law.kind]} (law {sc.law.kind})"
    holds: dict[str, bool] = {}
    warnings: list[str] = []

    def check(name: str, ok: bool, text: str) -> None:
        holds[name] = bool(ok)
        if not ok:
            warnings.append(f"{theorem} assumes {text}")

    unreached = chk["followers_unreached"]
    check("leader_reaches_all", not unreached,
          "a directed path from the leader to every follower in Ḡ(0), but "
          f"{'follower' if len(unreached) == 1 else 'followers'} {_some(unreached)} "
          f"{'is' if len(unreached) == 1 else 'are'} out of range of every agent the leader reaches "
          f"(graph.sensing_radius_m = {sc.sensing_radius_m:g} m)")
    close = chk["pairs_within_collision_distance"]
    pairs = [f"{_agent(a)} and {_agent(b)} start {dist:.3g} m apart" for a, b, dist in close]
    check("no_collision_at_t0", not close,
          f"no collision at t = 0, but {_some(pairs, 3)} "
          f"(graph.collision_distance_m = {sc.collision_distance_m:g} m)")
    check("model_satisfies_P2", sc.model.satisfies_p2,
          f"property P2 (Ṁ − 2C skew-symmetric), which model '{sc.model.name}' does not have")
    if sc.law.kind == "A":
        check("leader_constant_velocity", leader_accel == 0.0,
              f"a constant-velocity leader, but leader '{sc.leader.kind}' accelerates "
              f"(sup ||q̈_0|| = {leader_accel:.3g} m/s²; laws B and C allow it)")
    if sc.law.kind == "B":
        check("alpha_above_theorem2_bound", chk["alpha_satisfies_theorem2"],
              f"law.alpha > max{{σ_l, σ_l/√λmin(H(0))}} = {chk['theorem2_alpha_bound']:.4g}, "
              f"but law.alpha = {sc.law.alpha:g}")
    return {"theorem": theorem, "holds": holds, "warnings": warnings}


def theorem_assumptions(sc: Scenario) -> dict:
    """Which assumptions of the theorem for ``sc``'s law hold at t = 0 (``graph_check``):
    ``{"theorem": "Theorem 2 (law B)", "holds": {name: bool}, "warnings": [str]}``, one
    warning line per broken assumption (the run prints them and summary.json keeps them)."""
    return graph_check(sc)["assumptions"]
