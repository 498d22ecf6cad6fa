"""The 3-D flock view: where the agents are and head (``SceneView``: points, velocity
arrows, sensing spheres, trails) and the interaction graph drawn over it (``GraphView``:
Ḡ(t)'s edges by class, flashes of each round's changes, an event per change)."""
from __future__ import annotations

import numpy as np

from orchestrator.monitor.derive import edge_label, edge_mask, edge_pairs
from orchestrator.monitor.stream import Stream, index, rr

LEADER_COLOR = (255, 196, 0)
EDGE_STYLE = {  # colour, width [UI points]
    "leader": ((255, 196, 0, 200), 1.2),
    "follower": ((130, 170, 230, 150), 0.9),
    "added": ((60, 230, 110, 230), 1.6),
    "new": ((60, 255, 120, 255), 3.0),
    "lost": ((255, 50, 50, 255), 3.0),
    "dropped": ((255, 80, 40, 230), 1.8),
}
EVENTS_PER_BATCH = 8  # edge changes (or saturations) named per batch; the rest counted


class SceneView:
    """/world/leader, followers, velocities, sensing/focus, sensing/all and trails."""

    def __init__(self, out: Stream, meta, agent_colors: np.ndarray) -> None:
        self.out, self.meta = out, meta
        self.agent_colors = agent_colors  # (n+1, 3): the leader's, then the followers'
        self.arrow_time: float | None = meta.arrow_time_s  # q̇ · arrow_time is an arrow [s]
        self.trail_last: np.ndarray | None = None  # (n+1, 3) the last trail point of every agent

    def static(self) -> None:
        r, rec, p = rr(), self.out.rec, self.out.plan
        n, R = self.meta.n_followers, self.meta.sensing_radius_m
        colors = self.out.colors
        ui = r.components.Radius.ui_points
        labels = [f"F{i}" if (p.labels_all or i == p.focus) else "" for i in range(1, n + 1)]
        rec.log("/world/leader", r.Points3D.from_fields(colors=[LEADER_COLOR], radii=ui([p.point_radius_ui * 1.6]),
                                                         labels=["leader"], show_labels=True), static=True)
        rec.log("/world/followers", r.Points3D.from_fields(colors=colors, radii=ui([p.point_radius_ui]),
                                                            labels=labels, show_labels=True), static=True)
        rec.log("/world/velocities", r.Arrows3D.from_fields(colors=self.agent_colors, radii=ui([1.0])), static=True)
        focus_color = np.append(colors[p.focus - 1], 70).astype(np.uint8)
        rec.log("/world/sensing/focus", r.Ellipsoids3D.from_fields(
            half_sizes=[[R, R, R]], colors=[focus_color], fill_mode=r.components.FillMode.MajorWireframe,
            line_radii=ui([0.4])), static=True)
        all_colors = np.hstack([self.agent_colors, np.full((n + 1, 1), 60, dtype=np.uint8)])
        rec.log("/world/sensing/all", r.Ellipsoids3D.from_fields(
            half_sizes=[[R, R, R]], colors=all_colors, fill_mode=r.components.FillMode.MajorWireframe,
            line_radii=ui([0.4])), static=True)
        trail_colors = np.hstack([self.agent_colors, np.full((n + 1, 1), 200, dtype=np.uint8)])
        rec.log("/world/trails", r.LineStrips3D.from_fields(colors=trail_colors, radii=ui([1.5])), static=True)

    def log(self, b, d, w: np.ndarray, idx_w: list) -> None:
        """Where the agents are and where they head, at the scene's rows ``w``."""
        r, rec = rr(), self.out.rec
        n, R = self.meta.n_followers, self.meta.sensing_radius_m
        Kw = int(w.sum())
        Pw = d.P[w]
        rec.send_columns("/world/leader", indexes=idx_w, columns=r.Points3D.columns(positions=Pw[:, 0]))
        rec.send_columns("/world/followers", indexes=idx_w,
                         columns=r.Points3D.columns(positions=Pw[:, 1:].reshape(-1, 3)).partition(np.full(Kw, n)))
        if self.arrow_time is None:  # fixed by the first batch that moves
            vmax = float(np.max(np.linalg.norm(d.V, axis=2)))
            if vmax > 1e-12:
                self.arrow_time = 0.3 * R / vmax
        scale = 1.0 if self.arrow_time is None else self.arrow_time
        rec.send_columns("/world/velocities", indexes=idx_w, columns=r.Arrows3D.columns(
            origins=Pw.reshape(-1, 3), vectors=(d.V[w] * scale).reshape(-1, 3)).partition(np.full(Kw, n + 1)))
        rec.send_columns("/world/sensing/focus", indexes=idx_w,
                         columns=r.Ellipsoids3D.columns(centers=Pw[:, self.out.plan.focus]))
        rec.send_columns("/world/sensing/all", indexes=idx_w, columns=r.Ellipsoids3D.columns(
            centers=Pw.reshape(-1, 3)).partition(np.full(Kw, n + 1)))

    def log_trails(self, b, d) -> None:
        """A segment per agent every trail_every rounds (and at the final record)."""
        tr = np.flatnonzero((b.k % self.out.plan.trail_every == 0) | b.final)
        if not tr.size:
            return
        starts = np.concatenate([(self.trail_last if self.trail_last is not None else d.P[tr[0]])[None],
                                 d.P[tr[:-1]]])
        strips = np.stack([starts, d.P[tr]], axis=2).reshape(-1, 2, 3)  # (T·(n+1), 2, 3)
        self.out.rec.send_columns("/world/trails", indexes=index(b.k[tr], b.t[tr]),
                                  columns=rr().LineStrips3D.columns(strips=strips).partition(
                                      np.full(tr.size, self.meta.n_followers + 1)))
        self.trail_last = d.P[tr[-1]].copy()


class GraphView:
    """/world/edges/<class>: leader, follower (both at the reference round), added (absent
    then), dropped (impaired links), and the flashes new and lost; an event per change;
    the counts of edges added and lost for the status line."""

    def __init__(self, out: Stream, meta) -> None:
        self.out, self.meta = out, meta
        self.pairs = edge_pairs(meta.n_followers)  # (E, 2) the agents of each edge column (derive.edge_pairs)
        self.edge0: np.ndarray | None = None  # (E,) edges at the reference round
        self.last_edges: np.ndarray | None = None  # (E,) edges at the last round logged
        self.added = 0
        self.lost = 0

    def static(self) -> None:
        r = rr()
        ui = r.components.Radius.ui_points
        for kind, (col, w) in EDGE_STYLE.items():
            self.out.rec.log(f"/world/edges/{kind}", r.LineStrips3D.from_fields(colors=[col], radii=ui([w])),
                             static=True)

    def previous(self, E: np.ndarray) -> np.ndarray:
        """The edges one round before each row of ``E`` (the first row's own before any)."""
        return np.vstack([(self.last_edges if self.last_edges is not None else E[0])[None], E[:-1]])

    def log(self, b, d, prev: np.ndarray, w: np.ndarray, idx_w: list, ev: list) -> None:
        """The edges by class, flashes of each round's changes, and an event for each change."""
        m, R, E = self.meta, self.meta.sensing_radius_m, d.E
        if self.edge0 is None:
            self.edge0 = E[0].copy()
            names = [edge_label(a, c) for a, c in self.pairs[E[0]]]
            ref = "t = 0" if b.k[0] == 0 else f"round {b.k[0]} (the monitor joined late)"
            shown = ", ".join(names[:12]) + (f" and {len(names) - 12} more" if len(names) > 12 else "")
            lam0 = float(d.lam[0])
            ev.append((int(b.k[0]), float(b.t[0]), f"graph at {ref}: {len(names)} edges ({shown or 'none'}); "
                       f"λmin(H) = {lam0:.4g}" + ("" if lam0 > 1e-9 else ": the leader does not reach every follower"),
                       "INFO" if lam0 > 1e-9 else "WARN"))
        e0 = self.edge0
        is_leader = self.pairs[:, 1] == 0
        new = E & ~prev
        lost = ~E & prev
        classes = {"leader": E & e0 & is_leader, "follower": E & e0 & ~is_leader, "added": E & ~e0}
        if m.links_impaired:
            dropped = np.zeros_like(E)
            if b.f_rows.size:
                dropped[b.f_rows] = edge_mask(b.dropped) & E[b.f_rows]
            classes["dropped"] = dropped
        Pw = d.P[w]
        for kind, mask in classes.items():
            self._edges(kind, mask[w], Pw, idx_w)
        for kind, mask in (("new", new), ("lost", lost)):  # only rows where it happened
            rows = np.flatnonzero(mask.any(axis=1))
            if rows.size:
                self._edges(kind, mask[rows], d.P[rows], index(b.k[rows], b.t[rows]))
        rows, cols = np.nonzero(new | lost)
        self.added += int(new.sum())
        self.lost += int(lost.sum())
        for r, c in list(zip(rows, cols))[:EVENTS_PER_BATCH]:
            a, j = self.pairs[c]
            added = bool(E[r, c])
            ev.append((int(b.k[r]), float(b.t[r]), f"edge {edge_label(a, j)} {'added' if added else 'lost'} "
                       f"(d = {d.D[r, a, j]:.1f} m, R = {R:g} m)", "INFO" if added else "WARN"))
        if rows.size > EVENTS_PER_BATCH:
            r0, r1 = int(rows[EVENTS_PER_BATCH]), int(rows[-1])
            ev.append((int(b.k[r1]), float(b.t[r1]), f"… and {rows.size - EVENTS_PER_BATCH} more edge changes "
                       f"in rounds {b.k[r0]}–{b.k[r1]}", "INFO"))
        self.last_edges = E[-1].copy()

    def _edges(self, kind: str, mask: np.ndarray, P: np.ndarray, idx: list) -> None:
        rows, cols = np.nonzero(mask)
        a, c = self.pairs[cols, 0], self.pairs[cols, 1]
        strips = np.stack([P[rows, a], P[rows, c]], axis=1) if rows.size else np.zeros((0, 2, 3))
        self.out.rec.send_columns(f"/world/edges/{kind}", indexes=idx,
                                  columns=rr().LineStrips3D.columns(strips=strips).partition(mask.sum(axis=1)))
