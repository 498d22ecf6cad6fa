"""The run's own processes: started — forked by the fork server (orchestrator/run/forkserver.py)
or as fresh interpreters — each in its own process group with its stdout and stderr in
``logs/<name>.out|err``; watched; started again after a loss under
``runtime.on_follower_loss = "restart"`` (bounded attempts, doubling back-off, the old
process killed first, its logs kept renamed); and stopped at the end (their own exit, then
SIGTERM, then SIGKILL of every group).  ``logs/processes.json`` names them (name → pid,
command).  No Zenoh."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable

from orchestrator.run.procgroup import signal_groups, stop_groups

if TYPE_CHECKING:
    from orchestrator.run.forkserver import ForkedProcess

GRACE_S = 5.0  # children's time to exit on their own after the run ends
GRACE_FAILED_S = 1.5  # ... after a failed run (a frozen child will not exit by itself)


@dataclass
class Child:
    name: str
    cmd: list[str]
    popen: "subprocess.Popen | ForkedProcess"  # ForkedProcess: a child of orchestrator/run/forkserver.py
    out_path: Path
    err_path: Path

    @property
    def pid(self) -> int:
        return self.popen.pid

    def last_error_line(self) -> str:
        """The last line of the child's stderr, if it reports an error."""
        try:
            lines = [ln.strip() for ln in self.err_path.read_text(errors="replace").splitlines() if ln.strip()]
        except OSError:
            return ""
        if not lines:
            return ""
        last = lines[-1]
        return last[:300] if ("error" in last.lower() or "exception" in last.lower() or ": " in last
                              and not last[:2].isdigit()) else ""


def process_state(pid: int) -> str | None:
    """The state letter of process ``pid`` in /proc (R, S, T stopped, Z, ...), or None."""
    try:
        with open(f"/proc/{int(pid)}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()[0].decode()
    except (OSError, IndexError, ValueError):
        return None


class Children:
    """``launch_all(specs)``: start ``(name, module, extra flags, endpoints)`` each;
    ``procs`` name → ``Child`` (the current process of each name), ``retired`` the
    processes of followers started again; ``on_outage`` / ``restart_due`` the restart
    policy; ``first_exit``, ``lost_message``, ``stopped`` what the watchdog asks;
    ``stop(failed)`` the end.  ``log_line(sender, level, text)`` writes to events.log."""

    def __init__(self, run_dir: Path, run_id: str, scenario_path: Path, env: dict, python: str, runtime, *,
                 forkserver: bool, log_line: Callable[[str, str, str], None]):
        self.run_dir, self.run_id, self.scenario_path = Path(run_dir), run_id, Path(scenario_path)
        self.env, self.python, self.runtime = env, python, runtime
        self.use_forkserver = bool(forkserver) and hasattr(os, "fork")
        self.forkserver = None
        self.log_line = log_line
        self.procs: dict[str, Child] = {}
        self.retired: list[Child] = []
        self.restarts: dict[str, int] = {}  # follower name -> processes started again
        self._launch_args: dict[str, tuple] = {}  # name -> (module, extra, endpoints), to start it again
        self._due: dict[int, float] = {}  # follower -> when to start it again
        self._done: dict[int, int] = {}  # follower -> restarts so far
        self._out: set[int] = set()  # followers the plant has lost and not yet seen rejoin
        self._private: list[Path] = []  # key files the fork server removes if the orchestrator dies
        # follower name -> starts it again elsewhere (a follower placed on a cluster: cluster.py
        # PlacedProcesses.restart), given the restart's number; returns where it runs now
        self.elsewhere: dict[str, Callable[[int], str]] = {}

    @property
    def logs(self) -> Path:
        return self.run_dir / "logs"

    def start_forkserver(self) -> None:
        """The fork server, early: its imports overlap the credentials and the session."""
        if self.use_forkserver and self.forkserver is None:
            from orchestrator.run.forkserver import ForkServer

            self.forkserver = ForkServer(self.run_id, self.env, self.python, self.logs / "forkserver.err")

    def remove_at_exit(self, paths: list[Path]) -> None:
        """Key files the fork server removes even if the orchestrator is killed."""
        self._private = list(paths)
        if self.forkserver is not None:
            self.forkserver.remove_at_exit(self._private)

    def launch_all(self, specs: list[tuple], together: bool = False) -> None:
        """Start each ``(name, module, extra flags, endpoints)``: forked by the fork server,
        all asked for in one request (it forks them back to back; with ``together`` none
        runs before all are forked), or — without it, or for any it could not start — as
        fresh interpreters."""
        planned = []
        for name, module, extra, endpoints in specs:
            cmd = [self.python, "-m", module, "--run", self.run_id, "--scenario", str(self.scenario_path)] + extra
            cmd += endpoints.cli_args()
            planned.append((name, module, extra, endpoints, cmd, self.logs / f"{name}.out", self.logs / f"{name}.err"))
        forked = {}
        if self.use_forkserver:
            from orchestrator.run.forkserver import ForkServer, ForkServerError

            try:
                if self.forkserver is None:
                    self.forkserver = ForkServer(self.run_id, self.env, self.python, self.logs / "forkserver.err")
                    if self._private:
                        self.forkserver.remove_at_exit(self._private)
                got = self.forkserver.spawn_many([(name, f"{module}.process", cmd[3:], out_path, err_path)
                                                  for name, module, _, _, cmd, out_path, err_path in planned],
                                                 together=together)
            except ForkServerError as exc:
                got = {name: exc for name, *_ in planned}
            failed = [g for g in got.values() if isinstance(g, ForkServerError)]
            if failed:
                self.log_line("orchestrator", "warning", f"{failed[0]}; starting processes without it")
                self.use_forkserver = False
            forked = {name: g for name, g in got.items() if not isinstance(g, ForkServerError)}
        for name, module, extra, endpoints, cmd, out_path, err_path in planned:
            p = forked.get(name)
            if p is None:
                with open(out_path, "wb") as out, open(err_path, "wb") as err:
                    p = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=err, env=self.env,
                                         start_new_session=True, close_fds=True)
            self.procs[name] = Child(name, cmd, p, out_path, err_path)
            self._launch_args[name] = (module, extra, endpoints)

    def write_processes_json(self) -> None:
        try:
            (self.logs / "processes.json").write_text(json.dumps(
                {name: {"pid": c.pid, "cmd": c.cmd} for name, c in self.procs.items()}, indent=1) + "\n")
        except OSError:
            pass

    # ------------------------------------------------------------------ lost followers

    def on_outage(self, outage) -> None:
        """The plant lost a follower (its warning's ``stats.outage``): under "restart",
        plan to start it again (bounded attempts, back-off)."""
        if self.runtime.on_follower_loss != "restart" or not isinstance(outage, dict):
            return
        i = outage.get("follower")
        name = f"agent-{i}"
        if type(i) is not int or (name not in self._launch_args and name not in self.elsewhere):
            return
        self._out.add(i)
        self._plan_restart(i, name, "lost")

    def on_rejoin(self, i) -> None:
        """The plant says follower ``i`` answers again (its ``stats.rejoin``)."""
        self._out.discard(i)

    def on_placed_lost(self, name: str, restart: int) -> None:
        """A placed follower's worker left the cluster, taking with it the process of its
        ``restart``-th start (0: the first).  The plant reports a follower it loses
        (``on_outage``); one started again and lost with its new worker before it rejoined
        is news to no one but the cluster: planned again here (the same bounded attempts)."""
        if self.runtime.on_follower_loss != "restart" or not name.startswith("agent-") or name not in self.elsewhere:
            return
        i = int(name[6:])
        if restart > 0 and restart == self._done.get(i) and i in self._out:
            self._plan_restart(i, name, "lost again before it rejoined")

    def _plan_restart(self, i: int, name: str, how: str) -> None:
        if i in self._due:
            return
        done = self._done.get(i, 0)
        rt = self.runtime
        if done >= rt.restart_attempts:
            self.log_line("orchestrator", "warning", f"{name} lost again: not restarted ({done} of "
                          f"runtime.restart_attempts = {rt.restart_attempts} restarts used); it drifts")
            return
        wait_s = rt.restart_backoff_s * 2 ** done
        self._due[i] = time.monotonic() + wait_s
        self.log_line("orchestrator", "info", f"{name} {how}: restarting it in {wait_s:g} s "
                      f"(restart {done + 1} of {rt.restart_attempts})")

    @property
    def restarts_due(self) -> bool:
        return bool(self._due)

    def restart_due(self) -> None:
        """Start again the followers whose back-off is over: what is left of the old
        process (a frozen one) is killed first."""
        if not self._due:
            return
        now = time.monotonic()
        for i in [i for i, t in self._due.items() if t <= now]:
            del self._due[i]
            name = f"agent-{i}"
            if name in self.elsewhere:
                self._restart_elsewhere(i, name)
                continue
            old = self.procs.get(name)
            if old is not None:
                signal_groups([old.popen], signal.SIGKILL, 2.0)
                self.retired.append(old)
            module, extra, endpoints = self._launch_args[name]
            n = self._done[i] = self._done.get(i, 0) + 1
            for suffix in ("out", "err"):  # the old process's logs stay, renamed
                path = self.logs / f"{name}.{suffix}"
                if path.exists():
                    path.replace(self.logs / f"{name}.{n - 1}.{suffix}")
            extra = [*extra, "--rejoin"] if "--rejoin" not in extra else extra
            try:
                self.launch_all([(name, module, extra, endpoints)])
            except OSError as exc:
                self.log_line("orchestrator", "error", f"cannot start {name} again: {exc}")
                continue
            self.restarts[name] = n
            self.write_processes_json()
            self.log_line("orchestrator", "info", f"started {name} again (pid {self.procs[name].pid}, "
                          f"--rejoin; restart {n} of {self.runtime.restart_attempts})")

    def _restart_elsewhere(self, i: int, name: str) -> None:
        n = self._done[i] = self._done.get(i, 0) + 1
        try:
            where = self.elsewhere[name](n)
        except Exception as exc:  # noqa: BLE001 - the cluster's error (no live worker, its scheduler gone): it drifts
            self.log_line("orchestrator", "error", f"cannot start {name} again: {exc}; it drifts")
            return
        self.restarts[name] = n
        self.log_line("orchestrator", "info", f"started {name} again on {where}: --rejoin, restart {n} of "
                      f"{self.runtime.restart_attempts}")

    # ------------------------------------------------------------------ watching

    def first_exit(self, during: str) -> str | None:
        """The first process that has exited, as an error of the run's ``during`` phase."""
        for name, c in self.procs.items():
            code = c.popen.poll()
            if code is None:
                continue
            last = c.last_error_line()
            return f"{name} exited during {during} with status {code}" + (f": {last}" if last else "")
        return None

    def lost_message(self, name: str, rounds_logged: int) -> str:
        child = self.procs.get(name)
        code = child.popen.poll() if child is not None else None
        how = f" (exit status {code})" if code is not None else ""
        last = child.last_error_line() if child is not None else ""
        return f"{name} exited unexpectedly{how} after {rounds_logged} logged rounds" + (f": {last}" if last else "")

    def gone(self, name: str) -> bool | None:
        """Whether process ``name`` has exited; None if it is not one of ours."""
        child = self.procs.get(name)
        return None if child is None else child.popen.poll() is not None

    def stopped(self, name: str) -> bool:
        """Whether process ``name`` is stopped (SIGSTOP, a debugger)."""
        child = self.procs.get(name)
        return child is not None and process_state(child.pid) in ("T", "t")

    def live_pids(self) -> dict[str, int]:
        return {name: c.pid for name, c in self.procs.items() if c.popen.poll() is None}

    def exit_codes(self) -> dict[str, int | None]:
        return {name: c.popen.returncode for name, c in self.procs.items()}

    # ------------------------------------------------------------------ the end

    def stop(self, failed: bool) -> None:
        """Let the children exit on their own, then SIGTERM, then SIGKILL their groups; then
        the fork server."""
        deadline = time.monotonic() + (GRACE_FAILED_S if failed else GRACE_S)
        for c in self.procs.values():
            try:
                c.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        everyone = [*self.procs.values(), *self.retired]
        stop_groups([c.popen for c in everyone])
        for c in everyone:  # a process group may hold grandchildren: make sure none survive
            try:
                os.killpg(c.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        if self.forkserver is not None:
            self.forkserver.close()
