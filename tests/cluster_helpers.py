"""Helpers of the cluster tests (tests/test_cluster.py) and benchmarks/cluster.py: a test CA
for Dask's own TLS (the scheduler, the workers and the client share one leaf, as a small
lab's cluster may), the Dask configuration a client takes it from, and a lab of three
hosts (network namespaces on one switch) running a TLS Dask cluster."""
from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from zflock.net.security import _Authority, _key_pem, _pem


def dask_tls_files(where: Path, sans=("127.0.0.1", "localhost")) -> dict[str, str]:
    """ca.pem, node.pem, node.key (0600) of a fresh test CA in ``where``."""
    where.mkdir(parents=True, exist_ok=True)
    ca = _Authority("dask-test")
    cert, key = ca.issue("dask-node", sans)
    (where / "ca.pem").write_bytes(_pem(ca.cert))
    (where / "node.pem").write_bytes(_pem(cert))
    k = where / "node.key"
    k.write_bytes(_key_pem(key))
    os.chmod(k, 0o600)
    return {"ca": str(where / "ca.pem"), "cert": str(where / "node.pem"), "key": str(k)}


def dask_client_config(files: dict[str, str]) -> dict:
    """``dask.config.set(...)`` for a client that speaks TLS with these files."""
    return {"distributed.comm.tls.ca-file": files["ca"], "distributed.comm.tls.client.cert": files["cert"],
            "distributed.comm.tls.client.key": files["key"], "distributed.comm.require-encryption": True}


def dask_client_env(files: dict[str, str]) -> dict[str, str]:
    """The same as DASK_* environment variables (for a ``zflock`` subprocess)."""
    return {"DASK_DISTRIBUTED__COMM__TLS__CA_FILE": files["ca"],
            "DASK_DISTRIBUTED__COMM__TLS__CLIENT__CERT": files["cert"],
            "DASK_DISTRIBUTED__COMM__TLS__CLIENT__KEY": files["key"],
            "DASK_DISTRIBUTED__COMM__REQUIRE_ENCRYPTION": "True"}


def dask_security(files: dict[str, str]):
    from distributed.security import Security

    return Security(tls_ca_file=files["ca"], tls_scheduler_cert=files["cert"], tls_scheduler_key=files["key"],
                    tls_worker_cert=files["cert"], tls_worker_key=files["key"], tls_client_cert=files["cert"],
                    tls_client_key=files["key"], require_encryption=True)


ROOT = Path(__file__).resolve().parents[1]
SCHED_PORT = 8791


def lab_in(ns: str, *cmd: str) -> list[str]:
    """``cmd`` run in network namespace ``ns``."""
    return ["ip", "netns", "exec", ns, *cmd]


class Lab:
    """Three hosts on one switch (netns_helpers.switched_namespaces): ``h0`` runs the
    orchestrator, ``h1`` the Dask scheduler (TLS, a test CA of its own) and a worker, ``h2``
    a second worker.  ``hosts``: their addresses."""

    def __init__(self, names, hosts, files, log: Path, started: list):
        self.h0, self.h1, self.h2 = names
        self.hosts = tuple(hosts)
        self.files, self.log = files, log
        self.address = f"tls://{hosts[1]}:{SCHED_PORT}"
        self.env = {**os.environ, **dask_client_env(files)}
        self.started = started  # every process the lab started (killed at its end)

    def start_worker(self, ns: str, host: str, nthreads: int = 1, wait_s: float = 60.0) -> None:
        """A Dask worker in ``ns`` on ``host``, registered with the scheduler when this returns."""
        tls = ["--tls-ca-file", self.files["ca"], "--tls-cert", self.files["cert"], "--tls-key", self.files["key"]]
        before = self.log.read_text().count("Register worker")
        with open(self.log, "ab") as out:
            self.started.append(subprocess.Popen(
                lab_in(ns, sys.executable, "-m", "distributed.cli.dask_worker", self.address, "--host", host,
                       "--nworkers", "1", "--nthreads", str(nthreads), "--no-dashboard", "--name", f"w-{host}-"
                       f"{len(self.started)}", *tls), cwd=ROOT, stdout=out, stderr=out, start_new_session=True))
        deadline = time.monotonic() + wait_s
        while self.log.read_text().count("Register worker") <= before:
            if time.monotonic() > deadline:
                raise AssertionError(f"the worker on {host} did not register: {self.log.read_text()[-3000:]}")
            time.sleep(0.1)

    def zflock_run(self, run_dir: Path, rid: str, *extra: str) -> subprocess.Popen:
        """``zflock run paper-case-1 ... --cluster`` (this lab's) on h0."""
        return subprocess.Popen(lab_in(self.h0, sys.executable, "-m", "orchestrator", "run", "paper-case-1",
                                       "--dt", "0.02", "--quiet", "--rerun", "off", "--no-figures", "--out",
                                       str(run_dir), "--run-id", rid, "--cluster", self.address, *extra),
                                cwd=ROOT, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)

    def worker_pids(self, ns: str) -> list[int]:
        """The Dask worker's processes (its nanny and the worker) in namespace ``ns``."""
        from netns_helpers import ip

        pids = []
        for pid in ip("netns", "pids", ns).stdout.split():
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
            except OSError:
                continue
            if b"dask_worker" in cmd or b"distributed.nanny" in cmd or b"multiprocessing" in cmd:
                pids.append(int(pid))
        return pids


@contextlib.contextmanager
def three_host_lab(hosts, tmp: Path, nthreads: int = 1):
    """A ``Lab`` on three new namespaces addressed ``hosts`` (the scheduler's log in
    ``tmp``/dask.log); everything in them killed and the namespaces deleted on exit.
    Skips (or fails under ZFLOCK_REQUIRE_NETNS=1) where namespaces cannot be made."""
    from netns_helpers import switched_namespaces

    gen = switched_namespaces(list(hosts), "zc")
    names = next(gen)
    files = dask_tls_files(tmp / "dask", sans=(*hosts[1:], "127.0.0.1"))
    tls = ["--tls-ca-file", files["ca"], "--tls-cert", files["cert"], "--tls-key", files["key"]]
    log = tmp / "dask.log"
    started: list = []
    try:
        with open(log, "wb") as out:
            started.append(subprocess.Popen(lab_in(names[1], sys.executable, "-m", "distributed.cli.dask_scheduler",
                                                   "--host", hosts[1], "--port", str(SCHED_PORT), "--no-dashboard",
                                                   "--protocol", "tls", *tls), cwd=ROOT, stdout=out, stderr=out,
                                            start_new_session=True))
        time.sleep(1.0)
        lab = Lab(names, hosts, files, log, started)
        lab.start_worker(names[1], hosts[1], nthreads)
        lab.start_worker(names[2], hosts[2], nthreads)
        yield lab
    finally:
        for p in started:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait()
        gen.close()
