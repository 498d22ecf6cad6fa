"""The plant's control intake: the followers' answers (``ctrl/<i>``) taken into the open round.

Answers are worked on where Zenoh delivers them, in the callback thread of the ``ctrl/*``
subscription, through its gate (zflock/net/inbox.py):

* the fast path (``expected``, the gate's ``fast`` hook): a follower's first answer for
  the open round in the compiled codec's layout, every check passed
  (``CtrlDecoder.parse_block``), taken straight away;
* the general path (``on_ctrl``, the gate's ``handler``), after the gate's size, header
  and replay checks: the general decoder, which takes an answer of another layout or
  rejects it naming the reason.  A second, *different* valid answer of a follower for a
  round (the open one or the last ``CONFLICT_WINDOW``) is a conflict: posted as an
  ``Abort`` for the round loop (without authentication nothing says which one is
  genuine); an exact copy is a replay, dropped and counted; a lost follower's answer is
  dropped and counted as late (plant/outages.py).

The round's last answer calls the round loop's ``complete(r)`` in this thread
(plant/process.py, "Who runs a round").
"""
from __future__ import annotations

from zflock.net import wire
from zflock.net.inbox import Gate
from zflock.net.roleproc import CONFLICT_WINDOW


def _abort(text: str, who: str | None, k: int):
    """The run's ``Abort`` (plant/process.py, which imports this module: looked up when one is made)."""
    from plant.process import Abort

    return Abort(text, who, k)


class RoundAnswers:
    """The answers of one round, filled in by the answer thread (``ControlIntake``), whose
    last one moves the round loop on."""

    __slots__ = ("k", "blocks", "missing", "taken")

    def __init__(self, k: int, n: int, taken: list):
        self.k = k
        self.blocks: list = [None] * n  # agent-i's validated float block at i − 1
        self.missing = n
        self.taken = taken  # the payloads taken, for replays and conflicts (ControlIntake.taken[k])


class ControlIntake:
    """The open round's answers (``round``), the payloads taken in the last rounds, the
    answers refused, and the abort posted for the round loop (``abort``).

    ``open_round`` is called by the thread that runs a round, under the round loop's lock,
    before the round's measurements go out; everything else runs in the answer thread.
    ``book`` is the plant's ``OutageBook`` (its ``out``, ``late`` and ``take_lock``);
    ``complete(r)`` is called with a round whose last answer came; ``wake()`` wakes the
    round loop's main thread.  Attributes are slots and the outage book's are bound here:
    the fast path reads them once per answer.  More than twenty because it is one job —
    every answer is checked against the open round, the rounds taken, the lost followers
    and the gate's window together, in one thread — and each of those is one attribute
    read per answer; splitting them across objects would add a lookup to the hot path."""

    __slots__ = ("n", "run_id", "digest", "dims", "log", "index", "codec", "gate", "round", "abort", "taken",
                 "rejected", "window", "out", "late", "_book", "_take_lock", "_complete", "_wake", "_prefixes",
                 "_window_k", "_window_late")

    def __init__(self, *, n: int, run_id: str, digest: str, dims, keys, max_bytes: int, book, log, complete, wake):
        self.n, self.run_id, self.digest, self.dims = n, run_id, digest, dims
        self.log = log
        self.index = {keys.ctrl(i): i for i in range(1, n + 1)}  # key -> follower
        self.codec = wire.CtrlDecoder(run_id, digest, dims)
        self.round: RoundAnswers | None = None  # the round whose answers are being gathered (None before round 0)
        self.abort = None  # an Abort posted for the round loop (it raises it when it next wakes)
        self.taken: dict[int, list] = {}  # round -> [payload of follower i's answer or None]
        self.rejected: dict[int, tuple[int, str]] = {}  # follower -> (round, why) of the last answer on its key refused
        self.window: list[int] = []  # the rounds the gate admits, the one waited for first (``refresh``)
        self._book = book
        self.out, self.late, self._take_lock = book.out, book.late, book.take_lock
        self._complete, self._wake = complete, wake
        self._prefixes = wire.HeaderPrefixes("ctrl", run_id)
        self._window_k = self._window_late = None  # what ``window`` is of
        self.gate = Gate("ctrl", max_bytes=max_bytes, explain=self.explain, handler=self.on_ctrl, fast=self.expected,
                         refresh=self.refresh)

    def open_round(self, k: int) -> RoundAnswers:
        """Admit answers of round k (and of the last CONFLICT_WINDOW rounds, to spot a
        second, different one: the gate's window follows, ``refresh``); forget what was
        taken before."""
        old = self.taken.pop(k - CONFLICT_WINDOW - 1, None)
        if old is not None:
            seen = self.gate.seen
            for key, payload in zip(self.index, old):
                seen.discard((key, payload))
        self.taken[k] = taken = [None] * self.n
        r = self.round = RoundAnswers(k, self.n, taken)  # last: from here on the answer thread fills it in
        return r

    def refresh(self) -> None:
        """The gate's window (``window``, ``prefixes``) brought up to the open round and the
        lost followers' rounds, before the gate's checks of an answer the fast path left
        (``Gate.refresh``): rebuilt only when one comes, not every round — the expected
        answers are taken without them.  The round it reads is opened before that round's
        measurements go out, so before any of its answers can come."""
        r, late = self.round, self._book.late_prefixes
        k = None if r is None else r.k
        if k == self._window_k and late is self._window_late:
            return
        window = [] if k is None else [j for j in range(k, k - CONFLICT_WINDOW - 1, -1) if j >= 0]  # waited for first
        self.window = window
        self.gate.prefixes = self._prefixes.of(window) + late if window else ()
        self._window_k, self._window_late = k, late

    def explain(self, data: bytes) -> str:
        """Why the gate turned ``data`` away."""
        return wire.explain_header(data, "ctrl", self.run_id, self.window,
                                   none_open="an answer while no round is open (waiting for the leader's round 0)")

    def post(self, abort) -> None:
        """The round loop raises ``abort`` when it next wakes (the first one posted wins)."""
        if self.abort is None:
            self.abort = abort
            self._wake()

    def refused_note(self, who: str, k: int) -> str:
        """Why no answer of ``who`` was taken in round k, if one on its key was refused: a law
        that diverged (a non-finite u) shows here, not only as a rejection in events.log."""
        if not who.startswith("agent-"):
            return ""
        i = int(who[6:])
        k_refused, why = self.rejected.get(i, (None, ""))
        if k_refused != k:
            return ""
        return f"; an answer on its key for round {k} was refused: {why}"

    # ------------------------------------------------------------------ the answer thread

    def expected(self, key: str, payload: bytes) -> bool:
        """The gate's fast path (``Gate.fast``): a follower's first answer for the open
        round, in the compiled codec's layout and passing its every check
        (``CtrlDecoder.parse_block``: the whole header of round k from that follower), taken
        as ``on_ctrl`` takes it; anything else — another layout, a second message, a lost
        follower's, one to reject — is left to the gate's checks and ``on_ctrl``."""
        r = self.round
        if r is None or self.abort is not None:
            return False
        i = self.index.get(key)
        if i is None or i in self.out or r.taken[i - 1] is not None:
            return False
        block = self.codec.parse_block(payload, i, r.k)
        if block is None:
            return False
        self._take(r, i, key, payload, block)
        return True

    def on_ctrl(self, key: str, payload: bytes) -> None:
        """An answer that passed the gate's checks (the general path): validated and taken
        into the open round, or rejected, or a conflict posted."""
        if self.abort is not None:
            return
        r = self.round
        i = self.index.get(key)
        if i is None:
            self.log.reject(key, f"no follower {key.rsplit('/', 1)[-1]!r} in this run (followers 1..{self.n})", payload)
            return
        if i in self.out:
            self.late[i - 1] += 1  # a late answer of a lost follower: dropped
            return
        if r is None:
            self.log.reject(key, "an answer while no round is open (waiting for the leader's round 0)", payload)
            return
        k = r.k
        try:
            block = self.codec.decode_block(payload, i, k)  # wire.decode_output_block, compiled
        except wire.DigestMismatch as exc:
            self.post(_abort(f"agent-{i} cannot take part in this run: {exc}", f"agent-{i}", k))
            return
        except wire.WireError as exc:
            abort = self._second(i, key, payload, exc, k)
            if abort is not None:
                self.post(abort)
            return
        taken = r.taken
        if taken[i - 1] is not None:
            abort = self._conflict(i, key, payload, taken[i - 1], k)
            if abort is not None:
                self.post(abort)
            return
        self._take(r, i, key, payload, block)

    def _take(self, r: RoundAnswers, i: int, key: str, payload: bytes, block: bytes) -> None:
        """Agent-i's valid answer for round r.k, taken; the round's last one moves it on."""
        with self._take_lock:
            if i in self.out:  # lost while this answer was being checked
                self.late[i - 1] += 1
                return
            r.taken[i - 1] = payload
            self.gate.seen.add((key, payload))
            r.blocks[i - 1] = block
            r.missing -= 1
        if not r.missing:
            self._complete(r)

    def _second(self, i: int, key: str, payload: bytes, exc: wire.WireError, k: int):
        """An answer of agent-i that is not one for round k: a conflict (the Abort to post)
        if it is a valid, different answer for a round already taken; else rejected with
        ``exc`` (None)."""
        try:
            msg = wire.unpack(payload)
            kk = msg["k"]
            taken = self.taken.get(kk) if kk < k else None
            if taken is None or taken[i - 1] is None:
                raise exc
            prev = taken[i - 1]
        except wire.WireError as why:
            self.log.reject(key, str(why), payload)
            self.rejected[i] = (k, str(why))  # named if the round then times out waiting for agent-i
            return None
        return self._conflict(i, key, payload, prev, kk, msg)

    def _conflict(self, i: int, key: str, payload: bytes, prev: bytes, kk: int, msg: dict | None = None):
        """A second answer of agent-i for round kk: a replay (dropped), one to reject, or a
        conflict (the Abort to post)."""
        if payload == prev:
            self.log.reject(key, "an exact copy of a message already taken (a replay)", payload)
            return None
        try:
            wire.decode_output_block(payload if msg is None else msg, run=self.run_id, follower_id=i, dims=self.dims,
                                     round=kk, digest=self.digest)
        except wire.WireError as why:
            self.log.reject(key, str(why), payload)
            return None
        return _abort(f"two different answers on {key} for round {kk}: a process other than agent-{i} publishes on "
                      "its key (with --security off nothing authenticates the sender); the run's numbers cannot be "
                      "trusted", None, kk)
