"""The paper's figures (Figs. 1–6 style) as PNG, drawn from a run's store block by block.

* ``trajectories.png``: the tracks in the plane that shows the flock's motion (chosen from
  the data: the axis along which the flock travels most, and the one of the remaining
  axes along which it travels or spreads most), start and end marked; beside it a 3-D
  view with the proximity graph at the start and at the end; below, the graph at four
  instants, one small panel each, in the plane of the formation's spread (leader edges
  as arrows, follower edges as lines, edges absent at t = 0 dashed red — listed only if
  there were any).
* ``velocity_errors.png``: components of q̇_i − q̇_0 and ||q̇_i − q̇_0|| against time.
* ``distances.png``: the distance of every pair against time (up to 10 followers; beyond,
  the band from the smallest to the largest distance of each class of pair), the
  smallest distance over all pairs, R, d̄ and the collision distance; y from 0 to the
  largest distance, so no pair is cut off.
* ``adaptation.png``: θ̂_i against the true θ_i, α_ij (pairs that were ever neighbours)
  and β_i (law C), λmin(H(t)), and V.

Followers have colours of their own (tab10 up to 10, a colormap beyond: none repeats); a
legend names them up to 10 followers, a colour bar beyond.  Memory does not grow with the
run: every series is reduced, block by block, to at most ``POINTS`` min/max pairs per line
(the drawn line still reaches every sample's extreme: it is decimated for drawing only,
never the data, which stay in the store).
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.lines import Line2D

from zflock.analysis import metrics
from zflock.core.graph import edge_set, lambda_min_H
from zflock.core.scenario import Scenario

POINTS = 1500  # min/max pairs per drawn line at most
LEGEND_MAX = 10  # followers named in a legend; a colour bar beyond
PAIRS_MAX_FOLLOWERS = 10  # distances: every pair drawn up to this many followers
ALPHA_LINES_MAX_FOLLOWERS = 16  # adaptation: every α_ij line up to this many followers
DPI = 110
LEADER_COLOUR = "black"


# --------------------------------------------------------------------------- colours, units


def follower_colours(n: int) -> np.ndarray:
    """(n, 4) RGBA, distinct for every follower: tab10 up to 10, then a colormap."""
    if n <= 10:
        return np.asarray(plt.get_cmap("tab10").colors[:n], dtype=float)
    return plt.get_cmap("turbo")(np.linspace(0.05, 0.95, n))


def _colour_key(fig, ax, n: int, colours, pad: float = 0.02) -> None:
    """A legend of followers (n <= LEGEND_MAX) or a colour bar of follower ids; ``ax`` an
    axes or a list of them (stacked panels: the colour bar takes its room from every
    one alike, so their time axes stay aligned; the legend goes beside the first)."""
    if n <= LEGEND_MAX:
        first = ax[0] if isinstance(ax, (list, tuple, np.ndarray)) else ax
        handles = [Line2D([], [], color=colours[i], lw=1.5, label=f"follower {i + 1}") for i in range(n)]
        first.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    else:
        from matplotlib.colors import BoundaryNorm, ListedColormap

        cmap = ListedColormap(colours)
        sm = plt.cm.ScalarMappable(norm=BoundaryNorm(np.arange(0.5, n + 1.5), n), cmap=cmap)
        cb = fig.colorbar(sm, ax=list(ax) if isinstance(ax, (list, tuple, np.ndarray)) else ax, fraction=0.04, pad=pad)
        cb.set_ticks(sorted(set(np.linspace(1, n, min(n, 9)).round().astype(int).tolist())))
        cb.set_label("follower i", fontsize=8)
        cb.ax.tick_params(labelsize=7)


def coord_units(sc: Scenario) -> tuple[str, str]:
    """Units of q and q̇ for this model."""
    return ("rad", "rad/s") if sc.model.name == "two_link_arm" else ("m", "m/s")


def param_label(name: str) -> str:
    """'mass_kg' -> 'mass [kg]', 'damping_N_s_per_m' -> 'damping [N·s/m]'."""
    base, _, unit = name.partition("_")
    if not unit:
        return name
    unit = unit.replace("_per_", "/").replace("_", "·")
    return f"{base} [{unit}]"


def axis_names(p: int) -> list[str]:
    return list("xyz") if p == 3 else [f"q{c + 1}" for c in range(p)]


# --------------------------------------------------------------------------- decimation for drawing


class Envelope:
    """Series sampled at ``total`` rows, reduced to per-bin min and max for drawing
    (``POINTS`` bins at most; with fewer rows every row is its own bin, kept as is)."""

    def __init__(self, total: int, n_series: int, points: int | None = None):
        self.total = max(1, int(total))
        self.bins = min(self.total, POINTS if points is None else points)
        self.t = np.full(self.bins, np.nan)
        self.lo = np.full((self.bins, n_series), np.inf)
        self.hi = np.full((self.bins, n_series), -np.inf)

    def add(self, start: int, t: np.ndarray, values: np.ndarray) -> None:
        """Rows ``start .. start + len(t)`` of every series: ``values`` (rows, n_series)."""
        rows = np.arange(start, start + len(t))
        b = rows * self.bins // self.total
        first = np.isnan(self.t[b])
        self.t[b[first]] = t[first]
        v = np.asarray(values, dtype=float).reshape(len(t), -1)
        np.minimum.at(self.lo, b, v)
        np.maximum.at(self.hi, b, v)

    def lines(self) -> tuple[np.ndarray, np.ndarray]:
        """(x, y): x (m,), y (m, n_series), min and max of each bin in turn."""
        ok = ~np.isnan(self.t)
        t, lo, hi = self.t[ok], self.lo[ok], self.hi[ok]
        if self.bins == self.total:
            return t, lo
        x = np.repeat(t, 2)
        y = np.empty((2 * len(t), lo.shape[1]))
        y[0::2], y[1::2] = lo, hi
        return x, y


def _state_blocks(run, keys):
    """Blocks of the state rows (the stored rounds, then the final record if any)."""
    for block in run.iter_blocks(keys):
        yield block
    fin = run.final
    if fin is not None:
        block = {k: np.asarray(fin[k])[None] for k in keys}
        block["_start"] = run.rounds
        yield block


def _state_rows(run) -> int:
    return run.rounds + (1 if run.final is not None else 0)


def _state_row(run, r: int) -> dict:
    """State row ``r`` (``run.rounds`` is the final record)."""
    if r >= run.rounds:
        fin = run.final
        return {k: np.asarray(fin[k]) for k in ("t", "q", "q0", "adjacency")}
    return {k: run.array(k, r, r + 1)[0] for k in ("t", "q", "q0", "adjacency")}


# --------------------------------------------------------------------------- trajectories


def _tracks(run, stride_rows: int):
    """Every ``stride_rows``-th state row's positions (and the last): t, q0 (m, p), q (m, n, p)."""
    ts, q0s, qs = [], [], []
    total = _state_rows(run)
    for block in _state_blocks(run, ["t", "q", "q0"]):
        s = block["_start"]
        rows = np.arange(s, s + len(block["t"]))
        keep = (rows % stride_rows == 0) | (rows == total - 1)
        ts.append(block["t"][keep])
        q0s.append(block["q0"][keep])
        qs.append(block["q"][keep])
    return np.concatenate(ts), np.concatenate(q0s), np.concatenate(qs)


def choose_plane(q0: np.ndarray, q: np.ndarray) -> tuple[int, int]:
    """The two axes the main panel shows: the one along which the flock's centroid travels
    most, then the one of the others along which it travels or spreads most (if the flock
    hardly travels, the two of largest spread).  q0 (K, p), q (K, n, p)."""
    p = q.shape[-1]
    if p < 2:
        return (0, 0)
    P = np.concatenate([q0[:, None, :], q], axis=1)
    centroid = P.mean(axis=1)
    travel = centroid.max(axis=0) - centroid.min(axis=0)
    spread = (P.max(axis=1) - P.min(axis=1)).mean(axis=0)
    if travel.max() < 0.1 * spread.max():
        a, b = np.argsort(-spread)[:2]
        return tuple(sorted((int(a), int(b))))
    a1 = int(np.argmax(travel))
    rest = [c for c in range(p) if c != a1]
    a2 = max(rest, key=lambda c: travel[c] + spread[c])
    return (a2, a1) if a2 < a1 else (a1, a2)


def _draw_graph(ax, pts: np.ndarray, A: np.ndarray, e0: set, axes2: tuple[int, int], colours) -> bool:
    """Edges of A among points pts (n+1, p) on ax; returns whether any edge was absent at t = 0."""
    a, b = axes2
    added = False
    for j, i in sorted(edge_set(A)):
        new = (j, i) not in e0
        added |= new
        style = dict(color="tab:red", lw=1.1, ls="--") if new else dict(color="0.45", lw=0.8)
        if j == 0:
            ax.annotate("", xy=(pts[i, a], pts[i, b]), xytext=(pts[0, a], pts[0, b]),
                        arrowprops=dict(arrowstyle="->", shrinkA=3, shrinkB=3, **style))
        else:
            ax.plot([pts[i, a], pts[j, a]], [pts[i, b], pts[j, b]], **style)
    ax.plot(pts[0, a], pts[0, b], "s", color=LEADER_COLOUR, ms=6, zorder=3)
    ax.scatter(pts[1:, a], pts[1:, b], s=18 if len(pts) < 40 else 6, c=colours, zorder=3)
    return added


def trajectories(run, sc: Scenario, path: Path) -> None:
    total = _state_rows(run)
    stride = max(1, -(-total // POINTS))
    t, q0, q = _tracks(run, stride)
    n, p = q.shape[1], q.shape[2]
    colours = follower_colours(n)
    unit = coord_units(sc)[0]
    names = axis_names(p)
    first, last = _state_row(run, 0), _state_row(run, total - 1)
    e0 = edge_set(first["adjacency"])
    fig = plt.figure(figsize=(14, 9.5))
    gs = fig.add_gridspec(2, 4, height_ratios=[2.1, 1.0], hspace=0.4, wspace=0.3)
    ax = fig.add_subplot(gs[0, :2])
    a, b = choose_plane(q0, q)
    if p == 1:  # one coordinate: against time
        ax.plot(t, q0[:, 0], "-", color=LEADER_COLOUR, lw=1.2)
        for i in range(n):
            ax.plot(t, q[:, i, 0], "-", color=colours[i], lw=0.9)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(f"{names[0]} [{unit}]")
    else:
        ax.plot(q0[:, a], q0[:, b], "-", color=LEADER_COLOUR, lw=1.2)
        for i in range(n):
            ax.plot(q[:, i, a], q[:, i, b], "-", color=colours[i], lw=0.9)
        ax.plot(q0[0, a], q0[0, b], "s", mfc="none", mec=LEADER_COLOUR, ms=8)
        ax.plot(q0[-1, a], q0[-1, b], "s", color=LEADER_COLOUR, ms=8)
        ax.scatter(q[0, :, a], q[0, :, b], s=30, facecolors="none", edgecolors=colours, zorder=3)
        ax.scatter(q[-1, :, a], q[-1, :, b], s=30, c=colours, zorder=3)
        frame = " (LVLH)" if sc.model.name == "lvlh" else ""
        ax.set_xlabel(f"{names[a]}{frame} [{unit}]")
        ax.set_ylabel(f"{names[b]}{frame} [{unit}]")
        ax.set_aspect("equal", adjustable="datalim")
    handles = [Line2D([], [], color=LEADER_COLOUR, lw=1.2, label="leader track"),
               Line2D([], [], color="0.3", lw=0.9, label="follower tracks"),
               Line2D([], [], ls="none", marker="o", mfc="none", mec="0.2", label=f"start, t = {t[0]:g} s"),
               Line2D([], [], ls="none", marker="o", color="0.2", label=f"end, t = {t[-1]:g} s"),
               Line2D([], [], ls="none", marker="s", color=LEADER_COLOUR, label="leader (square)")]
    ax.legend(handles=handles, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=5, frameon=False)
    ax.set_title(f"{sc.name}: tracks ({names[a]}–{names[b]} plane: the flock's motion)" if p > 1
                 else f"{sc.name}: tracks")
    ax.grid(alpha=0.3)

    ax3 = fig.add_subplot(gs[0, 2:], projection="3d") if p >= 3 else None
    if ax3 is not None:
        ax3.plot(q0[:, 0], q0[:, 1], q0[:, 2], "-", color=LEADER_COLOUR, lw=1.2)
        for i in range(n):
            ax3.plot(q[:, i, 0], q[:, i, 1], q[:, i, 2], "-", color=colours[i], lw=0.8)
        for row, style, fill in ((first, dict(color="0.35", lw=1.0, ls=":"), False),
                                 (last, dict(color="0.1", lw=1.0), True)):
            P = np.vstack([row["q0"][None], row["q"]])
            for j, i in edge_set(row["adjacency"]):
                st = style if (j, i) in e0 else dict(color="tab:red", lw=1.0, ls="--")
                ax3.plot(*[[P[i, c], P[j, c]] for c in range(3)], **st)
            ax3.scatter(*P[1:, :3].T, s=14, c=colours if fill else "none", edgecolors=colours, depthshade=False)
            ax3.scatter(*P[0, :3], s=30, marker="s", c=LEADER_COLOUR if fill else "none",
                        edgecolors=LEADER_COLOUR, depthshade=False)
        ax3.set_xlabel(f"x [{unit}]")
        ax3.set_ylabel(f"y [{unit}]")
        ax3.set_zlabel(f"z [{unit}]")
        ax3.set_title("3-D: graph at the start (dotted, open markers) and the end (solid)", fontsize=10)
        _colour_key(fig, ax3, n, colours, pad=0.1)
    else:
        _colour_key(fig, ax, n, colours)

    # the graph at four instants, one panel each (no two instants drawn over each other)
    snaps = sorted(set(np.linspace(0, total - 1, 4).round().astype(int).tolist()))
    snap_rows = [_state_row(run, r) for r in snaps]
    snap_pts = [np.vstack([row["q0"][None], row["q"]]) for row in snap_rows]
    if p >= 2:
        spread = snap_pts[0].max(axis=0) - snap_pts[0].min(axis=0)
        fa, fb = sorted(int(c) for c in np.argsort(-spread)[:2])
        # every panel centred on its flock, all with one scale: the largest reach from a centre
        half = 1.08 * max(float(np.abs(P[:, [fa, fb]] - P[:, [fa, fb]].mean(axis=0)).max()) for P in snap_pts)
        half = max(half, 1e-9)
    else:
        fa = fb = 0
    any_added = False
    for col, (_r, row) in enumerate(zip(snaps, snap_rows)):
        sax = fig.add_subplot(gs[1, col])
        pts = snap_pts[col]
        if p >= 2:
            any_added |= _draw_graph(sax, pts, row["adjacency"], e0, (fa, fb), colours)
            c = pts[:, [fa, fb]].mean(axis=0)
            sax.set_xlim(c[0] - half, c[0] + half)
            sax.set_ylim(c[1] - half, c[1] + half)
            sax.set_aspect("equal", adjustable="box")
            sax.set_xlabel(f"{names[fa]} [{unit}]", fontsize=8)
            if col == 0:
                sax.set_ylabel(f"{names[fb]} [{unit}]", fontsize=8)
        sax.set_title(f"graph at t = {float(row['t']):g} s ({len(edge_set(row['adjacency']))} edges)", fontsize=9)
        sax.tick_params(labelsize=7)
        sax.grid(alpha=0.3)
    handles = [Line2D([], [], color="0.45", lw=0.8, label="edge of Ḡ(0)")]
    if any_added:
        handles.append(Line2D([], [], color="tab:red", lw=1.1, ls="--", label="edge added since t = 0"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False)
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)


# --------------------------------------------------------------------------- velocity errors


def velocity_errors(run, sc: Scenario, path: Path) -> None:
    total = _state_rows(run)
    n = sc.n_followers
    p = sc.dof
    comp = Envelope(total, n * p)
    norm = Envelope(total, n)
    for block in _state_blocks(run, ["t", "qd", "qd0"]):
        err = block["qd"] - block["qd0"][:, None, :]
        comp.add(block["_start"], block["t"], err.reshape(len(err), -1))
        norm.add(block["_start"], block["t"], np.maximum(np.linalg.norm(err, axis=-1), 1e-12))
    colours = follower_colours(n)
    vunit = coord_units(sc)[1]
    names = axis_names(p)
    fig, axes = plt.subplots(p + 1, 1, figsize=(10, 2.2 * (p + 1)), sharex=True)
    axes = np.atleast_1d(axes)
    x, y = comp.lines()
    y = y.reshape(len(x), n, p)
    lw = 0.9 if n <= 16 else 0.5
    for c in range(p):
        for i in range(n):
            axes[c].plot(x, y[:, i, c], color=colours[i], lw=lw)
        axes[c].set_ylabel(f"q̇_i{names[c]} − q̇_0{names[c]} [{vunit}]", fontsize=8)
        axes[c].grid(alpha=0.3)
    x, y = norm.lines()
    for i in range(n):
        axes[p].semilogy(x, y[:, i], color=colours[i], lw=lw)
    axes[p].set_ylabel(f"||q̇_i − q̇_0|| [{vunit}]", fontsize=8)
    axes[p].set_xlabel("t [s]")
    axes[p].grid(alpha=0.3, which="both")
    axes[0].set_title(f"{sc.name}: velocity errors (law {sc.law.kind})")
    _colour_key(fig, list(axes), n, colours)
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)


# --------------------------------------------------------------------------- distances


def distances(run, sc: Scenario, path: Path) -> None:
    total = _state_rows(run)
    n = sc.n_followers
    m = n + 1
    iu = np.triu_indices(m, k=1)  # pairs (a, b), a < b; a = 0 is the leader
    leader_pair = iu[0] == 0
    first = _state_row(run, 0)
    d0 = metrics.pair_distances_of(metrics.agent_positions(first["q0"][None], first["q"][None]))[0][iu]
    in_g0 = d0 < sc.sensing_radius_m
    every_pair = n <= PAIRS_MAX_FOLLOWERS
    classes = [(leader_pair & in_g0, "leader–follower, in Ḡ(0) (barrier potential)", "black", "-"),
               (leader_pair & ~in_g0, "leader–follower, not in Ḡ(0)", "black", ":"),
               (~leader_pair & in_g0, "follower–follower, in Ḡ(0) (barrier potential)", "tab:blue", "-"),
               (~leader_pair & ~in_g0, "follower–follower, not in Ḡ(0)", "tab:blue", ":")]
    classes = [c for c in classes if c[0].any()]
    env_pairs = Envelope(total, len(d0)) if every_pair else None
    env_class = Envelope(total, 2 * len(classes))
    dmin_all = Envelope(total, 1)
    dmax = 0.0
    for block in _state_blocks(run, ["t", "q", "q0"]):
        step = metrics.distance_rows(n, sc.dof)
        for s in range(0, len(block["t"]), step):
            D = metrics.pair_distances_of(metrics.agent_positions(block["q0"][s:s + step], block["q"][s:s + step]))
            d = D[:, iu[0], iu[1]]  # (rows, pairs)
            t = block["t"][s:s + step]
            start = block["_start"] + s
            if env_pairs is not None:
                env_pairs.add(start, t, d)
            cols = []
            for mask, *_ in classes:
                cols += [d[:, mask].min(axis=1), d[:, mask].max(axis=1)]
            env_class.add(start, t, np.stack(cols, axis=1))
            dmin_all.add(start, t, d.min(axis=1)[:, None])
            dmax = max(dmax, float(d.max()))
    fig, ax = plt.subplots(figsize=(10, 4.5))
    handles = []
    if every_pair:
        x, y = env_pairs.lines()
        for idx in range(len(d0)):
            cls = next(c for c in classes if c[0][idx])
            ax.plot(x, y[:, idx], cls[3], color=cls[2], lw=0.8)
        for _, label, colour, ls in classes:
            handles.append(Line2D([], [], color=colour, ls=ls, lw=0.8, label=label))
    else:
        x, y = env_class.lines()
        for c, (_, label, colour, ls) in enumerate(classes):
            lo, hi = y[:, 2 * c], y[:, 2 * c + 1]
            if env_class.bins < env_class.total:  # min of the bin's minima, max of its maxima
                lo, hi = np.minimum(lo[0::2], lo[1::2]), np.maximum(hi[0::2], hi[1::2])
                xx = x[0::2]
            else:
                xx = x
            ax.fill_between(xx, lo, hi, color=colour, alpha=0.2 if ls == "-" else 0.08, lw=0)
            ax.plot(xx, lo, ls, color=colour, lw=0.8)  # the band's edges, in the class's line style
            ax.plot(xx, hi, ls, color=colour, lw=0.8)
            handles.append(plt.Rectangle((0, 0), 1, 1, facecolor=colour, alpha=0.35 if ls == "-" else 0.15,
                                         edgecolor=colour, ls=ls, label=f"{label}: range over pairs"))
    x, y = dmin_all.lines()
    ax.plot(x, y[:, 0], "--", color="tab:purple", lw=1.3, zorder=4)
    handles.append(Line2D([], [], color="tab:purple", ls="--", lw=1.3, label="smallest distance over all pairs"))
    for value, colour, ls, label in ((sc.sensing_radius_m, "tab:red", "-", f"R = {sc.sensing_radius_m:g} m"),
                                     (sc.potential.d_bar_m, "tab:green", "-", f"d̄ = {sc.potential.d_bar_m:g} m"),
                                     (sc.collision_distance_m, "tab:orange", "--",
                                      f"collision distance = {sc.collision_distance_m:g} m")):
        ax.axhline(value, color=colour, lw=1.1, ls=ls)
        handles.append(Line2D([], [], color=colour, lw=1.1, ls=ls, label=label))
    ax.set_ylim(0, 1.05 * max(dmax, sc.sensing_radius_m))
    ax.set_xlabel("t [s]")
    ax.set_ylabel("||q_i − q_j|| [m]")
    dm = float(np.nanmin(y))
    ax.set_title(f"{sc.name}: pair distances (smallest {dm:.1f} m, largest {dmax:.1f} m)")
    ax.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    ax.grid(alpha=0.3)
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)


# --------------------------------------------------------------------------- adaptation


def adaptation(run, sc: Scenario, path: Path) -> None:
    K = run.rounds
    n = sc.n_followers
    n_par = sc.model.n_params
    colours = follower_colours(n)
    law_c = sc.law.kind == "C"
    ever = np.zeros((n, n + 1), dtype=bool)
    if law_c:
        for block in run.iter_blocks(["adjacency"]):
            ever |= block["adjacency"].any(axis=0)
    pairs = np.argwhere(ever)  # (i0, j)
    alpha_lines = n <= ALPHA_LINES_MAX_FOLLOWERS
    theta = Envelope(K, n * n_par)
    beta = Envelope(K, n)
    alpha = Envelope(K, len(pairs) if alpha_lines else 2)
    V = Envelope(K, 1)
    initial = None  # which pairs were within R at t = 0 (each pair's potential family), as the summary takes it
    keys = ["t", "theta_hat"] + (["alpha", "beta"] if law_c else []) + list(metrics.SUMMARY_ROW_KEYS) + ["v"]
    for block in run.iter_blocks(sorted(set(keys))):
        s, t = block["_start"], block["t"]
        theta.add(s, t, block["theta_hat"].reshape(len(t), -1))
        if law_c:
            beta.add(s, t, block["beta"])
            a = block["alpha"][:, pairs[:, 0], pairs[:, 1]] if len(pairs) else np.zeros((len(t), 0))
            if alpha_lines:
                alpha.add(s, t, a)
            elif a.shape[1]:
                alpha.add(s, t, np.stack([a.min(axis=1), a.max(axis=1)], axis=1))
        if initial is None:
            initial = metrics.initial_pairs(block["q"][0], block["q0"][0], sc.sensing_radius_m)
        Vb = metrics.lyapunov_rows(block["q"], block["qd"], block["qd0"], block["q0"], block["v"],
                                   block["theta_hat"], sc, initial)
        V.add(s, t, Vb[:, None])
    lam = Envelope(_state_rows(run), 1)
    cache: dict[bytes, float] = {}
    for block in _state_blocks(run, ["t", "adjacency"]):
        vals = []
        for A in block["adjacency"]:
            key = A.tobytes()
            if key not in cache:
                if len(cache) > 4096:
                    cache.clear()
                cache[key] = lambda_min_H(A)
            vals.append(cache[key])
        lam.add(block["_start"], block["t"], np.asarray(vals)[:, None])

    fig, axes = plt.subplots(2, 2, figsize=(13, 7.5))
    lw = 0.9 if n <= 16 else 0.5
    ax = axes[0, 0]
    x, y = theta.lines()
    y = y.reshape(len(x), n, n_par)
    true = np.array([sc.follower(i + 1).theta for i in range(n)])  # (n, pθ)
    for i in range(n):
        for c in range(n_par):
            ax.plot(x, y[:, i, c], color=colours[i], lw=lw)
            if n <= ALPHA_LINES_MAX_FOLLOWERS:
                ax.axhline(true[i, c], color=colours[i], lw=0.6, ls="--")
    if n > ALPHA_LINES_MAX_FOLLOWERS:  # a dashed line each would hide the estimates: ticks at the right edge
        for c in range(n_par):
            ax.scatter(np.full(n, x[-1]), true[:, c], marker="_", s=60, c=colours, lw=1.0, zorder=3)
    labels = [param_label(nm) for nm in sc.model.param_names]
    ax.set_ylabel("θ̂_i, θ_i: " + ", ".join(labels), fontsize=8)
    how = "dashed" if n <= ALPHA_LINES_MAX_FOLLOWERS else "ticks at the right edge"
    ax.set_title(f"parameter estimates θ̂_i (solid) and true θ_i ({how})", fontsize=10)
    ax = axes[0, 1]
    if law_c:
        x, y = alpha.lines()
        if alpha_lines:
            for idx, (i0, _) in enumerate(pairs):
                ax.plot(x, y[:, idx], color=colours[i0], lw=0.6, alpha=0.8)
            a_label = "α_ij (thin; pairs ever neighbours)"
        elif len(pairs):
            ax.fill_between(x, y[:, 0], y[:, 1], color="0.6", alpha=0.4, lw=0)
            a_label = f"α_ij: range over the {len(pairs)} pairs ever neighbours (grey band)"
        else:
            a_label = "α_ij (no pair was ever neighbours)"
        xb, yb = beta.lines()
        for i in range(n):
            ax.plot(xb, yb[:, i], color=colours[i], lw=1.3, ls="--")
        ax.set_ylabel("α_ij, β_i [units of v̇_i: m/s²]" if sc.model.name != "two_link_arm"
                      else "α_ij, β_i [units of v̇_i: rad/s²]", fontsize=8)
        ax.set_title(f"{a_label}; β_i (dashed)", fontsize=10)
    else:  # no gain adapts: the panel shows the estimation error instead (θ̂ beside is on the masses' scale)
        x, y = theta.lines()
        y = y.reshape(len(x), n, n_par)
        rel = true != 0
        for i in range(n):
            for c in range(n_par):
                err = (y[:, i, c] - true[i, c]) / (abs(true[i, c]) / 100.0) if rel[i, c] else y[:, i, c] - true[i, c]
                ax.plot(x, err, color=colours[i], lw=lw)
        ax.set_ylabel("θ̂_i − θ_i [% of θ_i]", fontsize=8)
        fixed = "γ" if sc.law.kind == "A" else "α"
        ax.set_title(f"estimation error (law {sc.law.kind} adapts no gain: its {fixed} is fixed)", fontsize=10)
    ax = axes[1, 0]
    x, y = lam.lines()
    ax.plot(x, y[:, 0], "k-", lw=1)
    ax.set_ylabel("λmin(H) [dimensionless]", fontsize=8)
    ax.set_title("λmin(H(t)), H = L_F + Λ", fontsize=10)
    ax = axes[1, 1]
    x, y = V.lines()
    ax.plot(x, y[:, 0], "k-", lw=1)
    ax.set_ylabel("V [–] (a sum of terms of mixed units)", fontsize=8)
    ax.set_title("Lyapunov function V = V1 + ½Σ|ṽ_i|² + V2", fontsize=10)
    for a in axes.ravel():
        a.grid(alpha=0.3)
        a.set_xlabel("t [s]")
    fig.suptitle(f"{sc.name}: adaptation, graph and Lyapunov function")
    fig.tight_layout()
    _colour_key(fig, axes[0, 1], n, colours)
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)


def write_all(run, sc: Scenario, run_dir: Path) -> list[str]:
    """Every figure of ``run`` (a ``runlog.RunReader``) into ``run_dir``; returns the names."""
    if _state_rows(run) < 2:
        return []
    out = []
    for name, fn in (("trajectories.png", trajectories), ("velocity_errors.png", velocity_errors),
                     ("distances.png", distances), ("adaptation.png", adaptation)):
        if name == "adaptation.png" and run.rounds < 1:
            continue
        fn(run, sc, Path(run_dir) / name)
        out.append(name)
    return out
