"""What every view of the Monitor writes through: the recording stream, the two time
columns of every temporal row ("round", "sim_time"), and the row shapes the views share
(scalars, a per-follower quantity's pages and band, a row at one time, events)."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from orchestrator.monitor import layout as lay
from orchestrator.monitor.derive import band

TIMELINE_ROUND = lay.TIMELINE_ROUND
TIMELINE_TIME = lay.TIMELINE_TIME
BAND_STYLE = (((190, 190, 190), 1.0), ((255, 255, 255), 2.5), ((150, 150, 150), 1.0))


def rr():
    import rerun

    return rerun


def index(k: np.ndarray, t: np.ndarray) -> list:
    """The time columns of rows at rounds ``k``, simulated times ``t`` [s]."""
    r = rr()
    return [r.TimeColumn(TIMELINE_ROUND, sequence=np.asarray(k, dtype=np.int64)),
            r.TimeColumn(TIMELINE_TIME, duration=np.asarray(t, dtype=float))]


class Stream:
    """One recording (``rec``, a ``rerun.RecordingStream``) and the run's ``plan``, for
    the views to send their rows to."""

    def __init__(self, rec, plan: lay.Plan, colors: np.ndarray) -> None:
        self.rec = rec
        self.plan = plan
        self.colors = colors  # (n, 3) the followers' colours

    def lines_style(self, path: str, names: list[str], colors: list, widths: list | None = None) -> None:
        self.rec.log(path, rr().SeriesLines(names=names, colors=colors, widths=widths), static=True)

    def quantity_style(self, key: str) -> None:
        """A per-follower quantity's line names and colours: its pages and its band."""
        p = self.plan
        q = p.quantities[key]
        cols = [tuple(int(x) for x in c) for c in self.colors]
        width = [1.5]
        for a, b in p.follower_pages[key]:
            names = [q.series_name(i, c) for i in range(a, b + 1) for c in range(q.per)]
            colors = [cols[i - 1] for i in range(a, b + 1) for _ in range(q.per)]
            self.lines_style(p.page_path(key, a, b), names, colors, width)
        if p.banded(key):
            tails = [""] if q.per == 1 else [f" {x}" for x in q.per_names]
            names, colors, widths = [], [], []
            for tail in tails:
                for label, (col, w) in zip(("max", "median", "min"), BAND_STYLE):
                    names.append(label + tail)
                    colors.append(col)
                    widths.append(w)
            self.lines_style(p.band_path(key), names, colors, widths)

    def scalars(self, path: str, k: np.ndarray, t: np.ndarray, values: np.ndarray) -> None:
        r = rr()
        values = np.asarray(values, dtype=float)
        if values.ndim == 1:
            values = values[:, None]
        col = r.Scalars.columns(scalars=values.reshape(-1))
        if values.shape[1] > 1:
            col = col.partition(np.full(values.shape[0], values.shape[1]))
        self.rec.send_columns(path, indexes=index(k, t), columns=col)

    def per_follower(self, key: str, k: np.ndarray, t: np.ndarray, X: np.ndarray) -> None:
        """A per-follower quantity X (K, n) or (K, n, per) to its lines (pages) and band."""
        p = self.plan
        X = np.asarray(X, dtype=float)
        if X.ndim == 2:
            X = X[:, :, None]
        K = X.shape[0]
        if not K:
            return
        rows = np.flatnonzero(k % p.page_every == 0) if p.page_every > 1 else np.arange(K)
        if rows.size:
            for a, b in p.follower_pages[key]:
                self.scalars(p.page_path(key, a, b), k[rows], t[rows], X[rows, a - 1:b, :].reshape(rows.size, -1))
        if p.banded(key):
            self.scalars(p.band_path(key), k, t, np.concatenate([band(X[:, :, c]) for c in range(X.shape[2])], axis=1))

    def at(self, path: str, k: int, t: float, archetype) -> None:
        """One row at round ``k``, time ``t``."""
        rec = self.rec
        rec.set_time(TIMELINE_ROUND, sequence=int(k))
        rec.set_time(TIMELINE_TIME, duration=float(t))
        try:
            rec.log(path, archetype)
        finally:
            rec.reset_time()

    def events(self, ks: Sequence[int], ts: Sequence[float], texts: Sequence[str], levels: Sequence[str]) -> None:
        """Lines of /events (a TextLog), in round order."""
        if not texts:
            return
        order = np.argsort(np.asarray(ks), kind="stable")
        self.rec.send_columns(
            "/events", indexes=index(np.asarray(ks)[order], np.asarray(ts, dtype=float)[order]),
            columns=rr().TextLog.columns(text=[texts[o] for o in order], level=[levels[o] for o in order]))
