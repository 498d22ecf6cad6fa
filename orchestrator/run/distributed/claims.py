"""The plant's end events taken as claims, confirmed or refuted by what the orchestrator
sees.  With ``--security off`` any process that reaches a listener can publish on any key,
so a ``finished`` or an ``abort`` on ``event/plant`` is a claim until it stands:

* a ``finished`` ends the run only once the final record is in (or the plant is gone);
* an ``abort`` once the plant is gone, or ``CLAIM_CONFIRM_S`` have passed with no round
  logged since — an abort after which rounds go on being logged was not the plant's, and
  is reported and ignored (``refuted``).

No Zenoh: what is known of the telemetry comes in as arguments."""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

from zflock.net import wire

CLAIM_CONFIRM_S = 2.0  # an abort claim stands once the plant is gone, or this long after it with no round logged
MAX_CLAIMS = 32


@dataclass
class Claim:
    """An end event on event/plant, when it came and how many rounds were logged then."""

    ev: wire.Event
    t: float
    rounds_logged: int


def claimed_batches(ended: wire.Event | None) -> int | None:
    """How many telemetry batches the plant's end event says it sent (None: it does not say)."""
    want = ended.stats.get("batches") if ended is not None else None
    return want if isinstance(want, int) and 0 <= want < 1 << 40 else None


class EndClaims:
    """``add(ev, rounds_logged)`` an end event; ``confirmed(...)`` the one that stands now,
    if any; ``standing(...)`` the one a wait for the end may return at once; ``claims``,
    ``refuted`` what the verdict reports.  ``log_line(sender, level, text)`` writes to
    events.log."""

    def __init__(self, planned: int, log_line: Callable[[str, str, str], None],
                 clock: Callable[[], float] = time.monotonic):
        self.planned, self.log_line, self.clock = planned, log_line, clock
        self.claims: list[Claim] = []  # end events on event/plant, not yet confirmed or refuted
        self.refuted: list[str] = []  # end events on event/plant that the run went on after (forged)

    def add(self, ev: wire.Event, rounds_logged: int) -> None:
        """An end event on event/plant: a claim until what follows confirms it."""
        if len(self.claims) >= MAX_CLAIMS:
            return
        self.claims.append(Claim(ev, self.clock(), rounds_logged))
        planned = self.planned
        if ev.kind == "finished" and (ev.k != planned or ev.stats.get("rounds") != planned):
            self.log_line("orchestrator", "warning",
                          f"a 'finished' on event/plant at round {ev.k} of {planned} ({rounds_logged} logged): "
                          "the run ends only once the plant's final record is in (or the plant is gone)")

    def confirmed(self, *, last_k: int, rounds_logged: int, final_logged: bool,
                  plant_gone: Callable[[], bool]) -> wire.Event | None:
        """The end of the run, once a claim stands: a ``finished`` with the final record
        logged; an ``abort`` with the plant gone, or CLAIM_CONFIRM_S after it with no round
        logged since.  An abort after which rounds went on is dropped as forged."""
        gone = None
        now = self.clock()
        for c in list(self.claims):
            ev = c.ev
            if ev.kind == "finished":
                if final_logged:
                    return ev
                continue
            if last_k >= ev.k or (rounds_logged > c.rounds_logged and now - c.t >= CLAIM_CONFIRM_S):
                self.claims.remove(c)
                text = (f"ignored an 'abort' on event/plant ({ev.text!r}, blaming {ev.who or 'no one'}): "
                        f"the plant went on to log round {last_k} — not the plant's (forged)")
                self.refuted.append(text)
                self.log_line("orchestrator", "warning", text)
                continue
            if gone is None:
                gone = plant_gone()
            if gone or now - c.t >= CLAIM_CONFIRM_S:
                return ev
        return None

    def standing(self, *, last_k: int, final_logged: bool) -> wire.Event | None:
        """A claim that stands without waiting: a 'finished' with the final record logged
        (preferred), or an 'abort' no logged round has gone past."""
        standing = [c.ev for c in self.claims
                    if (c.ev.kind == "finished" and final_logged) or (c.ev.kind == "abort" and last_k < c.ev.k)]
        if not standing:
            return None
        return ([e for e in standing if e.kind == "finished"] or standing)[-1]

    def last(self) -> wire.Event | None:
        """What a wait that timed out returns: the last 'finished' claimed, else the last claim."""
        fin = [c.ev for c in self.claims if c.ev.kind == "finished"]
        return (fin or [self.claims[-1].ev])[-1] if self.claims else None

    def first_abort(self) -> wire.Event | None:
        return next((c.ev for c in self.claims if c.ev.kind == "abort"), None)

    def texts(self) -> list[str]:
        return [f"{c.ev.kind}: {c.ev.text}" for c in self.claims][:MAX_CLAIMS]
