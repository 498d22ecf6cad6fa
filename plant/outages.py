"""The plant's outage book: the liveliness of the processes it waits for, which followers
are lost, since when, and who came back.

A watched process whose liveliness token vanishes is noted (``vanished``) for the round
loop, which ends the run for it — or, under ``runtime.on_follower_loss`` "drift" and
"restart" (zflock/core/outages.py), loses it if it is a follower.
A follower lost from round k has the row ``outages.lost_row`` in every round from k (u =
0, the rest held from its last answer) and no measurement; an answer it sends later is
dropped and counted (``late``); the outage {follower, from_round, to_round} stays open
(``to_round`` None) until its process declares its liveliness token again, when it is
taken back at the next round boundary (``take_back``).  The round loop (plant/process.py)
decides *when* a follower is lost; the book keeps the record of it and fills the open
round's rows.
"""
from __future__ import annotations

import threading

import numpy as np

from zflock.core.outages import lost_row, records_answered
from zflock.net import wire

MAX_OUTAGES_SENT = 64
"""Most outages the plant's end event lists (with their total: an event stays small)."""


class OutageBook:
    """Liveliness, lost followers and their outages.  The round loop calls it under its
    lock, but for ``on_leave`` and ``on_join`` (Zenoh's liveliness thread: they append to
    ``vanished`` and ``joins`` and call ``wake()``, the round loop's wake-up) and ``out``,
    ``late`` and ``take_lock``, which the answer thread uses (plant/intake.py):
    ``take_lock`` keeps a loss and an answer of the same follower from crossing."""

    def __init__(self, n: int, dims, run_id: str, policy: str, watched: set[str], log, wake):
        self.n = n
        self.width = 4 * dims.p + dims.n_params + n + 2  # a control row's floats (types.output_floats)
        self.p = dims.p
        self.run_id = run_id
        self.policy = policy  # runtime.on_follower_loss
        self.tolerant = records_answered(policy)  # a lost follower drifts (else: the run ends)
        self.watched = watched  # the processes whose liveliness counts: "leader", "agent-<i>", ...
        self.log = log
        self.wake = wake
        self.watching = False  # the run is under way: a token that vanishes counts
        self.vanished: list[str] = []  # watched processes whose token vanished, not yet acted on
        self.out: set[int] = set()  # followers lost and not back
        self.outages: list[dict] = []  # {follower, from_round, to_round}, in the order they began
        self.late = [0] * n  # answers of lost followers, dropped
        self.joins: list[int] = []  # lost followers whose liveliness token came back (Zenoh's thread)
        self.take_lock = threading.Lock()
        self.answered = None  # the open round's answered flags (n,) bool (``fill``)
        self.rows = None  # the last round's control rows (the round loop's), for ``lost_row``
        self.late_prefixes: tuple[bytes, ...] = ()  # ctrl headers of the rounds the followers out were lost in

    def on_leave(self, name: str) -> None:
        """A liveliness token vanished (Zenoh's thread)."""
        if self.watching and name in self.watched:
            if self.tolerant and name.startswith("agent-") and int(name[6:]) in self.out:
                return  # already lost: its process leaving is no news
            self.vanished.append(name)
            self.wake()

    def on_join(self, name: str) -> None:
        """A liveliness token declared (Zenoh's thread): a lost follower's new process,
        taken back at the next round boundary (``take_back``)."""
        if self.watching and self.tolerant and name.startswith("agent-") and name in self.watched \
                and int(name[6:]) in self.out:
            self.joins.append(int(name[6:]))

    def lose(self, i: int, k: int, why: str, r) -> int | None:
        """Follower i lost from round k, or from k + 1 if its answer for k is in the open
        round ``r`` (a ``RoundAnswers``, or None before round 0): the round it is lost
        from, or None if it was out already."""
        if i in self.out:
            return None
        with self.take_lock:
            self.out.add(i)
            answered = r is not None and r.k == k and r.blocks[i - 1] is not None
            if r is not None and r.k == k and not answered:
                r.blocks[i - 1] = self.lost_block(i)
                self.answered[i - 1] = False
                r.missing -= 1
        start = k + 1 if answered else k
        last = next((o for o in reversed(self.outages) if o["follower"] == i), None)
        if last is not None and last["to_round"] == start:  # taken back, never answered: the same outage
            last["to_round"] = None
            outage = last
        else:
            outage = {"follower": i, "from_round": start, "to_round": None}
            self.outages.append(outage)
        self._open_late()
        self.log.warning(f"agent-{i} lost from round {start}: {why}; runtime.on_follower_loss = "
                         f"{self.policy!r}: it drifts with u = 0", stats={"outage": dict(outage)})
        return start

    def _open_late(self) -> None:
        """The ctrl headers of the rounds the followers out were lost in (a frozen one woken
        up sends one): the ctrl gate admits them, the intake drops and counts them."""
        self.late_prefixes = wire.header_prefixes("ctrl", self.run_id, sorted({o["from_round"] for o in self.outages
                                                                               if o["to_round"] is None}))

    def lost_block(self, i: int) -> bytes:
        """Follower i's row while it is lost, as the float block an answer would carry."""
        prev = self.rows[i - 1] if self.rows is not None else None
        return lost_row(prev, self.width, self.p).astype("<f8").tobytes()

    def fill(self, r) -> None:
        """The rows of the followers out, in round ``r`` (right after it is opened)."""
        answered = self.answered = np.ones(self.n, dtype=bool)
        if self.out:
            with self.take_lock:
                for i in self.out:
                    r.blocks[i - 1] = self.lost_block(i)
                    answered[i - 1] = False
                    r.missing -= 1

    def take_back(self, k: int) -> None:
        """Lost followers whose process came back answer again from round k."""
        while self.joins:
            i = self.joins.pop(0)
            if i not in self.out:
                continue
            self.out.discard(i)
            outage = next(o for o in reversed(self.outages) if o["follower"] == i)
            outage["to_round"] = k
            self._open_late()
            self.log.info(f"agent-{i} rejoined: it answers from round {k} with a fresh controller",
                          stats={"rejoin": {"follower": i, "round": k}})

    def stats(self) -> dict:
        """The outages for the plant's end event."""
        return {"outages": self.outages[:MAX_OUTAGES_SENT], "outages_total": len(self.outages),
                "late_answers": self.late}
