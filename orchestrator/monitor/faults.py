"""The faults view of an impaired run: lost measurements (a series, a bar per follower,
a summary event every ``FAULT_SUMMARY_S`` simulated seconds), λmin(H) of the graph the
followers used, saturated inputs, lost followers, and the followers × time strip."""
from __future__ import annotations

import numpy as np

from orchestrator.monitor.derive import lambda_min_h, run_starts
from orchestrator.monitor.stream import Stream, index, rr
from orchestrator.monitor.world import EVENTS_PER_BATCH

FAULT_SUMMARY_S = 10.0  # lost measurements: one summary event per this many simulated seconds
LANE_STATES = ("ok", "saturated", "lost")


class FaultsView:
    """/faults/lost, lost_by_follower, state/F<i>, /series/graph/lambda_min_H_delivered,
    the saturation and loss events; the fault counts for the status line."""

    def __init__(self, out: Stream, meta) -> None:
        self.out, self.meta = out, meta
        n = meta.n_followers
        self.lam_cache: dict = {}  # λmin(H) by delivered graph (derive.lambda_min_h)
        self.lost_by_follower = np.zeros(n, dtype=np.int64)
        self.lost_window = np.zeros(n, dtype=np.int64)  # measurements lost in the current summary window
        self.lost_window_idx: int | None = None  # that window: t in [idx, idx + 1) · FAULT_SUMMARY_S
        self.last_saturated: np.ndarray | None = None  # (n,) at the last round with the key
        self.lane: np.ndarray | None = None  # (n,) per-follower state index (lanes)
        self.saturated_rounds = 0
        self.outage_rounds = 0

    def static(self) -> None:
        out, m = self.out, self.meta
        if m.links_impaired:
            out.lines_style("/series/graph/lambda_min_H_delivered", ["λmin(H) of the graph the followers used"],
                            [(220, 120, 220)], [1.2])
            out.lines_style("/faults/lost", ["measurements lost"], [(255, 80, 40)], [1.0])
        if out.plan.fault_lanes:
            conf = rr().StateConfiguration(values=list(LANE_STATES),
                                           labels=["answering", "u saturated", "lost: drifts with u = 0"],
                                           colors=[[60, 150, 60], [230, 170, 40], [220, 50, 50]])
            for i in range(1, m.n_followers + 1):
                out.rec.log(f"/faults/state/F{i}", conf, static=True)

    def log(self, b, ev: list) -> None:
        """The fault series, lanes and events of a batch (records carrying the fault keys)."""
        out, n = self.out, self.meta.n_followers
        if b.f_rows.size:
            fk, ft = b.k[b.f_rows], b.t[b.f_rows]
            per = b.dropped.sum(axis=2)  # (Kf, n)
            out.scalars("/faults/lost", fk, ft, per.sum(axis=1).astype(float))
            out.scalars("/series/graph/lambda_min_H_delivered", fk, ft, lambda_min_h(b.delivered, self.lam_cache))
            self.lost_by_follower += per.sum(axis=0)
            # one summary event per FAULT_SUMMARY_S simulated seconds (and one at the end)
            window = np.floor(ft / FAULT_SUMMARY_S).astype(np.int64)
            for u in np.unique(window):
                sel = window == u
                if self.lost_window_idx is not None and u != self.lost_window_idx:
                    first = int(np.flatnonzero(sel)[0])
                    self.summarise_lost(int(fk[first]), float(ft[first]))
                self.lost_window_idx = int(u)
                self.lost_window += per[sel].sum(axis=0)
            out.at("/faults/lost_by_follower", int(fk[-1]), float(ft[-1]),
                   rr().BarChart(self.lost_by_follower.astype(float), abscissa=np.arange(1, n + 1, dtype=float)))
        if b.s_rows.size:
            self.saturated_rounds += int(b.saturated.sum())
            hits = run_starts(b.saturated, self.last_saturated)
            for hit in hits[:EVENTS_PER_BATCH]:
                r = int(b.s_rows[hit[0]])
                ev.append((int(b.k[r]), float(b.t[r]), f"F{hit[1] + 1}'s input saturated (‖u‖ > plant.u_max_N)",
                           "WARN"))
            if len(hits) > EVENTS_PER_BATCH:
                r = int(b.s_rows[hits[-1][0]])
                ev.append((int(b.k[r]), float(b.t[r]), f"… and {len(hits) - EVENTS_PER_BATCH} more saturations",
                           "WARN"))
            self.last_saturated = b.saturated[-1].copy()
        if b.o_rows.size:
            self.outage_rounds += int((~b.answered).sum())
        if out.plan.fault_lanes and (b.s_rows.size or b.o_rows.size):
            self._log_lanes(b)

    def end(self, k: int, t: float) -> None:
        """The run ended at round ``k``: the last summary of lost measurements."""
        if self.lost_window.any():
            self.summarise_lost(k, t)

    def summarise_lost(self, k: int, t: float) -> None:
        w = self.lost_window
        total = int(w.sum())
        if total and self.lost_window_idx is not None:
            top = np.argsort(-w, kind="stable")[:3]
            most = ", ".join(f"F{i + 1} {int(w[i]):,}" for i in top if w[i] > 0)
            t0 = self.lost_window_idx * FAULT_SUMMARY_S
            self.out.events([k], [t], [f"{total:,} measurements lost in t = {t0:g}–{t0 + FAULT_SUMMARY_S:g} s "
                                       f"(most: {most})"], ["INFO"])
        self.lost_window = np.zeros_like(w)

    def _log_lanes(self, b) -> None:
        """The followers × time strip: a state change per follower when its state changes."""
        n = self.meta.n_followers
        K = b.k.size
        state = np.zeros((K, n), dtype=np.int8)  # indices into LANE_STATES
        if b.s_rows.size:
            state[b.s_rows] = np.where(b.saturated, 1, state[b.s_rows])
        if b.o_rows.size:
            state[b.o_rows] = np.where(~b.answered, 2, state[b.o_rows])
        has = np.zeros(K, dtype=bool)
        has[b.s_rows] = True
        has[b.o_rows] = True
        rows = np.flatnonzero(has)
        if not rows.size:
            return
        S = state[rows]
        prev = np.vstack([(self.lane if self.lane is not None else np.full(n, -1, dtype=np.int8))[None], S[:-1]])
        for i in range(n):
            ch = np.flatnonzero(S[:, i] != prev[:, i])
            if ch.size:
                self.out.rec.send_columns(f"/faults/state/F{i + 1}", indexes=index(b.k[rows[ch]], b.t[rows[ch]]),
                                          columns=rr().StateChange.columns(state=[LANE_STATES[s] for s in S[ch, i]]))
        self.lane = S[-1].copy()
