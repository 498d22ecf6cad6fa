"""The live view's layout, built from the run's meta: which views exist, what each one
asks, and the entity paths the recorder logs to (docs/monitor.md shows each view).

``Plan`` is pure (no Rerun): the decisions by flock size and scenario, shared by the
recorder (what to log where) and ``blueprint`` (how to show it), and read by the tests.

    the flock (3-D)   where is everyone, who senses whom, what changed this round
    status, events    round k of K, rate, ETA, pace, faults so far; what happened
    flocking          do the velocities match the leader's (Theorem 1-3)?  is anyone near
                      a collision, is the lattice forming at d̄?  does the leader still
                      reach everyone (λmin(H) > 0)?  does V decrease?  how hard do the
                      thrusters work?
    estimator, gains  how far is θ̂_i from θ_i, is it bounded, is it learning?  where
                      do the gains α_ij, β_i grow?
    health            is the runtime keeping up: rounds/s, round time, CPU, memory,
                      backlogs, rejected messages
    faults            (impaired links, a thrust limit, lost followers) what failed, where

Up to ``LINES_MAX`` followers a per-follower quantity is one line per follower; beyond,
its band across followers (max, median, min) by default, the lines in pages of at most
``PAGE_SERIES`` series (tabs beside the band).  No time-series view holds more than
``PAGE_SERIES`` series.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np

from orchestrator.monitor.derive import LINES_MAX, PAGE_SERIES, MonitorError, MonitorMeta, pages

PAGE_HZ = 25.0
"""Rows per simulated second of the per-follower lines beside a band (large flocks): a
plot a few hundred pixels wide shows no more, and the band keeps every round."""
TIMELINE_ROUND = "round"
TIMELINE_TIME = "sim_time"


@dataclass(frozen=True)
class Quantity:
    """A per-follower time series: its entity folder, its view's title and unit, the
    series names of follower i (``per`` of them: pθ for the estimator's)."""

    key: str
    title: str
    short: str  # the quantity in a tab's name
    per_names: tuple[str, ...] = ("",)
    refs: tuple[str, ...] = ()  # reference lines logged beside it (entity names under its folder, a series each)
    legend: str = "RightTop"
    extra: tuple[tuple[str, int], ...] = ()  # other entities in its views: (path, series)

    @property
    def beside(self) -> int:
        """Series shown beside the followers' in each of its views."""
        return len(self.refs) + sum(count for _, count in self.extra)

    @property
    def per(self) -> int:
        return len(self.per_names)

    def folder(self) -> str:
        return f"/series/{self.key}"

    def series_name(self, i: int, c: int) -> str:
        tail = self.per_names[c]
        return f"F{i}" + (f" {tail}" if tail else "")


@dataclass(frozen=True)
class Plan:
    """What the live view of one run shows (module docstring)."""

    meta: MonitorMeta
    aggregate: bool  # large flock: per-follower quantities as bands by default, the lines in pages
    quantities: dict[str, Quantity]
    follower_pages: dict[str, list[tuple[int, int]]]  # quantity key -> [(first, last) follower]
    focus: int  # the follower whose sensing sphere and α_ij lines are drawn
    labels_all: bool  # a label on every follower (else the leader's and the focus follower's)
    point_radius_ui: float  # followers' points [UI points]
    trail_s: float  # trails: the last trail_s simulated seconds
    trail_every: int  # rounds between trail points
    heat_every: int  # rounds between rows of the α heat map
    page_every: int  # rounds between rows of the per-follower pages (the lines beside a band)
    flash_s: float  # how long an edge lost (or added) this round stays marked
    eye: tuple[tuple[float, float, float], tuple[float, float, float]] | None  # (position, look target)
    fault_lanes: bool  # the followers × time strip (outages, saturation)
    notes: tuple[str, ...] = field(default=())

    @property
    def n(self) -> int:
        return self.meta.n_followers

    @property
    def app_id(self) -> str:
        """The recording's application id.  A viewer keeps one layout per application id
        (whichever recording of it it showed first, whatever a later one asks), so runs
        laid out differently — another flock size, scenario or set of fault views — get
        ids of their own, and a replay shares its live run's."""
        m = self.meta
        extra = "".join(f" {w}" for w, on in (("links-impaired", m.links_impaired), ("thrust-limit", m.saturation),
                                              (f"on-loss-{m.loss_policy}", m.outages)) if on)
        name = re.sub(r"[^A-Za-z0-9_-]+", "-", m.scenario).strip("-") or "run"
        return f"zflock {name} {self.n} followers{extra}"

    def banded(self, key: str) -> bool:
        """Quantity ``key`` as a band, its lines in pages: a large flock, or more series than
        a view holds (several parameters per follower)."""
        q = self.quantities[key]
        return self.aggregate or self.n * q.per + q.beside > PAGE_SERIES

    def page_path(self, key: str, first: int, last: int) -> str:
        q = self.quantities[key]
        return f"{q.folder()}/followers" if not self.banded(key) else f"{q.folder()}/F{first}-F{last}"

    def band_path(self, key: str) -> str:
        return f"{self.quantities[key].folder()}/band"

    def band_title(self, key: str) -> str:
        return f"{self.quantities[key].title} (band)"

    def page_title(self, key: str, first: int, last: int) -> str:
        return f"{self.quantities[key].short}: F{first}–F{last}"

    def timeseries_views(self) -> dict[str, int]:
        """Every time-series view's name -> the number of series it shows by default."""
        out = {}
        for key, q in self.quantities.items():
            refs = q.beside
            if self.banded(key):
                out[self.band_title(key)] = 3 * q.per + refs
                for a, b in self.follower_pages[key]:
                    out[self.page_title(key, a, b)] = (b - a + 1) * q.per + refs
            else:
                out[q.title] = self.n * q.per + refs
        return out


def _unit(name: str) -> str:
    """'mass_kg' -> 'kg'; a name without a unit suffix -> ''."""
    head, _, tail = name.rpartition("_")
    return tail if head and tail.isalpha() and len(tail) <= 6 else ""


TRAIL_POINTS = 200  # points of each agent's trail


def trail_seconds(meta: MonitorMeta) -> float:
    """The trails' length: the last half of the horizon (at least 10 simulated seconds).
    The flock moves slowly against its size (0.2 m/s against hundreds of metres in the
    paper's cases): a trail of a few seconds would not show."""
    T = meta.duration_s or (meta.rounds_planned or 0) * (meta.dt_s or 0.0) or 60.0
    return float(max(10.0, 0.5 * T))


def camera(meta: MonitorMeta) -> tuple[tuple[float, float, float], tuple[float, float, float]] | None:
    """An eye that frames the flock at t = 0 from above and aside (z up): (position, target)."""
    P = meta.initial_positions_m
    if P is None:
        return None
    P3 = np.zeros((P.shape[0], 3))
    P3[:, :min(3, P.shape[1])] = P[:, :3]
    center = 0.5 * (P3.min(axis=0) + P3.max(axis=0))
    radius = max(float(np.max(np.linalg.norm(P3 - center, axis=1))), 0.5 * meta.sensing_radius_m, 1.0)
    direction = np.array([-0.45, -1.0, 0.75])
    direction /= np.linalg.norm(direction)
    eye = center + 3.2 * radius * direction
    return tuple(float(x) for x in eye), tuple(float(x) for x in center)


def plan(meta: MonitorMeta, focus: int | None = None) -> Plan:
    """What the live view of a run with ``meta`` shows; ``focus``: the follower whose
    sensing sphere and α_ij lines are drawn (default 1)."""
    n = meta.n_followers
    focus = 1 if focus is None else focus
    if isinstance(focus, bool) or not isinstance(focus, int) or not 1 <= focus <= n:
        raise MonitorError.about("focus", f"the run has followers 1..{n}", value=focus)
    aggregate = n > LINES_MAX
    pnames = meta.param_names
    theta_tail = tuple(pnames) if len(pnames) > 1 else ("",)
    units = {_unit(p) for p in pnames}
    drift_unit = f" [{units.pop()}]" if len(units) == 1 and "" not in units else ""
    quantities = {
        "velocity_error": Quantity("velocity_error", "‖q̇_i − q̇_0‖ [m/s]: velocity matching", "‖q̇_i − q̇_0‖"),
        "u_norm": Quantity("u_norm", "‖u_i‖ [N]: control effort", "‖u_i‖ [N]",
                           refs=("limit",) if meta.saturation else ()),
        "theta_error": Quantity("theta_error", "θ̂_i − θ_i [% of θ_i]: estimation error", "θ̂_i − θ_i [%]",
                                theta_tail, legend="RightBottom"),
        "theta_drift": Quantity("theta_drift", f"θ̂_i − θ̂_i(0){drift_unit}: adaptation", "θ̂_i − θ̂_i(0)",
                                theta_tail, legend="LeftTop"),
    }
    if meta.gains:
        quantities["gains"] = Quantity("gains", "β_i, max and mean α_ij: adaptive gains", "β_i, α_ij",
                                       legend="LeftTop", extra=(("/series/gains/alpha", 2),))
    follower_pages = {key: pages(n, max(1, (PAGE_SERIES - q.beside) // q.per)) for key, q in quantities.items()}
    dt = meta.dt_s or 0.01
    trail_s = trail_seconds(meta)
    T = meta.duration_s or trail_s
    return Plan(
        meta=meta, aggregate=aggregate, quantities=quantities, follower_pages=follower_pages, focus=focus,
        labels_all=n <= 16, point_radius_ui=8.0 if n <= 8 else (6.0 if n <= 16 else (4.5 if n <= 64 else 3.0)),
        trail_s=trail_s, trail_every=max(1, int(round(trail_s / TRAIL_POINTS / dt))),
        heat_every=max(1, int(round(max(1.0, T / 600.0) / dt))), flash_s=max(2.0, trail_s / 10.0),
        page_every=max(1, int(round(1.0 / (PAGE_HZ * dt)))) if aggregate else 1,  # (banded by size)
        eye=camera(meta), fault_lanes=meta.outages or meta.saturation,
    )


# --------------------------------------------------------------------------- the blueprint


def _window(seconds: float, dt: float):
    """A sliding window of the last ``seconds`` on both timelines (a per-entity override
    must name every timeline it applies on)."""
    import rerun.blueprint as rrb

    cur = rrb.TimeRangeBoundary.cursor_relative
    rounds = max(1, int(math.ceil(seconds / dt)))
    return rrb.VisibleTimeRanges([
        rrb.VisibleTimeRange(TIMELINE_TIME, start=cur(seconds=-float(seconds)), end=cur()),
        rrb.VisibleTimeRange(TIMELINE_ROUND, start=cur(seq=-rounds), end=cur()),
    ])


def blueprint(p: Plan):
    """The Rerun blueprint of plan ``p`` (module docstring)."""
    import rerun.blueprint as rrb
    import rerun.blueprint.encodings as rre_b
    import rerun.encodings as rre

    whole_run = rrb.TimeAxis(view_range=rre.TimeRange(start=rrb.TimeRangeBoundary.infinite(),
                                                      end=rrb.TimeRangeBoundary.infinite()))
    dt = p.meta.dt_s or 0.01

    def ts(name, contents, *, legend="RightTop", series=1, origin="/"):
        return rrb.TimeSeriesView(
            origin=origin, contents=contents, name=name, axis_x=whole_run,
            plot_legend=rrb.PlotLegend(corner=legend, visible=series <= 6),
            interaction=rrb.PlotInteraction(tooltip_mode="All"))

    def quantity_view(key: str):
        q = p.quantities[key]
        refs = [f"{q.folder()}/{r}" for r in q.refs] + [path for path, _ in q.extra]
        if not p.banded(key):
            return ts(q.title, [p.page_path(key, 1, p.n)] + refs, legend=q.legend,
                      series=p.n * q.per + q.beside)
        views = [ts(p.band_title(key), [p.band_path(key)] + refs, legend=q.legend, series=3 * q.per + q.beside)]
        views += [ts(p.page_title(key, a, b), [p.page_path(key, a, b)] + refs, legend=q.legend,
                     series=(b - a + 1) * q.per + q.beside) for a, b in p.follower_pages[key]]
        return rrb.Tabs(*views, active_tab=0)

    m = p.meta
    hidden = rrb.EntityBehavior(visible=False)
    flash = _window(p.flash_s, dt)
    overrides = {"/world/trails": _window(p.trail_s, dt), "/world/sensing/all": hidden,
                 "/world/edges/lost": flash, "/world/edges/new": flash}
    eye = None
    if p.eye is not None:
        eye = rrb.EyeControls3D(kind="Orbital", position=p.eye[0], look_target=p.eye[1], eye_up=[0.0, 0.0, 1.0])
    flock = rrb.Spatial3DView(origin="/world", name="the flock (3-D, LVLH) — edges: gold leader, blue "
                              "followers, green added since t = 0, red lost or dropped",
                              overrides=overrides, eye_controls=eye,
                              line_grid=rrb.LineGrid3D(visible=True, color=[60, 60, 60, 255]))
    status = rrb.TextDocumentView(origin="/status", name="status")
    events = rrb.TextLogView(
        origin="/events", name="events",
        columns=rrb.TextLogColumns(
            timeline_columns=[rre_b.TimelineColumn(TIMELINE_TIME), rre_b.TimelineColumn(TIMELINE_ROUND, visible=False)],
            text_log_columns=[rre_b.TextLogColumn("LogLevel"), rre_b.TextLogColumn("Body"),
                              rre_b.TextLogColumn("EntityPath", visible=False)]))
    graph = ["/series/graph/lambda_min_H", "/series/graph/zero"] + (
        ["/series/graph/lambda_min_H_delivered"] if m.links_impaired else [])
    flocking = [
        quantity_view("velocity_error"),
        ts("distances [m] against d̄, R and collision", ["/series/distances/**"],
           legend="RightTop", series=3 + 3),
        ts("λmin(H) > 0: the leader reaches every follower", graph, legend="RightBottom", series=len(graph)),
        ts("V (Lyapunov function): must not grow", ["/series/lyapunov"], series=1),
        quantity_view("u_norm"),
    ]
    estimator = [quantity_view("theta_error"), quantity_view("theta_drift")]
    if m.gains:
        heat = rrb.TensorView(origin="/gains/alpha", name="α_ij now (row i: follower, column j: agent, 0 = leader)",
                              scalar_mapping=rrb.TensorScalarMapping(colormap="Viridis", gamma=0.5),
                              view_fit="Fill")
        focus = ts(f"α_{p.focus}j of F{p.focus}", ["/series/alpha_focus"], series=PAGE_SERIES)
        estimator += [rrb.Tabs(heat, focus, active_tab=0), quantity_view("gains")]
    health = [
        ts("rounds/s (over the last second)", ["/health/rate/**"], series=2),
        ts("round time [ms]: median, p99", ["/health/round_ms"], series=2),
        ts("CPU [% of one core]", ["/health/cpu"], series=5),
        ts("memory [MB]", ["/health/memory"], series=5),
        ts("queues and rejected messages", ["/health/queues"], series=3),
    ]
    left = [flock, status, events]
    left_shares = [7, 1, 2.2]
    if m.faults:  # what failed, where: under the flock it is about
        faults = []
        if m.links_impaired:
            faults += [ts("measurements lost per round", ["/faults/lost"], series=1),
                       rrb.BarChartView(origin="/faults/lost_by_follower", name="lost so far, by follower i",
                                        plot_legend=rrb.PlotLegend(visible=False))]
        if p.fault_lanes:
            faults.append(rrb.StateTimelineView(origin="/faults/state", name="followers: answering, lost, saturated"))
        left.insert(1, rrb.Horizontal(*faults))
        left_shares = [5.5, 2.2, 1, 2.2]
    columns = [rrb.Vertical(*left, row_shares=left_shares), rrb.Vertical(*flocking), rrb.Vertical(*estimator),
               rrb.Vertical(*health)]
    shares = [36, 22, 22, 20]
    return rrb.Blueprint(
        rrb.Horizontal(*columns, column_shares=shares),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=TIMELINE_TIME, state="collapsed"),
    )
