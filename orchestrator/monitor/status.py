"""The text and health views: the run's health samples (``HealthView``: /health/*), the
one-line status (``StatusView``: /status, round k of K, rate, ETA, pace, faults) and the
events log it places (/events, events that differ only in their sender as one line)."""
from __future__ import annotations

import time

import numpy as np

from orchestrator.monitor.stream import Stream, rr

PROCESS_LINES = ["plant", "leader", "orchestrator", "followers max", "followers median"]


def _sender_order(name: str) -> tuple:
    """plant, leader, orchestrator, then agent-1, agent-2, ... in number order."""
    if name.startswith("agent-") and name[6:].isdigit():
        return (1, int(name[6:]), "")
    return (0, 0, name)


class HealthView:
    """/health/rate/*, round_ms, cpu, memory, queues: one row per health sample (the run's
    supervisor makes one a second of wall time); ``last`` the last sample placed."""

    def __init__(self, out: Stream, meta) -> None:
        self.out, self.meta = out, meta
        self.last: dict | None = None
        self.prev: tuple[float, int] | None = None  # (wall_s, rejected total) of the last sample

    def static(self) -> None:
        out = self.out
        out.lines_style("/health/rate/rounds_per_s", ["rounds/s"], [(120, 220, 255)], [2.0])
        out.lines_style("/health/rate/pace", ["paced: pace / dt"], [(255, 200, 80)], [1.0])
        out.lines_style("/health/round_ms", ["median", "p99"], [(120, 220, 255), (255, 140, 60)], [2.0, 1.2])
        pcols = [(255, 120, 60), (255, 200, 0), (200, 200, 200), (120, 170, 255), (120, 220, 255)]
        out.lines_style("/health/cpu", PROCESS_LINES, pcols, [1.5] * 5)
        out.lines_style("/health/memory", PROCESS_LINES, pcols, [1.5] * 5)
        out.lines_style("/health/queues", ["telemetry batches waiting (plant)", "records waiting (monitor)",
                                           "rejected messages / s"],
                        [(120, 220, 255), (255, 200, 0), (255, 60, 60)], [1.5] * 3)

    def log(self, s: dict) -> None:
        def num(key):
            v = s.get(key)
            return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) else np.nan

        out, dt = self.out, self.meta.dt_s
        k = s.get("k")
        if not isinstance(k, int) or isinstance(k, bool) or k < 0:
            return  # not a sample of this run's rounds: nothing to place it at
        t = num("t")
        if not np.isfinite(t):
            t = k * (dt or 0.0)
        kk, tt = np.array([k]), np.array([t])
        out.scalars("/health/rate/rounds_per_s", kk, tt, [num("rounds_per_s")])
        pace = num("pace")
        if np.isfinite(pace) and dt:
            out.scalars("/health/rate/pace", kk, tt, [pace / dt])
        out.scalars("/health/round_ms", kk, tt, [[num("round_ms_p50"), num("round_ms_p99")]])
        procs = s.get("processes") if isinstance(s.get("processes"), dict) else {}

        def per(field):
            def val(name):
                v = procs.get(name, {}) if isinstance(procs.get(name), dict) else {}
                x = v.get(field)
                return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else np.nan

            own = val("orchestrator")
            if not np.isfinite(own):
                own = val("zflock")
            agents = [val(nm) for nm in procs if nm.startswith("agent-")]
            agents = [x for x in agents if np.isfinite(x)]
            return [val("plant"), val("leader"), own, max(agents) if agents else np.nan,
                    float(np.median(agents)) if agents else np.nan]

        out.scalars("/health/cpu", kk, tt, [per("cpu_pct")])
        out.scalars("/health/memory", kk, tt, [per("rss_mb")])
        rejected = s.get("rejected") if isinstance(s.get("rejected"), dict) else {}
        total = sum(int(v) for v in rejected.values() if isinstance(v, int) and not isinstance(v, bool))
        wall = num("wall_s")
        rate = np.nan
        if self.prev is not None and np.isfinite(wall) and wall > self.prev[0]:
            rate = max(0, total - self.prev[1]) / (wall - self.prev[0])
        if np.isfinite(wall):
            self.prev = (wall, total)
        out.scalars("/health/queues", kk, tt, [[num("telemetry_waiting"), num("monitor_waiting"), rate]])
        self.last = s


class StatusView:
    """/status (a markdown TextDocument) and /events (a TextLog): where the run is, from
    the rounds logged, the last health sample and the other views' counts."""

    def __init__(self, out: Stream, meta, health: HealthView, graph, faults) -> None:
        self.out, self.meta = out, meta
        self.health, self.graph, self.faults = health, graph, faults  # read for their counts
        self.last_k: int | None = None  # the last round logged (None: none yet)
        self.t_of_last = 0.0
        self.ended = False  # the final record was logged
        self.rate_ref: tuple[float, int] | None = None  # (wall, k) to estimate the rate without health
        self.rate_est: float | None = None

    def note_rounds(self, b) -> None:
        """The last round logged, and the rounds/s the status shows, measured over a second
        or more of wall time."""
        now = time.monotonic()
        if self.rate_ref is None:
            self.rate_ref = (now, int(b.k[0]))
        elif now - self.rate_ref[0] >= 1.0:
            self.rate_est = (int(b.k[-1]) - self.rate_ref[1]) / (now - self.rate_ref[0])
            self.rate_ref = (now, int(b.k[-1]))
        self.last_k = int(b.k[-1])
        self.t_of_last = float(b.t[-1])

    def text(self) -> str:
        """The one-line status: rounds done of K, time, rate and round time, ETA, pace, the
        loss policy, faults so far, the kernels (markdown)."""
        m = self.meta
        k = self.last_k
        K = m.rounds_planned
        h = self.health.last or {}
        parts = []
        if k is None:
            parts.append("waiting for the first round")
        else:  # rounds done, as the progress line counts them: the last record logged is round done − 1
            done = k if self.ended else k + 1
            t_done = self.t_of_last + (0.0 if self.ended else (m.dt_s or 0.0))
            how = "**finished**: " if self.ended else ("**paused** after " if h.get("paused") else "")
            of = f" of {K:,}" if K is not None else ""
            T = f" of {m.duration_s:g}" if m.duration_s else ""
            parts.append(f"{how}**{done:,}**{of} rounds · t = {t_done:.2f}{T} s")
        rate = h.get("rounds_per_s") if isinstance(h.get("rounds_per_s"), (int, float)) else self.rate_est
        if rate:
            text = f"{rate:,.0f} rounds/s"
            p50, p99 = h.get("round_ms_p50"), h.get("round_ms_p99")
            if isinstance(p50, (int, float)) and isinstance(p99, (int, float)):
                text += f" (round {p50:.2f} ms, p99 {p99:.2f} ms)"
            parts.append(text)
            if k is not None and K is not None and not self.ended and not h.get("paused") and rate > 0:
                parts.append(f"ETA {max(0, K - k - 1) / rate:,.0f} s")
        pace = h.get("pace", m.pace)
        parts.append("as fast as it goes" if not pace else f"pace ×{pace:g}")
        parts.append(f"on follower loss: {m.loss_policy}")
        faults = []
        if m.links_impaired:
            faults.append(f"{int(self.faults.lost_by_follower.sum()):,} measurements lost")
        if m.saturation:
            faults.append(f"{self.faults.saturated_rounds:,} saturated inputs")
        if m.outages:
            faults.append(f"{self.faults.outage_rounds:,} follower-rounds lost")
        faults.append(f"{self.graph.added} edges added, {self.graph.lost} lost")
        parts.append("faults: " + ", ".join(faults) if len(faults) > 1 else faults[0])
        kern = h.get("kernels") or m.kernels
        if kern:
            parts.append(f"kernels: {kern}")
        parts.append(f"{m.n_followers} followers, {m.mode}")
        return " · ".join(parts)

    def log(self) -> None:
        k = self.last_k if self.last_k is not None else 0
        self.out.at("/status", k, self.t_of_last, rr().TextDocument(self.text(), media_type="text/markdown"))

    def log_events(self, events: list[tuple[int | None, float | None, str, str]]) -> None:
        """Queued events (k, t, text, level), placed at the last round logged where they
        name none; those whose text differs only in its "[sender] " head, one line."""
        groups: dict[tuple[str, str], list] = {}
        order: list[tuple[str, str]] = []
        for k, t, text, level in events:
            sender, body = "", text
            if text.startswith("[") and "] " in text:
                sender, body = text[1:text.index("] ")], text[text.index("] ") + 2:]
            key = (level, body if sender else text)
            if key not in groups:
                groups[key] = []
                order.append(key)
            groups[key].append((k, t, sender, text))
        ks, ts, texts, levels = [], [], [], []
        for key in order:
            items = groups[key]
            k, t = items[-1][0], items[-1][1]
            if k is None:
                k, t = (self.last_k or 0), (self.t_of_last if t is None else float(t))
            elif t is None:
                t = int(k) * (self.meta.dt_s or 0.0)
            senders = sorted((s for *_, s, _ in items if s), key=_sender_order)
            if len(items) == 1 or len(senders) != len(items):
                for _, _, _, text in items:
                    ks.append(int(k)), ts.append(float(t)), texts.append(text), levels.append(key[0])
                continue
            shown = ", ".join(senders[:3]) + (f" … {senders[-1]}" if len(senders) > 4 else
                                              (f", {senders[3]}" if len(senders) == 4 else ""))
            ks.append(int(k)), ts.append(float(t)), levels.append(key[0])
            texts.append(f"[{len(senders)} processes: {shown}] {key[1]}")
        self.out.events(ks, ts, texts, levels)
