"""``logs/events.log``: every process's events and the orchestrator's own lines, one line
each (``HH:MM:SS [sender] level: text``), every text printable (``wire.printable``) under
the sender named by the key it came on; at most ``EVENT_LINES_PER_S`` lines a second from
one sender (the rest counted, one line a second says how many); each line also goes to the
live view's feed.  No Zenoh: testable on its own."""
from __future__ import annotations

import time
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
