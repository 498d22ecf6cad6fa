"""Lost followers: what a round records when a follower's controller does not answer, the
outage list a run reports, and the outage schedule the in-process run replays.

A follower is *lost* from round k when its answer for round k is not used: its process
died (liveliness gone) or did not answer within ``runtime.round_timeout_s``.  Under the
scenario's ``runtime.on_follower_loss`` = "drift" or "restart" (zflock/core/scenario.py)
the run goes on; the plant then, every round of the outage,

* integrates the spacecraft with u_i = 0 (it is still a body: its true q_i, q̇_i evolve by
  the model's own dynamics, it is measured by and measures its neighbours, and others'
  potentials keep it at a distance);
* records for it a control row (``lost_row``) of u = 0 and, for the controller's
  telemetry (v, v̇, s, θ̂, α, β), the values of the last answer it used from that follower
  (zeros if there was none): nothing new is known about a controller that does not answer;
* records ``answered`` (n,) bool, False for the lost followers (``ANSWERED_KEY``, in every
  round of a run whose policy is not "abort", so such a run's record has one shape
  throughout; a run under "abort" logs today's bytes).

An outage ends when a new controller for the follower answers: a restarted process (or
one started by hand with ``zflock agent --rejoin``) rejoins at a round boundary k₂ with a
*fresh* controller state — v_i = init.v0_m_s, θ̂_i = init.theta_hat0, α_ij = init.alpha0,
β_i = init.beta0 (the follower's own values, as at t = 0) — and takes its round-k₂
measurement as its "round 0": the pair families of V_ij (within R initially or not) are
those of its neighbours in that first measurement.  Its controller then counts rounds from
k₂ (``law_round`` = k − k₂).

An outage is ``{"follower": i, "from_round": k, "to_round": k₂ or None}``: rounds
k .. k₂−1 were lost, None if it never ended.  ``OutageTracker`` derives the list from the
per-round ``answered`` arrays (the distributed run's orchestrator from the telemetry it
checks, the in-process run from its own records), so a run's outages are what its log
shows.  ``OutageSchedule`` is the same list read back: the in-process run replays it
(orchestrator/run/inproc.py) and gives the distributed run's numbers bit for bit.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np
from zflock.errors import UsageError

ANSWERED_KEY = "answered"
"""Optional per-round record key, (n,) bool: follower i's answer for the round was used."""


def records_answered(policy: str) -> bool:
    """Whether a run under ``runtime.on_follower_loss`` = ``policy`` records ``answered``."""
    return policy != "abort"


def lost_row(previous: np.ndarray | None, width: int, p: int) -> np.ndarray:
    """The control row (``types.output_floats`` order, float64) recorded for a lost
    follower: u = 0, the rest held from ``previous`` (its last recorded row), or zeros."""
    row = np.zeros(width) if previous is None else np.array(previous, dtype=np.float64)
    row[:p] = 0.0
    return row


class OutageError(UsageError):
    """An outage schedule that cannot be replayed (one line)."""


@dataclass(frozen=True)
class Outage:
    follower: int
    from_round: int
    to_round: int | None  # the round a fresh controller answered again, or None

    def as_dict(self) -> dict:
        return {"follower": self.follower, "from_round": self.from_round, "to_round": self.to_round}

    def covers(self, k: int) -> bool:
        return self.from_round <= k and (self.to_round is None or k < self.to_round)


class OutageSchedule:
    """A run's outages, per follower, to replay: round k of follower i is lost iff an
    outage covers it; a fresh controller starts at every outage's ``to_round``."""

    def __init__(self, outages: Iterable[Outage | Mapping], n_followers: int, rounds: int | None = None):
        items = []
        for j, o in enumerate(outages):
            if not isinstance(o, Outage):
                o = _outage_of(o, j)
            if not 1 <= o.follower <= n_followers:
                raise OutageError(f"outage {j}: follower {o.follower}, the scenario has followers 1..{n_followers}")
            if rounds is not None and o.from_round >= rounds:
                raise OutageError(f"outage {j}: from_round {o.from_round} is past the run's {rounds} rounds")
            items.append(o)
        items.sort(key=lambda o: (o.follower, o.from_round))
        for a, b in zip(items, items[1:]):
            if a.follower == b.follower and (a.to_round is None or b.from_round < a.to_round):
                raise OutageError(f"outages of follower {a.follower} from rounds {a.from_round} and {b.from_round} "
                                  "overlap")
        self.outages = tuple(items)
        self.n = int(n_followers)
        self._lost_from: dict[int, list[int]] = {}
        self._back_at: dict[int, list[int]] = {}
        for o in items:
            self._lost_from.setdefault(o.from_round, []).append(o.follower)
            if o.to_round is not None:
                self._back_at.setdefault(o.to_round, []).append(o.follower)

    def __bool__(self) -> bool:
        return bool(self.outages)

    def lost_from(self, k: int) -> list[int]:
        """Followers whose outage begins at round k."""
        return self._lost_from.get(k, [])

    def back_at(self, k: int) -> list[int]:
        """Followers whose fresh controller answers from round k on."""
        return self._back_at.get(k, [])

    def as_list(self) -> list[dict]:
        return [o.as_dict() for o in self.outages]


def _outage_of(d: Mapping, j: int) -> Outage:
    if not isinstance(d, Mapping):
        raise OutageError(f"outage {j}: expected a table {{follower, from_round, to_round}}, got {d!r}")
    unknown = set(d) - {"follower", "from_round", "to_round"}
    if unknown:
        raise OutageError(f"outage {j}: unknown field(s) {', '.join(sorted(unknown))}")

    def whole(name, value, minimum):
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise OutageError(f"outage {j}: {name} = {value!r}, need a whole number >= {minimum}")
        return int(value)

    f = whole("follower", d.get("follower"), 1)
    k = whole("from_round", d.get("from_round"), 0)
    to = d.get("to_round")
    if to is not None:
        to = whole("to_round", to, k + 1)
    return Outage(f, k, to)


def load_schedule(source: str | Path | Sequence[Outage | Mapping], n_followers: int,
                  rounds: int | None = None) -> OutageSchedule:
    """An outage schedule from a finished run's directory or summary.json (its
    ``faults.outages``), a JSON file holding such a list, or the list itself."""
    if isinstance(source, (str, Path)):
        path = Path(source)
        if path.is_dir():
            path = path / "summary.json"
        try:
            data = json.loads(path.read_text())
        except OSError as exc:
            raise OutageError(f"{path}: cannot read it ({exc.strerror or exc})") from None
        except ValueError as exc:
            raise OutageError(f"{path}: not JSON ({exc})") from None
        if isinstance(data, dict):
            faults = data.get("faults")
            if not isinstance(faults, dict) or "outages" not in faults:
                raise OutageError(f"{path}: no faults.outages (a run with no lost follower, or not a summary)")
            data = faults["outages"]
        if not isinstance(data, list):
            raise OutageError(f"{path}: expected a list of outages")
        return OutageSchedule(data, n_followers, rounds)
    return OutageSchedule(source, n_followers, rounds)


class OutageTracker:
    """The outage list of a run from its rounds' ``answered`` arrays, fed in round order."""

    def __init__(self, n: int):
        self.n = int(n)
        self._open: dict[int, dict] = {}
        self.outages: list[dict] = []
        self.rounds = 0

    def feed(self, k: int, answered) -> None:
        a = np.asarray(answered, dtype=bool).reshape(-1)
        if a.all() and not self._open:
            self.rounds += 1
            return
        for i0 in np.flatnonzero(~a).tolist():
            if i0 + 1 not in self._open:
                o = {"follower": i0 + 1, "from_round": int(k), "to_round": None}
                self._open[i0 + 1] = o
                self.outages.append(o)
        for i in [i for i in self._open if a[i - 1]]:
            self._open.pop(i)["to_round"] = int(k)
        self.rounds += 1

    def feed_block(self, ks, answered) -> None:
        for k, a in zip(np.asarray(ks).tolist(), np.asarray(answered)):
            self.feed(k, a)
