"""The plant's telemetry out: the rounds' records gathered into batches (``TelemetryOut``)
and put by a thread of their own (``TelemetrySender``), on a session that connects only
where the plant connects (``collector_options``).

The round loop (plant/process.py) hands over, once a round, the values of the round that
just ended (``TelemetryOut.done``) and logs them while the followers compute the next
(``log_done``): a batch's records are packed only when it goes out (``flush``), in one
go, rather than one in each round, where a process woken once per round packs with cold
caches at several times the cost.  A batch goes out when it holds
``runtime.telemetry_batch_rounds`` records or its oldest waited ``TELEMETRY_MAX_AGE_S``.
"""
from __future__ import annotations

import dataclasses
import queue
import threading
import time

import zenoh

from zflock.net import wire
from zflock.net.inbox import Backlog

TELEMETRY_MAX_AGE_S = 0.2
"""The longest a record waits in the batch before the batch goes out (checked at each record)."""
TELEMETRY_BACKLOG = 1024
"""Most telemetry batches waiting for the sender thread (50 rounds each by default)."""
TELEMETRY_BACKLOG_BYTES = 64 * 2**20
"""Most bytes of telemetry waiting for the sender thread: with many followers a batch is
megabytes, and a count alone would let a stalled reader hold gigabytes in the plant."""
TELEMETRY_CLOSE_S = 5.0
"""How long the plant waits, at the end, for its telemetry backlog to go out."""


class TelemetrySender:
    """The plant's telemetry batches, put by a thread of their own: the round loop hands a
    batch over and goes on, so a reader that stops reading (with Zenoh's lowlatency
    transport a put waits for every subscriber's socket) holds up this thread, never a
    round.  At most ``max_batches`` batches and ``max_bytes`` bytes wait (a batch alone
    larger than ``max_bytes`` still goes when nothing waits); beyond that a batch is dropped
    and counted — its sequence number stays used, so the orchestrator sees the gap and the
    run is not reported ok."""

    def __init__(self, publisher, max_batches: int = TELEMETRY_BACKLOG, max_bytes: int = TELEMETRY_BACKLOG_BYTES):
        self._pub = publisher
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.backlog = Backlog(max_batches, max_bytes)
        self.sent = 0
        self.dropped = 0
        self.failed = 0
        self.put_since: float | None = None  # when the put under way began
        self.blocked_max_s = 0.0
        self._thread = threading.Thread(target=self._run, name="zflock-telemetry", daemon=True)
        self._thread.start()

    def send(self, parts: list[bytes]) -> bool:
        size = sum(len(part) for part in parts)
        if not self.backlog.admit(size):
            self.dropped += 1
            return False
        self._q.put((parts, size))
        return True

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            parts, size = item
            t0 = self.put_since = time.monotonic()
            try:
                for part in parts:
                    self._pub.put(part)
            except zenoh.ZError:
                self.failed += 1
            self.put_since = None
            self.blocked_max_s = max(self.blocked_max_s, time.monotonic() - t0)
            self.sent += 1
            self.backlog.release(size)

    @property
    def waiting(self) -> int:
        return self.backlog.items

    @property
    def waiting_bytes(self) -> int:
        return self.backlog.bytes

    def close(self, timeout_s: float) -> bool:
        """Let the backlog go out (up to ``timeout_s``); False if the thread is stuck."""
        self._q.put(None)
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def stats(self) -> dict:
        return {"telemetry_sent": self.sent, "telemetry_dropped": self.dropped, "telemetry_unsent": self.backlog.items,
                "telemetry_failed": self.failed, "telemetry_blocked_max_s": round(self.blocked_max_s, 3)}


class TelemetryOut:
    """The batch being gathered, numbered batches handed to ``sender`` (a ``TelemetrySender``,
    or anything with its ``send(parts)``; None until the plant's ``run`` starts one).  Used
    by the round loop under its lock only.

    A batch's items are a record's bytes (``log_record``: the final record) or a round's
    values ``(plant_k, leader_k, meas, controls, faults, answered)`` (``log_done``), packed
    at the flush (``wire.pack_round``: ``pack_record(make_record(...))``, compiled).  What
    waits is immutable (new arrays each round, read-only views) and bounded by the batch's
    size and age."""

    __slots__ = ("sender", "run_id", "batch_rounds", "max_age_s", "done", "seq", "_pending", "_first_k", "_last_k",
                 "_last_flush")

    def __init__(self, sender, run_id: str, batch_rounds: int, max_age_s: float = TELEMETRY_MAX_AGE_S):
        self.sender = sender
        self.run_id = run_id
        self.batch_rounds = int(batch_rounds)
        self.max_age_s = max_age_s
        self.done = None  # the values of the last completed round, not yet logged (set by the round loop)
        self.seq = 0  # the next batch's sequence number: the batches handed over so far
        self._pending: list = []
        self._first_k = self._last_k = 0
        self._last_flush = time.monotonic()

    def log_record(self, record: dict) -> None:
        self.log_packed(record["k"], wire.pack_record(record))

    def log_packed(self, k: int, item) -> None:
        """Round k's record (bytes, or the round's values) into the batch; the batch out if full or old."""
        if not self._pending:
            self._first_k = k
        self._pending.append(item)
        self._last_k = k
        if len(self._pending) >= self.batch_rounds or time.monotonic() - self._last_flush >= self.max_age_s:
            self.flush()

    def log_done(self) -> None:
        """The last completed round (``done``) into the batch, if it is not yet."""
        done = self.done
        if done is not None:
            self.log_packed(int(done[0].round), done)
            self.done = None

    def flush(self) -> None:
        """The batch out, its rounds packed here one after the other."""
        self._last_flush = time.monotonic()
        if not self._pending:
            return
        pack = wire.pack_round
        records = [item if type(item) is bytes else pack(*item[:5], answered=item[5]) for item in self._pending]
        self.sender.send(wire.encode_telemetry(records, self._first_k, self._last_k, self.seq, self.run_id))
        self.seq += 1
        self._pending = []


def collector_options(opts):
    """Zenoh options of the plant's telemetry session: connect where the plant connects
    (the orchestrator), listen nowhere — peers do not forward between other peers, so only
    the processes the plant connects to receive it.  None when the plant connects nowhere
    (the orchestrator connects to it instead): telemetry then goes out on the main session."""
    if not opts.connect:
        return None
    return dataclasses.replace(opts.connecting_only(), listen=())
