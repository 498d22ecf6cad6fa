"""Keys on the terminal that steer a run under way: pause, step, pace.

When stdin and stdout are a terminal (and this process is in its foreground), ``zflock
run`` — distributed and in-process alike — reads single keys in cbreak mode in a thread
of its own (``KeyReader``; the terminal's settings come back on every way out: the end of
the run, an exception, Ctrl-C, SIGTERM).  Cbreak mode leaves the terminal's signals on,
so Ctrl-C still interrupts the run as it always did.  Off a terminal no key is read and
nothing changes.

    space     pause / resume
    n  or  .  one round (while paused)
    s         one simulated second: round(1 / dt) rounds (while paused)
    +  or  =  pace × 2 (up to × 2^20)
    -  or  _  pace ÷ 2 (down to × 2^-10); from "as fast as it goes": the largest power of two below the
              rate the run goes at now (× real time), or × 1 before any rate is known
    1         real time (pace × 1)
    0         as fast as it goes (no pace)

``actions_for_key`` says what a key does given the run's state; the run carries it out: the
distributed run sends the plant controls (zflock/net/wire.py "control", on
``control/plant``), the in-process run acts on its pacer (``SharedPacer``).
"""
from __future__ import annotations

import math
import os
import select
import signal
import sys
import threading
import time
from typing import Callable

from zflock.core.pacing import Pacer, pace_text

KEYS_HINT = "keys: space pause/resume · n one round · s one second · + faster · - slower · 1 real time · 0 fastest"
MIN_PACE = 2.0 ** -10
MAX_PACE = 2.0 ** 20


def actions_for_key(ch: str, *, paused: bool, pace: float | None, rate: float | None, dt_s: float) -> list[tuple]:
    """What key ``ch`` does to a run that is ``paused`` (or not) at ``pace`` (None: as
    fast as it goes), going at ``rate`` × real time (None: not known yet): a list of
    ``(cmd, value)`` — ("pause", None), ("resume", None), ("step", rounds), ("pace", x or
    None) — empty for a key that does nothing here."""
    if ch == " ":
        return [("resume", None)] if paused else [("pause", None)]
    if ch in "n.":
        return [("step", 1)] if paused else []
    if ch == "s":
        return [("step", max(1, round(1.0 / dt_s)))] if paused else []
    if ch in "+=":
        return [] if pace is None or pace >= MAX_PACE else [("pace", min(pace * 2.0, MAX_PACE))]
    if ch in "-_":
        if pace is not None:
            return [] if pace <= MIN_PACE else [("pace", max(pace / 2.0, MIN_PACE))]
        if rate is None or not math.isfinite(rate) or rate <= 0:
            return [("pace", 1.0)]
        return [("pace", min(max(2.0 ** math.ceil(math.log2(rate) - 1), MIN_PACE), MAX_PACE))]
    if ch == "1":
        return [] if pace == 1.0 else [("pace", 1.0)]
    if ch == "0":
        return [] if pace is None else [("pace", None)]
    return []


def keys_available(stdin=None, stdout=None) -> bool:
    """Whether keys can be read: stdin and stdout are terminals and this process is in
    the terminal's foreground (a background job that set the terminal's mode would be
    stopped by SIGTTOU)."""
    stdin = sys.stdin if stdin is None else stdin
    stdout = sys.stdout if stdout is None else stdout
    try:
        if not (stdin.isatty() and stdout.isatty()):
            return False
        return os.tcgetpgrp(stdin.fileno()) == os.getpgrp()
    except (AttributeError, OSError, ValueError):
        return False


class RunControl:
    """Where the keys go: the run under way ``bind``\\s itself (an object with ``key(ch)``,
    called from the key thread); keys that come while nothing is bound are dropped.
    ``active``: keys are being read (``KeyReader``), so the run can be paused and resumed
    — and started paused."""

    def __init__(self, active: bool = False):
        self.active = active
        self._target = None

    def bind(self, target) -> None:
        self._target = target

    def unbind(self) -> None:
        self._target = None

    def key(self, ch: str) -> None:
        target = self._target
        if target is not None:
            target.key(ch)

    @property
    def hint(self) -> str | None:
        return KEYS_HINT if self.active else None


class KeyReader:
    """A thread reading single keys from the terminal in cbreak mode (no echo, no line
    buffering, signals still on) while in a ``with`` block, handing each to
    ``on_key(ch)``.  Inactive (reads nothing, changes nothing) when ``keys_available`` is
    false.  The terminal's settings are restored when the block ends, whatever ends it,
    and on SIGTERM (then the signal's default action, as before); after a stop (Ctrl-Z)
    and ``fg`` cbreak mode is set again."""

    def __init__(self, on_key: Callable[[str], None], stdin=None, stdout=None):
        self.on_key = on_key
        self.stdin = sys.stdin if stdin is None else stdin
        self.active = keys_available(self.stdin, stdout)
        self._saved = None
        self._fd = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._old_handlers: dict = {}
        self._lock = threading.Lock()

    def __enter__(self) -> "KeyReader":
        if not self.active:
            return self
        import termios
        import tty

        self._fd = self.stdin.fileno()
        try:
            self._saved = termios.tcgetattr(self._fd)
            tty.setcbreak(self._fd, termios.TCSANOW)
        except (termios.error, OSError):
            self.active = False
            self._saved = None
            return self
        self._install_signals()
        self._thread = threading.Thread(target=self._run, name="zflock-keys", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
            self._thread = None
        self._restore()
        for sig, old in self._old_handlers.items():
            try:
                signal.signal(sig, old)
            except (ValueError, OSError):
                pass
        self._old_handlers = {}

    def _restore(self) -> None:
        with self._lock:
            saved, self._saved = self._saved, None
        if saved is None:
            return
        import termios

        try:
            termios.tcsetattr(self._fd, termios.TCSADRAIN, saved)
        except (termios.error, OSError):
            pass

    def _install_signals(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for sig, handler in ((signal.SIGTERM, self._on_term), (signal.SIGCONT, self._on_cont)):
            try:
                if signal.getsignal(sig) in (signal.SIG_DFL, None):
                    self._old_handlers[sig] = signal.signal(sig, handler)
            except (ValueError, OSError):
                pass

    def _on_term(self, signum, _frame) -> None:
        """SIGTERM while no one else handles it: the terminal back, then its default action."""
        self._restore()
        signal.signal(signum, signal.SIG_DFL)
        os.kill(os.getpid(), signum)

    def _on_cont(self, _signum, _frame) -> None:
        """Back from a stop (Ctrl-Z, fg): the shell has set its own mode; cbreak again."""
        if self._saved is None or self._stop.is_set():
            return
        import termios
        import tty

        try:
            if os.tcgetpgrp(self._fd) == os.getpgrp():
                tty.setcbreak(self._fd, termios.TCSANOW)
        except (termios.error, OSError):
            pass

    def _run(self) -> None:
        fd = self._fd
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([fd], [], [], 0.1)
                if not ready:
                    continue
                data = os.read(fd, 64)
            except (OSError, ValueError):
                return
            if not data:
                return  # the terminal went away
            text = data.decode("utf-8", errors="ignore")
            if "\x1b" in text:  # an escape sequence (arrow keys ...): only what comes before it
                text = text.split("\x1b", 1)[0]
            for ch in text:
                try:
                    self.on_key(ch)
                except Exception:  # noqa: BLE001 - a key must never cost the run
                    pass


class SharedPacer:
    """The in-process run's pacer (zflock/core/pacing.py), shared by its loop (``wait``,
    the main thread) and the keys (``key``, the key thread) under one condition."""

    def __init__(self, dt_s: float, pace: float | None = None, paused: bool = False,
                 clock: Callable[[], float] = time.monotonic):
        self.pacer = Pacer(dt_s, pace, paused=paused, clock=clock)
        self.dt_s = float(dt_s)
        self.clock = clock
        self.free = self.pacer.free  # read lock-free by the loop, once per round
        self.k_next = 0  # the round the loop starts next (the controls act from it)
        self.rate: float | None = None  # × real time, measured by the loop (for "-" from no pace)
        self._cond = threading.Condition()

    def key(self, ch: str) -> None:
        with self._cond:
            p = self.pacer
            for cmd, value in actions_for_key(ch, paused=p.paused, pace=p.pace, rate=self.rate, dt_s=self.dt_s):
                self._apply(cmd, value)

    def control(self, cmd: str, value=None) -> None:
        """A control, as the distributed run's plant takes it: "pause", "resume", "step"
        (``value`` rounds), "pace" (``value`` × real time, or None)."""
        with self._cond:
            self._apply(cmd, value)

    def _apply(self, cmd: str, value) -> None:
        p, at = self.pacer, self.k_next
        if cmd == "pause":
            p.pause()
        elif cmd == "resume":
            p.resume(at)
        elif cmd == "step":
            p.step(value, at)
        elif cmd == "pace":
            p.set_pace(value, at)
        else:
            raise ValueError(f"unknown control {cmd!r}")
        self.free = p.free
        self._cond.notify_all()

    @property
    def paused(self) -> bool:
        return self.pacer.paused

    @property
    def pace(self) -> float | None:
        return self.pacer.pace

    def halted(self) -> bool:
        with self._cond:
            return self.pacer.halted

    def wait(self, k: int, until: float) -> bool:
        """Wait until round ``k`` may start (True; the round counts as started) or the
        clock reaches ``until`` (False)."""
        with self._cond:
            self.k_next = k
            p = self.pacer
            while True:
                if p.due(k):
                    p.started(k)
                    self.k_next = k + 1
                    return True
                left = until - self.clock()
                if left <= 0:
                    return False
                due_in = p.wait_s(k)
                self._cond.wait(left if due_in is None else min(due_in, left))

    def describe(self) -> str:
        p = self.pacer
        return ("paused" if p.halted else "running") + f", {pace_text(p.pace)}"
