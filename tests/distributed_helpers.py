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

from orchestrator.run.distributed import run_distributed
from orchestrator.run.inproc import run_inproc
from zflock.store import RunLogWriter
from orchestrator.run.runner import make_meta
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


class StartedByHand:
    """A role process started by hand, as on another host: once the run has written its
    certificate bundle (``ready_file``, e.g. ``bundles/agent-2/agent-2.key``), ``cmd``
    starts with stderr to ``err_path`` (or a pipe).  ``wait`` / ``kill`` as Popen's."""

    def __init__(self, cmd: list[str], ready_file: Path | None, err_path: Path | None = None,
                 timeout_s: float = 30.0, cwd: Path | None = None, env: dict | None = None):
        import subprocess
        import threading

        self.proc = None
        self._ready = threading.Event()
        self._stop = threading.Event()

        def start() -> None:
            deadline = time.monotonic() + timeout_s
            while ready_file is not None and not ready_file.exists() and time.monotonic() < deadline:
                if self._stop.wait(0.02):
                    break
            if not self._stop.is_set():
                err = open(err_path, "wb") if err_path is not None else subprocess.PIPE
                self.proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=err,
                                             start_new_session=True)
            self._ready.set()

        self._thread = threading.Thread(target=start, daemon=True)
        self._thread.start()

    def wait(self, timeout: float) -> int:
        assert self._ready.wait(timeout), "the process was never started (no bundle)"
        return self.proc.wait(timeout=timeout)

    def kill(self) -> None:
        self._stop.set()
        self._ready.wait(5)
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
        if self.proc is not None:
            self.proc.wait()
