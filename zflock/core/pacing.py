"""The timing of rounds, shared by both run modes: when a round may start (``Pacer``) and
how long the last rounds took (``RoundTimes``).  Pure: no Zenoh, msgpack or Rerun, no
thread of its own; whoever holds a Pacer serialises the calls on it (the plant under its
round lock, the in-process run under a lock of its own).

A ``Pacer`` holds three things:

* the pace: None runs the rounds as fast as they go; X > 0 runs them at X × real time,
  round k starting no earlier than ``anchor_t + (k − anchor_k) · dt / X``;
* a pause: no round starts while paused;
* a step budget: ``step(n)`` lets n more rounds start, then the run is paused again (from
  a paused run: n rounds forward; from a running one: pause after n more rounds).

Resuming, stepping from a pause and changing the pace re-anchor the schedule at the next
round (``at``, or the round after the last one ``started``): round ``at`` may start at
once, and the rounds after it at the pace from then — no burst of catch-up rounds after a
pause.  A run that falls more than ``max_lag_s`` behind its schedule (a machine too slow
for the pace, a debugger) is re-anchored where it is, for the same reason; smaller lags
are caught up, so a paced run's loop takes at least its simulated time / X.

The end of the run counts as round ``rounds`` (the final record is due at t = rounds · dt):
a paced run of K rounds takes at least K · dt / X from round 0's start to its end.

Nothing here changes a number of the run: a Pacer only says *when*, never *what*.
"""
from __future__ import annotations

import math
import time
from array import array
from typing import Callable
from zflock.errors import UsageError


class PacingError(UsageError):
    """A pace, a step or a time step that a Pacer cannot take; ``str(err)`` names the value."""


MAX_STEP_ROUNDS = 1 << 40
"""The most rounds one ``step`` may ask for (far more than any run has)."""


def check_pace(pace, name: str = "pace") -> float | None:
    """``pace`` as a float (None: as fast as it goes), or PacingError naming the value: a
    pace is a finite number > 0 (1 = real time, 2 = twice as fast, 0.5 = half)."""
    if pace is None:
        return None
    if isinstance(pace, bool) or not isinstance(pace, (int, float)):
        raise PacingError.about(name, "expected a number > 0 (1 = real time) or None (as fast as it goes)", value=pace)
    x = float(pace)
    if not math.isfinite(x) or x <= 0.0:
        raise PacingError.about(name, "must be a finite number > 0 (1 = real time, 2 = twice as fast)", value=pace)
    return x


def check_rounds(rounds, name: str = "rounds") -> int:
    """A number of rounds to step: a whole number 1 .. MAX_STEP_ROUNDS."""
    if isinstance(rounds, bool) or not isinstance(rounds, int) or not 1 <= rounds <= MAX_STEP_ROUNDS:
        raise PacingError.about(name, "expected a whole number of rounds >= 1", value=rounds)
    return rounds


class Pacer:
    """When round k may start (module docstring).  ``clock`` is ``time.monotonic`` (a
    parameter for the tests); every method is O(1)."""

    __slots__ = ("dt_s", "max_lag_s", "clock", "_pace", "_period", "_paused", "_budget", "_anchor_k", "_anchor_t",
                 "_next")

    def __init__(self, dt_s: float, pace: float | None = None, paused: bool = False,
                 clock: Callable[[], float] = time.monotonic, max_lag_s: float = 1.0):
        if isinstance(dt_s, bool) or not isinstance(dt_s, (int, float)) or not math.isfinite(dt_s) or dt_s <= 0:
            raise PacingError.about("dt_s", "the round period must be a finite number of seconds > 0", value=dt_s)
        self.dt_s = float(dt_s)
        self.max_lag_s = float(max_lag_s)
        self.clock = clock
        self._pace = check_pace(pace)
        self._period = 0.0 if self._pace is None else self.dt_s / self._pace
        self._paused = bool(paused)
        self._budget = 0
        self._next = 0  # the next round to start (after ``started``)
        self._anchor_k = 0
        self._anchor_t = clock()

    # ------------------------------------------------------------------ state

    @property
    def pace(self) -> float | None:
        return self._pace

    @property
    def paused(self) -> bool:
        """Paused by ``pause`` (also while ``step`` runs its rounds: they end paused)."""
        return self._paused

    @property
    def halted(self) -> bool:
        """No round may start until ``resume`` or ``step``: paused, no step budget left."""
        return self._paused and self._budget == 0

    @property
    def stepping(self) -> int:
        """Rounds the step under way may still start (0: none)."""
        return self._budget if self._paused else 0

    @property
    def free(self) -> bool:
        """Nothing to wait for, ever, until the state changes: not paused, no pace."""
        return not self._paused and self._pace is None

    @property
    def next_round(self) -> int:
        return self._next

    # ------------------------------------------------------------------ the schedule

    def wait_s(self, k: int | None = None) -> float | None:
        """Seconds until round ``k`` (default: the next) may start: 0.0 now, None while
        halted (no time: only ``resume`` or ``step`` lets it start)."""
        if self._paused and self._budget == 0:
            return None
        if self._pace is None:
            return 0.0
        k = self._next if k is None else k
        left = self._anchor_t + (k - self._anchor_k) * self._period - self.clock()
        return left if left > 0.0 else 0.0

    def due(self, k: int | None = None) -> bool:
        """Whether round ``k`` (default: the next) may start now."""
        if self._paused and self._budget == 0:
            return False
        if self._pace is None:
            return True
        k = self._next if k is None else k
        return self.clock() >= self._anchor_t + (k - self._anchor_k) * self._period

    def started(self, k: int) -> None:
        """Round ``k`` has started: a step's budget goes down by one; a run that had
        fallen more than ``max_lag_s`` behind its schedule is re-anchored at k."""
        self._next = k + 1
        if self._paused and self._budget:
            self._budget -= 1
        if self._pace is not None:
            now = self.clock()
            if now - (self._anchor_t + (k - self._anchor_k) * self._period) > self.max_lag_s:
                self._anchor_k, self._anchor_t = k, now

    def reanchor(self, at: int | None = None) -> None:
        """Round ``at`` (default: the next) may start now, the rounds after it at the pace."""
        if at is not None:
            self._next = int(at)
        self._anchor_k, self._anchor_t = self._next, self.clock()

    # ------------------------------------------------------------------ controls

    def pause(self) -> bool:
        """Start no further round (the one under way ends).  False if it was paused and
        not stepping already (nothing changed)."""
        changed = not self.halted
        self._paused = True
        self._budget = 0
        return changed

    def resume(self, at: int | None = None) -> bool:
        """Run on from round ``at`` (default: the next), at the pace, re-anchored.  False
        if it was not paused (nothing changed)."""
        if not self._paused:
            return False
        self._paused = False
        self._budget = 0
        self.reanchor(at)
        return True

    def step(self, rounds: int = 1, at: int | None = None) -> None:
        """Let ``rounds`` more rounds start, then pause again; from a halted pacer the
        schedule is re-anchored at round ``at`` (default: the next).  Steps add up."""
        rounds = check_rounds(rounds)
        if self.halted:
            self.reanchor(at)
        self._paused = True
        self._budget = min(self._budget + rounds, MAX_STEP_ROUNDS)

    def set_pace(self, pace: float | None, at: int | None = None) -> None:
        """X × real time from round ``at`` (default: the next), re-anchored; None: as
        fast as it goes."""
        self._pace = check_pace(pace)
        self._period = 0.0 if self._pace is None else self.dt_s / self._pace
        self.reanchor(at)

    def __repr__(self) -> str:
        state = "halted" if self.halted else f"stepping {self._budget}" if self._paused else "running"
        pace = "as fast as it goes" if self._pace is None else f"×{self._pace:g}"
        return f"Pacer({state}, {pace}, next round {self._next})"


def pace_text(pace: float | None) -> str:
    """``×2``, ``×0.5``, or "as fast as it goes"."""
    return "as fast as it goes" if pace is None else f"×{pace:g}"


class RoundTimes:
    """The last ``size`` rounds' start and end stamps (``time.perf_counter``), written on
    the round path as two stores into preallocated arrays (``starts[k & mask]``,
    ``ends[k & mask]``) and read once a second: rounds per second and the busy span of
    each round (its start to its controls applied) over the rounds that ended since the
    last reading."""

    __slots__ = ("size", "mask", "starts", "ends", "_last_k", "_last_t")

    def __init__(self, size: int = 8192, clock: Callable[[], float] = time.perf_counter):
        if size < 1 or size & (size - 1):
            raise ValueError(f"size {size}: must be a power of two")
        self.size = size
        self.mask = size - 1
        self.starts = array("d", bytes(8 * size))
        self.ends = array("d", bytes(8 * size))
        self._last_k = -1  # the last round counted by ``read``
        self._last_t = clock()

    def read(self, last_ended: int, now: float) -> tuple[float | None, float | None, float | None]:
        """(rounds per second, p50 and p99 of the busy spans [ms]) of the rounds that
        ended after the last ``read`` up to ``last_ended``; spans None when none did,
        rounds per second None on the first reading of a zero-length window."""
        first = self._last_k + 1
        dt = now - self._last_t
        count = max(0, last_ended - self._last_k)
        self._last_k = max(self._last_k, last_ended)
        self._last_t = now
        rate = count / dt if dt > 0 else None
        if count == 0:
            return (0.0 if rate is not None else None), None, None
        first = max(first, last_ended - self.size + 1)
        m, s, e = self.mask, self.starts, self.ends
        spans = sorted(e[j & m] - s[j & m] for j in range(first, last_ended + 1))
        return rate, 1000.0 * quantile(spans, 0.5), 1000.0 * quantile(spans, 0.99)


def quantile(ordered: list[float], q: float) -> float:
    """The q-quantile of a sorted, non-empty list, linearly interpolated (numpy's default)."""
    pos = q * (len(ordered) - 1)
    lo = int(pos)
    hi = min(lo + 1, len(ordered) - 1)
    return ordered[lo] + (ordered[hi] - ordered[lo]) * (pos - lo)
