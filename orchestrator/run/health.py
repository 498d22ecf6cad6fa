"""A run's health, once a second: how fast the rounds go, whether they are paused or paced,
what waits where, and what each local process costs — for ``RUN/logs/health.jsonl`` and
the live monitor (``monitor.health(sample)``).

One sample (``SAMPLE_KEYS``, exactly these keys, in both run modes)::

    k                  int    the last round started (the plant's, distributed)
    t                  float  its simulated time [s]
    wall_s             float  since the rounds began [s]
    rounds_per_s       float | None   rounds ended over the last second (None: not known yet)
    round_ms_p50       float | None   median busy span of those rounds (a round's start to
    round_ms_p99       float | None   its controls applied) [ms]; None when none ended
    paused             bool
    pace               float | None   × real time; None: as fast as it goes
    telemetry_waiting  int | None     batches in the plant's telemetry sender (None in-process)
    monitor_waiting    int | None     telemetry batches waiting for the monitor (None: no
                                      monitor, or in-process, where it is fed in the loop)
    rejected           {name: int}    messages each process rejected so far (as it reported)
    processes          {name: {"cpu_pct": float, "rss_mb": float}}
                                      every local process of the run still running: CPU in %
                                      of one core since the last sample, resident memory
    kernels            "compiled" | "python"   which forms of the per-round kernels run

The distributed run builds it from the plant's latest "health" event (zflock/net/wire.py
``HEALTH_FIELDS``) and its own sampling of its children (orchestrator/run/distributed.py
``_tick``); the in-process run from its own loop (zflock/api.py).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

SAMPLE_KEYS = ("k", "t", "wall_s", "rounds_per_s", "round_ms_p50", "round_ms_p99", "paused", "pace",
               "telemetry_waiting", "monitor_waiting", "rejected", "processes", "kernels")
HEALTH_S = 1.0
"""Wall time between two samples."""


KERNELS_PARTLY = "compiled physics, python wire codec"
"""``kernels_in_use()`` when the core's kernels are compiled but the wire codec is not."""


def kernels_in_use() -> str:
    """"compiled", "python" or ``KERNELS_PARTLY``: which forms of the per-round kernels
    (zflock/core/kernels.py) and of the wire codec (zflock/net/codec.py) this interpreter
    runs; a run's processes are forked from it or run the same code."""
    from zflock.core import kernels
    from zflock.net import codec

    if not kernels.AVAILABLE:
        return "python"
    return "compiled" if codec.AVAILABLE else KERNELS_PARTLY


def make_sample(*, k: int, t: float, wall_s: float, rounds_per_s: float | None = None,
                round_ms_p50: float | None = None, round_ms_p99: float | None = None, paused: bool = False,
                pace: float | None = None, telemetry_waiting: int | None = None, monitor_waiting: int | None = None,
                rejected: dict | None = None, processes: dict | None = None, kernels: str | None = None) -> dict:
    """One sample with exactly ``SAMPLE_KEYS`` (module docstring)."""
    def num(x):
        return None if x is None else round(float(x), 3)

    return {"k": int(k), "t": float(f"{float(t):.12g}"), "wall_s": round(float(wall_s), 3),
            "rounds_per_s": num(rounds_per_s), "round_ms_p50": num(round_ms_p50), "round_ms_p99": num(round_ms_p99),
            "paused": bool(paused), "pace": None if pace is None else float(pace),
            "telemetry_waiting": None if telemetry_waiting is None else int(telemetry_waiting),
            "monitor_waiting": None if monitor_waiting is None else int(monitor_waiting),
            "rejected": dict(rejected or {}), "processes": dict(processes or {}),
            "kernels": kernels or kernels_in_use()}


class ProcessSampler:
    """CPU and resident memory of processes by pid (psutil, one cached ``Process`` each):
    CPU in % of one core since the last sample (the first: since the process started).
    A process that has exited is skipped, and forgotten."""

    def __init__(self):
        self._procs: dict[int, tuple] = {}  # pid -> (psutil.Process, cpu seconds, when)

    def sample(self, pids: dict[str, int]) -> dict[str, dict]:
        import psutil

        out: dict[str, dict] = {}
        now = time.monotonic()
        seen = set()
        for name, pid in pids.items():
            seen.add(pid)
            entry = self._procs.get(pid)
            try:
                proc = entry[0] if entry is not None else psutil.Process(pid)
                with proc.oneshot():
                    if proc.status() == psutil.STATUS_ZOMBIE:
                        raise psutil.ZombieProcess(pid)
                    times = proc.cpu_times()
                    cpu = times.user + times.system
                    rss = proc.memory_info().rss
                    if entry is None:
                        since = time.time() - proc.create_time()
                        pct = 100.0 * cpu / since if since > 0 else 0.0
                    else:
                        span = now - entry[2]
                        pct = 100.0 * (cpu - entry[1]) / span if span > 0 else 0.0
            except (psutil.NoSuchProcess, psutil.ZombieProcess, psutil.AccessDenied, ProcessLookupError):
                self._procs.pop(pid, None)
                continue
            self._procs[pid] = (proc, cpu, now)
            out[name] = {"cpu_pct": round(max(pct, 0.0), 1), "rss_mb": round(rss / 2**20, 1)}
        for pid in [p for p in self._procs if p not in seen]:
            del self._procs[pid]
        return out


class HealthLog:
    """``logs/health.jsonl``: one JSON line per sample, flushed.  A write that fails (a full
    disk) turns it off and is reported once (``error``): health is for watching, the run's
    numbers do not depend on it."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.error: str | None = None
        self.samples = 0
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "a", encoding="utf-8")
        except OSError as exc:
            self._f = None
            self.error = f"cannot write {self.path}: {exc.strerror or exc}"

    def write(self, sample: dict) -> None:
        if self._f is None:
            return
        try:
            self._f.write(json.dumps(sample, separators=(",", ":")) + "\n")
            self._f.flush()
            self.samples += 1
        except (OSError, ValueError) as exc:
            self.error = f"cannot write {self.path}: {getattr(exc, 'strerror', None) or exc}"
            self.close()

    def close(self) -> None:
        if self._f is not None:
            try:
                self._f.close()
            except OSError:
                pass
            self._f = None


def call_health(monitor, sample: dict) -> bool:
    """``monitor.health(sample)`` if the monitor has it; False if it raised (never passed on)."""
    fn = getattr(monitor, "health", None)
    if fn is None:
        return True
    try:
        fn(sample)
    except Exception:  # noqa: BLE001 - a monitor problem must not cost the run
        return False
    return True
