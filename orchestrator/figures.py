"""The paper's figures (Figs. 1–6 style) as PNG, from a run's arrays.

* ``trajectories.png``: the leader (square) and followers (circles) in the x–y plane of
  the LVLH frame, their tracks, and the proximity-graph edges at a few instants (leader
  edges as arrows, follower edges as lines, edges added since t = 0 in another colour),
  plus a 3-D view.
* ``velocity_errors.png``: components of q̇_i − q̇_0 and ||q̇_i − q̇_0|| against time.
* ``distances.png``: every pair's distance against time with R, d̄ and the collision bound.
* ``adaptation.png``: θ̂_i against the true θ_i, α_ij and β_i (law C), λmin(H), V.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from orchestrator import metrics  # noqa: E402
from zflock.core.graph import edge_set  # noqa: E402
from zflock.core.scenario import Scenario  # noqa: E402

COLOURS = plt.rcParams["axes.prop_cycle"].by_key()["color"]


def _c(i: int) -> str:
    return COLOURS[(i - 1) % len(COLOURS)]


def trajectories(arrays: dict, sc: Scenario, path: Path) -> None:
    q, q0, adj = arrays["q"], arrays["q0"], arrays["adjacency"]
    n = q.shape[1]
    e0 = edge_set(adj[0])
    fig = plt.figure(figsize=(13, 6))
    ax = fig.add_subplot(1, 2, 1)
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    ax.plot(q0[:, 0], q0[:, 1], "k-", lw=1, label="leader")
    ax3.plot(q0[:, 0], q0[:, 1], q0[:, 2], "k-", lw=1)
    for i in range(n):
        ax.plot(q[:, i, 0], q[:, i, 1], "-", color=_c(i + 1), lw=1, label=f"follower {i + 1}")
        ax3.plot(q[:, i, 0], q[:, i, 1], q[:, i, 2], "-", color=_c(i + 1), lw=1)
    snaps = sorted(set(np.linspace(0, q.shape[0] - 1, 4).astype(int)))
    for k in snaps:
        pts = np.vstack([q0[k][None], q[k]])
        ax.plot(*pts[0, :2], "ks", ms=7)
        for i in range(n):
            ax.plot(*pts[i + 1, :2], "o", color=_c(i + 1), ms=6)
        for j, i in edge_set(adj[k]):
            style = dict(color="0.45", lw=0.8) if (j, i) in e0 else dict(color="tab:red", lw=1.2, ls="--")
            if j == 0:
                ax.annotate("", xy=pts[i, :2], xytext=pts[0, :2], arrowprops=dict(arrowstyle="->", **style))
            else:
                ax.plot([pts[i, 0], pts[j, 0]], [pts[i, 1], pts[j, 1]], **style)
        ax.annotate(f"t={arrays['t'][k]:.0f}s", pts[0, :2], textcoords="offset points", xytext=(6, 6), fontsize=7)
    ax.plot([], [], color="0.45", lw=0.8, label="edge of Ḡ(0)")
    ax.plot([], [], color="tab:red", lw=1.2, ls="--", label="edge added")
    ax.set_xlabel("x (radial) [m]")
    ax.set_ylabel("y (along-track) [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=7, loc="best")
    ax.set_title(f"{sc.name}: trajectories and proximity graph")
    ax3.set_xlabel("x [m]")
    ax3.set_ylabel("y [m]")
    ax3.set_zlabel("z [m]")
    ax3.set_title("3-D")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def velocity_errors(arrays: dict, sc: Scenario, path: Path) -> None:
    t = arrays["t"]
    err = arrays["qd"] - arrays["qd0"][:, None, :]
    n, p = err.shape[1], err.shape[2]
    fig, axes = plt.subplots(p + 1, 1, figsize=(9, 2.2 * (p + 1)), sharex=True)
    names = "xyz" if p == 3 else [str(c) for c in range(p)]
    for c in range(p):
        for i in range(n):
            axes[c].plot(t, err[:, i, c], color=_c(i + 1), lw=0.9, label=f"follower {i + 1}" if c == 0 else None)
        axes[c].set_ylabel(f"q̇_i{names[c]} − q̇_0{names[c]} [m/s]", fontsize=8)
        axes[c].grid(alpha=0.3)
    ve = metrics.velocity_error(arrays)
    for i in range(n):
        axes[p].semilogy(t, np.maximum(ve[:, i], 1e-12), color=_c(i + 1), lw=0.9)
    axes[p].set_ylabel("||q̇_i − q̇_0|| [m/s]", fontsize=8)
    axes[p].set_xlabel("t [s]")
    axes[p].grid(alpha=0.3, which="both")
    if n <= 12:
        axes[0].legend(fontsize=7, ncol=min(n, 6))
    axes[0].set_title(f"{sc.name}: velocity errors (law {sc.law.kind})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def distances(arrays: dict, sc: Scenario, path: Path) -> None:
    t = arrays["t"]
    d = metrics.pair_distance_series(arrays)
    n1 = d.shape[1]
    fig, ax = plt.subplots(figsize=(9, 4))
    initial = d[0] < sc.sensing_radius_m
    for i in range(n1):
        for j in range(i + 1, n1):
            ls = "-" if initial[i, j] else ":"
            ax.plot(t, d[:, i, j], ls, lw=0.8, color="k" if i == 0 else _c(j))
    ax.axhline(sc.sensing_radius_m, color="tab:red", lw=1, label="R")
    ax.axhline(sc.potential.d_bar_m, color="tab:green", lw=1, label="d̄")
    ax.plot([], [], "k-", lw=0.8, label="pair in Ḡ(0) (barrier)")
    ax.plot([], [], "k:", lw=0.8, label="pair not in Ḡ(0)")
    ax.set_ylim(0, max(sc.sensing_radius_m * 1.6, float(np.percentile(d[d > 0], 5)) * 1.1))
    ax.set_xlabel("t [s]")
    ax.set_ylabel("||q_i − q_j|| [m]")
    ax.set_title(f"{sc.name}: pair distances (min {metrics.min_distance_series(arrays).min():.1f} m)")
    ax.legend(fontsize=7, loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def adaptation(arrays: dict, sc: Scenario, path: Path, lyapunov: np.ndarray | None) -> None:
    K = arrays["u"].shape[0]
    t = arrays["t"][:K]
    n = arrays["q"].shape[1]
    fig, axes = plt.subplots(2, 2, figsize=(12, 7))
    ax = axes[0, 0]
    for i in range(n):
        for c in range(arrays["theta_hat"].shape[2]):
            ax.plot(t, arrays["theta_hat"][:, i, c], color=_c(i + 1), lw=0.9)
            ax.axhline(sc.follower(i + 1).theta[c], color=_c(i + 1), lw=0.6, ls="--")
    ax.set_title("θ̂_i (solid) and true θ_i (dashed)")
    ax.set_xlabel("t [s]")
    ax = axes[0, 1]
    if sc.law.kind == "C":
        adj = arrays["adjacency"][:K]
        for i in range(n):
            for j in range(n + 1):
                if adj[:, i, j].any():
                    ax.plot(t, arrays["alpha"][:, i, j], color=_c(i + 1), lw=0.7)
            ax.plot(t, arrays["beta"][:, i], color=_c(i + 1), lw=1.4, ls="--")
        ax.set_title("α_ij (thin, neighbours ever seen) and β_i (dashed)")
    else:
        ax.text(0.5, 0.5, f"law {sc.law.kind}: fixed gains", ha="center", va="center", transform=ax.transAxes)
        ax.set_title("adaptive gains")
    ax.set_xlabel("t [s]")
    ax = axes[1, 0]
    ax.plot(arrays["t"], metrics.lambda_min_series(arrays["adjacency"]), "k-", lw=1)
    ax.set_title("λmin(H(t))")
    ax.set_xlabel("t [s]")
    ax = axes[1, 1]
    if lyapunov is not None:
        ax.plot(t, lyapunov, "k-", lw=1)
    ax.set_title("Lyapunov function V (V1 + ½Σ|ṽ|² + V2)")
    ax.set_xlabel("t [s]")
    for a in axes.ravel():
        a.grid(alpha=0.3)
    fig.suptitle(f"{sc.name}: adaptation, graph and Lyapunov function")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_all(arrays: dict, sc: Scenario, run_dir: Path, lyapunov: np.ndarray | None) -> list[str]:
    if arrays["q"].shape[0] < 2:
        return []
    out = []
    for name, fn in (
        ("trajectories.png", lambda p: trajectories(arrays, sc, p)),
        ("velocity_errors.png", lambda p: velocity_errors(arrays, sc, p)),
        ("distances.png", lambda p: distances(arrays, sc, p)),
        ("adaptation.png", lambda p: adaptation(arrays, sc, p, lyapunov)),
    ):
        fn(Path(run_dir) / name)
        out.append(name)
    return out
