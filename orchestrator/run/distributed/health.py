"""The distributed run's health samples, once a second (orchestrator/run/health.py says what a
sample holds): the plant's latest "health" event (it is not written to events.log) with
this orchestrator's sampling of every local process's CPU and memory, the monitor's
backlog and every process's rejections — to ``logs/health.jsonl`` and the live view."""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Callable

from orchestrator.run.health import HEALTH_S, HealthLog, ProcessSampler, kernels_in_use, make_sample


class HealthReporter:
    """``plant(stats)`` the plant's latest health event; ``due()`` whether a sample is
    due; ``report(...)`` makes one, writes it and hands it to ``feed``.  ``rate(dt_s)``
    how fast the run goes now, × real time (for the keys: halving the pace from "as fast
    as it goes")."""

    def __init__(self, path: Path, dt_s: float, log_line: Callable[[str, str, str], None]):
        self.dt_s = float(dt_s)
        self.log_line = log_line
        self.log = HealthLog(path)
        self.plant_stats: dict | None = None
        self.samples = 0
        self.t_ready: float | None = None  # the rounds began (perf_counter); no sample before
        self._due = 0.0
        self._procs = ProcessSampler()
        self._kernels = kernels_in_use()

    def start(self, t_ready: float) -> None:
        self.t_ready = t_ready
        self._due = time.monotonic() + HEALTH_S

    def plant(self, stats: dict) -> None:
        self.plant_stats = stats

    def rate(self) -> float | None:
        h = self.plant_stats
        rate = h.get("rounds_per_s") if h else None
        return None if not rate else rate * self.dt_s

    def due(self) -> bool:
        return self.t_ready is not None and time.monotonic() >= self._due

    def report(self, *, last_k: int, paused_asked: bool, pace: float | None, pids: dict[str, int],
               rejected: dict, feed=None) -> dict | None:
        """One sample (None before the rounds began), written and handed to ``feed``."""
        self._due = time.monotonic() + HEALTH_S
        if self.t_ready is None:
            return None
        h = self.plant_stats or {}
        k = h.get("k", max(last_k, 0))
        pids = {**pids, "orchestrator": os.getpid()}
        rejected = dict(rejected)
        if "rejected" in h:
            rejected["plant"] = h["rejected"]
        sample = make_sample(
            k=k, t=h.get("t", k * self.dt_s), wall_s=time.perf_counter() - self.t_ready,
            rounds_per_s=h.get("rounds_per_s"), round_ms_p50=h.get("round_ms_p50"), round_ms_p99=h.get("round_ms_p99"),
            paused=h.get("paused", paused_asked), pace=h.get("pace", pace),
            telemetry_waiting=h.get("telemetry_waiting"),
            monitor_waiting=feed.backlog.items if feed is not None else None,
            rejected=rejected, processes=self._procs.sample(pids), kernels=self._kernels)
        self.samples += 1
        log = self.log
        log.write(sample)
        if log.error is not None and log.samples >= 0:
            self.log_line("orchestrator", "warning", f"{log.error}: no more health samples are written")
            log.samples = -1 << 62  # (said once)
        if feed is not None:
            feed.health(sample)
        return sample

    def close(self) -> None:
        self.log.close()
