"""Stopping processes that each lead their own session (process group): the run's
children, the floor's, a Rerun server.  No Zenoh, no numpy: the monitor uses it too."""
from __future__ import annotations

import os
import signal
import subprocess
import time
from typing import Iterable, Sequence

TERM_THEN_KILL = ((signal.SIGTERM, 1.0), (signal.SIGKILL, 5.0))
BACKGROUND_NICE = 10
"""The nice value of the threads that only watch a run (the live view's): on 2 cores
shared with the plant and every follower, the rounds get the CPU first."""


def lower_this_thread(nice: int = BACKGROUND_NICE) -> bool:
    """Give the calling thread (not its process) a lower CPU priority, on Linux, where a
    thread's nice value is its own (setpriority on its thread id); True if it took.  What
    it does then only waits for the CPU the rounds leave: the live view lags, never the run."""
    try:
        tid = __import__("threading").get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, max(os.getpriority(os.PRIO_PROCESS, tid), nice))
        return True
    except (AttributeError, OSError):
        return False


def signal_groups(procs: Iterable, sig: int, wait_s: float) -> list:
    """Send ``sig`` to the process group of each of ``procs`` (Popen-like) that is still
    running, then wait up to ``wait_s`` in all for them to exit; returns the processes
    signalled."""
    alive = [p for p in procs if p.poll() is None]
    for p in alive:
        try:
            os.killpg(p.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass
    deadline = time.monotonic() + wait_s
    for p in alive:
        try:
            p.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass
    return alive


def stop_groups(procs: Sequence, stages: Sequence[tuple[int, float]] = TERM_THEN_KILL) -> None:
    """``signal_groups`` stage by stage (signal, seconds to wait) until none is left."""
    for sig, wait_s in stages:
        if not signal_groups(procs, sig, wait_s):
            return
