"""The time-series views: how well the flock flocks (``FlockingView``: velocity error,
distances against their bounds, λmin(H), V, ‖u‖) and what the agents estimate
(``AgentsView``: θ̂ error and drift, the adaptive gains β and α, α's heat map)."""
from __future__ import annotations

import numpy as np

from orchestrator.monitor import layout as lay
from orchestrator.monitor.derive import agent_label, alpha_heat, alpha_summary, band, theta_errors
from orchestrator.monitor.stream import Stream, rr

CONSTANT_EVERY = 64  # rounds between the points of a constant series (reference lines)


class FlockingView:
    """/series/velocity_error, distances/*, graph/lambda_min_H and zero, lyapunov, u_norm."""

    def __init__(self, out: Stream, meta) -> None:
        self.out, self.meta = out, meta

    def static(self) -> None:
        out, m = self.out, self.meta
        for key in ("velocity_error", "u_norm"):
            out.quantity_style(key)
        if m.saturation:
            out.lines_style("/series/u_norm/limit", ["u_max_N (plant.u_max_N)"], [(255, 255, 255)], [2.0])
        out.lines_style("/series/distances/min_pair", ["closest pair"], [(255, 255, 255)], [2.5])
        out.lines_style("/series/distances/nn_max", ["nearest: max"], [(120, 170, 255)], [1.2])
        out.lines_style("/series/distances/nn_median", ["nearest: median"], [(120, 220, 255)], [1.8])
        if m.d_bar_m is not None:
            out.lines_style("/series/distances/d_bar", ["d̄"], [(90, 200, 90)], [1.0])
        out.lines_style("/series/distances/R", ["R"], [(140, 140, 140)], [1.0])
        if m.collision_bound_m is not None:
            out.lines_style("/series/distances/collision", ["collision"], [(255, 60, 60)], [1.5])
        out.lines_style("/series/graph/lambda_min_H", ["λmin(H) of Ḡ(t)"], [(120, 220, 120)], [2.0])
        out.lines_style("/series/graph/zero", ["0: a follower the leader does not reach"], [(255, 60, 60)], [1.0])
        out.lines_style("/series/lyapunov", ["V"], [(230, 180, 90)], [2.0])

    def log(self, b, d) -> None:
        out, m, R = self.out, self.meta, self.meta.sensing_radius_m
        out.per_follower("velocity_error", b.k, b.t, d.verr)
        out.scalars("/series/distances/min_pair", b.k, b.t, d.dmin)
        nn = band(d.nearest)
        out.scalars("/series/distances/nn_max", b.k, b.t, nn[:, 0])
        out.scalars("/series/distances/nn_median", b.k, b.t, nn[:, 1])
        out.scalars("/series/graph/lambda_min_H", b.k, b.t, d.lam)
        const = (b.k % CONSTANT_EVERY == 0) | b.final
        if const.any():
            kc, tc, c1 = b.k[const], b.t[const], np.ones(int(const.sum()))
            out.scalars("/series/distances/R", kc, tc, R * c1)
            if m.d_bar_m is not None:
                out.scalars("/series/distances/d_bar", kc, tc, m.d_bar_m * c1)
            if m.collision_bound_m is not None:
                out.scalars("/series/distances/collision", kc, tc, m.collision_bound_m * c1)
            out.scalars("/series/graph/zero", kc, tc, 0.0 * c1)
        if d.lyapunov is not None:
            rows_c, vals = d.lyapunov
            out.scalars("/series/lyapunov", b.k[rows_c], b.t[rows_c], vals)
        if b.u_rows.size:
            ku, tu = b.k[b.u_rows], b.t[b.u_rows]
            out.per_follower("u_norm", ku, tu, np.linalg.norm(b.u, axis=2))
            if m.saturation:
                cu = (ku % CONSTANT_EVERY == 0)
                if cu.any():
                    out.scalars("/series/u_norm/limit", ku[cu], tu[cu], np.full(int(cu.sum()), m.u_max_N))


class AgentsView:
    """/series/theta_error, theta_drift (pages and bands), gains (β), gains/alpha,
    alpha_focus (the focus follower's α_fj), and /gains/alpha (α's heat map)."""

    QUANTITIES = ("theta_error", "theta_drift", "gains")

    def __init__(self, out: Stream, meta, agent_colors: np.ndarray) -> None:
        self.out, self.meta = out, meta
        self.agent_colors = agent_colors  # (n+1, 3): the leader's, then the followers'
        n = meta.n_followers
        self.theta0: np.ndarray | None = None  # θ̂_i of the first round seen, (n, pθ)
        self.alpha_ever = np.zeros((n, n + 1), dtype=bool)  # where the graph (so α) has been
        self.focus_cols: np.ndarray | None = None  # α_fj's columns j shown

    def static(self) -> None:
        for key in self.QUANTITIES:
            if key in self.out.plan.quantities:
                self.out.quantity_style(key)
        if self.meta.gains:
            self.out.lines_style("/series/gains/alpha", ["max α_ij", "mean α_ij over neighbours"],
                                 [(255, 210, 60), (255, 150, 40)], [2.0, 1.5])

    def log(self, b, ev: list, first: bool) -> None:
        """The rows of the records carrying the agent part (``first``: the run's first batch)."""
        out, m, p = self.out, self.meta, self.out.plan
        n = m.n_followers
        ka, ta = b.ka, b.ta
        th = b.theta_hat
        if self.theta0 is None:
            self.theta0 = th[0].copy()
            if b.ka[0] != 0:
                ev.append((int(ka[0]), float(ta[0]), f"θ̂_i(0) taken at round {ka[0]} (the monitor joined late)",
                           "INFO"))
        if m.theta_true is not None and m.theta_true.shape == th.shape[1:]:
            err, _ = theta_errors(th, m.theta_true)
            out.per_follower("theta_error", ka, ta, err)
        if self.theta0.shape == th.shape[1:]:
            out.per_follower("theta_drift", ka, ta, th - self.theta0[None])
        if not m.gains:
            return
        A = b.A_nb if b.nb_rows.size == b.k.size else None
        if A is not None:
            self.alpha_ever |= A[b.a_rows].any(axis=0)
        else:  # α moves only where the graph has been: what moved away from α(0) marks it
            self.alpha_ever |= (b.alpha != b.alpha[:1]).any(axis=0)
        out.per_follower("gains", ka, ta, b.beta)
        out.scalars("/series/gains/alpha", ka, ta, alpha_summary(b.alpha, self.alpha_ever))
        f = p.focus
        if self.focus_cols is None:  # every other agent up to 16 followers; beyond, its neighbours so far
            ever = [j for j in np.flatnonzero(self.alpha_ever[f - 1]) if j != f]
            cols = [j for j in range(n + 1) if j != f] if n <= lay.PAGE_SERIES or not ever else ever
            self.focus_cols = np.asarray(cols[:lay.PAGE_SERIES], dtype=np.int64)
            names = [f"α_{f}{agent_label(int(j)).replace('F', '') if j else '0'} ({agent_label(int(j))})"
                     for j in self.focus_cols]
            colors = [tuple(int(x) for x in self.agent_colors[j]) for j in self.focus_cols]
            out.lines_style("/series/alpha_focus", names, colors, [1.5])
        out.scalars("/series/alpha_focus", ka, ta, b.alpha[:, f - 1, self.focus_cols])
        heat = np.flatnonzero(ka % p.heat_every == 0)
        if heat.size == 0 and first:
            heat = np.array([0])
        for r in heat:
            M = alpha_heat(b.alpha[r])
            top = float(np.nanmax(M)) if np.isfinite(M).any() else 0.0
            out.at("/gains/alpha", int(ka[r]), float(ta[r]),
                   rr().Tensor(np.nan_to_num(M, nan=0.0), dim_names=["follower i", "agent j (0 = leader)"],
                               value_range=[0.0, top if top > 0 else 1.0]))
