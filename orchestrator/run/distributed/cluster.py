"""A distributed run placed on a Dask cluster's workers (``zflock run --cluster ADDRESS``).

The orchestrator stays where the command runs; the plant, the leader and the followers are
the run's ``external`` processes (network.py: the run waits for their liveliness tokens and
writes each a certificate bundle), and this module starts them: one long-running Dask task
per process (``run_role``, on the worker it is placed on) writes the process's bundle and
the scenario into a private 0700 directory on the worker (keys 0600), starts the same
``python -m plant|leader|agent ...`` command a user would type by hand — forked from the
run's fork server on that worker (``_take_forkserver``), else a fresh interpreter — waits
for it and returns its exit status, stdout, stderr and stats, which the orchestrator writes into
RUN/logs/ as a local child's.  The task's directory goes when the process ends, or when
its worker dies (a janitor process waits on the worker).

    Cluster          the client: address checked (keys only over tls://), versions
                     compared, workers listed, placement planned (round-robin, --place)
    PlacedProcesses  the tasks of one run: launched, their pids, watched (a worker that
                     leaves the cluster loses its processes), a lost follower started
                     again on a live worker (``restart``, under on_follower_loss =
                     "restart": the same files sent again, ``--rejoin``), stopped, their
                     logs written

The Dask client takes its TLS settings (``distributed.comm.tls.*``) from Dask's own
configuration, as any Dask client does.  No Zenoh here, and nothing of the math.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

from zflock.errors import RunError, UsageError
from zflock.net.keys import run_processes

PLACEHOLDER = "{ZFLOCK_PRIVATE_DIR}"
"""Stands for the task's private directory on the worker in a placed process's command line."""
MAX_LOG_BYTES = 8 << 20  # of stdout and of stderr brought back per process (the tail past it is cut)
STOP_GRACE_S = 3.0  # a placed process's time to exit after SIGTERM before SIGKILL
WATCH_EVERY_S = 0.5  # how often the orchestrator asks the scheduler which workers are still there
ROLE_ORDER = {"plant": 0, "leader": 1}


# ----------------------------------------------------------------------------- placement


@dataclass(frozen=True)
class Slot:
    """Where one process runs: the worker's address, its host and its name."""
    worker: str
    host: str
    worker_name: str

    def text(self) -> str:
        return f"host {self.host} (worker {self.worker})"


def endpoint(scheme: str, host: str, port: int) -> str:
    """A Zenoh endpoint: ``tls/10.0.0.2:7447``, an IPv6 address in brackets (``tcp/[::1]:7447``)."""
    return f"{scheme}/[{host}]:{int(port)}" if ":" in host else f"{scheme}/{host}:{int(port)}"


def worker_host(address: str) -> str:
    """``tls://10.0.0.2:40123`` → ``10.0.0.2``; ``tcp://[::1]:1`` → ``::1``."""
    rest = address.split("://", 1)[-1]
    if rest.startswith("["):
        return rest[1:rest.index("]")]
    return rest.rsplit(":", 1)[0]


def _names_of(target: str, names: list[str], n: int, spec: str) -> list[str]:
    m = re.fullmatch(r"agent-(\d+)\.\.(?:agent-)?(\d+)", target)
    if m:
        lo, hi = int(m.group(1)), int(m.group(2))
        if not 1 <= lo <= hi <= n:
            raise UsageError.about("place", f"followers {lo}..{hi}: the run has followers 1..{n}", value=spec)
        return [f"agent-{i}" for i in range(lo, hi + 1)]
    if target not in names:
        raise UsageError.about("place", f"'{target}' is not a process of this run (plant, leader, agent-I or "
                               f"agent-I..J with I, J in 1..{n})", value=spec)
    return [target]


def parse_place(values: Iterable[str], n_followers: int) -> list[tuple[list[str], str, str]]:
    """``--place ROLE=WORKER_OR_HOST`` values → [(process names, target, the value as typed)]."""
    names = run_processes(n_followers)
    out = []
    for spec in values:
        if not isinstance(spec, str) or spec.count("=") != 1:
            raise UsageError.about("place", "expected ROLE=WORKER_OR_HOST, e.g. plant=10.0.0.2 or agent-1..8=HOST",
                                   value=spec)
        role, target = (s.strip() for s in spec.split("="))
        if not role or not target:
            raise UsageError.about("place", "expected ROLE=WORKER_OR_HOST, e.g. plant=10.0.0.2 or agent-1..8=HOST",
                                   value=spec)
        out.append((_names_of(role, names, n_followers, spec), target, spec))
    return out


def plan_placement(names: list[str], workers: dict[str, dict], place: Iterable[str] = (),
                   n_followers: int | None = None) -> dict[str, Slot]:
    """Each process's worker: those ``place`` names go to the worker it names (an address,
    a worker's name, or a host: then round-robin over that host's workers), the others
    round-robin over every worker (sorted by address), the plant first."""
    if not workers:
        raise RunError.about("cluster", "the cluster has no workers")
    n = n_followers if n_followers is not None else sum(1 for x in names if x.startswith("agent-"))
    slots = {addr: Slot(addr, info.get("host") or worker_host(addr), str(info.get("name", addr)))
             for addr, info in sorted(workers.items())}
    order = list(slots.values())
    fixed: dict[str, Slot] = {}
    for targets, target, spec in parse_place(place, n):
        matches = [s for s in order if target in (s.worker, s.worker_name)] or [s for s in order if s.host == target]
        if not matches:
            known = ", ".join(sorted({s.host for s in order}))
            raise UsageError.about("place", f"no worker is '{target}' and none runs on that host (the cluster's "
                                   f"hosts: {known}; or a worker's address or name)", value=spec)
        for j, name in enumerate(targets):
            fixed[name] = matches[j % len(matches)]
    plan, k = {}, 0
    for name in names:
        if name in fixed:
            plan[name] = fixed[name]
        else:
            plan[name] = order[k % len(order)]
            k += 1
    return plan


def placement_text(plan: dict[str, Slot]) -> str:
    """``plant, leader → 10.0.0.2 (tcp://...); agent-1..4 → ...``: runs of names per worker."""
    groups: dict[str, list[str]] = {}
    for name, slot in plan.items():
        groups.setdefault(slot.worker, []).append(name)
    parts = []
    for worker, names in groups.items():
        parts.append(f"{_ranges(names)} → {plan[names[0]].host} ({worker})")
    return "; ".join(parts)


def _ranges(names: list[str]) -> str:
    out = [n for n in names if not n.startswith("agent-")]
    agents = sorted(int(n[6:]) for n in names if n.startswith("agent-"))
    i = 0
    while i < len(agents):
        j = i
        while j + 1 < len(agents) and agents[j + 1] == agents[j] + 1:
            j += 1
        out.append(f"agent-{agents[i]}" if i == j else f"agent-{agents[i]}..{agents[j]}")
        i = j + 1
    return ", ".join(out)


# ----------------------------------------------------------------------------- the client


def check_address(address: str, security: bool) -> str:
    """The scheduler's address; a tcp:// one only with ``security`` off (the processes'
    keys would cross the network in the clear)."""
    if not isinstance(address, str) or not address.strip():
        raise UsageError.about("cluster", "expected a Dask scheduler address, e.g. tls://HOST:8786", value=address)
    address = address.strip()
    scheme = address.split("://", 1)[0] if "://" in address else "tcp"
    if scheme not in ("tls", "tcp", "inproc", "ws", "wss"):
        raise UsageError.about("cluster", "expected tls://HOST:PORT (or tcp:// with --security off)", value=address)
    if security and scheme not in ("tls", "wss"):
        raise UsageError.about("cluster", f"the connection to the scheduler is {scheme}://, not TLS: the run's keys "
                               "would cross the network in the clear — use a tls:// scheduler (Dask's "
                               "distributed.comm.tls configuration), or --security off", value=address)
    return address


def _worker_facts() -> dict:
    """What a worker says of itself (run there by ``Client.run``)."""
    import zflock

    return {"zflock": zflock.__version__, "python": sys.version.split()[0], "executable": sys.executable}


def _free_port(host: str) -> int:
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class Cluster:
    """The Dask client of one placed run: connected, versions checked, workers listed."""

    def __init__(self, address: str, *, security: bool, timeout_s: float = 20.0):
        self.address = check_address(address, security)
        try:
            from distributed import Client
        except ImportError:  # pragma: no cover - a dependency of zflock
            raise RunError.about("cluster", "needs the 'distributed' package (pip install distributed)") from None
        if self.address.startswith("tls://"):
            from distributed.security import Security

            if Security().get_connection_args("client").get("ssl_context") is None:
                raise UsageError.about(
                    "cluster", "a tls:// scheduler needs Dask's TLS settings for its clients "
                    "(distributed.comm.tls.ca-file, .client.cert and .client.key, in Dask's configuration files "
                    "or DASK_DISTRIBUTED__COMM__TLS__* variables), and none is set", value=self.address)
        try:
            self.client = Client(self.address, timeout=f"{timeout_s:g}s", set_as_default=False)
        except (OSError, TimeoutError, ValueError, TypeError) as exc:
            raise RunError.about("cluster", f"cannot connect: {' '.join(str(exc).split())}",
                                 value=self.address) from None
        try:
            self.check_versions()
            self.workers = self.client.scheduler_info(n_workers=-1)["workers"]
        except BaseException:
            self.close()
            raise

    def check_versions(self) -> None:
        """Dask's own check (client, scheduler and workers run the same dask, distributed
        and their required packages), then zflock's version on every worker: one line."""
        from zflock import __version__

        try:
            self.client.get_versions(check=True)
        except ValueError as exc:
            text = " ".join(str(exc).split())
            raise RunError.about("cluster", f"the client and the cluster disagree on versions: {text[:400]}",
                                 value=self.address) from None
        try:
            facts = self.client.run(_worker_facts)
        except Exception as exc:  # noqa: BLE001 - a worker without zflock: say so
            raise RunError.about("cluster", f"a worker cannot run zflock ({type(exc).__name__}: {exc}); install "
                                 f"zflock {__version__} on every worker", value=self.address) from None
        wrong = {w: f["zflock"] for w, f in facts.items() if f["zflock"] != __version__}
        if wrong:
            w, v = sorted(wrong.items())[0]
            raise RunError.about("cluster", f"worker {w} runs zflock {v}, this orchestrator zflock {__version__} "
                                 f"({len(wrong)} of {len(facts)} workers differ): install the same version",
                                 value=self.address)

    def my_address(self) -> str:
        """The address of this host toward the scheduler (the orchestrator's listener binds it)."""
        host = worker_host(self.client.scheduler.address)
        port = int(self.client.scheduler.address.rsplit(":", 1)[1])
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect((host, port))
            return s.getsockname()[0]

    def free_port(self, slot: Slot) -> int:
        """A free port on the worker's host (for the plant's listener)."""
        return self.client.run(_free_port, slot.host, workers=[slot.worker])[slot.worker]

    def live_workers(self) -> set[str]:
        return set(self.client.scheduler_info(n_workers=-1)["workers"])

    def live_slots(self) -> dict[str, Slot]:
        """The workers the scheduler lists now: address → Slot."""
        workers = self.client.scheduler_info(n_workers=-1)["workers"]
        return {addr: Slot(addr, info.get("host") or worker_host(addr), str(info.get("name", addr)))
                for addr, info in sorted(workers.items())}

    def close(self) -> None:
        try:
            self.client.close(timeout=5)
        except Exception:  # noqa: BLE001 - closing a client whose scheduler is gone
            pass


# ----------------------------------------------------------------------------- on the worker

_LIVE: dict[tuple[str, str], dict] = {}
"""On a worker: (run id, name) → {"pid", "stop" (a threading.Event)} of the placed processes it runs."""
_SERVERS: dict[tuple[str, bool], dict] = {}
"""On a worker: (run id, tuned) → {"server": its ForkServer, "users": tasks using it, "dir": its log's
directory, "janitor": that directory's}."""
_SERVERS_LOCK = threading.Lock()
FORK_ON_WORKERS = True  # the role processes forked from a fork server per worker and run (False: fresh interpreters)


def _take_forkserver(run_id: str, tuned: bool):
    """This worker's fork server for the run (started by the first of its tasks here, ≈ 0.3 s
    of imports once instead of once per process), or None when none can be started.  Its
    stdin is this worker's: when the worker dies the server kills its children and exits."""
    from orchestrator.run.forkserver import ForkServer, ForkServerError
    from zflock.net.security import _private_base
    from zflock.net.transport import ZenohOptions, child_env

    with _SERVERS_LOCK:
        entry = _SERVERS.get((run_id, tuned))
        if entry is None:
            d = Path(tempfile.mkdtemp(prefix=f"zflock-{run_id[:40]}-forkserver-", dir=_private_base()))
            janitor = _Janitor(d)
            try:
                server = ForkServer(run_id, child_env(ZenohOptions(tuned=tuned)), sys.executable,
                                    d / "forkserver.err")
            except (OSError, ForkServerError):
                shutil.rmtree(d, ignore_errors=True)
                janitor.release()
                return None
            entry = _SERVERS[(run_id, tuned)] = {"server": server, "users": 0, "dir": d, "janitor": janitor}
        entry["users"] += 1
        return entry


def _give_back_forkserver(run_id: str, tuned: bool) -> None:
    """The last task of the run on this worker closes its fork server."""
    with _SERVERS_LOCK:
        entry = _SERVERS.get((run_id, tuned))
        if entry is None:
            return
        entry["users"] -= 1
        if entry["users"] > 0:
            return
        del _SERVERS[(run_id, tuned)]
    entry["server"].close()
    shutil.rmtree(entry["dir"], ignore_errors=True)
    entry["janitor"].release()


def _usage(pid: int) -> tuple[float, float] | None:
    """(CPU seconds, peak RSS in MB) of a running process, from /proc (a forked role is the
    fork server's child: its rusage never reaches this worker)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            fields = f.read().rsplit(b")", 1)[1].split()
        cpu = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        with open(f"/proc/{pid}/status", "rb") as f:
            hwm = next((ln for ln in f if ln.startswith(b"VmHWM:")), b"VmHWM: 0 kB")
        return cpu, int(hwm.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        return None


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """The role process gets SIGKILL when the thread that started it dies (its worker killed)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _abandoned(worker, key) -> bool:
    """The client no longer wants the task (it was cancelled, or its client is gone)."""
    try:
        ts = worker.state.tasks.get(key)
    except Exception:  # noqa: BLE001 - another version's worker state
        return False
    return ts is None or ts.state in ("cancelled", "released", "forgotten")


class _Janitor:
    """A small ``sh`` that removes a placed process's private directory (its key with it)
    once the worker that made it is gone: it reads a pipe whose one writer is the worker, so
    a worker killed (SIGKILL, the OOM killer), whose ``finally`` never runs, still leaves no
    key behind — the role process itself dies with its worker (``_die_with_parent``).  In
    a session of its own, so what kills the worker's group spares it.  On a normal end the
    worker removes the directory itself and ``release`` closes the pipe (the ``sh`` then
    finds nothing to remove).  Without an ``sh`` on the worker, none: what a killed worker
    leaves stays until the host's temp files are cleared."""

    def __init__(self, path: Path):
        self._w = self._p = None
        sh = shutil.which("sh")
        if sh is None:
            return
        r, w = os.pipe()  # (both ends close-on-exec: no other child of the worker holds the writer)
        try:
            self._p = subprocess.Popen([sh, "-c", 'cat >/dev/null; rm -rf -- "$1"', "zflock-janitor", str(path)],
                                       stdin=r, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                       start_new_session=True, close_fds=True)
            self._w = w
        except OSError:
            os.close(w)
        finally:
            os.close(r)

    def release(self) -> None:
        if self._w is not None:
            os.close(self._w)
            self._w = None
        if self._p is not None:
            try:
                self._p.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self._p.kill()
                self._p.wait()


def _tail(path: Path) -> bytes:
    size = path.stat().st_size
    with open(path, "rb") as f:
        if size <= MAX_LOG_BYTES:
            return f.read()
        f.seek(size - MAX_LOG_BYTES)
        return b"[zflock: the first %d bytes were cut]\n" % (size - MAX_LOG_BYTES) + f.read()


def run_role(run_id: str, name: str, argv: list[str], files: dict[str, tuple[bytes, int]], tuned: bool) -> dict:
    """A Dask task: process ``name`` of run ``run_id`` (``python -m`` + ``argv``, where
    PLACEHOLDER stands for a fresh private directory holding ``files``: name → (bytes,
    mode)), waited for; returns its exit status, stdout, stderr and stats.  It ends the
    process when asked (``stop_roles``) or when the client no longer wants the task."""
    from distributed import get_worker, secede

    from zflock.net.security import _private_base, _write_new
    from zflock.net.transport import ZenohOptions, child_env

    worker = get_worker()
    key = worker.get_current_task()
    secede()  # a long-running task: it does not hold one of the worker's threads
    t0 = time.time()
    tmp = Path(tempfile.mkdtemp(prefix=f"zflock-{run_id[:40]}-{name}-", dir=_private_base()))
    janitor = _Janitor(tmp)  # (before the key is written: no moment when a killed worker leaves it)
    ended_by = "exit"
    entry = None
    try:
        os.chmod(tmp, 0o700)
        for fname, (data, mode) in files.items():
            _write_new(tmp / fname, data, mode)
        cmd = [sys.executable, "-m", *[a.replace(PLACEHOLDER, str(tmp)) for a in argv]]
        out_path, err_path = tmp / "stdout", tmp / "stderr"
        p = forked = None
        if FORK_ON_WORKERS:
            server = _take_forkserver(run_id, tuned)
            if server is not None:
                forked = (run_id, tuned)
                try:
                    p = server["server"].spawn(name, f"{cmd[2]}.process", cmd[3:], out_path, err_path)
                except Exception:  # noqa: BLE001 - ForkServerError: a fresh interpreter instead
                    p = None
        if p is None:
            with open(out_path, "wb") as out, open(err_path, "wb") as err:
                p = subprocess.Popen(cmd, cwd=tmp, stdin=subprocess.DEVNULL, stdout=out, stderr=err,
                                     env=child_env(ZenohOptions(tuned=tuned)), start_new_session=True,
                                     close_fds=True, preexec_fn=_die_with_parent)
        is_forked = not isinstance(p, subprocess.Popen)
        stop = threading.Event()
        entry = _LIVE[(run_id, name)] = {"pid": p.pid, "stop": stop}
        code = ru = None
        usage = None
        term_at = None
        while code is None:
            if is_forked:
                code = p.poll()
                if code is not None:
                    break
                usage = _usage(p.pid) or usage
            else:
                pid, st, r = os.wait4(p.pid, os.WNOHANG)
                if pid:
                    code, ru = os.waitstatus_to_exitcode(st), r
                    p.returncode = code  # (Popen must not wait for it again)
                    break
            if term_at is None and (stop.is_set() or _abandoned(worker, key)):
                ended_by = "stop" if stop.is_set() else "abandoned"
                term_at = time.monotonic()
                _signal_group(p.pid, signal.SIGTERM)
            elif term_at is not None and time.monotonic() - term_at > STOP_GRACE_S:
                _signal_group(p.pid, signal.SIGKILL)
            stop.wait(0.05 if term_at is not None else 0.2)
        _signal_group(p.pid, signal.SIGKILL)  # whatever it left in its group
        cpu_s, peak_mb = ((ru.ru_utime + ru.ru_stime, ru.ru_maxrss / 1024.0) if ru is not None
                          else usage or (None, None))
        return {"name": name, "returncode": code, "pid": p.pid, "forked": is_forked,
                "worker": worker.address, "host": worker_host(worker.address), "ended_by": ended_by,
                "stdout": _tail(out_path), "stderr": _tail(err_path), "cmd": cmd,
                "cpu_s": cpu_s, "peak_rss_mb": peak_mb, "wall_s": time.time() - t0}
    finally:
        if _LIVE.get((run_id, name)) is entry:  # (a process of the same name started again here is not ours)
            del _LIVE[(run_id, name)]
        if forked is not None:
            _give_back_forkserver(*forked)
        shutil.rmtree(tmp, ignore_errors=True)  # the key with it
        janitor.release()


def _signal_group(pid: int, sig: int) -> None:
    try:
        os.killpg(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def live_roles(run_id: str) -> dict[str, int]:
    """On a worker: name → pid of run ``run_id``'s processes it runs."""
    return {name: v["pid"] for (rid, name), v in list(_LIVE.items()) if rid == run_id}


def stop_roles(run_id: str, names: list[str] | None = None) -> list[str]:
    """On a worker: ask run ``run_id``'s processes (``names``, or all) to end."""
    hit = []
    for (rid, name), v in list(_LIVE.items()):
        if rid == run_id and (names is None or name in names):
            v["stop"].set()
            hit.append(name)
    return hit


# ----------------------------------------------------------------------------- the orchestrator's side


@dataclass
class Placed:
    name: str
    slot: Slot
    future: object
    cmd: list[str]
    pid: int | None = None
    result: dict | None = None
    lost: str | None = None  # why the process is gone without a result (its worker left)
    logged: bool = False
    extra: dict = field(default_factory=dict)
    log_name: str = ""  # its logs' name in RUN/logs (``name``; ``name.N`` for a process started again since)
    restart: int = 0  # 0: the first process of its name; n: its n-th start again

    def __post_init__(self):
        self.log_name = self.log_name or self.name


class PlacedProcesses:
    """The placed processes of one run (``Cluster``'s client, the ``plan``): ``launch``,
    ``first_exit``, ``tick`` (a worker gone), ``stop``; their logs into ``logs``."""

    def __init__(self, cluster: Cluster, plan: dict[str, Slot], run_id: str, logs: Path, *,
                 log_line: Callable[[str, str, str], None]):
        self.cluster, self.plan, self.run_id, self.logs = cluster, plan, run_id, Path(logs)
        self.log_line = log_line
        self.procs: dict[str, Placed] = {}  # the current process of each name
        self.retired: list[Placed] = []  # the lost processes of followers started again
        self._specs: dict[str, tuple] = {}  # name -> (argv, files, tuned): to start it again
        self._rr = 0  # the round-robin over live workers of the processes started again
        # told of each process its worker took with it: (its name, its ``restart``)
        self.on_lost: Callable[[str, int], None] = lambda name, restart: None
        self._next_watch = 0.0

    @property
    def client(self):
        return self.cluster.client

    def launch(self, specs: list[tuple[str, list[str], dict[str, tuple[bytes, int]], bool]],
               timeout_s: float = 30.0) -> None:
        """Submit one task per ``(name, argv, files, tuned)``, then wait (up to
        ``timeout_s``) until each has its process's pid or has ended."""
        for name, argv, files, tuned in specs:
            self._specs[name] = (argv, files, tuned)
            self._submit(name, self.plan[name], argv, f"zflock-{self.run_id}-{name}")
        deadline = time.monotonic() + timeout_s
        workers = sorted({p.slot.worker for p in self.procs.values()})
        while time.monotonic() < deadline:
            try:
                live = self.client.run(live_roles, self.run_id, workers=workers, on_error="return")
            except Exception:  # noqa: BLE001 - a worker gone: tick() finds it
                live = {}
            for got in live.values():
                if isinstance(got, dict):
                    for name, pid in got.items():
                        if name in self.procs:
                            self.procs[name].pid = pid
            if all(p.pid is not None or p.future.done() for p in self.procs.values()):
                break
            time.sleep(0.05)
        self.write_processes_json()

    def _submit(self, name: str, slot: Slot, argv: list[str], key: str) -> Placed:
        from orchestrator.run.distributed.cluster import run_role  # (by reference: the worker imports it)

        _, files, tuned = self._specs[name]
        fut = self.client.submit(run_role, self.run_id, name, argv, files, tuned, key=key, workers=[slot.worker],
                                 allow_other_workers=False, pure=False, retries=0)
        p = self.procs[name] = Placed(name, slot, fut, ["python", "-m", *argv])
        return p

    def restart(self, name: str, n: int) -> str:
        """Start follower ``name`` again (its ``n``-th restart) with ``--rejoin``, on the next
        live worker round-robin — not the one it was lost with, while another is live —
        with its files (scenario, bundle) sent again; the old process, if its task still
        runs (frozen, or its worker not yet seen gone), cancelled: its task kills it.  Its
        logs so far are kept as ``name.N-1.out|err``.  Returns where it runs now; raises
        RunError when no worker is live."""
        self.tick(force=True)
        old = self.procs[name]
        if not old.future.done():
            old.future.cancel()
            old.lost = old.lost or "started again elsewhere: its task cancelled"
        try:
            live = self.cluster.live_slots()
        except Exception as exc:  # noqa: BLE001 - the scheduler unreachable
            raise RunError.about("cluster", f"cannot list the workers: {type(exc).__name__}: {exc}") from None
        candidates = [s for a, s in live.items() if a != old.slot.worker] or list(live.values())
        if not candidates:
            raise RunError.about("cluster", "no worker is live")
        slot = candidates[self._rr % len(candidates)]
        self._rr += 1
        old.log_name = f"{name}.{n - 1}"
        for suffix in ("out", "err"):  # what it already wrote back (a process that exited), renamed
            path = self.logs / f"{name}.{suffix}"
            if path.exists():
                path.replace(self.logs / f"{old.log_name}.{suffix}")
        self.retired.append(old)
        argv = self._specs[name][0]
        argv = argv if "--rejoin" in argv else [argv[0], "--rejoin", *argv[1:]]
        self._submit(name, slot, argv, f"zflock-{self.run_id}-{name}-restart-{n}").restart = n
        self.write_processes_json()
        return slot.text()

    def _learn_pids(self) -> None:
        """The pids of processes started again (asked of their workers, without waiting)."""
        waiting = [p for p in self.procs.values() if p.pid is None and not p.future.done() and p.lost is None]
        if not waiting:
            return
        try:
            live = self.client.run(live_roles, self.run_id, workers=sorted({p.slot.worker for p in waiting}),
                                   on_error="return")
        except Exception:  # noqa: BLE001 - a worker gone: tick() finds it
            return
        learnt = False
        for p in waiting:
            got = live.get(p.slot.worker)
            if isinstance(got, dict) and got.get(p.name):
                p.pid, learnt = got[p.name], True
        if learnt:
            self.write_processes_json()

    # ------------------------------------------------------------------ watching

    def _collect(self, p: Placed) -> None:
        if p.logged or not p.future.done():
            return
        p.logged = True
        try:
            p.result = p.future.result(timeout=10)
        except Exception as exc:  # noqa: BLE001 - the task failed, was cancelled, or its worker went
            why = " ".join(str(exc).split())[:200]
            p.lost = p.lost or f"its task ended without a result ({type(exc).__name__}: {why})"
            return
        p.pid = p.result.get("pid", p.pid)
        for suffix, data in (("out", p.result.get("stdout", b"")), ("err", p.result.get("stderr", b""))):
            try:
                (self.logs / f"{p.log_name}.{suffix}").write_bytes(data)
            except OSError:
                pass

    def tick(self, force: bool = False) -> None:
        """At most every WATCH_EVERY_S: the finished tasks' logs written; a process whose
        worker has left the cluster marked lost (its task cancelled: it is never run again)."""
        now = time.monotonic()
        if now < self._next_watch and not force:
            return
        self._next_watch = now + WATCH_EVERY_S
        for p in [*self.procs.values(), *self.retired]:
            self._collect(p)
        self._learn_pids()
        try:
            live = self.cluster.live_workers()
        except Exception:  # noqa: BLE001 - the scheduler itself unreachable: the processes may run on
            return
        for p in self.procs.values():
            if p.result is None and p.lost is None and p.slot.worker not in live:
                p.lost = f"its worker {p.slot.worker} (host {p.slot.host}) left the cluster"
                p.logged = True
                p.future.cancel()
                self.log_line("orchestrator", "warning", f"{p.name} lost: {p.lost}")
                self.on_lost(p.name, p.restart)

    def first_exit(self, during: str) -> str | None:
        self.tick()
        for p in self.procs.values():
            if p.lost is not None:
                return f"{p.name} on host {p.slot.host} lost during {during}: {p.lost}"
            if p.result is not None:
                last = _last_error_line(p.result.get("stderr", b""))
                return (f"{p.name} exited during {during} with status {p.result['returncode']} on "
                        f"{p.slot.text()}" + (f": {last}" if last else ""))
        return None

    def where(self, name: str) -> str | None:
        p = self.procs.get(name)
        if p is None:
            return None
        return p.slot.text() + (f"; {p.lost}" if p.lost else "")

    def exit_codes(self) -> dict[str, int | None]:
        return {n: (p.result or {}).get("returncode") for n, p in self.procs.items()}

    def stats(self) -> dict[str, dict]:
        return {n: {k: p.result[k] for k in ("cpu_s", "peak_rss_mb", "wall_s", "ended_by")}
                for n, p in self.procs.items() if p.result is not None}

    def report(self) -> dict[str, dict]:
        """name → {host, worker, pid, cmd, ...} (logs/processes.json, distributed.json)."""
        out = {}
        for n, p in self.procs.items():
            out[n] = {"pid": p.pid, "host": p.slot.host, "worker": p.slot.worker,
                      "cmd": (p.result or {}).get("cmd", p.cmd)}
            if p.result is not None:
                out[n]["exit"] = p.result["returncode"]
                out[n]["forked"] = bool(p.result.get("forked"))  # from the worker's fork server, or a fresh interpreter
            if p.lost:
                out[n]["lost"] = p.lost
        for p in self.retired:  # the processes of followers started again, oldest first
            out[p.name].setdefault("before", []).append(
                {"pid": p.pid, "host": p.slot.host, "worker": p.slot.worker, "logs": p.log_name,
                 **({"exit": p.result["returncode"]} if p.result is not None else {}),
                 **({"lost": p.lost} if p.lost else {})})
        return out

    def write_processes_json(self) -> None:
        path = self.logs / "processes.json"
        try:
            old = json.loads(path.read_text()) if path.exists() else {}
        except (OSError, ValueError):
            old = {}
        try:
            path.write_text(json.dumps({**old, **self.report()}, indent=1) + "\n")
        except OSError:
            pass

    # ------------------------------------------------------------------ the end

    def stop(self, grace_s: float) -> None:
        """Let the processes exit on their own (``grace_s``), then ask the tasks to end
        theirs (SIGTERM, then SIGKILL), then cancel what is left; every result's logs
        written, processes.json brought up to date."""
        deadline = time.monotonic() + grace_s
        pending = lambda: [p for p in self.procs.values() if not p.future.done() and p.lost is None]  # noqa: E731
        self.tick(force=True)  # (a process whose worker is gone is not waited for, nor asked)
        while pending() and time.monotonic() < deadline:
            time.sleep(0.05)
            self.tick()
        if pending():
            workers = sorted({p.slot.worker for p in pending()})
            try:
                # (a worker gone: not waited for)
                self.client.run(stop_roles, self.run_id, workers=workers, on_error="ignore", wait=False)
            except Exception:  # noqa: BLE001
                pass
            deadline = time.monotonic() + STOP_GRACE_S + 5.0
            while pending() and time.monotonic() < deadline:
                time.sleep(0.05)
        for p in [*self.procs.values(), *self.retired]:
            if not p.future.done():
                p.future.cancel()  # the task sees it (``_abandoned``) and kills its process
                p.lost = p.lost or "its task did not end: cancelled"
            self._collect(p)
        self.write_processes_json()


def _last_error_line(stderr: bytes) -> str:
    lines = [ln.strip() for ln in stderr.decode(errors="replace").splitlines() if ln.strip()]
    return lines[-1][:300] if lines else ""


def connect_and_plan(address: str, place, sc, opts, plant_listen, external, security: bool):
    """Connect to the cluster, check it and plan where each process runs: (the cluster, the
    plan, the Zenoh options with the orchestrator's listener on this host's address toward
    the cluster, the plant's listeners on its worker's address, the names placed).  Bad
    ``place`` input fails before any connection."""
    import dataclasses

    from zflock.net.transport import ZenohOptions, free_port

    if list(external):
        raise UsageError.about("cluster", "places every process on the cluster: no external=/--external with it",
                               value=address)
    place = list(place)
    parse_place(place, sc.n_followers)
    names = run_processes(sc.n_followers)
    cluster = Cluster(address, security=security)
    try:
        plan = plan_placement(names, cluster.workers, place, sc.n_followers)
        scheme = "tls" if security else "tcp"
        opts = opts or ZenohOptions()
        if not opts.listen:
            opts = dataclasses.replace(opts, listen=(endpoint(scheme, cluster.my_address(), free_port()),))
        plant_listen = list(plant_listen) or [endpoint(scheme, plan["plant"].host, cluster.free_port(plan["plant"]))]
    except BaseException:
        cluster.close()
        raise
    return cluster, plan, opts, plant_listen, names


def start_placed(cluster: Cluster, plan: dict[str, Slot], run_id: str, logs: Path, net, specs: list[tuple], *,
                 scenario: bytes, timeout_s: float, log_line: Callable[[str, str, str], None]) -> "PlacedProcesses":
    """Start every process of ``specs`` ((name, module, extra flags, its endpoints)) on its
    worker: the same command as by hand, with the scenario, its bundle (``net``: the run's
    RunNetwork) and a --zenoh-config file sent along — never over a connection that is not
    TLS, unless the run is not secured (``check_address``)."""
    import dataclasses

    from zflock.net.security import CA_FILE, cert_file, key_file

    placed = PlacedProcesses(cluster, plan, run_id, logs, log_line=log_line)
    cfg = net.opts.config_file
    config = Path(cfg).read_bytes() if cfg is not None else None
    tasks = []
    for name, module, extra, endpoints in specs:
        files = {"scenario.toml": (scenario, 0o644)}
        endpoints = dataclasses.replace(
            endpoints, tls_dir=Path(PLACEHOLDER) if endpoints.tls_dir else None,
            config_file=Path(PLACEHOLDER) / "zenoh.json5" if config is not None else None)
        if config is not None:
            files["zenoh.json5"] = (config, 0o644)
        if net.security:
            bundle = net.credentials.bundle_dirs[name]
            files[CA_FILE] = ((bundle / CA_FILE).read_bytes(), 0o644)
            files[cert_file(name)] = ((bundle / cert_file(name)).read_bytes(), 0o644)
            files[key_file(name)] = ((bundle / key_file(name)).read_bytes(), 0o600)
        argv = [module, "--run", run_id, "--scenario", f"{PLACEHOLDER}/scenario.toml", *extra, *endpoints.cli_args()]
        tasks.append((name, argv, files, endpoints.tuned))
    placed.launch(tasks, timeout_s=timeout_s)
    return placed
