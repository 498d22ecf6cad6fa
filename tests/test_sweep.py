"""Sweeps (zflock/sweeps.py): a point is the single run with the same overrides, bit
for bit; seeds only where the scenario draws random numbers; resumable; one table."""
import json
from pathlib import Path

import numpy as np
import pytest

import zflock
from conftest import zflock as zflock_cli
from zflock.sweeps import SweepTable, _theorem2_bound, parse_grid, read_table
from zflock.core.scenario import read_raw

TIMING = {"wall_s", "startup_s", "loop_s", "rounds_per_s", "mode"}


@pytest.fixture(scope="module")
def scheduler():
    """One small Dask cluster for the API's sweeps (the CLI test starts its own)."""
    import logging

    from distributed import LocalCluster

    cluster = LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address="127.0.0.1:0",
                           silence_logs=logging.ERROR)
    yield cluster.scheduler_address
    cluster.close()


def _same_arrays(a, b) -> None:
    assert sorted(a) == sorted(b)
    for key in a:
        assert np.array_equal(np.asarray(a[key]), np.asarray(b[key])), key


@pytest.mark.slow
def test_a_sweep_point_equals_the_single_run_bit_for_bit(tmp_path):
    out = tmp_path / "sweep"
    r = zflock_cli("sweep", "paper-case-3", "--duration", "0.3", "--set", "law.gamma2=0.01",
                   "--grid", "law.gamma1=0.003,0.01", "--workers", "2", "--keep-runs", "--out", str(out), timeout=300)
    assert r.returncode == 0, r.stderr
    assert "2 points in" in r.stdout and "ran 2" in r.stdout
    rows = read_table(out / "results.parquet")
    assert sorted(r_["law.gamma1"] for r_ in rows) == [0.003, 0.01]
    row = next(r_ for r_ in rows if r_["law.gamma1"] == 0.01)
    assert row["overrides"] == ["law.gamma2=0.01", "law.gamma1=0.01", "scenario.duration_s=0.3"]
    single = tmp_path / "single"
    r = zflock_cli("run", "paper-case-3", "--inproc", "--quiet", "--rerun", "off", "--no-figures", "--set",
                   "law.gamma2=0.01", "--set", "law.gamma1=0.01", "--duration", "0.3", "--out", str(single))
    assert r.returncode == 0, r.stderr
    point, ref = zflock.open_run(row["run_dir"]), zflock.open_run(single)
    _same_arrays(point.arrays, ref.arrays)
    assert (point.meta["overrides"] == ref.meta["overrides"]
            and point.scenario.digest == ref.scenario.digest == row["digest"])
    summary = json.loads((single / "summary.json").read_text())
    for key, value in summary.items():  # the table's row is the run's summary, flattened
        if key not in TIMING and not isinstance(value, dict):
            assert row[key] == value, key
    assert row["final_velocity_error"] == summary["final_velocity_error"]  # exactly, not approximately
    assert (out / "final_velocity_error.png").stat().st_size > 10_000
    assert (point.run_dir / "velocity_errors.png").exists()  # a kept run has its figures


@pytest.mark.slow
def test_resume_skips_the_points_in_the_table_and_a_wider_grid_runs_only_the_new(tmp_path, scheduler):
    out = tmp_path / "sweep"
    kw = dict(out=out, duration_s=0.2, scheduler=scheduler, echo=lambda _t: None)
    first = zflock.sweep("paper-case-3", {"law.gamma1": [0.003, 0.01]}, **kw)
    assert (first.ran, first.skipped, first.failed) == (2, 0, 0) and len(first.rows) == 2
    again = zflock.sweep("paper-case-3", ["law.gamma1=0.003,0.01"], **kw)
    assert (again.ran, again.skipped) == (0, 2)
    assert [r["wall_s"] for r in again.rows] == [r["wall_s"] for r in first.rows]  # the same rows, not re-run
    wider = zflock.sweep("paper-case-3", {"law.gamma1": [0.003, 0.01, 0.03]}, **kw)
    assert (wider.ran, wider.skipped) == (1, 2) and len(read_table(out / "results.parquet")) == 3
    with pytest.raises(zflock.CliError, match="another base scenario"):
        zflock.sweep("paper-case-3", {"law.gamma1": [0.003]}, **{**kw, "duration_s": 0.3})


@pytest.mark.slow
def test_seeds_vary_only_the_points_that_draw_random_numbers(tmp_path, scheduler):
    res = zflock.sweep("paper-case-3", {"network.drop_probability": [0.0, 0.3]}, seeds=2, out=tmp_path / "s",
                       duration_s=0.3, scheduler=scheduler, echo=lambda _t: None)
    assert res.notes == ["1 of 2 grid points have no random parts and run once each, not 2 times"]
    by = {(r["network.drop_probability"], r["network.seed"]): r for r in res.rows}
    assert sorted(by) == [(0.0, 0), (0.3, 0), (0.3, 1)]
    assert by[(0.3, 0)]["faults.totals.dropped"] != by[(0.3, 1)]["faults.totals.dropped"]  # other seed, other drops
    assert "faults.totals.dropped" not in by[(0.0, 0)] or by[(0.0, 0)]["faults.totals.dropped"] is None
    line = zflock_cli("sweep", "paper-case-3", "--grid", "law.gamma1=0.003,0.01", "--seeds", "3",
                      "--out", str(tmp_path / "no"))
    assert line.returncode == 2 and len(line.stderr.strip().splitlines()) == 1
    assert "--seeds 3: no point of this sweep has random parts" in line.stderr
    assert not (tmp_path / "no").exists()


@pytest.mark.slow
def test_a_distributed_sweep_point_equals_the_inprocess_run(tmp_path, scheduler):
    from distributed_helpers import processes_of

    res = zflock.sweep("paper-case-3", {"law.gamma1": [0.01]}, mode="distributed", keep_runs=True, out=tmp_path / "d",
                       duration_s=0.2, scheduler=scheduler, echo=lambda _t: None)
    assert res.ok, res.rows
    point = zflock.open_run(res.rows[0]["run_dir"])
    assert point.mode == "distributed"
    with zflock.run(zflock.load("paper-case-3", duration_s=0.2, overrides={"law.gamma1": 0.01})) as ref:
        _same_arrays(point.arrays, ref.arrays)
    assert processes_of(point.meta["run_id"]) == []


@pytest.mark.parametrize("args,needle", [
    (("--grid", "law.gamma1=0.003", "--set", "law.gamma1=0.01"), "--grid law.gamma1: also fixed by 'law.gamma1=0.01'"),
    (("--grid", "law.gamma1=0.003,-1"), "--grid point law.gamma1=-1: scenario field 'law.gamma1'"),
    (("--grid", "law.alpha=0.04"), "'law.alpha'"),  # law C never reads it: the ux check, per point
    (("--grid", "law.gamma1"), "must look like FIELD=V1,V2"),
    (("--grid", "law.gamma1=0.1,0.1"), "given twice"),
    (("--grid", "law.gamma1=0.1", "--workers", "0"), "--workers 0"),
])
def test_a_bad_sweep_is_one_line(tmp_path, args, needle):
    r = zflock_cli("sweep", "paper-case-3", *args, "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and needle in r.stderr, r.stderr


def test_grid_values_and_the_table_round_trip(tmp_path):
    axis = parse_grid('init.theta_hat0=[0.0],[20.0, 1e-3] , [3]')
    assert axis.field == "init.theta_hat0" and axis.values == ([0.0], [20.0, 1e-3], [3])
    assert parse_grid("law.sign=tanh,sgn").values == ("tanh", "sgn")
    table = SweepTable(tmp_path / "results.parquet")
    rows = [{"law.alpha": 0.04, "status": "ok", "edge_events": [[12, "added", [0, 2]]], "digest": "a", "x": None},
            {"law.alpha": 0.08, "status": "ok", "edge_events": [], "digest": "b", "x": [1.5, 2.0]}]
    for row in rows:
        table.add(row)
    assert read_table(table.path) == rows  # edge_events (mixed types) as JSON text, decoded on reading
    table.add({**rows[0], "status": "error"})  # a point run again replaces its row
    assert [r["digest"] for r in read_table(table.path)] == ["b", "a"]


@pytest.mark.slow
def test_the_figure_marks_theorem2s_bound_on_law_bs_alpha():
    chk = zflock_cli("check", "paper-case-2", "--json")
    bound = json.loads(chk.stdout)["theorem2_alpha_bound"]
    assert _theorem2_bound(read_raw("paper-case-2"), [], [], {"init.theta_hat0": [0.0]}) == bound
    assert _theorem2_bound(read_raw("paper-case-3"), [], [], {}) is None  # law C: no such bound


def _workers_of(pid: int) -> set:
    """The Dask worker processes (multiprocessing's spawned children) below process ``pid``:
    this sweep's own, never another's running on the same machine."""
    import psutil

    try:
        children = psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return set()
    return {c for c in children if "spawn_main" in " ".join(c.cmdline() or ()) or
            "multiprocessing.spawn" in " ".join(c.cmdline() or ())}


@pytest.mark.slow
def test_an_interrupted_sweep_keeps_its_rows_stops_its_workers_and_resumes(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    from conftest import ROOT

    out = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "orchestrator", "sweep", "paper-case-3", "--duration", "40", "--workers", "1",
           "--grid", "law.gamma1=0.001,0.002,0.003,0.004,0.005", "--out", str(out)]
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (out / "results.parquet").exists():
            assert time.monotonic() < deadline and p.poll() is None, p.communicate()
            time.sleep(0.05)
        workers = _workers_of(p.pid)
        assert workers, "the sweep started no worker process"
        p.send_signal(signal.SIGINT)
        stdout, stderr = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, stderr
    written = read_table(out / "results.parquet")
    assert 1 <= len(written) < 5 and all(r["status"] == "ok" for r in written)  # no cancelled point as a failure
    assert f"interrupted: {len(written)} of 5 points were written" in stdout
    deadline = time.monotonic() + 20
    while any(w.is_running() for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(w.is_running() and w.status() != "zombie" for w in workers), "the sweep's Dask workers outlived it"
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert f"ran {5 - len(written)}, already there {len(written)}" in r.stdout
    assert len(read_table(out / "results.parquet")) == 5


_CREDENTIALS_PROBE = r"""
import sys
from distributed import Client
from distributed.security import Security
from zflock.sweeps import _make_client

client, cluster = _make_client(1, None)
try:
    address = cluster.scheduler_address
    assert address.startswith("tls://127.0.0.1:"), address
    assert client.submit(sum, [1, 2]).result(timeout=60) == 3
    let_in = []
    for name, attempt in (("no TLS context", lambda: Client(address, timeout=3)),
                          ("tcp://", lambda: Client(address.replace("tls://", "tcp://"), timeout=3)),
                          ("a certificate of its own",
                           lambda: Client(address, security=Security.temporary(), timeout=3))):
        try:
            attempt().close()
            let_in.append(name)
        except Exception:  # Dask raises TypeError (no TLS context) or a comm error
            pass
    assert not let_in, f"the sweep's scheduler let in a client with {let_in}"
finally:
    client.close()
    cluster.close()
print("refused")
"""


@pytest.mark.slow
def test_the_local_cluster_takes_no_client_without_its_credentials():
    """A tcp:// Dask scheduler runs whatever a client sends: on a shared host any local user
    could reach the sweep's loopback port and run code as the sweep's user.  The local
    cluster is mutual TLS with Dask's temporary credentials.  (In a fresh interpreter: Dask's
    event-loop thread outlives a closed client and makes garbage in later tests' windows.)"""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", _CREDENTIALS_PROBE], capture_output=True, text=True, timeout=120,
                       cwd=str(Path(__file__).resolve().parents[1]))
    assert r.returncode == 0 and "refused" in r.stdout, r.stderr[-2000:]


_UNGUARDED = """
import zflock
zflock.sweep("paper-case-3", {"law.gamma1": [0.001, 0.002]}, out=%(out)r, workers=1, duration_s=0.5)
"""
_GUARDED = """
import zflock
if __name__ == "__main__":
    zflock.sweep("paper-case-3", {"law.gamma1": [0.001, 0.002]}, out=%(out)r, workers=1, duration_s=0.5)
"""


@pytest.mark.slow
def test_a_script_that_sweeps_without_a_main_guard_is_told_the_cure(tmp_path):
    """The README's sweep call pasted into a script at its top level: Dask's workers start
    by importing the script again, which used to end in a wall of multiprocessing's
    bootstrapping errors; now the script fails at once, its last line naming the guard —
    and the guarded script runs the sweep."""
    import subprocess
    import sys
    import time

    for name, text, ok in (("unguarded", _UNGUARDED, False), ("guarded", _GUARDED, True)):
        script, out = tmp_path / f"{name}.py", tmp_path / name
        script.write_text(text % {"out": str(out)})
        t0 = time.monotonic()
        r = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=300)
        if ok:
            assert r.returncode == 0, r.stderr
            assert len(read_table(out / "results.parquet")) == 2
        else:
            last = r.stderr.strip().splitlines()[-1]
            assert r.returncode != 0 and 'if __name__ == "__main__":' in last and str(script) in last, r.stderr[-2000:]
            assert time.monotonic() - t0 < 60


@pytest.mark.slow
def test_the_sweep_figure_names_its_y_axis_with_its_unit(tmp_path, monkeypatch):
    from zflock import sweeps as sweep_mod

    labels = []
    import matplotlib.axes

    real = matplotlib.axes.Axes.set_ylabel
    monkeypatch.setattr(matplotlib.axes.Axes, "set_ylabel", lambda self, text, *a, **k: (labels.append(text),
                                                                                          real(self, text, *a, **k))[1])
    rows = [{"status": "ok", "law.gamma": g, "final_velocity_error": 0.1 / (1 + i)} for i, g in enumerate((0.02, 0.04))]
    out = sweep_mod.plot_sweep(rows, [sweep_mod.Axis("law.gamma", (0.02, 0.04))], "final_velocity_error", tmp_path,
                               {"scenario": {"name": "x"}}, [], [])
    assert out is not None and out.exists()
    assert labels[-1] == "max_i ‖q̇_i − q̇_0‖ at the end [m/s]"


@pytest.mark.parametrize("args,needle", [
    (("--cluster", "tcp://127.0.0.1:9"),
     "--cluster tcp://127.0.0.1:9: places each point's processes on the cluster's workers"),
    (("--cluster", "tcp://127.0.0.1:9", "--mode", "inproc"),
     "use the distributed mode (--mode distributed), not inproc"),
    (("--cluster", "tcp://127.0.0.1:9", "--mode", "distributed", "--scheduler", "tcp://127.0.0.1:8"),
     "--cluster tcp://127.0.0.1:9: places each point's processes on that cluster's workers, the points' "
     "orchestrators running here; not together with the scheduler tcp://127.0.0.1:8"),
    (("--cluster", "tcp://127.0.0.1:9", "--mode", "distributed"), "--cluster tcp://127.0.0.1:9: the connection to "
                                                                  "the scheduler is tcp://, not TLS"),
    (("--place", "plant=127.0.0.1", "--mode", "distributed"), "--place plant=127.0.0.1: places a point's processes "
                                                              "on a cluster's workers: give the cluster too"),
    (("--security", "off"), "security off (--security off): the Zenoh of distributed points"),
])
def test_a_sweep_on_a_cluster_is_refused_in_one_line_where_it_does_not_fit(tmp_path, args, needle):
    r = zflock_cli("sweep", "paper-case-3", "--grid", "law.gamma1=0.003,0.01", *args, "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and needle in r.stderr, r.stderr
    assert not (tmp_path / "x").exists()


def test_the_api_refuses_a_cluster_with_another_mode_or_a_scheduler(tmp_path):
    from zflock.errors import UsageError

    for kw in ({}, {"mode": "distributed", "scheduler": "tcp://127.0.0.1:8"}):
        with pytest.raises(UsageError) as exc:
            zflock.sweep("paper-case-3", {"law.gamma1": [0.01]}, out=tmp_path / "x", cluster="tcp://127.0.0.1:9",
                         security=False, **kw)
        assert exc.value.param == "cluster" and str(exc.value).startswith("cluster = 'tcp://127.0.0.1:9': ")
    assert not (tmp_path / "x").exists()
