"""The backlogs between a run and a slow reader are bounded in bytes, not only in batches:
at N = 64 one telemetry batch is megabytes, so a count of batches alone let a stalled
reader (the orchestrator for the plant, the viewer for the orchestrator) hold gigabytes."""
from __future__ import annotations

import threading
import time

import numpy as np

from orchestrator.run.distributed import _MonitorFeed
from plant.process import TelemetrySender


class _BlockedPublisher:
    """A Zenoh publisher whose put waits until released (a subscriber that stopped reading)."""

    def __init__(self):
        self.release = threading.Event()
        self.put_sizes: list[int] = []

    def put(self, payload: bytes) -> None:
        self.release.wait(10.0)
        self.put_sizes.append(len(payload))


def _wait_until(cond, timeout_s: float = 5.0) -> None:
    t_end = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < t_end:
        time.sleep(0.005)


def test_telemetry_backlog_is_bounded_in_bytes():
    pub = _BlockedPublisher()
    sender = TelemetrySender(pub, max_batches=1000, max_bytes=10_000)
    batch = [b"x" * 1500, b"y" * 1500]  # 3000 bytes a batch
    assert sender.send(batch)  # taken by the thread, which then waits in put
    _wait_until(lambda: sender.waiting == 1 and sender.put_since is not None)
    accepted = [sender.send(batch) for _ in range(20)]
    # the batch under way counts: 3 of 3000 bytes fit beside it under 10 000, the rest drop
    assert accepted.count(True) == 2 and sender.dropped == 18
    assert sender.waiting_bytes <= 10_000
    pub.release.set()
    assert sender.close(5.0)
    assert sender.sent == 3 and sender.waiting_bytes == 0
    assert pub.put_sizes == [1500] * 6


def test_one_telemetry_batch_larger_than_the_bound_still_goes_when_nothing_waits():
    pub = _BlockedPublisher()
    pub.release.set()
    sender = TelemetrySender(pub, max_batches=10, max_bytes=100)
    assert sender.send([b"z" * 1000])
    assert sender.close(5.0) and sender.sent == 1 and sender.dropped == 0


class _SlowMonitor:
    def __init__(self):
        self.release = threading.Event()
        self.batches = 0

    def log_records(self, records):
        self.release.wait(10.0)
        self.batches += 1

    def event(self, text, level):
        pass


def test_monitor_backlog_is_bounded_in_bytes():
    monitor = _SlowMonitor()
    feed = _MonitorFeed(monitor, max_batches=1000, max_bytes=4 * 2**20)
    record = {"k": 1, "q": np.zeros((64, 3)), "alpha": np.zeros((64, 64))}
    batch = [dict(record) for _ in range(50)]  # ≈ 1.7 MB, as at N = 64 with dense α
    size = _MonitorFeed.batch_bytes(batch)
    assert 1.5e6 < size < 2e6
    for _ in range(30):
        feed.records(batch)
    assert feed.backlog.bytes <= 4 * 2**20 + size
    assert feed.dropped >= 27
    monitor.release.set()
    feed.close(5.0)
    assert monitor.batches == 30 - feed.dropped
