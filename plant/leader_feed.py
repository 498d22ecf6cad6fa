"""The plant's leader feed: the leader's states asked for ahead, in batches, and taken.

The leader listens to no one, so the plant asks for ``runtime.leader_batch_rounds`` (B)
rounds at a time, a batch ahead of the round it runs (``ask``), and the leader process
wakes once per B rounds.  A batch is taken only if it is the one asked for first
(``take``); a second, different valid batch for rounds already taken (the last
``CONFLICT_WINDOW`` batches) ends the run: without authentication nothing says which of the
two is genuine.  An exact copy of a batch taken is a replay: dropped and counted.
"""
from __future__ import annotations

import time
from collections import deque

from zflock.net import wire
from zflock.net.inbox import Gate
from zflock.net.roleproc import CONFLICT_WINDOW


def _abort(text: str, who: str | None, k: int):
    """The run's ``Abort`` (plant/process.py, which imports this module: looked up when one is made)."""
    from plant.process import Abort

    return Abort(text, who, k)


class LeaderFeed:
    """Leader states by round (``states``), asked for ahead and taken from ``leader/state``.

    Main thread only, under the round loop's lock, but for ``gate``, which Zenoh's callback
    reads.  ``pub`` is the ``leader/req`` publisher (the plant declares it once its
    session is ready; ``put(payload)`` is all this uses)."""

    def __init__(self, *, run_id: str, digest: str, dims, rounds: int, batch_rounds: int, key: str, req_key: str,
                 max_bytes: int, log, pub=None):
        self.run_id, self.digest, self.dims = run_id, digest, dims
        self.last = int(rounds)  # the run's last round: the final record's leader state
        self.batch = int(batch_rounds)
        self.key, self.req_key = key, req_key
        self.log = log
        self.pub = pub
        self.states: dict[int, object] = {}  # round -> LeaderState, received, not yet used
        self.asked = 0  # rounds 0 .. asked − 1 have been asked for
        self.pending: deque[tuple[int, int]] = deque()  # (first, count) asked, not yet received
        self.taken: dict[int, bytes] = {}  # first round of a batch -> its payload (the last CONFLICT_WINDOW)
        self.putting: tuple[float, str] | None = None  # (since, key) while a request is being put
        self._prefixes = wire.HeaderPrefixes("leader_state", run_id)
        self.gate = Gate("leader", key=key, max_bytes=max_bytes, capacity=16, explain=self.explain)

    def explain(self, data: bytes) -> str:
        """Why the gate turned ``data`` away."""
        return wire.explain_header(data, "leader_state", self.run_id, [f for f, _ in self.pending] + list(self.taken),
                                   none_open="leader states that were not asked for")

    def ask(self, up_to_round: int) -> None:
        """Ask for batches of leader states until every round ≤ ``up_to_round`` (and ≤ the
        run's last) has been asked for."""
        last = self.last
        while self.asked <= min(up_to_round, last):
            first = self.asked
            count = min(self.batch, last + 1 - first)
            self.pending.append((first, count))
            self._open()  # before the request: the answer may come right after it
            self.putting = (time.monotonic(), self.req_key)
            self.pub.put(wire.encode_leader_request(first, self.run_id, count))
            self.putting = None
            self.asked = first + count

    def _open(self) -> None:
        """Admit batches for the rounds asked for, and for those taken lately (to spot a
        second, different batch for them)."""
        rounds = [f for f, _ in self.pending] + list(self.taken)
        self.gate.prefixes = self._prefixes.of(rounds)
        self.gate.seen = {(self.key, p) for p in self.taken.values()}

    def take(self, payload: bytes, k: int) -> None:
        """A leader/state message, while the plant runs round ``k``: the batch asked for
        first, or rejected; raises Abort on a scenario-digest mismatch or a conflict."""
        if not self.pending:
            self._second(payload, wire.WireError("leader states that were not asked for"), k)
            return
        first, count = self.pending[0]
        try:
            states = wire.decode_leader_states(payload, run=self.run_id, dims=self.dims, round=first, count=count,
                                               digest=self.digest)
        except wire.DigestMismatch as exc:
            raise _abort(f"the leader cannot take part in this run: {exc}", "leader", first) from None
        except wire.WireError as exc:
            self._second(payload, exc, k)
            return
        self.pending.popleft()
        for st in states:
            self.states[st.round] = st
        self.taken[first] = payload
        if len(self.taken) > CONFLICT_WINDOW:
            del self.taken[next(iter(self.taken))]
        self._open()

    def _second(self, payload: bytes, exc: wire.WireError, k: int) -> None:
        """A batch that is not the one wanted: a conflict if it is a valid, different batch
        for rounds already taken; else rejected with ``exc``."""
        try:
            msg = wire.unpack(payload)
            first = msg["k"]
            taken = self.taken.get(first)
            if taken is None:
                raise exc
            if taken == payload:
                raise wire.WireError("an exact copy of a message already taken (a replay)")
            wire.decode_leader_states(msg, run=self.run_id, dims=self.dims, round=first, digest=self.digest)
        except wire.WireError as why:
            self.log.reject(self.key, str(why), payload)
            return
        raise _abort(f"two different leader batches for rounds from {first} on {self.key}: a process other than the "
                     "leader publishes on its key (with --security off nothing authenticates the sender); the run's "
                     "numbers cannot be trusted", None, k)
