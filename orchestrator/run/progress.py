"""A run's progress on stdout, for the in-process and the distributed run alike.

On a terminal: a live rich bar (start-up: processes ready; then round, simulated time,
rounds per second, elapsed time).  Anywhere else (a log file, a CI job, a pipe) a live bar
prints nothing until the end, so plain lines are printed instead, e.g.::

    round 6000/60000 (10 %)  t = 60.00 s  587 rounds/s  elapsed 10.2 s  left ~92 s

one every ``PLAIN_INTERVAL_S`` (10 s), and one each time another tenth of the rounds is
done (``PLAIN_STEPS``) unless the last line is less than ``PLAIN_MIN_GAP_S`` (5 s) old: a
slow run prints every 10 s, a fast one at most every 5 s, never two lines at once.  The
last line, at the end of the run, is always printed.

A paused run shows "paused at round k" (on the bar; as a line elsewhere), a paced one its
pace ("×2"); with keys read on the terminal (orchestrator/run/console.py) a one-line key hint
is printed above the bar once the rounds begin (``show_hint``).
"""
from __future__ import annotations

import sys
import time
from typing import Callable, TextIO

PLAIN_INTERVAL_S = 10.0
PLAIN_STEPS = 10  # a line each tenth of the rounds
PLAIN_MIN_GAP_S = 5.0
LIVE_REFRESH_S = 0.1


def is_terminal(stream: TextIO) -> bool:
    """Whether ``stream`` is an interactive terminal (rich's rules: TTY, TERM, FORCE_COLOR)."""
    from rich.console import Console

    return Console(file=stream).is_terminal


class RunProgress:
    """Start-up count, then round, simulated time and rounds per second.

    ``start(text)`` once, ``update_startup(ready, total)`` while processes come up,
    ``update_rounds(done, t_loop_start)`` as rounds are logged (``final=True`` once at the
    end), ``stop()``.  ``terminal`` (default: detected on ``stream``) picks the live bar or
    plain lines; ``clock`` is ``time.perf_counter`` (a parameter for the tests)."""

    def __init__(self, total_rounds: int, dt_s: float, enabled: bool, *, stream: TextIO | None = None,
                 terminal: bool | None = None, clock: Callable[[], float] = time.perf_counter,
                 hint: str | None = None):
        self.total = int(total_rounds)
        self.dt = float(dt_s)
        self.enabled = enabled
        self.stream = stream if stream is not None else sys.stdout
        self.terminal = is_terminal(self.stream) if (enabled and terminal is None) else bool(terminal)
        self.clock = clock
        self._bar = None
        self._t_start = clock()
        self._last = -1e18  # clock time of the last update shown
        self._last_step = 0  # plain: the last tenth printed (0: none yet)
        self._startup_done = False
        self._last_done = -1  # plain: the round count of the last line printed
        self.hint = hint  # the keys' one-line hint (shown on a terminal only)
        self._paused_at: int | None = None  # the round the run is paused at (None: running)
        self._stepping = 0  # rounds of a step under way from there
        self._pace: float | None = None
        self._done = 0
        self._t_loop: float | None = None

    # ------------------------------------------------------------------ pace and pause

    def show_hint(self) -> None:
        """The keys' hint, once, above the bar (a terminal only)."""
        if self.enabled and self._bar is not None and self.hint:
            self._bar.console.print(self.hint, markup=False, highlight=False)

    def set_pace(self, pace: float | None) -> None:
        self._pace = pace
        self._refresh()

    def paused(self, k: int | None, stepping: int = 0) -> None:
        """Paused at round k (None: running again); ``stepping``: that many rounds from k
        are under way (a step, after which it is paused again)."""
        if k == self._paused_at and stepping == self._stepping:
            return
        was, self._paused_at, self._stepping = self._paused_at, k, stepping if k is not None else 0
        if not self.enabled or (stepping and self._bar is None):
            return
        if self._bar is None:
            self._line(f"paused at round {k}/{self.total}" if k is not None else f"resumed at round {was}/{self.total}")
        else:
            self._refresh()

    def _refresh(self) -> None:
        if self.enabled and self._bar is not None and self._t_loop is not None:
            self._last = -1e18
            self.update_rounds(self._done, self._t_loop)

    def _info(self, done: int, rate: float) -> str:
        pace = "" if self._pace is None else f"   ×{self._pace:g}"
        if self._paused_at is not None and self._stepping:
            return f"{self._stepping} round{'s' if self._stepping > 1 else ''} from round {self._paused_at}{pace}"
        if self._paused_at is not None:
            return f"paused at round {self._paused_at}   t = {self._paused_at * self.dt:.2f} s{pace}"
        return f"t = {done * self.dt:.2f} s   {rate:.0f} rounds/s{pace}"

    # ------------------------------------------------------------------ phases

    def start(self, text: str) -> None:
        if not self.enabled:
            return
        self._t_start = self.clock()
        if not self.terminal:
            self._line(text)
            return
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self._bar = Progress(
            TextColumn("[bold]{task.description}"), MofNCompleteColumn(), BarColumn(),
            TextColumn("{task.fields[info]}"), TimeElapsedColumn(), transient=False,
            console=Console(file=self.stream),
        )
        self._bar.start()
        self._task = self._bar.add_task(text, total=self.total, info="")

    def update_startup(self, n_ready: int, total: int) -> None:
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(self._task, description="ready", completed=n_ready, total=total, info="processes")
            return
        now = self.clock()
        if n_ready >= total and not self._startup_done:
            self._startup_done = True
            self._line(f"all {total} processes ready after {now - self._t_start:.1f} s")
        elif n_ready < total and now - self._last >= PLAIN_INTERVAL_S:
            self._line(f"ready: {n_ready}/{total} processes after {now - self._t_start:.1f} s")

    def update_rounds(self, done: int, t_loop_start: float | None, final: bool = False) -> None:
        if not self.enabled:
            return
        now = self.clock()
        self._done, self._t_loop = done, t_loop_start
        rate = done / (now - t_loop_start) if t_loop_start is not None and now > t_loop_start else 0.0
        if self._bar is not None:
            if not final and now - self._last < LIVE_REFRESH_S:
                return
            self._last = now
            what = "round" if self._paused_at is None else "stepping" if self._stepping else "paused"
            self._bar.update(self._task, description=what,
                             completed=done, total=self.total, info=self._info(done, rate))
            return
        step = done * PLAIN_STEPS // self.total if self.total else 0
        since = now - self._last
        due = since >= PLAIN_INTERVAL_S or (step > self._last_step and since >= PLAIN_MIN_GAP_S)
        if final and (done == self._last_done or t_loop_start is None):
            return  # that line is out already, or the rounds never started
        if not final and not due:
            return
        self._last_step, self._last_done = step, done
        pct = 100.0 * done / self.total if self.total else 100.0
        text = (f"round {done}/{self.total} ({pct:.0f} %)  t = {done * self.dt:.2f} s  {rate:.0f} rounds/s  "
                f"elapsed {now - self._t_start:.1f} s")
        if not final and 0 < done < self.total and rate > 0:
            left = (self.total - done) / rate
            text += f"  left ~{left:.0f} s" if left >= 10 else f"  left ~{left:.1f} s"
        self._line(text)

    def stop(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None

    # ------------------------------------------------------------------ plain lines

    def _line(self, text: str) -> None:
        self._last = self.clock()
        try:
            print(text, file=self.stream, flush=True)
        except (OSError, ValueError):  # a closed pipe must not cost the run
            self.enabled = False
