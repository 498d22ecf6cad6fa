"""The proximity graph Ḡ(t) of the paper (§II-B) and the quantities built on it.

Nodes: 0 = leader, 1..n = followers.  Followers i, j are neighbours iff ||q_i − q_j|| < R
(undirected); the leader is a neighbour of follower i iff ||q_i − q_0|| < R (directed:
the leader never listens).  a_ij ∈ {0, 1}.

    adjacency A     (n, n+1) boolean: A[i−1, j] = a_ij, column 0 = leader
    L_F             Laplacian of the follower graph G_F
    Λ               diag(a_10 … a_n0)
    H = L_F + Λ     the leader-follower topology matrix; H > 0 iff the leader has a
                    directed path to every follower (Lemma 1)

Neighbour search: the compiled kernels' (cells of side R, or every pair for small
flocks: zflock/core/kernels.py), else scipy's cKDTree (``query_pairs``, which is ≤ r;
pairs at exactly d = R are then dropped to keep the strict inequality of the paper).
"""
from __future__ import annotations

import numpy as np

from zflock.core import kernels

# scipy is imported where it is used: the plant process needs only the dense path for
# small flocks, and importing scipy costs it ~35 MB and start-up time.


def adjacency(q_followers: np.ndarray, q_leader: np.ndarray, R: float) -> np.ndarray:
    """A (n, n+1) bool with A[i−1, j] = a_ij (j = 0 is the leader).

    With the compiled kernels this is their neighbour search (the one the plant's
    measurements use: zflock/core/kernels.py ``neighbour_csr``), else numpy's pairwise
    distances for small flocks and scipy's cKDTree for larger ones."""
    n = q_followers.shape[0]
    if kernels.AVAILABLE:
        q = np.ascontiguousarray(q_followers, dtype=np.float64)
        q0 = np.ascontiguousarray(q_leader, dtype=np.float64).reshape(-1)
        offsets, cols, _, _ = kernels.neighbour_csr(q, q, q0, q0, R)
        A = np.zeros((n, n + 1), dtype=bool)
        A[np.repeat(np.arange(n), np.diff(offsets)), cols] = True
        return A
    return adjacency_numpy(q_followers, q_leader, R)


def adjacency_numpy(q_followers: np.ndarray, q_leader: np.ndarray, R: float) -> np.ndarray:
    """``adjacency`` without the compiled kernels (the oracle of their neighbour search)."""
    n = q_followers.shape[0]
    pts = np.vstack([q_leader[None, :], q_followers])  # node index = agent id
    A = np.zeros((n + 1, n + 1), dtype=bool)
    if n + 1 <= 32:
        diff = pts[:, None, :] - pts[None, :, :]
        d = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
        A = d < R
        np.fill_diagonal(A, False)
    else:
        from scipy.spatial import cKDTree

        pairs = cKDTree(pts).query_pairs(R, output_type="ndarray")
        if pairs.size:
            d = np.linalg.norm(pts[pairs[:, 0]] - pts[pairs[:, 1]], axis=1)
            pairs = pairs[d < R]
            A[pairs[:, 0], pairs[:, 1]] = True
            A[pairs[:, 1], pairs[:, 0]] = True
    return A[1:, :]  # drop the leader's row: it has no neighbours


def neighbour_lists(A: np.ndarray) -> list[np.ndarray]:
    """Sorted neighbour ids (0 = leader) of each follower, from A (n, n+1)."""
    return [np.flatnonzero(row) for row in A]


def edge_set(A: np.ndarray) -> set[tuple[int, int]]:
    """Edges as (j, i) pairs meaning "i hears j": leader edges (0, i), follower edges with
    j < i listed once."""
    edges = set()
    for i0, row in enumerate(A):
        i = i0 + 1
        for j in np.flatnonzero(row):
            if j == 0 or j < i:
                edges.add((int(j), i))
    return edges


def topology_matrices(A: np.ndarray) -> np.ndarray:
    """H = L_F + Λ for each of K graphs: (K, n, n+1) adjacency -> (K, n, n).  The follower
    block is taken as undirected (a pair is an edge when either side lists the other), as
    Ḡ is; a graph whose measurements were lost one way (impaired links) is read the same."""
    A = np.asarray(A, dtype=bool)
    AF = A[:, :, 1:].astype(float)
    AF = np.maximum(AF, np.swapaxes(AF, 1, 2))
    n = AF.shape[1]
    diag = np.arange(n)
    AF[:, diag, diag] = 0.0  # no follower is its own neighbour
    H = -AF
    H[:, diag, diag] = AF.sum(axis=2) + A[:, :, 0]
    return H


def lambda_min_H_rows(A: np.ndarray) -> np.ndarray:
    """λmin(H(t_k)) for each of K graphs: (K, n, n+1) -> (K,)."""
    return np.linalg.eigvalsh(topology_matrices(A))[:, 0]


def topology_matrix(A: np.ndarray) -> np.ndarray:
    """H = L_F + Λ (n × n) of one graph (``topology_matrices`` of one)."""
    return topology_matrices(np.asarray(A)[None])[0]


def lambda_min_H(A: np.ndarray) -> float:
    return float(lambda_min_H_rows(np.asarray(A)[None])[0])


def unreached_followers(A: np.ndarray) -> list[int]:
    """Ids of the followers the leader has no directed path to in Ḡ (sorted)."""
    from scipy.sparse.csgraph import breadth_first_order

    n = A.shape[0]
    M = np.zeros((n + 1, n + 1), dtype=bool)
    M[1:, :] = A  # M[i, j]: i hears j
    order = breadth_first_order(M.T.astype(np.int8), 0, directed=True, return_predecessors=False)
    return sorted(set(range(1, n + 1)) - {int(x) for x in order})


def leader_reaches_all(A: np.ndarray) -> bool:
    """Whether the leader has a directed path to every follower in Ḡ."""
    return not unreached_followers(A)


def pair_distances(q_followers: np.ndarray, q_leader: np.ndarray) -> np.ndarray:
    """(n+1, n+1) distances between all agents, node index = agent id."""
    pts = np.vstack([q_leader[None, :], q_followers])
    diff = pts[:, None, :] - pts[None, :, :]
    return np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
