"""The Python API (zflock/api.py, re-exported by ``zflock``): what the CLI is built on."""
import json
import signal
import subprocess
import sys

import numpy as np
import pytest

import zflock
from conftest import ROOT, zflock as zflock_cli
from zflock.core.scenario import parse_override

QUICK = dict(duration_s=0.5, dt_s=0.01)
TIMING = {"wall_s", "startup_s", "loop_s", "rounds_per_s"}


def _same_arrays(a, b) -> None:
    assert sorted(a) == sorted(b)
    for key in a:
        assert np.array_equal(np.asarray(a[key]), np.asarray(b[key])), key


def _untimed(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in TIMING}


def test_zflock_core_stays_light_and_the_api_loads_on_first_use():
    code = ("import sys, zflock, zflock.core.scenario\n"
            "heavy = lambda: sorted(m for m in sys.modules if m.split('.')[0] in "
            "('orchestrator', 'zenoh', 'rerun', 'dask') or m == 'zflock.api')\n"
            "print(','.join(heavy()))\n"
            "zflock.load\n"
            "print(','.join(heavy()))\n"
            "print(zflock.run is __import__('zflock.api').api.run)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.returncode == 0, out.stderr
    before, after, same = out.stdout.splitlines()
    assert before == "", f"import zflock.core pulled in: {before}"
    assert "zflock.api" in after.split(",")
    assert not any(m.split(".")[0] in ("zenoh", "rerun", "dask") for m in after.split(",") if m), after
    assert same == "True"


def test_load_takes_a_mapping_or_set_texts_and_records_them():
    by_map = zflock.load("paper-case-2", duration_s=3, overrides={"law.alpha": 0.06, "init.theta_hat0": [30.0],
                                                                  "law.sign": "tanh"})
    by_text = zflock.load("paper-case-2", duration_s=3, overrides=["law.alpha=0.06", "init.theta_hat0=[30.0]",
                                                                   "law.sign=tanh"])
    assert by_map.digest == by_text.digest
    assert by_map.law.alpha == 0.06 and by_map.law.sign == "tanh" and by_map.rounds == 300
    assert by_map.overrides == ('law.alpha=0.06', 'init.theta_hat0=[30.0]', 'law.sign="tanh"',
                                "scenario.duration_s=3.0")
    further = zflock.load(by_map, dt_s=0.02)  # a Scenario overridden further
    assert further.rounds == 150 and further.overrides == by_map.overrides + ("scenario.dt_s=0.02",)
    for value in (0.1, 1e-05, 3, True, [0.0, -2.5e300], "tanh"):
        assert parse_override(zflock.override_text("law.x", value))[1] == value


def test_bad_fields_raise_the_errors_the_cli_prints():
    with pytest.raises(zflock.ScenarioError) as exc:
        zflock.load("paper-case-2", overrides={"law.alpha": -1.0})
    assert exc.value.field == "law.alpha"
    with pytest.raises(zflock.ScenarioError) as exc:
        zflock.load("paper-case-3", overrides={"law.alpha": 0.05})  # a field law C never reads
    assert exc.value.field == "law.alpha"
    sc = zflock.load("paper-case-3", **QUICK)
    with pytest.raises(zflock.UsageError, match="^mode = 'sideways': expected 'inproc' or 'distributed'"):
        zflock.run(sc, mode="sideways")
    with pytest.raises(zflock.CliError, match="plant_listen"):
        zflock.run(sc, plant_listen=["tcp/127.0.0.1:7447"])
    with pytest.raises(zflock.UsageError, match="^rerun = 'loud': expected save"):
        zflock.run(sc, rerun="loud")


@pytest.mark.slow
def test_run_equals_the_cli_run_and_open_run_is_the_same_object(tmp_path):
    overrides = {"law.gamma1": 0.01}
    cli_dir = tmp_path / "cli"
    r = zflock_cli("run", "paper-case-3", "--inproc", "--quiet", "--rerun", "off", "--no-figures", "--duration", "0.5",
                   "--dt", "0.01", "--set", "law.gamma1=0.01", "--out", str(cli_dir))
    assert r.returncode == 0, r.stderr
    sc = zflock.load("paper-case-3", overrides=overrides, **QUICK)
    res = zflock.run(sc, out=tmp_path / "api", figures=False)
    assert res.ok and res.error is None and res.run_dir == tmp_path / "api" and not res.temporary
    assert res.summary == json.loads((res.run_dir / "summary.json").read_text())
    cli_summary = json.loads((cli_dir / "summary.json").read_text())
    assert _untimed(res.summary) == _untimed(cli_summary)
    cli_run = zflock.open_run(cli_dir)
    _same_arrays(res.arrays, cli_run.arrays)
    assert res.arrays["q"].shape == (50, 4, 3) and res.final["q"].shape == (4, 3) and res.final["k"] == 50
    assert res.meta["overrides"] == cli_run.meta["overrides"] == ["law.gamma1=0.01", "scenario.duration_s=0.5",
                                                                  "scenario.dt_s=0.01"]
    again = zflock.open_run(res.run_dir)
    assert again.summary == res.summary and again.meta == res.meta and again.ok
    assert again.scenario.digest == res.scenario.digest == sc.digest and again.scenario.overrides == sc.overrides
    _same_arrays(again.arrays, res.arrays)
    with pytest.raises(zflock.CliError, match="already holds a run"):
        zflock.run(sc, out=res.run_dir)  # the CLI's --out refusal, the same exception
    assert zflock.run(sc, out=res.run_dir, overwrite=True).ok
    with pytest.raises(zflock.CliError, match="not a finished run"):
        zflock.open_run(tmp_path)


def test_a_run_without_out_owns_a_temporary_directory(tmp_path):
    sc = zflock.load("paper-case-3", **QUICK)
    with zflock.run(sc) as res:
        where = res.run_dir
        assert res.temporary and where.is_dir() and res.summary["rounds"] == 50
        assert not list(where.glob("*.png"))  # no figures unless asked: nobody would see them
        q = res.arrays["q"]
    assert not where.exists() and q.shape == (50, 4, 3)
    res = zflock.run(sc)
    where = res.run_dir
    del res  # collected: removed too
    import gc

    gc.collect()
    assert not where.exists()


def test_ctrl_c_raises_run_interrupted_with_the_rounds_that_ran(tmp_path, monkeypatch):
    from orchestrator.run import inproc

    real = inproc.run_inproc

    def interrupted(sc, sink, rounds=None, on_round=None):
        real(sc, sink, rounds=20, on_round=on_round)
        raise KeyboardInterrupt

    monkeypatch.setattr(inproc, "run_inproc", interrupted)
    sc = zflock.load("paper-case-3", **QUICK)
    with pytest.raises(zflock.RunInterrupted) as exc:
        zflock.run(sc, out=tmp_path / "run", figures=True)
    res = exc.value.result
    assert exc.value.signal == signal.SIGINT and isinstance(exc.value, KeyboardInterrupt)
    assert not res.ok and res.summary["rounds"] == 20 and "interrupted by SIGINT" in res.error
    assert "figures" not in res.summary and json.loads((tmp_path / "run" / "summary.json").read_text())["rounds"] == 20


@pytest.mark.slow
def test_distributed_through_the_api_equals_inproc(run_ids):
    sc = zflock.load("paper-case-3", duration_s=0.3, dt_s=0.01)
    with zflock.run(sc, mode="distributed", run_id=run_ids("api")) as dist, zflock.run(sc) as ref:
        assert dist.ok, dist.error
        assert dist.mode == "distributed" and dist.summary["rounds"] == 30
        _same_arrays(dist.arrays, ref.arrays)
        assert (dist.run_dir / "logs" / "events.log").is_file()


def test_a_run_that_would_not_fit_on_the_disk_is_refused_before_it_starts(tmp_path):
    """``--duration 1e9`` would write tens of terabytes: refused with the figures, nothing
    created (it used to start, and fill the disk for as long as it was let run)."""
    from orchestrator.run.runner import planned_bytes

    sc = zflock.load("paper-case-3", duration_s=1e9)
    with pytest.raises(zflock.CliError, match=r"^out = .*does not fit.*log_every=M.*rerun='off'") as err:
        zflock.run(sc, out=tmp_path / "huge", rerun="save")
    assert "TB" in str(err.value) and "free on" in str(err.value)
    assert not (tmp_path / "huge").exists()
    out = zflock_cli("run", "paper-case-3", "--duration", "1e9", "--out", str(tmp_path / "cli"))
    assert out.returncode == 2 and "does not fit" in out.stderr and not (tmp_path / "cli").exists()
    assert f"--out {tmp_path / 'cli'}: " in out.stderr and "--log-every M" in out.stderr, out.stderr  # the flags
    assert "--rerun off" in out.stderr and "--no-disk-check" in out.stderr and "log_every" not in out.stderr
    assert planned_bytes(sc, "off")["recording"] == 0 < planned_bytes(sc, "save")["recording"]


@pytest.mark.slow
def test_the_planned_bytes_are_of_the_size_a_run_writes(tmp_path):
    from orchestrator.run.runner import planned_bytes

    sc = zflock.load("swarm-16", duration_s=5.0)
    with zflock.run(sc, out=tmp_path / "r", rerun="save", figures=False) as result:
        assert result.ok
    store = sum(p.stat().st_size for p in (tmp_path / "r" / "store.zarr").rglob("*") if p.is_file())
    rrd = (tmp_path / "r" / "monitor.rrd").stat().st_size
    plan = planned_bytes(sc, "save")
    assert plan["store"] / 3 < store < plan["store"] * 3, (store, plan)
    assert plan["recording"] / 3 < rrd < plan["recording"] * 3, (rrd, plan)
