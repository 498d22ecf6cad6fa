"""Helpers shared by the distributed-runtime tests: unique run ids, the reference
in-process run, a distributed run into a directory, and the check that no process of a
run outlives its test."""
from __future__ import annotations

import itertools
import os
import secrets
import signal
import time
from pathlib import Path

import psutil

from orchestrator.distributed import run_distributed
from orchestrator.inproc import run_inproc
from orchestrator.runlog import RunLogWriter
from orchestrator.runner import make_meta
from zflock.core.scenario import write_scenario

_counter = itertools.count()


def unique_run_id(tag: str) -> str:
    return f"zt-{tag}-{os.getpid()}-{next(_counter)}-{secrets.token_hex(2)}"


def processes_of(run_id: str) -> list[psutil.Process]:
    """Every live process whose command line names ``run_id`` (not this one)."""
    me = os.getpid()
    out = []
    for p in psutil.process_iter(["pid", "cmdline", "status"]):
        try:
            if p.pid != me and p.info["status"] != psutil.STATUS_ZOMBIE and run_id in " ".join(p.info["cmdline"] or ()):
                out.append(p)
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            pass
    return out


def assert_no_leftovers(run_ids, grace_s: float = 3.0) -> None:
    """Fail (after killing them) if processes of these runs are still alive."""
    deadline = time.monotonic() + grace_s
    left = []
    while time.monotonic() < deadline:
        left = [p for r in run_ids for p in processes_of(r)]
        if not left:
            return
        time.sleep(0.05)
    for p in left:
        try:
            os.kill(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    raise AssertionError(f"processes left running: {[(p.pid, ' '.join(p.cmdline())[:120]) for p in left]}")


def inproc_run(sc, run_dir: Path) -> Path:
    run_dir.mkdir(parents=True, exist_ok=True)
    writer = RunLogWriter(run_dir, make_meta(sc, "inproc", "ref"))
    run_inproc(sc, writer.write)
    writer.close()
    return run_dir


def distributed_run(sc, run_dir: Path, run_id: str, **kw):
    run_dir.mkdir(parents=True, exist_ok=True)
    write_scenario(sc, run_dir / "scenario.toml")
    kw.setdefault("progress", False)
    return run_distributed(sc, run_dir, run_id, make_meta(sc, "distributed", run_id), **kw)
