"""A process's inbound messages: bounded, checked before they are queued, and never
blocking Zenoh.

Why: a Zenoh FIFO channel handler blocks the Zenoh thread that delivers into it once it is
full, and a ``put`` delivers to the process's own matching subscribers on the calling
thread.  A flood of junk on a process's key therefore filled its channel, and the next put
of its own (a rejection event) blocked its main thread — the only reader of that channel —
for good: the plant deadlocked with every thread in a futex wait (a junk flood did it).  Here the
Zenoh callback never waits for anything: it puts into a Python queue or drops.

Each subscription has a ``Gate``: what it lets into the one queue the process's main
thread reads.  In the Zenoh callback, before the payload is even copied out of Zenoh:

1. its length, against the gate's ``max_bytes`` (``wire.Limits``: the largest message
   of that type this scenario produces);
2. its header, against the gate's ``prefixes`` (``wire.header_prefix``: type, run and the
   rounds the receiver can act on) — junk, stale and wrong-run messages stop here;
3. an exact copy, on the same key, of a message the receiver has taken already
   (``seen``: replays);
4. the gate's ``capacity``: at most that many of its messages wait in the queue, so no one
   key can crowd out another's.

What fails is dropped and counted in the process's ``RejectLog`` with its reason (the
reason is worked out only for a message that failed, from its header:
``wire.explain_header``).  The main thread then decodes and validates in full
(zflock/net/wire/) what got through.  ``wake`` (a watchdog, a lost process) and control
items bypass the gates and are never dropped.

Cost per message, measured on the 2-core VM: the callback style is as fast as a FIFO
channel read in the main thread for a ping-pong between two processes (30–46 µs round
trips either way); the checks above are a few C calls.
"""
from __future__ import annotations

import queue
import re
import threading
import time
import traceback
from typing import Callable, Iterable

from zflock.net import wire


class Backlog:
    """What waits for a consumer thread, bounded in items and in bytes: ``admit(size)``
    takes an item in or says to drop it (False); ``release(size)`` once the consumer has
    taken it.  An item alone larger than ``max_bytes`` is taken when nothing waits, so a
    bound in bytes never stops everything.  Safe from any thread."""

    def __init__(self, max_items: int, max_bytes: int):
        self.max_items = int(max_items)
        self.max_bytes = int(max_bytes)
        self.items = 0
        self.bytes = 0
        self._lock = threading.Lock()

    def admit(self, size: int) -> bool:
        with self._lock:
            if self.items >= self.max_items or (self.items and self.bytes + size > self.max_bytes):
                return False
            self.items += 1
            self.bytes += size
            return True

    def release(self, size: int) -> None:
        with self._lock:
            self.items -= 1
            self.bytes -= size


class RejectLog:
    """Rejected messages, counted per reason and reported at most once per ``period_s``
    per reason with the first ``examples`` kept: a flood costs a line per reason per
    period, not a line per message.  ``note`` may run on any thread (Zenoh callbacks);
    ``flush`` runs on the process's main thread and calls ``emit(text, total)`` once per
    reason seen since the last flush (``total``: rejections so far).  Reasons are the
    wire's own texts with their numbers masked, so their kinds are few: ``max_reasons``
    (32) a period bounds the lines, and a slow round that takes in every kind of bad
    message at once (tests/test_failures.py) still names each (16 did not, under load)."""

    OTHER = "(other reasons)"

    def __init__(self, emit: Callable[[str, int], None], period_s: float = 1.0, examples: int = 2,
                 max_reasons: int = 32):
        self.emit = emit
        self.period_s = float(period_s)
        self.examples = int(examples)
        self.max_reasons = int(max_reasons)
        self.total = 0
        self._lock = threading.Lock()
        self._window: dict[str, list] = {}  # reason kind -> [count, [(key, reason, payload head)]]
        self._t0 = time.monotonic()

    @staticmethod
    def kind_of(reason: str) -> str:
        """A reason with its numbers masked: "stale message: round 3, expected round 5" and
        "... round 8, expected round 9" are one kind (quoted values stay: which sender, which
        run; at most ``max_reasons`` kinds a period, the rest counted together)."""
        return _MASK.sub("#", reason)[:160]

    def note(self, key: str, reason: str, payload: bytes | None = None) -> None:
        kind = self.kind_of(reason)
        with self._lock:
            self.total += 1
            w = self._window.get(kind)
            if w is None:
                if len(self._window) >= self.max_reasons:
                    kind = self.OTHER
                    w = self._window.get(kind)
                if w is None:
                    w = self._window[kind] = [0, []]
            w[0] += 1
            if len(w[1]) < self.examples:
                w[1].append((key, reason, payload[:512] if payload else None))

    def due(self) -> bool:
        """Something to report and the period is over (a cheap read, no lock)."""
        return bool(self._window) and time.monotonic() - self._t0 >= self.period_s

    def flush(self, force: bool = False) -> None:
        now = time.monotonic()
        with self._lock:
            if not self._window or (not force and now - self._t0 < self.period_s):
                return
            window, self._window = self._window, {}
            dt, self._t0 = now - self._t0, now
            total = self.total
        for kind, (count, examples) in window.items():
            first = _example(*examples[0])
            if kind == self.OTHER:
                text = f"rejected {count} messages for still other reasons in {dt:.1f} s, the first {first}"
            elif count == 1:
                text = f"rejected {first}"
            else:
                text = f"rejected {count} messages in {dt:.1f} s, the first {first}"
                if len(examples) > 1 and examples[1][1] != examples[0][1]:
                    text += f"; another {_example(*examples[1])}"
            self.emit(text, total)


_MASK = re.compile(r"-?\d+(?:\.\d+)?(?:e-?\d+)?")


def _example(key: str, reason: str, payload: bytes | None) -> str:
    sender = wire.sender_of(payload) if payload else None
    return f"a message on {key}" + (f" (claims to be from {sender!r})" if sender else "") + f": {reason}"


class Gate:
    """What one subscription lets into an ``Inbox`` (module docstring).  The process's
    main thread may replace ``prefixes`` and mutate ``seen`` at any time (the callback
    reads each once per message)."""

    __slots__ = ("name", "key", "max_bytes", "prefixes", "seen", "explain", "capacity", "queued", "handler", "fast",
                 "refresh")

    def __init__(self, name: str, *, max_bytes: int, prefixes: tuple[bytes, ...] = (),
                 explain: Callable[[bytes], str] | None = None, capacity: int = 256, key: str | None = None,
                 handler: Callable[[str, bytes], None] | None = None,
                 fast: Callable[[str, bytes], bool] | None = None, refresh: Callable[[], None] | None = None):
        self.name = name
        self.key = key  # the one key of a single-key subscription (saves formatting it per message)
        self.max_bytes = int(max_bytes)
        self.prefixes = prefixes
        self.seen: set[tuple[str, bytes]] = set()  # (key, payload) of messages taken
        self.explain = explain or (lambda data: "header not as expected")
        self.capacity = int(capacity)
        self.queued = 0
        self.handler = handler  # called in the callback thread instead of queueing (see Inbox.subscribe)
        self.fast = fast  # tried first in the callback thread: True if it took the message (see Inbox.subscribe)
        self.refresh = refresh  # brings prefixes and seen up to date before the checks (see Inbox.subscribe)

    def __repr__(self) -> str:
        return f"Gate({self.name!r})"


WAKE = Gate("wake", max_bytes=0, capacity=0)
"""The gate of ``Inbox.wake`` items."""
CONTROL = Gate("control", max_bytes=0, capacity=0)
"""The gate of ``Inbox.put`` items (not from Zenoh: joins, leaves, signals)."""


class Inbox:
    """One queue of ``(gate, key, payload bytes)`` fed by Zenoh callbacks through gates."""

    def __init__(self, rejects: RejectLog):
        self.rejects = rejects
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._subs: list = []

    def subscribe(self, session, key_expr: str, gate: Gate, **options):
        """Declare a subscriber on ``key_expr`` whose samples pass through ``gate``.

        A gate with a ``handler`` hands what passes to ``handler(key, payload)`` right in
        the callback thread instead of queueing it: the per-round messages (a follower's
        measurement, the followers' answers at the plant) are worked on where they arrive,
        one thread hop from Zenoh as with a channel read in the main thread (a hop more per
        message costs 5–15 µs of CPU, measured).  Zenoh calls one subscription's callback
        from one thread, one sample at a time.  A handler that raises posts
        ``(CONTROL, "error", exc)``.

        A gate's ``fast(key, payload) -> bool``, if set, is tried right after the size
        check: the receiver's compiled parse of *the one message it waits for next* (the
        round it expects, in the canonical layout, every field checked), which takes the
        message (True) or leaves it (False) to the checks below and the handler.  It admits
        only what those would admit — its parse matches the expected round's whole header,
        a narrower test than ``prefixes``, and a message it waits for has not been taken, so
        it is no replay — and it saves the per-round cost of the general path (at N = 4 a
        sizeable share of a follower's CPU).  ``refresh()``, if set, runs before the checks
        of a message ``fast`` left: a receiver whose fast path moves its round on without
        rebuilding ``prefixes`` and ``seen`` every time rebuilds them there."""
        q_put, lock, note = self._q.put, self._lock, self.rejects.note
        has_header = wire.has_header

        def on_sample(sample) -> None:
            try:
                key = gate.key or str(sample.key_expr)
                payload = sample.payload
                size = len(payload)
                if size > gate.max_bytes:
                    note(key, f"a {size}-byte payload, larger than the {gate.max_bytes} bytes any message on "
                              "this key can have in this run (dropped before decoding)")
                    return
                data = payload.to_bytes()
                fast = gate.fast
                if fast is not None:
                    try:
                        if fast(key, data):
                            return
                    except Exception as exc:  # noqa: BLE001 - a bug: the main thread ends the process with it
                        traceback.print_exc()
                        q_put((CONTROL, "error", exc))
                        return
                if gate.refresh is not None:
                    gate.refresh()
                if not has_header(data, gate.prefixes):
                    note(key, gate.explain(data), data)
                    return
                if (key, data) in gate.seen:
                    note(key, "an exact copy of a message already taken (a replay)", data)
                    return
                handler = gate.handler
                if handler is not None:
                    try:
                        handler(key, data)
                    except Exception as exc:  # noqa: BLE001 - a bug: the main thread ends the process with it
                        traceback.print_exc()
                        q_put((CONTROL, "error", exc))
                    return
                with lock:
                    full = gate.queued >= gate.capacity
                    if not full:
                        gate.queued += 1
                if full:
                    note(key, f"inbound queue for {gate.name} full ({gate.capacity} messages waiting)", data)
                    return
                q_put((gate, key, data))
            except Exception as exc:  # noqa: BLE001 - a callback must never raise into Zenoh
                note(str(getattr(sample, "key_expr", "?")), f"could not be taken in: {type(exc).__name__}: {exc}")

        sub = session.declare_subscriber(key_expr, on_sample, **options)
        self._subs.append(sub)
        return sub

    def get(self, timeout: float | None = None) -> tuple[Gate, str | None, object]:
        """The next item, waiting up to ``timeout`` seconds (``queue.Empty`` after that)."""
        item = self._q.get(timeout=timeout)
        gate = item[0]
        if gate.capacity:
            with self._lock:
                gate.queued -= 1
        return item

    def wake(self) -> None:
        """Wake the reader (any thread): a ``WAKE`` item."""
        self._q.put((WAKE, None, None))

    def put(self, kind: str, item: object = None) -> None:
        """A ``CONTROL`` item ``(CONTROL, kind, item)`` (any thread), never dropped."""
        self._q.put((CONTROL, kind, item))

    def close(self, subs: Iterable | None = None) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001 - closing: nothing left to deliver
                pass
        self._subs = []
