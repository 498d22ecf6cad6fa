"""``logs/events.log``: every process's events and the orchestrator's own lines, one line
each (``HH:MM:SS [sender] level: text``), every text printable (``wire.printable``) under
the sender named by the key it came on; at most ``EVENT_LINES_PER_S`` lines a second from
one sender (the rest counted, one line a second says how many); each line also goes to the
live view's feed; ``EventIntake`` checks an event as it comes in.  No Zenoh: testable on
its own."""
from __future__ import annotations

import hashlib
import time
from collections import deque
from pathlib import Path
from typing import Callable

from zflock.net import wire

EVENT_LINES_PER_S = 100  # events.log lines per sender per second; beyond, counted


class EventLog:
    """``line(sender, level, text)`` writes one line; ``may_log(sender)`` is the per-sender
    rate limit for a process's own log events; ``tick()`` (once a second) says what was
    not shown; ``presence(kind, name)`` a join (once per process) or a leave.  A write that
    fails (a full disk) closes the file and calls ``on_disk_error(text)`` once."""

    def __init__(self, path: Path, on_disk_error: Callable[[str], None] = lambda text: None,
                 clock: Callable[[], float] = time.monotonic):
        self.path = Path(path)
        self._file = open(self.path, "a", encoding="utf-8")
        self._on_disk_error = on_disk_error
        self._clock = clock
        self.feed = None  # the live view's feed (feed.MonitorFeed), once there is one
        self._lines: dict[str, int] = {}  # sender -> lines this second
        self._suppressed: dict[str, int] = {}
        self._window_t0 = clock()
        self._joined: set[str] = set()

    def line(self, sender: str, level: str, text: str) -> None:
        text = wire.printable(text)
        stamp = f"{time.strftime('%H:%M:%S')} [{wire.printable(sender)}] {level}: {text}\n"
        if self._file is not None:
            try:
                self._file.write(stamp)
                self._file.flush()
            except OSError as exc:  # a full disk: no more events.log, and the run stops
                self._file = None
                self._on_disk_error(f"cannot write {self.path}: {exc.strerror}")
        if self.feed is not None:  # events are few (joins, leaves, rejections, the end): rate-limited below
            self.feed.event(f"[{sender}] {text}", level)

    def may_log(self, sender: str) -> bool:
        """At most EVENT_LINES_PER_S log lines a second from one sender."""
        n = self._lines.get(sender, 0) + 1
        self._lines[sender] = n
        if n <= EVENT_LINES_PER_S:
            return True
        self._suppressed[sender] = self._suppressed.get(sender, 0) + 1
        return False

    def tick(self) -> None:
        """Once a second: a line per sender for the events not shown."""
        now = self._clock()
        if now - self._window_t0 < 1.0:
            return
        for sender, count in self._suppressed.items():
            self.line("orchestrator", "warning", f"{count} more events from {sender} in the last "
                      f"{now - self._window_t0:.1f} s not shown (more than {EVENT_LINES_PER_S} a second)")
        self._lines.clear()
        self._suppressed.clear()
        self._window_t0 = now

    def presence(self, kind: str, name: str) -> None:
        """A join (once per process) or a leave.  A leave is news, not a failure: every
        process leaves at the end, and a loss mid-run is reported as an error by whoever
        notices it (the plant's abort, the orchestrator's end)."""
        if kind == "joined" and name not in self._joined:
            self._joined.add(name)
            self.line(name, "info", "joined the run (liveliness token declared)")
        elif kind == "left":
            self.line(name, "info", "left the run (liveliness token gone)")

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


class EventIntake:
    """An event taken in: its sender from the key it came on (``event/<name>``: access
    control lets ``<name>`` alone publish there) and checked against the message's own
    field (``wire.decode_event``); an exact copy of one already taken is a replay; an
    event on ``event/orchestrator`` is never this orchestrator's own (its publisher is
    remote-only), so it is kept as forged (``forged``).  ``decode(key, payload)`` gives the
    event to act on, or None.  No Zenoh."""

    SEEN = 4096  # digests of the events taken, to drop replays
    MAX_FORGED = 20

    def __init__(self, keys, run_id: str, note_reject: Callable, log_line: Callable[[str, str, str], None]):
        self.keys, self.run_id, self.note_reject, self.log_line = keys, run_id, note_reject, log_line
        self._seen: deque[bytes] = deque(maxlen=self.SEEN)
        self._seen_set: set[bytes] = set()
        self.forged: list[str] = []  # texts of events on event/orchestrator (never this orchestrator's)

    def decode(self, key: str, payload: bytes):
        sender = self.keys.name_of_event(key)
        try:
            if sender is None:
                raise wire.WireError(f"{key!r} is not a process's event key")
            ev = wire.decode_event(payload, run=self.run_id, sender=sender)
        except wire.WireError as exc:
            self.note_reject(key, str(exc), payload)
            return None
        digest = hashlib.blake2b(payload, digest_size=16).digest()
        if digest in self._seen_set:
            self.note_reject(key, "an exact copy of an event already taken (a replay)", payload)
            return None
        if len(self._seen) == self._seen.maxlen:
            self._seen_set.discard(self._seen[0])
        self._seen.append(digest)
        self._seen_set.add(digest)
        if sender == "orchestrator":
            if len(self.forged) < self.MAX_FORGED:
                self.forged.append(ev.text)
                self.log_line("orchestrator", "warning",
                              f"a '{ev.kind}' on {key} that this orchestrator did not send ({ev.text!r}): another "
                              "process publishes as the orchestrator (nothing authenticates senders with "
                              "--security off)")
            return None
        return ev
