"""Start a run's role processes by forking one warm interpreter.

A role process spends ~0.25 s of CPU before it does anything: the interpreter starts and
imports numpy, msgpack, zenoh and zflock.  With 64 followers on 2 cores that is most of a
run's start-up.  The orchestrator therefore starts one fork server per run,

    python -m orchestrator.forkserver --run RUN_ID

which imports the three role modules once (single-threaded: ``OPENBLAS_NUM_THREADS=1``,
so forking is safe) and then, for each request on its stdin, forks a child that becomes
the role: its own session (``setsid``, so the orchestrator can signal its process group
as before), stdin from /dev/null, stdout/stderr to the run's ``logs/<name>.out|err``,
then ``<role>.process.main(argv)`` with the same arguments ``python -m <role>`` would
get.  Each child is still its own OS process, with its own Zenoh session; only the
start-up is shared.  The run id is in the server's command line, which the children
inherit, so a process of the run is still found by its run id.

Protocol (JSON lines).  Request: ``{"name", "module", "argv", "out", "err"}`` (``module``
one of ``MODULES``; ``out``/``err`` paths, or null for /dev/null).  Replies:
``{"name", "pid"}`` once forked and the child leads its own session, so its process group
can be signalled from then on (or ``{"name", "error"}``), ``{"exit": pid, "code": c}``
when a child ends (``c`` as ``subprocess.Popen.returncode``: −N for signal N).  When its
stdin closes (the orchestrator is done, or gone), the server kills what is left of its
children and exits, so nothing outlives the run.
"""
from __future__ import annotations

import importlib
import json
import os
import selectors
import signal
import subprocess
import sys
import threading
import traceback
from pathlib import Path

MODULES = ("agent.process", "leader.process", "plant.process", "orchestrator.floor")
"""What a child may run (its ``main(argv)``); all imported once by the server.  The bare
floor (orchestrator/floor.py) starts its processes the same way as the runtime."""
ENV = {"OPENBLAS_NUM_THREADS": "1"}
"""Environment the server needs (numpy's BLAS must not start threads before a fork)."""


# ----------------------------------------------------------------------------- the server


def _child(req: dict, started_w: int) -> None:
    """In the forked child: become the role; never returns.  ``started_w`` is written to
    once the child leads its own session, so its pid is reported only when its process
    group can be signalled."""
    code = 1
    try:
        os.setsid()
        os.write(started_w, b"s")
        signal.set_wakeup_fd(-1)
        for sig in (signal.SIGCHLD, signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_DFL)
        fd = os.open(os.devnull, os.O_RDONLY)
        os.dup2(fd, 0)
        for target, path in ((1, req["out"]), (2, req["err"])):
            fd = os.open(path or os.devnull, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            os.dup2(fd, target)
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


def _preload(req: dict) -> None:
    """Before forking a role: its scenario and wire limits loaded once in the server
    (zflock/net/roleproc.py ``preload_role_inputs``), inherited by every child."""
    module = sys.modules.get(req["module"])
    build = getattr(module, "build_parser", None)
    if build is not None and req["module"] != "orchestrator.floor":
        from zflock.net.roleproc import preload_role_inputs

        preload_role_inputs(build, list(req.get("argv") or ()))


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

    def reap() -> None:
        while children:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            children.discard(pid)
            reply({"exit": pid, "code": os.waitstatus_to_exitcode(status)})

    while True:
        for key, _ in sel.select():
            if key.fd == wake_r:
                os.read(wake_r, 4096)
                reap()
                continue
            data = os.read(stdin, 65536)
            if not data:  # the orchestrator is done or gone: nothing may outlive the run
                for pid in list(children):
                    try:
                        os.killpg(pid, signal.SIGKILL)
                    except (ProcessLookupError, PermissionError):
                        pass
                return 0
            buf += data
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                req = json.loads(line)
                if req.get("module") not in MODULES:
                    reply({"name": req.get("name"), "error": f"unknown module {req.get('module')!r}"})
                    continue
                _preload(req)
                started_r, started_w = os.pipe()
                pid = os.fork()
                if pid == 0:
                    _child(req, started_w)
                os.close(started_w)
                os.read(started_r, 1)  # the child has called setsid (or died: then b"")
                os.close(started_r)
                children.add(pid)
                reply({"name": req["name"], "pid": pid})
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


class ForkServerError(RuntimeError):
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
        self.proc = subprocess.Popen([python, "-m", "orchestrator.forkserver", "--run", run_id],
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
        req = {"name": name, "module": module, "argv": argv, "out": str(out_path) if out_path else None,
               "err": str(err_path) if err_path else None}
        try:
            self.proc.stdin.write((json.dumps(req) + "\n").encode())
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError) as exc:
            raise ForkServerError(f"the fork server is gone ({exc})") from None
        with self._cond:
            ok = self._cond.wait_for(lambda: name in self._replies or "\0eof" in self._replies, self.timeout_s)
            msg = self._replies.pop(name, None)
            if not ok or msg is None:
                raise ForkServerError(f"the fork server did not start {name}: {self._last_log_line()}")
            if "error" in msg:
                raise ForkServerError(f"the fork server could not start {name}: {msg['error']}")
            p = ForkedProcess(int(msg["pid"]), [f"python -m {module}"] + argv)
            self._procs[p.pid] = p
            if p.pid in self._early:
                p._ended(self._early.pop(p.pid))
        return p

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

    ap = argparse.ArgumentParser(prog="python -m orchestrator.forkserver", description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="the run id (so the server and its children are found by it)")
    ap.parse_args(argv)
    return serve()


if __name__ == "__main__":
    sys.exit(main())
