"""A distributed run placed on a Dask cluster's workers (``zflock run --cluster``,
orchestrator/run/distributed/cluster.py).

On one host: a ``distributed.LocalCluster`` of worker processes on loopback, plain tcp://
with ``--security off`` and tls:// (a test CA of our own for Dask, the run's own CA for
Zenoh); the placed run equals the in-process run bit for bit.  Refusals: keys over tcp://,
bad --place input, a zflock version the workers do not run.  Failures: a worker killed
mid-run loses its follower (drift goes on, abort names the host, restart starts it again
on the other worker and it rejoins, and once more if it is lost again before it rejoined);
no key left on a worker, not even a killed one's; the orchestrator killed leaves no process
and no key behind.  Across hosts (three network namespaces on one switch: the orchestrator;
the scheduler and a worker; a second worker — skipped without root, required in CI): a
secured run placed across both workers equals the local run, every listener of zflock's on
a host's own address; the second worker killed mid-run under "restart" moves its followers
to the first and the run equals the replay of its outages; a bundle stolen from a worker
gets no link to the next run; the second worker's network cut mid-run under "drift" loses
its followers and the run goes on.
"""
from __future__ import annotations

import glob
import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cluster_helpers import dask_client_config, dask_client_env, dask_security, dask_tls_files, lab_in
from conftest import ROOT
from distributed_helpers import distributed_run, inproc_run, processes_of
from zflock.analysis.compare import compare_runs
from zflock.api import load

pytestmark = pytest.mark.slow  # Dask clusters and distributed runs on them


def _cluster(n_workers=2, **kw):
    from distributed import LocalCluster

    return LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                        dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR, **kw)


@pytest.fixture(scope="module")
def tcp_cluster():
    cl = _cluster()
    try:
        yield cl
    finally:
        cl.close()


@pytest.fixture(scope="module")
def tls_cluster(tmp_path_factory):
    files = dask_tls_files(tmp_path_factory.mktemp("dask-tls"))
    cl = _cluster(protocol="tls://", security=dask_security(files))
    try:
        yield cl, files
    finally:
        cl.close()


def _key_dirs(rid: str) -> list[str]:
    return glob.glob(f"/tmp/zflock-{rid[:40]}*") + glob.glob(f"/run/user/*/zflock-{rid[:40]}*")


def _placement_recorded(run_dir: Path, names: list[str]) -> dict:
    procs = json.loads((run_dir / "logs" / "processes.json").read_text())
    meta = json.loads((run_dir / "meta.json").read_text())
    for n in names:
        assert {"host", "worker", "pid"} <= set(procs[n]), procs[n]
        assert procs[n]["pid"] and procs[n]["host"] == "127.0.0.1"
        assert meta["placement"]["processes"][n]["worker"] == procs[n]["worker"]
        assert (run_dir / "logs" / f"{n}.err").is_file()  # its stderr came back
    return procs


def test_a_placed_run_equals_the_inproc_run(tmp_path, run_ids, tcp_cluster):
    sc = load("paper-case-1", duration_s=1.0, dt_s=0.02)
    rid = run_ids("cl")
    res = distributed_run(sc, tmp_path / "run", rid, cluster=tcp_cluster.scheduler_address, security=False)
    assert res.error is None and res.rounds == sc.rounds
    assert set(res.exit_codes.values()) == {0}
    procs = _placement_recorded(tmp_path / "run", ["plant", "leader"] + [f"agent-{i}" for i in range(1, 5)])
    assert len({p["worker"] for p in procs.values() if "worker" in p}) == 2  # round-robin over both workers
    assert all(p["forked"] for p in procs.values()), procs  # by each worker's fork server of the run
    assert "stopping after 50 rounds" in (tmp_path / "run" / "logs" / "agent-3.err").read_text()
    assert not _private_dirs(rid)  # (the fork servers' directories too)
    cmp = compare_runs(tmp_path / "run", inproc_run(sc, tmp_path / "ref"))
    assert not cmp.differs(0.0) and cmp.rounds_a == sc.rounds, (cmp.max_abs, cmp.problems)


def test_a_secured_run_placed_over_tls(tmp_path, run_ids, tls_cluster):
    import dask

    cl, files = tls_cluster
    sc = load("paper-case-1", duration_s=1.0, dt_s=0.02)
    rid = run_ids("cltls")
    with dask.config.set(dask_client_config(files)):  # the client's TLS: Dask's own configuration
        second = sorted(cl.workers.values(), key=lambda w: w.worker_address)[1].worker_address
        res = distributed_run(sc, tmp_path / "run", rid, cluster=cl.scheduler_address,
                              place=["plant=127.0.0.1", "agent-1..4=" + second])
    assert res.error is None and res.rounds == sc.rounds, res.error
    procs = _placement_recorded(tmp_path / "run", ["plant", "leader", "agent-1"])
    plant = procs["plant"]["cmd"]
    assert "--tls-dir" in plant and plant[plant.index("--listen") + 1].startswith("tls/127.0.0.1:")  # no wildcard
    assert len({procs[f"agent-{i}"]["worker"] for i in range(1, 5)}) == 1
    assert not _key_dirs(rid)  # every private directory (the keys with it) went with its process
    cmp = compare_runs(tmp_path / "run", inproc_run(sc, tmp_path / "ref"))
    assert not cmp.differs(0.0), (cmp.max_abs, cmp.problems)


def _zflock(*args, env=None, timeout=120):
    return subprocess.run([sys.executable, "-m", "orchestrator", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env=env)


def test_a_run_placed_on_an_ipv6_cluster_equals_the_inproc_run(tmp_path, run_ids):
    """Workers on ::1: the plant's and the orchestrator's Zenoh endpoints are tcp/[::1]:PORT
    (an IPv6 address in brackets, as Zenoh reads it), and the run is the in-process run —
    here with the role processes started as fresh interpreters (FORK_ON_WORKERS off)."""
    from distributed import Client, LocalCluster

    from orchestrator.run.distributed import cluster as cluster_module

    cl = LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="[::1]", dashboard_address=":0",
                      silence_logs=logging.ERROR)
    try:
        with Client(cl.scheduler_address, set_as_default=False) as c:  # (and the fresh interpreters' path)
            c.run(setattr, cluster_module, "FORK_ON_WORKERS", False)
        sc = load("paper-case-1", duration_s=1.0, dt_s=0.02)
        run_dir = tmp_path / "run"
        res = distributed_run(sc, run_dir, run_ids("clv6"), cluster=cl.scheduler_address, security=False)
        assert res.error is None, res.error
        procs = json.loads((run_dir / "logs" / "processes.json").read_text())
        plant = procs["plant"]["cmd"]
        assert plant[plant.index("--listen") + 1].startswith("tcp/[::1]:"), plant
        assert not any(p["forked"] for p in procs.values()) and all(p["exit"] == 0 for p in procs.values()), procs
        cmp = compare_runs(run_dir, inproc_run(sc, tmp_path / "ref"))
        assert not cmp.differs(0.0) and cmp.rounds_a == sc.rounds, (cmp.max_abs, cmp.problems)
    finally:
        cl.close()


def test_bench_measures_a_placed_run_beside_the_local_one(tmp_path, tcp_cluster):
    """``zflock bench --modes distributed placed --cluster``: a row each, with its rate and
    its start-up (placing starts fresh interpreters on the workers: never faster to start)."""
    out = tmp_path / "bench.json"
    r = subprocess.run([sys.executable, "-m", "orchestrator", "bench", "--followers", "2", "--rounds", "60",
                        "--modes", "distributed", "placed", "--security", "off", "--cluster",
                        tcp_cluster.scheduler_address, "--json", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = {row["mode"]: row for row in json.loads(out.read_text())["rows"]}
    assert set(rows) == {"distributed", "placed"}
    for row in rows.values():
        assert row["security"] == "off" and row["rounds_per_s"] > 0 and row["startup_s"] > 0, row
    assert "placed" in r.stdout and "start-up" in r.stdout


def test_keys_are_not_sent_over_tcp(tmp_path, tcp_cluster):
    r = _zflock("run", "paper-case-1", "--quiet", "--rerun", "off", "--out", str(tmp_path / "run"),
                "--cluster", tcp_cluster.scheduler_address)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"zflock: --cluster {tcp_cluster.scheduler_address}: "), lines
    assert "not TLS" in lines[0] and "--security off" in lines[0]
    assert not (tmp_path / "run").exists()


def test_a_tls_scheduler_without_dask_s_tls_settings_is_one_line(tmp_path):
    """tls:// with no TLS settings of Dask's for its clients: one line naming --cluster, at
    once — not Dask's TypeError as an internal error, nor its client's 40 s close at exit."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("DASK_")}
    t0 = time.monotonic()
    r = _zflock("run", "paper-case-1", "--quiet", "--rerun", "off", "--out", str(tmp_path / "run"),
                "--cluster", "tls://127.0.0.1:9", env=env)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("zflock: --cluster tls://127.0.0.1:9: "), lines
    assert "Dask's TLS settings" in lines[0] and "distributed.comm.tls" in lines[0]
    assert time.monotonic() - t0 < 30
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("place, says", [
    ("agent-9=127.0.0.1", "--place agent-9=127.0.0.1: 'agent-9' is not a process of this run"),
    ("agent-2..7=127.0.0.1", "--place agent-2..7=127.0.0.1: followers 2..7: the run has followers 1..4"),
    ("plant", "--place plant: expected ROLE=WORKER_OR_HOST"),
    ("plant=10.9.9.9", "--place plant=10.9.9.9: no worker is '10.9.9.9'"),
])
def test_bad_place_names_the_flag_and_the_value(tmp_path, tcp_cluster, place, says):
    r = _zflock("run", "paper-case-1", "--quiet", "--rerun", "off", "--out", str(tmp_path / "run"),
                "--security", "off", "--cluster", tcp_cluster.scheduler_address, "--place", place)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines() == [r.stderr.strip()] and r.stderr.startswith(f"zflock: {says}"), r.stderr


def test_a_zflock_version_the_workers_do_not_run_is_one_line(tmp_path, tcp_cluster, monkeypatch):
    import zflock
    from zflock.errors import RunError

    monkeypatch.setattr(zflock, "__version__", "0.0.0-other")
    sc = load("paper-case-1", duration_s=1.0, dt_s=0.02)
    with pytest.raises(RunError) as exc:
        distributed_run(sc, tmp_path / "run", "zt-version", cluster=tcp_cluster.scheduler_address, security=False)
    text = str(exc.value)
    assert "\n" not in text and "runs zflock" in text and "0.0.0-other" in text, text


def _kill_worker_at(cluster, worker: str, at_round: int):
    """An ``on_round`` that SIGKILLs ``worker``'s process (and so, by PR_SET_PDEATHSIG, the
    role process it runs: a host lost) once ``at_round`` rounds are logged."""
    from distributed import Client

    with Client(cluster.scheduler_address, set_as_default=False) as c:
        pid = c.run(os.getpid, workers=[worker])[worker]
    done = []

    def on_round(run, rounds):
        if rounds >= at_round and not done:
            done.append(time.monotonic())
            os.kill(pid, signal.SIGKILL)
    return on_round, done


@pytest.mark.parametrize("policy", ["drift", "abort"])
def test_a_worker_lost_mid_run_loses_its_follower(tmp_path, run_ids, policy):
    cl = _cluster()
    try:
        w1, w2 = sorted(w.worker_address for w in cl.workers.values())
        sc = load("paper-case-1", duration_s=6.0, dt_s=0.02, overrides=[f"runtime.on_follower_loss={policy}"])
        on_round, done = _kill_worker_at(cl, w2, 40)
        rid = run_ids(f"cl{policy}")
        res = distributed_run(sc, tmp_path / "run", rid, cluster=cl.scheduler_address, security=False,
                              place=[f"plant={w1}", f"leader={w1}", f"agent-1..2={w1}", f"agent-4={w1}",
                                     f"agent-3={w2}"], on_round=on_round, pace=2.0)
        assert done, "the worker was never killed"
        t_killed = done
        procs = json.loads((tmp_path / "run" / "logs" / "processes.json").read_text())
        events = (tmp_path / "run" / "logs" / "events.log").read_text()
        if policy == "drift":
            assert "agent-3 lost" in events, events[-2000:]
            assert res.error is None and res.rounds == sc.rounds, res.error
            assert [o["follower"] for o in res.outages] == [3]
            assert procs["agent-3"].get("lost") and "left the cluster" in procs["agent-3"]["lost"]
        else:
            assert res.error is not None and res.failed_process == "agent-3", res.error
            assert "agent-3" in res.error and "host 127.0.0.1" in res.error and w2 in res.error, res.error
            # the end is not held up by the worker that is gone (waiting on its task would take
            # Dask's own timeouts, minutes); a bound far above a loaded machine's few seconds
            assert time.monotonic() - t_killed[0] < 60
        # no private directory (no key) of the run left, not even the killed worker's, whose
        # own clean-up never ran (its janitor's did)
        _wait_for(lambda: not _private_dirs(rid), 10, f"the private directories of {rid} to go: {_private_dirs(rid)}")
    finally:
        cl.close()


def _private_dirs(run_id: str) -> list[str]:
    from zflock.net.security import _private_base

    return sorted(p.name for p in _private_base().glob(f"zflock-{run_id[:40]}-*"))


def test_a_worker_lost_mid_run_under_restart_starts_its_follower_again_on_a_live_worker(tmp_path, run_ids):
    """runtime.on_follower_loss = "restart": agent-3's worker killed mid-run; agent-3 is
    started again on the other worker (its bundle sent again, --rejoin), rejoins with a
    fresh controller and answers to the end; the run finishes "ok_with_faults" with the
    outage closed, as a local restart (tests/test_outages.py)."""
    from orchestrator.run.runner import summarise_run
    from zflock.store import open_run, read_records

    cl = _cluster()
    try:
        w1, w2 = sorted(w.worker_address for w in cl.workers.values())
        # 1500 rounds at 4 × real time (7.5 s): the restart (back-off, a fresh interpreter on
        # the worker, the rejoin: a second or two) comes well before the end
        sc = load("paper-case-1", duration_s=30.0, dt_s=0.02,
                  overrides=["runtime.on_follower_loss=restart", "runtime.restart_backoff_s=0.2"])
        on_round, done = _kill_worker_at(cl, w2, 40)
        rid = run_ids("clrestart")
        run_dir = tmp_path / "run"
        res = distributed_run(sc, run_dir, rid, cluster=cl.scheduler_address, security=False,
                              place=[f"plant={w1}", f"leader={w1}", f"agent-1..2={w1}", f"agent-4={w1}",
                                     f"agent-3={w2}"], on_round=on_round, pace=4.0)
        assert done, "the worker was never killed"
        assert res.error is None and res.rounds == sc.rounds, res.error
        (outage,) = res.outages
        k, k2 = outage["from_round"], outage["to_round"]
        assert outage["follower"] == 3 and k2 is not None and k < k2 < sc.rounds, outage
        assert res.restarts == {"agent-3": 1} and res.exit_codes["agent-3"] == 0  # the new process ran to the end
        summary = summarise_run(open_run(run_dir), sc, "distributed", res.wall_s, res.error,
                                run_faults={"outages": res.outages, "restarts": res.restarts})
        assert summary["status"] == "ok_with_faults", summary["status"]
        recs = read_records(run_dir)
        ans = np.stack([np.asarray(r["answered"]) for r in recs if not r["final"]])
        assert not ans[k:k2, 2].any() and ans[k2:].all() and ans[:k].all()
        procs = json.loads((run_dir / "logs" / "processes.json").read_text())
        assert procs["agent-3"]["worker"] == w1 and procs["agent-3"]["pid"], procs["agent-3"]  # where it runs now
        (before,) = procs["agent-3"]["before"]
        assert before["worker"] == w2 and "left the cluster" in before["lost"], before
        events = (run_dir / "logs" / "events.log").read_text()
        assert "agent-3 lost: its worker" in events, events[-3000:]
        assert f"started agent-3 again on host 127.0.0.1 (worker {w1})" in events, events[-3000:]
        assert f"agent-3 rejoined: it answers from round {k2}" in events, events[-3000:]
        assert "not started again" not in events
        assert (run_dir / "logs" / "agent-3.err").is_file()  # the new process's stderr came back
    finally:
        cl.close()


class _FakeFuture:
    def __init__(self):
        self.cancelled = False

    def done(self):
        return self.cancelled

    def cancel(self):
        self.cancelled = True

    def result(self, timeout=None):
        raise RuntimeError("cancelled")


class _FakeCluster:
    """The client side PlacedProcesses uses, without Dask: workers that come and go."""

    def __init__(self, workers):
        from orchestrator.run.distributed.cluster import Slot

        self.slots = {w: Slot(w, "127.0.0.1", w) for w in workers}
        self.submitted = []
        self.client = self

    def live_slots(self):
        return dict(sorted(self.slots.items()))

    def live_workers(self):
        return set(self.slots)

    def submit(self, fn, run_id, name, argv, files, tuned, *, key, workers, **kw):
        self.submitted.append((name, argv, files, key, workers))
        return _FakeFuture()

    def run(self, fn, *a, workers=(), **kw):
        return {}


def test_a_placed_restart_goes_round_robin_over_the_live_workers_and_not_the_dead_one(tmp_path):
    """PlacedProcesses.restart: the next live worker but the one the follower was lost with
    (round-robin), the same files again with --rejoin, a new task key, the earlier process
    under 'before' in processes.json; no live worker: RunError (the follower drifts)."""
    from orchestrator.run.distributed.cluster import PlacedProcesses
    from zflock.errors import RunError

    fake = _FakeCluster(["tcp://a:1", "tcp://b:1", "tcp://c:1"])
    lines = []
    placed = PlacedProcesses(fake, {"agent-1": fake.slots["tcp://b:1"]}, "zt-rr", tmp_path,
                             log_line=lambda *a: lines.append(a))
    files = {"agent-1.key": (b"k", 0o600)}
    placed.launch([("agent-1", ["agent", "--run", "zt-rr", "--id", "1"], files, False)], timeout_s=0.1)
    del fake.slots["tcp://b:1"]  # its worker dies
    placed.tick(force=True)
    assert placed.procs["agent-1"].lost and lines and "left the cluster" in lines[-1][2]
    assert placed.restart("agent-1", 1) == "host 127.0.0.1 (worker tcp://a:1)"
    name, argv, sent, key, workers = fake.submitted[-1]
    assert argv == ["agent", "--rejoin", "--run", "zt-rr", "--id", "1"] and sent == files
    assert key == "zflock-zt-rr-agent-1-restart-1" and workers == ["tcp://a:1"]
    fake.slots["tcp://b:1"] = fake.slots["tcp://a:1"].__class__("tcp://b:1", "127.0.0.1", "tcp://b:1")  # back
    assert placed.restart("agent-1", 2).endswith("(worker tcp://c:1)")  # round-robin, never where it runs now
    procs = json.loads((tmp_path / "processes.json").read_text())
    assert procs["agent-1"]["worker"] == "tcp://c:1"
    assert [b["worker"] for b in procs["agent-1"]["before"]] == ["tcp://b:1", "tcp://a:1"]
    fake.slots.clear()
    with pytest.raises(RunError, match="no worker is live"):
        placed.restart("agent-1", 3)


def test_a_follower_lost_again_before_it_rejoined_is_started_again_once_more(tmp_path):
    """The plant reports a follower it loses once; the process started again in its place,
    lost with its own worker before it rejoined, is news to the cluster alone: the run's
    children plan another restart (bounded as ever), not for the first process's loss
    (the plant's report does), not for one that has rejoined (the plant reports its next
    loss), not past runtime.restart_attempts."""
    import dataclasses

    from orchestrator.run.distributed.children import Children
    from orchestrator.run.distributed.cluster import PlacedProcesses

    fake = _FakeCluster(["tcp://a:1", "tcp://b:1", "tcp://c:1"])
    lines = []
    log = lambda *a: lines.append(a)  # noqa: E731
    rt = dataclasses.replace(load("paper-case-1").runtime, on_follower_loss="restart", restart_attempts=2,
                             restart_backoff_s=0.0)
    (tmp_path / "logs").mkdir()
    kids = Children(tmp_path, "zt-again", tmp_path / "scenario.toml", {}, sys.executable, rt, forkserver=False,
                    log_line=log)
    placed = PlacedProcesses(fake, {"agent-1": fake.slots["tcp://b:1"]}, "zt-again", tmp_path / "logs", log_line=log)
    placed.launch([("agent-1", ["agent", "--run", "zt-again", "--id", "1"], {}, False)], timeout_s=0.1)
    kids.elsewhere["agent-1"] = lambda n: placed.restart("agent-1", n)
    placed.on_lost = kids.on_placed_lost

    def lose(worker):
        del fake.slots[worker]
        placed.tick(force=True)

    lose("tcp://b:1")  # the first process's worker: the plant reports it, not the cluster's news
    assert not kids.restarts_due
    kids.on_outage({"follower": 1, "from_round": 10, "to_round": None})
    kids.restart_due()
    assert placed.procs["agent-1"].restart == 1 and kids.restarts == {"agent-1": 1}
    lose(placed.procs["agent-1"].slot.worker)  # before it rejoined
    assert kids.restarts_due and "lost again before it rejoined" in lines[-1][2], lines[-1]
    kids.restart_due()
    assert placed.procs["agent-1"].restart == 2 and kids.restarts == {"agent-1": 2}
    fake.slots.update({w: fake.slots[next(iter(fake.slots))].__class__(w, "127.0.0.1", w)
                       for w in ("tcp://a:1", "tcp://b:1", "tcp://c:1") if w not in fake.slots})
    lose(placed.procs["agent-1"].slot.worker)  # the attempts are used up
    assert not kids.restarts_due and "not restarted (2 of runtime.restart_attempts = 2" in lines[-1][2], lines[-1]
    # one that has rejoined and is lost: the plant's next report plans it, not the cluster
    kids2 = Children(tmp_path, "zt-again", tmp_path / "scenario.toml", {}, sys.executable, rt, forkserver=False,
                     log_line=log)
    kids2.elsewhere["agent-1"] = kids.elsewhere["agent-1"]
    kids2.on_outage({"follower": 1, "from_round": 10, "to_round": None})
    kids2.restart_due()
    kids2.on_rejoin(1)
    kids2.on_placed_lost("agent-1", kids2.restarts["agent-1"])
    assert not kids2.restarts_due


def test_the_orchestrator_killed_leaves_no_process_and_no_key(tmp_path, run_ids, tls_cluster):
    cl, files = tls_cluster
    rid = run_ids("clkill")
    run_dir = tmp_path / "run"
    env = {**os.environ, **dask_client_env(files)}
    proc = subprocess.Popen([sys.executable, "-m", "orchestrator", "run", "paper-case-1", "--dt", "0.02",
                             "--duration", "30", "--pace", "1", "--quiet", "--rerun", "off", "--no-figures",
                             "--out", str(run_dir), "--run-id", rid, "--cluster", cl.scheduler_address],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        events = run_dir / "logs" / "events.log"
        while time.monotonic() < deadline and not (events.exists() and "starting 1500 rounds" in events.read_text()):
            assert proc.poll() is None, proc.stderr.read().decode()
            time.sleep(0.1)
        assert events.exists() and "starting 1500 rounds" in events.read_text()
        assert len(processes_of(rid)) >= 7  # the orchestrator (and its fork server) and its six placed processes
        t0 = time.monotonic()
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        sc = load(str(run_dir / "scenario.toml"))
        bound = float(sc.runtime.round_timeout_s) + 5.0
        while time.monotonic() - t0 < bound and (processes_of(rid) or _key_dirs(rid)):
            time.sleep(0.1)
        assert not processes_of(rid) and not _key_dirs(rid), (time.monotonic() - t0, _key_dirs(rid))
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


# ----------------------------------------------------------------------------- across network namespaces

LAB = ("10.232.0.1", "10.232.0.2", "10.232.0.3")  # the orchestrator's host; the scheduler's and worker 1's; worker 2's


def _wait_for(path_or_fn, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path_or_fn():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    from cluster_helpers import three_host_lab

    with three_host_lab(LAB, tmp_path_factory.mktemp("lab")) as the_lab:
        yield the_lab


def _why(run_dir: Path, stderr: str) -> str:
    """What a failed ``zflock run`` said, and its run's error and events.log's tail."""
    logs = run_dir / "logs"
    report = json.loads((logs / "distributed.json").read_text()) if (logs / "distributed.json").exists() else {}
    events = (logs / "events.log").read_text() if (logs / "events.log").exists() else ""
    return f"error: {report.get('error')}\n--- stderr:\n{stderr[-2000:]}\n--- events.log:\n{events[-4000:]}"


def _assert_equals_its_replay(run_dir: Path, ref: Path) -> None:
    """The run equals the in-process run of its scenario replaying its outages, bit for bit
    (``zflock run SCENARIO --inproc --outages RUN``, as a user checks a faulted run)."""
    r = subprocess.run([sys.executable, "-m", "orchestrator", "run", str(run_dir / "scenario.toml"), "--inproc",
                        "--quiet", "--rerun", "off", "--no-figures", "--outages", str(run_dir), "--out", str(ref)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    cmp = compare_runs(run_dir, ref)
    assert not cmp.differs(0.0), (cmp.max_abs, cmp.problems)


def _listeners(ns: str) -> list[str]:
    """The local addresses of the TCP sockets zflock's processes (the orchestrator, the
    plant, the leader, the followers: not Dask's own) listen on in namespace ``ns``."""
    import re

    r = subprocess.run(lab_in(ns, "ss", "-ltnpH"), capture_output=True, text=True, timeout=20)
    assert r.returncode == 0, r.stderr
    out = []
    for line in r.stdout.splitlines():
        pids = [int(x) for x in re.findall(r"pid=(\d+)", line)]
        cmds = []
        for pid in pids:
            try:
                cmds.append(Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0"))
            except OSError:
                pass
        if any(len(c) > 2 and c[1] == b"-m" and c[2] in (b"orchestrator", b"plant", b"leader", b"agent")
               for c in cmds):
            out.append(line.split()[3])
    return out


def _steal(rid: str, name: str, to: Path) -> bool:
    """Copy what a worker holds of process ``name`` of run ``rid`` (its private directory:
    the bundle, the key in it), as someone with the worker host's root would."""
    import shutil

    from zflock.net.security import _private_base

    for d in _private_base().glob(f"zflock-{rid[:40]}-{name}-*"):
        if (d / f"{name}.key").exists():
            shutil.copytree(d, to, dirs_exist_ok=True)
            return True
    return False


def test_a_run_placed_across_two_worker_hosts_equals_the_local_run(tmp_path, run_ids, lab):
    """The orchestrator on h0, the plant, the leader and two followers on h1's worker, two
    followers on h2's: secured over TLS, equal to the in-process run bit for bit; every
    listener on a host's own address (none on a wildcard), each process where it was
    placed.  And a bundle stolen from h2's worker mid-run is kept for the next test."""
    rid = run_ids("lab")
    run_dir = tmp_path / "run"
    proc = lab.zflock_run(run_dir, rid, "--duration", "3", "--pace", "1", "--place", f"plant={LAB[1]}",
                          "--place", f"leader={LAB[1]}", "--place", f"agent-1..2={LAB[1]}", "--place",
                          f"agent-3..4={LAB[2]}")
    try:
        events = run_dir / "logs" / "events.log"
        _wait_for(lambda: events.exists() and "starting 150 rounds" in events.read_text(), 90, "the rounds to start")
        listening = {ns: _listeners(ns) for ns in (lab.h0, lab.h1, lab.h2)}
        stolen = _steal(rid, "agent-4", STOLEN)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, _why(run_dir, err)
    assert stolen, "no bundle of agent-4 on its worker mid-run"
    for ns, addrs in listening.items():
        wild = [a for a in addrs if a.startswith(("0.0.0.0:", "*:", "[::]:"))]
        assert not wild, (ns, addrs)
    assert any(a.startswith(f"{LAB[0]}:") for a in listening[lab.h0])  # the orchestrator's own listener
    procs = json.loads((run_dir / "logs" / "processes.json").read_text())
    assert {n: p["host"] for n, p in procs.items()} == {"plant": LAB[1], "leader": LAB[1], "agent-1": LAB[1],
                                                      "agent-2": LAB[1], "agent-3": LAB[2], "agent-4": LAB[2]}
    plant = procs["plant"]["cmd"]
    assert plant[plant.index("--listen") + 1].startswith(f"tls/{LAB[1]}:")
    assert not _private_dirs(rid)  # the keys went with the run, on both workers
    sc = load(str(run_dir / "scenario.toml"))
    cmp = compare_runs(run_dir, inproc_run(sc, tmp_path / "ref"))
    assert not cmp.differs(0.0) and cmp.rounds_a == sc.rounds == 150, (cmp.max_abs, cmp.problems)


STOLEN = Path(f"/tmp/zflock-test-stolen-{os.getpid()}")  # (between the two tests of one module, one process)


def test_a_worker_host_killed_mid_run_under_restart_and_a_stolen_bundle_refused(tmp_path, run_ids, lab):
    """h2's worker killed mid-run (on_follower_loss = restart): its two followers are
    started again on h1's worker and rejoin; the run ends ok_with_faults and equals the
    in-process replay of its outages bit for bit; no key of the run is left.  Meanwhile a
    stranger on h0 with the bundle stolen from the last run gets no link to this one."""
    if not (STOLEN / "agent-4.key").exists():
        pytest.skip("needs the bundle stolen in test_a_run_placed_across_two_worker_hosts_equals_the_local_run")
    rid = run_ids("labkill")
    run_dir = tmp_path / "run"
    proc = lab.zflock_run(run_dir, rid, "--duration", "12", "--pace", "2", "--place", f"plant={LAB[1]}",
                          "--place", f"leader={LAB[1]}", "--place", f"agent-1..2={LAB[1]}", "--place",
                          f"agent-3..4={LAB[2]}", "--set", "runtime.on_follower_loss=restart", "--set",
                          "runtime.restart_backoff_s=0.2")
    rogue = None
    try:
        events = run_dir / "logs" / "events.log"
        _wait_for(lambda: events.exists() and "starting 600 rounds" in events.read_text(), 90, "the rounds to start")
        procs = json.loads((run_dir / "logs" / "processes.json").read_text())
        agent = procs["agent-4"]["cmd"]
        connects = [x for j, x in enumerate(agent) if j and agent[j - 1] == "--connect"]
        rogue = subprocess.Popen(lab_in(lab.h0, sys.executable, "-m", "orchestrator", "agent", "--run", rid,
                                     "--scenario", str(run_dir / "scenario.toml"), "--id", "4", "--tls-dir",
                                     str(STOLEN), "--startup-timeout", "4",
                                     *[a for c in connects for a in ("--connect", c)]),
                                 cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                 start_new_session=True)
        time.sleep(1.0)
        victims = lab.worker_pids(lab.h2)
        assert victims, "no worker process in h2"
        for pid in victims:
            os.kill(pid, signal.SIGKILL)
        out, err = proc.communicate(timeout=150)
        try:
            rogue_err = rogue.communicate(timeout=30)[1]
        except subprocess.TimeoutExpired:
            os.killpg(rogue.pid, signal.SIGKILL)
            raise AssertionError(f"the stranger still runs: {rogue.communicate()[1][-3000:]}") from None
    finally:
        for p in (proc, rogue):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        import shutil

        shutil.rmtree(STOLEN, ignore_errors=True)
    assert proc.returncode == 0, _why(run_dir, err)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "ok_with_faults", summary["status"]
    assert sorted(o["follower"] for o in summary["faults"]["outages"]) == [3, 4]
    assert all(o["to_round"] is not None for o in summary["faults"]["outages"]), summary["faults"]
    procs = json.loads((run_dir / "logs" / "processes.json").read_text())
    for name in ("agent-3", "agent-4"):
        assert procs[name]["host"] == LAB[1] and procs[name]["before"][0]["host"] == LAB[2], procs[name]
    # the stranger: the plant's listener and the orchestrator's took no link from another run's CA
    assert rogue.returncode == 2 and "cannot connect to" in rogue_err and "within 10 s" in rogue_err, rogue_err[-2000:]
    assert "is the certificate bundle of this run?" in rogue_err, rogue_err[-2000:]
    _wait_for(lambda: not _private_dirs(rid), 10, f"no private directory of {rid}: {_private_dirs(rid)}")
    _assert_equals_its_replay(run_dir, tmp_path / "ref")


def _link(ns: str, state: str) -> None:
    """Namespace ``ns``'s link to the switch ``up`` or ``down`` (its network cut)."""
    from netns_helpers import ip

    links = [ln.split(":")[1].strip().split("@")[0] for ln in ip("-n", ns, "-o", "link").stdout.splitlines()]
    (dev,) = [d for d in links if d != "lo"]
    r = ip("-n", ns, "link", "set", dev, state)
    assert r.returncode == 0, r.stderr


def test_a_worker_host_cut_off_mid_run_under_drift_loses_its_followers_and_the_run_goes_on(tmp_path, run_ids, lab):
    """h2's network cut mid-run (its worker alive, unreachable): the plant loses agent-3 and
    agent-4 after runtime.round_timeout_s, the run goes on to the end ok_with_faults and
    equals the in-process replay of its outages; the end is not held up by the tasks the
    cluster cannot reach; once h2 is back, nothing of the run is left on it."""
    if not lab.worker_pids(lab.h2):  # (the test before killed h2's worker: a new one)
        lab.start_worker(lab.h2, LAB[2])
    rid = run_ids("labcut")
    run_dir = tmp_path / "run"
    proc = lab.zflock_run(run_dir, rid, "--duration", "8", "--pace", "2", "--place", f"plant={LAB[1]}",
                          "--place", f"leader={LAB[1]}", "--place", f"agent-1..2={LAB[1]}", "--place",
                          f"agent-3..4={LAB[2]}", "--set", "runtime.on_follower_loss=drift", "--set",
                          "runtime.round_timeout_s=1.0", "--security", "off")
    cut = False
    try:
        events = run_dir / "logs" / "events.log"
        _wait_for(lambda: events.exists() and "starting 400 rounds" in events.read_text(), 90, "the rounds to start")
        time.sleep(1.0)
        _link(lab.h2, "down")
        cut, t_cut = True, time.monotonic()
        out, err = proc.communicate(timeout=150)
        t_end = time.monotonic()
    finally:
        if cut:
            _link(lab.h2, "up")
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, _why(run_dir, err)
    assert t_end - t_cut < 60, t_end - t_cut
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "ok_with_faults", summary["status"]
    outages = sorted(summary["faults"]["outages"], key=lambda o: o["follower"])
    assert [o["follower"] for o in outages] == [3, 4] and all(o["to_round"] is None for o in outages), outages
    text = events.read_text()
    assert "agent-3 lost from round" in text and "within 1 s (runtime.round_timeout_s)" in text, text[-3000:]
    _assert_equals_its_replay(run_dir, tmp_path / "ref")
    # back on the network: the processes there have ended (their plant gone), and with them
    # their directories
    _wait_for(lambda: not _private_dirs(rid), 60, f"no private directory of {rid}: {_private_dirs(rid)}")


# ----------------------------------------------------------------------------- sweeps placed on a cluster


def test_a_sweep_placed_on_the_cluster_equals_its_single_runs(tmp_path, tcp_cluster):
    """``zflock sweep --mode distributed --cluster``: every point a run placed on the
    cluster's workers (--place as ``zflock run``'s), its orchestrator here; each point's store
    equals its single ``zflock.run`` bit for bit, and no process of a point outlives it."""
    import numpy as np

    import zflock
    from zflock.sweeps import read_table

    addr = tcp_cluster.scheduler_address
    second = sorted(w.worker_address for w in tcp_cluster.workers.values())[1]
    out = tmp_path / "sweep"
    r = _zflock("sweep", "paper-case-3", "--duration", "0.2", "--grid", "law.gamma1=0.003,0.01", "--mode",
                "distributed", "--cluster", addr, "--security", "off", "--place", f"agent-1..4={second}",
                "--workers", "2", "--keep-runs", "--out", str(out), timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "2 points in" in r.stdout and "ran 2" in r.stdout and f"placed on the cluster at {addr}" in r.stdout
    rows = read_table(out / "results.parquet")
    assert sorted(x["law.gamma1"] for x in rows) == [0.003, 0.01] and all(x["status"] == "ok" for x in rows)
    spec = json.loads((out / "sweep.json").read_text())
    assert spec["cluster"] == addr and spec["place"] == [f"agent-1..4={second}"]
    run_ids = set()
    for row in rows:
        point = zflock.open_run(row["run_dir"])
        assert point.mode == "distributed" and point.meta["placement"]["cluster"] == addr
        procs = json.loads((point.run_dir / "logs" / "processes.json").read_text())
        assert {procs[f"agent-{i}"]["worker"] for i in range(1, 5)} == {second}  # --place, as zflock run's
        run_ids.add(point.meta["run_id"])
        with zflock.run(zflock.load("paper-case-3", overrides=row["overrides"])) as ref:
            assert sorted(point.arrays) == sorted(ref.arrays)
            for key in ref.arrays:
                assert np.array_equal(np.asarray(point.arrays[key]), np.asarray(ref.arrays[key])), key
            assert point.scenario.digest == ref.scenario.digest == row["digest"]
            assert row["final_velocity_error"] == ref.summary["final_velocity_error"]  # exactly
    assert len(run_ids) == 2  # each point its own run (run id, key prefix)
    assert not any(processes_of(rid) for rid in run_ids)


def test_a_secured_sweep_placed_over_tls_takes_dask_s_settings_of_the_caller(tmp_path, tls_cluster, monkeypatch):
    """The API's sweep under ``dask.config.set`` (the client's TLS files, nothing in the
    environment): each point's orchestrator, a subprocess, gets the caller's Dask settings."""
    import dask

    import zflock

    cl, files = tls_cluster
    for k in [k for k in os.environ if k.startswith("DASK_")]:
        monkeypatch.delenv(k)  # the settings come from dask.config.set alone
    with dask.config.set(dask_client_config(files)):
        res = zflock.sweep("paper-case-3", {"law.gamma1": [0.01]}, mode="distributed", cluster=cl.scheduler_address,
                           keep_runs=True, out=tmp_path / "s", duration_s=0.2, workers=1, echo=lambda _t: None)
    assert res.ok and res.ran == 1, res.rows
    point = zflock.open_run(res.rows[0]["run_dir"])
    procs = json.loads((point.run_dir / "logs" / "processes.json").read_text())
    assert "--tls-dir" in procs["plant"]["cmd"]
    assert not _key_dirs(point.meta["run_id"])
    cmp = compare_runs(point.run_dir, inproc_run(point.scenario, tmp_path / "ref"))
    assert not cmp.differs(0.0), (cmp.max_abs, cmp.problems)


def test_an_interrupted_placed_sweep_stops_its_points_and_writes_none(tmp_path, tcp_cluster):
    out = tmp_path / "sweep"
    p = subprocess.Popen([sys.executable, "-m", "orchestrator", "sweep", "paper-case-3", "--duration", "60", "--grid",
                          "law.gamma1=0.003,0.01,0.02", "--mode", "distributed", "--cluster",
                          tcp_cluster.scheduler_address, "--security", "off", "--workers", "2", "--keep-runs",
                          "--out", str(out)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(lambda: len(glob.glob(f"{out}/runs/*/logs/events.log")) == 2 and all(
            "starting" in Path(e).read_text() for e in glob.glob(f"{out}/runs/*/logs/events.log")), 120,
            "two points to start their rounds")
        rids = [json.loads(Path(m).read_text())["run_id"] for m in glob.glob(f"{out}/runs/*/meta.json")]
        assert len(rids) == 2 and all(processes_of(r) for r in rids)
        p.send_signal(signal.SIGINT)
        stdout, stderr = p.communicate(timeout=90)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 130, stderr
    assert "interrupted: 0 of 3 points were written" in stdout
    assert not (out / "results.parquet").exists() and len(glob.glob(f"{out}/runs/*")) == 2  # the third never began
    _wait_for(lambda: not any(processes_of(r) for r in rids), 20, "the points' processes to end")
