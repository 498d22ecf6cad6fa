"""The live view's own queue and thread in a distributed run: the orchestrator hands the
monitor each batch of records, each events.log line and each health sample and goes on,
so a monitor slower than the run never holds up the collection of telemetry."""
from __future__ import annotations

import queue
import threading

from orchestrator.run.procgroup import lower_this_thread
from zflock.net.inbox import Backlog

MONITOR_BACKLOG = 2048  # telemetry batches waiting for the monitor; beyond, the monitor skips (and counts) them
MONITOR_BACKLOG_BYTES = 128 * 2**20  # and the most bytes of their arrays (a batch at N = 64 is megabytes)


class MonitorFeed:
    """The live view's own queue and thread: the orchestrator hands each batch of records
    (and each events.log line) over and goes on, so a monitor slower than the run never
    holds up the collection of telemetry.  Up to MONITOR_BACKLOG batches and
    MONITOR_BACKLOG_BYTES bytes of their arrays wait (zflock/net/inbox.py ``Backlog``) — the
    monitor then lags; beyond that it skips batches (``dropped``; the run's log has them
    all).  ``close`` waits for the backlog.  A monitor that raises on records is disabled
    (``failed``); one that cannot show events only loses the events."""

    def __init__(self, monitor, max_batches: int = MONITOR_BACKLOG, max_bytes: int = MONITOR_BACKLOG_BYTES):
        self.monitor = monitor
        self.backlog = Backlog(max_batches, max_bytes)
        self.dropped = 0
        self.failed: BaseException | None = None
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="zflock-monitor-feed", daemon=True)
        self._thread.start()

    @staticmethod
    def batch_bytes(records: list[dict]) -> int:
        """The bytes a batch holds: its arrays' buffers, plus a little per other value."""
        return sum(getattr(value, "nbytes", 64) for record in records for value in record.values())

    def records(self, records: list[dict]) -> None:
        if self.failed is not None:
            return
        size = self.batch_bytes(records)
        if not self.backlog.admit(size):
            self.dropped += 1
            return
        self._q.put(("records", (records, size)))

    def event(self, text: str, level: str) -> None:
        if self.failed is None and self.backlog.items < self.backlog.max_items:
            self._q.put(("event", (text, level)))

    def health(self, sample: dict) -> None:
        """A health sample (orchestrator/run/health.py) for ``monitor.health``: skipped if the
        monitor has no such method or it once raised (``health_failed``)."""
        if (self.failed is None and self.health_failed is None and getattr(self.monitor, "health", None) is not None
                and self.backlog.items < self.backlog.max_items):
            self._q.put(("health", sample))

    health_failed: BaseException | None = None

    def _run(self) -> None:
        lower_this_thread()  # V and the view's records: after the rounds (procgroup.BACKGROUND_NICE)
        while True:
            item = self._q.get()
            if item is None:
                return
            what, data = item
            if what == "records":
                data, size = data
                self.backlog.release(size)
                if self.failed is None:
                    try:
                        self.monitor.log_records(data)
                    except Exception as exc:  # noqa: BLE001 - a viewer problem must not cost the run
                        self.failed = exc
            elif what == "health":
                if self.failed is None and self.health_failed is None:
                    try:
                        self.monitor.health(data)
                    except Exception as exc:  # noqa: BLE001 - a viewer problem must not cost the run
                        self.health_failed = exc
            elif self.failed is None:
                try:
                    self.monitor.event(*data)
                except Exception:  # noqa: BLE001
                    pass

    def close(self, stuck_s: float = 30.0) -> None:
        """Wait for the backlog — as long as the monitor takes batches in; one that has
        taken none for ``stuck_s`` is left behind (``stuck``)."""
        self._q.put(None)
        while self._thread.is_alive():
            waiting = self.backlog.items
            self._thread.join(stuck_s)
            if self._thread.is_alive() and self.backlog.items >= waiting:
                self.stuck = True
                return

    stuck = False
