"""Start a run's role processes by forking one warm interpreter.

A role process spends ~0.25 s of CPU before it does anything: the interpreter starts and
imports numpy, msgpack, zenoh and zflock.  With 64 followers on 2 cores that is most of a
run's start-up.  The orchestrator therefore starts one fork server per run,

    python -m orchestrator.run.forkserver --run RUN_ID

which imports the three role modules once (single-threaded: ``OPENBLAS_NUM_THREADS=1``,
so forking is safe) and then, for each request on its stdin, forks a child that becomes
the role: its own session (``setsid``, so the orchestrator can signal its process group
as before), stdin from /dev/null, stdout/stderr to the run's ``logs/<name>.out|err``,
then ``<role>.process.main(argv)`` with the same arguments ``python -m <role>`` would
get.  Each child is still its own OS process, with its own Zenoh session; only the
start-up is shared.  The run id is in the server's command line, which the children
inherit, so a process of the run is still found by its run id.

Protocol (JSON lines).  Request: ``{"name", "module", "argv", "out", "err"[, "hold"]}``
(``module`` one of ``MODULES``; ``out``/``err`` paths, or null for /dev/null); every
request read is forked at once, without waiting for the children before it.  A child of a
request with ``"hold": true`` leads its session and runs its role up to its first Zenoh
session (its flags, scenario, controller, session config and access control: ≈ 9 ms of
CPU a follower, on the core the forks leave free), then waits there until a
``{"release": true}`` line (zflock/net/transport.py ``hold_first_session``): the
orchestrator asks for a run's followers as one held batch, so that the server's forks
(≈ 1–4 ms of CPU each on this VM, most of it copying page tables) are not starved by the
Zenoh links of the children forked before them — at 256 followers on 2 cores they spread
over 4–6 s, the whole start-up, and now take ≈ 1–2 s.  A held child whose flags or
scenario are wrong ends before the release, and its exit is reported at once.  Replies:
``{"name", "pid"}`` once forked and the child leads its own session, so its process
group can be signalled from then on (or ``{"name", "error"}``: an unknown module, or the
fork itself failed — a process limit, no memory — which ends neither the server nor the
other requests), ``{"exit": pid, "code":
c}`` when a child ends (``c`` as ``subprocess.Popen.returncode``: −N for signal N; always
after its pid).  When its
stdin closes (the orchestrator is done, or gone), the server kills what is left of its
children, held or not, removes the paths a ``{"remove_at_exit": [path, ...]}`` line named
(a secured run's key directory and bundles: the private keys do not outlive an
orchestrator killed with SIGKILL, which cannot remove them itself), and exits, so nothing
outlives the run.
"""
from __future__ import annotations

import importlib
import json
import os
import selectors
import shutil
import signal
import subprocess
import sys
import threading
import time
import traceback
from pathlib import Path
from zflock.errors import RunError

MODULES = ("agent.process", "leader.process", "plant.process", "orchestrator.bench.floor")
"""What a child may run (its ``main(argv)``); all imported once by the server.  The bare
floor (orchestrator/bench/floor.py) starts its processes the same way as the runtime."""
ENV = {"OPENBLAS_NUM_THREADS": "1"}
"""Environment the server needs (numpy's BLAS must not start threads before a fork)."""


# ----------------------------------------------------------------------------- the server


def _child(req: dict, started_w: int, gate: tuple[int, int] | None) -> None:
    """In the forked child: become the role; never returns.  ``started_w`` is written to
    once the child leads its own session, so its pid is reported only when its process
    group can be signalled; a child of a held batch keeps the ``gate`` pipe's read end and
    waits, before its first Zenoh session opens, until the server closes the write end
    (every child of the batch is forked)."""
    code = 1
    try:
        if gate is not None:
            os.close(gate[1])  # (only the server's copy may keep the gate shut)
        os.setsid()
        os.write(started_w, b"s")
        keep = gate[0] if req.get("hold") and gate is not None else None  # a held child's gate
        signal.set_wakeup_fd(-1)
        for sig in (signal.SIGCHLD, signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_DFL)
        fd = os.open(os.devnull, os.O_RDONLY)
        os.dup2(fd, 0)
        for target, path in ((1, req["out"]), (2, req["err"])):
            fd = os.open(path or os.devnull, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            os.dup2(fd, target)
        if keep is not None:  # the gate's read end stays open until the child's first session
            os.closerange(3, keep)
            os.closerange(keep + 1, 1 << 16)
            from zflock.net.transport import hold_first_session

            hold_first_session(keep)
        else:
            os.closerange(3, 1 << 16)
        module = req["module"]
        sys.argv = [f"python -m {module.removesuffix('.process')}"] + list(req["argv"])
        code = int(sys.modules[module].main(list(req["argv"])) or 0)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:  # noqa: BLE001 - a child must end here, whatever happened
        traceback.print_exc()
        code = 1
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)


_SCENARIO_FLAGS = ("--run", "--run-id", "--scenario", "--set")
"""The flags a role's preloaded inputs depend on (zflock/net/cliargs.py ``add_role_arguments``)."""
_preloaded_for: list = [None]  # what the last preload was for (_preload_key)


def _preload_key(req: dict):
    """What ``_preload`` for ``req`` depends on: the module, the flags naming its run and
    scenario, and the scenario file's identity on disk (a follower's flags differ from its
    siblings' by ``--id`` alone: one preload serves the whole batch)."""
    argv = [str(a) for a in req.get("argv") or ()]
    flags = tuple((a, argv[i + 1] if i + 1 < len(argv) else None) for i, a in enumerate(argv)
                  if a in _SCENARIO_FLAGS or a.startswith(tuple(f + "=" for f in _SCENARIO_FLAGS)))
    files = []
    for flag, value in flags:
        path = value if flag == "--scenario" else (flag.split("=", 1)[1] if flag.startswith("--scenario=") else None)
        if path is not None:
            try:
                st = os.stat(path)
                files.append((st.st_ino, st.st_size, st.st_mtime_ns))
            except OSError:
                files.append(None)
    return req["module"], flags, tuple(files)


def _preload(req: dict) -> None:
    """Before forking a role: its scenario and wire limits loaded once in the server
    (zflock/net/roleproc.py ``preload_role_inputs``), inherited by every child; skipped
    when the last preload was for the same module, run and scenario file (the child still
    takes the preloaded scenario only if the file's bytes are those it was loaded from).
    Parsing a role's flags and hashing the file cost ≈ 2 ms of the server's CPU per child
    (most of it copy-on-write faults on pages its earlier children share)."""
    module = sys.modules.get(req["module"])
    build = getattr(module, "build_parser", None)
    if build is not None and req["module"] != "orchestrator.bench.floor":
        key = _preload_key(req)
        if key == _preloaded_for[0]:
            return
        from zflock.net.roleproc import preload_role_inputs

        preload_role_inputs(build, list(req.get("argv") or ()))
        _preloaded_for[0] = key


def serve() -> int:
    for module in MODULES:
        importlib.import_module(module)
    import gc

    gc.collect()
    gc.freeze()  # keep the preloaded objects' pages shared with the children

    out = sys.stdout

    def reply(obj: dict) -> None:
        out.write(json.dumps(obj) + "\n")
        out.flush()

    children: set[int] = set()
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the orchestrator decides when we stop
    sel = selectors.DefaultSelector()
    stdin = sys.stdin.fileno()
    sel.register(stdin, selectors.EVENT_READ)
    sel.register(wake_r, selectors.EVENT_READ)
    buf = b""

    leftovers: list[str] = []  # removed at exit (remove_at_exit)
    gate = None  # (read, write) ends of the pipe the children of a held batch wait on
    starting: dict[int, tuple[str, int]] = {}  # started pipe's read end -> (name, pid), pid not reported yet
    ended_early: dict[int, int] = {}  # pid not reported yet -> its exit code

    def reap() -> None:
        while children or starting:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            code = os.waitstatus_to_exitcode(status)
            if pid in children:
                children.discard(pid)
                reply({"exit": pid, "code": code})
            else:  # its pid is not out yet: its exit follows it
                ended_early[pid] = code

    def started(fd: int) -> None:
        """A child has called setsid (it wrote to its pipe) or died before (EOF): its pid
        may be reported now."""
        name, pid = starting.pop(fd)
        sel.unregister(fd)
        os.close(fd)
        reply({"name": name, "pid": pid})
        if pid in ended_early:
            reply({"exit": pid, "code": ended_early.pop(pid)})
        else:
            children.add(pid)

    while True:
        for key, _ in sel.select():
            if key.fd == wake_r:
                os.read(wake_r, 4096)
                reap()
                continue
            if key.fd in starting:
                started(key.fd)
                continue
            data = os.read(stdin, 65536)
            if not data:  # the orchestrator is done or gone: nothing may outlive the run
                for pid in list(children) + [pid for _, pid in starting.values() if pid not in ended_early]:
                    for kill in (os.killpg, os.kill):  # (one still starting may not lead its group yet)
                        try:
                            kill(pid, signal.SIGKILL)
                        except (ProcessLookupError, PermissionError):
                            pass
                for path in leftovers:
                    shutil.rmtree(path, ignore_errors=True)
                return 0
            buf += data
            # every request in the buffer is forked at once; each pid is reported when its
            # child has its own session (its pipe is read above), so a batch of requests
            # does not wait for each child in turn to be scheduled
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                req = json.loads(line)
                if isinstance(req.get("remove_at_exit"), list):
                    leftovers += [str(p) for p in req["remove_at_exit"]]
                    continue
                if req.get("release"):  # the held batch is forked: let it run
                    if gate is not None:
                        os.close(gate[0])
                        os.close(gate[1])
                        gate = None
                    continue
                if req.get("module") not in MODULES:
                    reply({"name": req.get("name"), "error": f"unknown module {req.get('module')!r}"})
                    continue
                _preload(req)
                try:
                    if req.get("hold") and gate is None:
                        gate = os.pipe()
                    started_r, started_w = os.pipe()
                except OSError as exc:  # out of file descriptors: this child cannot start, the server goes on
                    reply({"name": req["name"], "error": f"no pipe for it ({exc})"})
                    continue
                try:
                    pid = os.fork()
                except OSError as exc:  # a process limit or no memory: this child is not started, the others are
                    os.close(started_r)
                    os.close(started_w)
                    reply({"name": req["name"], "error": f"fork failed ({exc})"})
                    continue
                if pid == 0:
                    _child(req, started_w, gate)
                os.close(started_w)
                starting[started_r] = (req["name"], pid)
                sel.register(started_r, selectors.EVENT_READ)
        reap()


# ----------------------------------------------------------------------------- the client


class ForkedProcess:
    """What the orchestrator uses of ``subprocess.Popen`` (pid, poll, wait, returncode)
    for a child of the fork server."""

    def __init__(self, pid: int, args: list[str]):
        self.pid = pid
        self.args = args
        self.returncode: int | None = None
        self._done = threading.Event()

    def _ended(self, code: int) -> None:
        self.returncode = code
        self._done.set()

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if not self._done.wait(timeout):
            raise subprocess.TimeoutExpired(self.args, timeout)
        return self.returncode


class ForkServerError(RunError):
    pass


class ForkServer:
    """The orchestrator's handle on its run's fork server."""

    def __init__(self, run_id: str, env: dict, python: str, log_path: Path, timeout_s: float = 60.0):
        self.timeout_s = timeout_s
        self._cond = threading.Condition()
        self._replies: dict[str, dict] = {}
        self._procs: dict[int, ForkedProcess] = {}
        self._early: dict[int, int] = {}  # exits reported before the pid reply was handled
        self._log = open(log_path, "wb")
        self.proc = subprocess.Popen([python, "-m", "orchestrator.run.forkserver", "--run", run_id],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log,
                                     env={**env, **ENV}, start_new_session=True, close_fds=True)
        self._reader = threading.Thread(target=self._read, name="zflock-forkserver", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                msg = json.loads(line)
            except ValueError:
                continue
            with self._cond:
                if "exit" in msg:
                    p = self._procs.get(msg["exit"])
                    if p is None:
                        self._early[msg["exit"]] = msg["code"]
                    else:
                        p._ended(msg["code"])
                else:
                    self._replies[msg.get("name")] = msg
                self._cond.notify_all()
        with self._cond:
            self._replies["\0eof"] = {}
            self._cond.notify_all()

    def spawn(self, name: str, module: str, argv: list[str], out_path: Path | None,
              err_path: Path | None) -> ForkedProcess:
        """Fork ``module``'s ``main(argv)`` as process ``name`` (output to the paths, or
        /dev/null for None)."""
        got = self.spawn_many([(name, module, argv, out_path, err_path)])[name]
        if isinstance(got, ForkServerError):
            raise got
        return got

    def spawn_many(self, requests: list[tuple[str, str, list[str], Path | None, Path | None]],
                   together: bool = False) -> dict[str, "ForkedProcess | ForkServerError"]:
        """``spawn`` for each ``(name, module, argv, out_path, err_path)``, all asked for
        at once (the server forks them back to back, without a round trip each): name →
        its process, or the ForkServerError that says why it was not started.  With
        ``together`` none of them runs its role before all are forked: the server's forks
        then do not compete for the CPU with the start-up of the children forked before."""
        hold = {"hold": True} if together else {}
        lines = b"".join((json.dumps({"name": name, "module": module, "argv": argv,
                                      "out": str(out) if out else None, "err": str(err) if err else None, **hold})
                          + "\n").encode() for name, module, argv, out, err in requests)
        if together:
            lines += b'{"release": true}\n'
        try:
            self.proc.stdin.write(lines)
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError) as exc:
            gone = ForkServerError(f"the fork server is gone ({exc})")
            return {name: gone for name, *_ in requests}
        out: dict[str, ForkedProcess | ForkServerError] = {}
        deadline = time.monotonic() + self.timeout_s
        with self._cond:
            for name, module, argv, *_ in requests:
                ok = self._cond.wait_for(lambda: name in self._replies or "\0eof" in self._replies,  # noqa: B023 (called here)
                                         max(0.0, deadline - time.monotonic()))
                msg = self._replies.pop(name, None)
                if not ok or msg is None:
                    out[name] = ForkServerError(f"the fork server did not start {name}: {self._last_log_line()}")
                elif "error" in msg:
                    out[name] = ForkServerError(f"the fork server could not start {name}: {msg['error']}")
                else:
                    p = out[name] = ForkedProcess(int(msg["pid"]), [f"python -m {module}"] + argv)
                    self._procs[p.pid] = p
                    if p.pid in self._early:
                        p._ended(self._early.pop(p.pid))
        return out

    def remove_at_exit(self, paths) -> None:
        """Have the server remove ``paths`` (directories) when its stdin closes — also when
        this process is killed and cannot remove them itself."""
        try:
            self.proc.stdin.write((json.dumps({"remove_at_exit": [str(p) for p in paths]}) + "\n").encode())
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError):
            pass

    def _last_log_line(self) -> str:
        try:
            self._log.flush()
            lines = [ln for ln in Path(self._log.name).read_text(errors="replace").splitlines() if ln.strip()]
            return lines[-1][:300] if lines else f"exit status {self.proc.poll()}"
        except OSError:
            return "no log"

    def close(self, timeout_s: float = 5.0) -> None:
        """Close its stdin: it kills any child still running and exits."""
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            self.proc.wait()
        self._reader.join(timeout=timeout_s)
        self._log.close()


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m orchestrator.run.forkserver", description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="the run id (so the server and its children are found by it)")
    ap.parse_args(argv)
    return serve()


if __name__ == "__main__":
    sys.exit(main())
