"""The command line, in subprocesses, as a user runs it."""
import json

import numpy as np
import pytest

from zflock.store import open_run

from conftest import zflock


def test_scenarios_lists_shipped():
    r = zflock("scenarios")
    assert r.returncode == 0
    for name in ("paper-case-1", "paper-case-2", "paper-case-3", "swarm-16"):
        assert name in r.stdout


@pytest.mark.slow
def test_check_reports_graph_and_theorem2_bound():
    r = zflock("check", "paper-case-2", "--json")
    assert r.returncode == 0, r.stderr
    chk = json.loads(r.stdout)
    assert chk["leader_reaches_all"] is True
    assert chk["edges_initial"] == [[0, 1], [1, 2], [1, 4], [2, 3], [3, 4]]
    # H(0) for the paper's layout: a 4-cycle plus the leader edge to follower 1
    H = np.array([[3, -1, 0, -1], [-1, 2, -1, 0], [0, -1, 2, -1], [-1, 0, -1, 2]], float)
    assert chk["lambda_min_H0"] == pytest.approx(np.linalg.eigvalsh(H).min(), rel=1e-12)
    sigma = 2 * 0.1 * 2 * np.pi / 60
    assert chk["theorem2_alpha_bound"] == pytest.approx(max(sigma, sigma / np.sqrt(chk["lambda_min_H0"])), rel=1e-6)
    assert chk["alpha_satisfies_theorem2"] is False  # the paper's α = 0.04 is below its own bound
    r = zflock("check", "paper-case-2")
    assert "does NOT satisfy" in r.stdout


@pytest.mark.slow
def test_run_inproc_writes_run_directory_and_records_overrides(tmp_path):
    out = tmp_path / "run"
    r = zflock("run", "paper-case-3", "--inproc", "--quiet", "--rerun", "off", "--duration", "3", "--dt", "0.02",
               "--set", "law.gamma1=0.01", "--out", str(out))
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    for key in ("scenario", "mode", "followers", "rounds", "dt", "duration_s", "final_velocity_error", "min_distance",
                "edges_initial", "edges_added", "edges_lost", "wall_s", "rounds_per_s"):
        assert key in summary, key
    assert summary["mode"] == "inproc" and summary["rounds"] == 150 and summary["dt"] == 0.02
    meta = json.loads((out / "meta.json").read_text())
    assert "law.gamma1=0.01" in meta["overrides"] and "scenario.duration_s=3.0" in meta["overrides"]
    assert "gamma1 = 0.01" in (out / "scenario.toml").read_text()
    run = open_run(out)
    assert run.complete and run.rounds == 150 and int(run.final["k"]) == 150
    assert run.array("q").shape == (150, 4, 3) and run.array("u").shape == (150, 4, 3)
    assert run.array("adjacency").shape == (150, 4, 5) and run.final["q"].shape == (4, 3)
    assert not (out / "log.msgpack").exists() and not (out / "arrays.npz").exists()  # one copy of the numbers


@pytest.mark.slow
@pytest.mark.parametrize("mode", [["--inproc"], []], ids=["inproc", "distributed"])
def test_a_run_without_out_is_kept_in_runs_run_id(tmp_path, mode):
    """The README's quick start, ``zflock run paper-case-3``, without ``--out``: the run
    stays in ./runs/<run id>/ (it used to go to a temporary directory that was removed when
    the command ended, the summary naming a directory that no longer existed)."""
    r = zflock("run", "paper-case-3", *mode, "--quiet", "--rerun", "off", "--no-figures", "--duration", "1",
               "--dt", "0.02", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert run_dir.name.startswith("paper-case-3-") and run_dir.name in r.stdout
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["rounds"] == 50 and summary["mode"] == ("inproc" if mode else "distributed")
    run = open_run(run_dir)
    assert run.complete and run.rounds == 50
    assert json.loads((run_dir / "meta.json").read_text())["run_id"] == run_dir.name


@pytest.mark.parametrize(
    "args,needle",
    [
        (("run", "paper-case-1", "--inproc", "--set", "law.gamma=-2"), "law.gamma"),
        (("run", "nope", "--inproc"), "nope"),
        (("check", "paper-case-1", "--set", "followers.9.theta=[1.0]"), "followers"),
        (("run", "paper-case-1", "--inproc", "--rerun", "sideways"), "--rerun"),
    ],
)
def test_bad_input_is_one_line_without_traceback(args, needle, tmp_path):
    r = zflock(*args, "--out", str(tmp_path / "x")) if args[0] == "run" else zflock(*args)
    assert r.returncode == 2
    assert needle in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_the_run_path_imports_no_matplotlib_until_figures_are_made():
    """matplotlib costs ≈ 0.4–0.8 s to import on the 2-core VM: ``zflock run --no-figures``,
    the bench and every role process start without it (figures.py is imported when a run
    writes its figures)."""
    import subprocess
    import sys

    code = ("import sys, orchestrator.cli, orchestrator.run.runner, orchestrator.run.distributed, "
            "orchestrator.run.inproc, orchestrator.bench, plant.process, agent.process, leader.process; "
            "print('matplotlib' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_a_run_and_a_bench_on_the_python_kernels_say_so_once(tmp_path):
    """With the Python forms of the kernels (ZFLOCK_KERNELS=python here; a tree whose
    kernels are not built the same), ``zflock run`` and ``zflock bench`` print one warning
    naming them; a run on the compiled kernels prints none."""
    import os

    from zflock.core import kernels

    slow = dict(os.environ, ZFLOCK_KERNELS="python")
    run = ("run", "paper-case-3", "--inproc", "--duration", "0.05", "--rerun", "off", "--no-figures", "--quiet")
    r = zflock(*run, "--out", str(tmp_path / "a"), env=slow)
    assert r.returncode == 0, r.stderr
    said = [ln for ln in r.stderr.splitlines() if "kernels are the Python forms" in ln]
    assert len(said) == 1 and said[0].startswith("zflock: warning:") and "ZFLOCK_KERNELS" in said[0], r.stderr
    b = zflock("bench", "--followers", "2", "--rounds", "20", "--modes", "inproc", env=slow)
    assert b.returncode == 0, b.stderr
    assert len([ln for ln in b.stderr.splitlines() if "kernels are the Python forms" in ln]) == 1, b.stderr
    if kernels.AVAILABLE:
        env = {k: v for k, v in os.environ.items() if k != "ZFLOCK_KERNELS"}
        r = zflock(*run, "--out", str(tmp_path / "b"), env=env)
        assert r.returncode == 0 and "kernels are the Python forms" not in r.stderr, r.stderr


def test_the_kernels_warning_says_how_to_build_them(monkeypatch, capsys):
    from orchestrator.cli.roles import warn_if_python_kernels
    from zflock.core import kernels

    monkeypatch.setattr(kernels, "AVAILABLE", False)
    monkeypatch.setattr(kernels, "STATUS", "Python forms: the compiled kernels are not built (No module named "
                                           "'zflock.core._kernels'); build them with `python -m pip install -e .`")
    warn_if_python_kernels()
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "the compiled kernels are not built" in err
    assert "python setup.py build_ext --inplace" in err and "pip install -e ." in err


def test_a_wire_codec_not_built_is_said_too(monkeypatch, capsys):
    """The core's kernels compiled but not the wire codec: the run is slower too, and says
    so; meta.json and the health samples record which half runs."""
    from orchestrator.cli.roles import warn_if_python_kernels
    from orchestrator.run.health import KERNELS_PARTLY, kernels_in_use
    from zflock.core import kernels
    from zflock.net import codec

    monkeypatch.setattr(kernels, "AVAILABLE", True)
    monkeypatch.setattr(codec, "AVAILABLE", False)
    monkeypatch.setattr(codec, "STATUS", "Python forms: the compiled wire codec is not built (No module named "
                                         "'zflock.net._codec'); build it with `python -m pip install -e .`")
    assert kernels_in_use() == KERNELS_PARTLY
    warn_if_python_kernels()
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "the wire codec is the Python forms" in err
    assert "the compiled wire codec is not built" in err and "pip install -e ." in err
