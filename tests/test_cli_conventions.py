"""What a new user meets on the command line: a run directory is never reused silently,
user errors are one line with status 2, internal errors say where their traceback went,
Ctrl-C exits 130, --version, help that is whole, units in the tables."""
import errno
import json
import os
import re
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from conftest import ROOT, zflock
from orchestrator import cli
from zflock import api

QUICK = ("--inproc", "--quiet", "--rerun", "off", "--no-figures", "--duration", "0.5")
WIDE = dict(os.environ, COLUMNS="400")


def _snapshot(root: Path) -> dict:
    """Every file under ``root``: its bytes and its mtime."""
    return {str(p.relative_to(root)): (p.read_bytes(), p.stat().st_mtime_ns)
            for p in sorted(root.rglob("*")) if p.is_file()}


def _one_line_error(r, status=2) -> str:
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == status and len(lines) == 1 and "Traceback" not in r.stderr, (r.returncode, r.stderr)
    return lines[0]


# ----------------------------------------------------------------------------- --out


@pytest.mark.slow
def test_out_onto_an_earlier_run_is_refused_and_leaves_it_untouched(tmp_path):
    out = tmp_path / "run"
    assert zflock("run", "paper-case-3", *QUICK, "--out", str(out)).returncode == 0
    (out / "replay.rrd").write_bytes(b"an earlier replay")
    (out / "logs").mkdir(exist_ok=True)
    (out / "logs" / "events.log").write_text("the earlier run's events\n")
    before = _snapshot(out)
    time.sleep(0.01)  # an mtime written now would differ
    line = _one_line_error(zflock("run", "paper-case-1", *QUICK, "--out", str(out)))
    assert str(out) in line and "already holds a run" in line and "--overwrite" in line
    assert _snapshot(out) == before


@pytest.mark.slow
def test_overwrite_replaces_the_earlier_run_whole(tmp_path):
    out = tmp_path / "run"
    assert zflock("run", "paper-case-3", *QUICK, "--out", str(out), "--run-id", "first").returncode == 0
    (out / "replay.rrd").write_bytes(b"stale")
    (out / "logs").mkdir(exist_ok=True)
    (out / "logs" / "events.log").write_text("stale events\n")
    r = zflock("run", "paper-case-1", *QUICK, "--out", str(out), "--run-id", "second", "--overwrite")
    assert r.returncode == 0, r.stderr
    assert not (out / "replay.rrd").exists() and not (out / "logs" / "events.log").exists()
    assert json.loads((out / "meta.json").read_text())["run_id"] == "second"
    assert json.loads((out / "summary.json").read_text())["scenario"] == "paper-case-1"
    assert sorted(p.name for p in out.iterdir()) == sorted(["store.zarr", "meta.json", "scenario.toml", "summary.json",
                                                            "logs"])
    assert [p.name for p in (out / "logs").iterdir()] == ["health.jsonl"]  # the new run's own, nothing else


@pytest.mark.slow
def test_a_non_empty_directory_that_holds_no_run_is_never_emptied(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("my own file")
    for extra in ((), ("--overwrite",)):
        line = _one_line_error(zflock("run", "paper-case-3", *QUICK, "--out", str(out), *extra))
        assert str(out) in line and "holds no run" in line
    assert [p.name for p in out.iterdir()] == ["notes.txt"]
    empty = tmp_path / "empty"
    empty.mkdir()
    assert zflock("run", "paper-case-3", *QUICK, "--out", str(empty)).returncode == 0


# ----------------------------------------------------------------------------- one-line errors


@pytest.mark.slow
def test_user_errors_are_one_line_with_status_2(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    run = ("run", "paper-case-3", *QUICK, "--out")
    no_meta = tmp_path / "no-meta"
    no_meta.mkdir()
    (no_meta / "store.zarr").mkdir()
    cases = [
        ((*run, str(afile / "run")), str(afile / "run")),  # under a regular file
        ((*run, str(afile)), str(afile)),  # a regular file
        ((*run, "/proc/zflock-test/run"), "/proc/zflock-test/run"),
        ((*run, "/sys/zflock-test"), "/sys/zflock-test"),
        (("view", str(no_meta)), "meta.json"),
        (("view", str(tmp_path / "nowhere")), "nowhere"),
        (("view", str(no_meta), "--rerun", "off"), "--rerun off"),
        ((*run, str(tmp_path / "rid"), "--run-id", "bad/id"), "--run-id"),  # in-process too: it names the directory
    ]
    for args, needle in cases:
        line = _one_line_error(zflock(*args))
        assert needle in line, (args, line)


def test_a_full_disk_is_one_line(tmp_path, monkeypatch, capsys):
    from zflock import store as runlog

    def full(self, rec):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(tmp_path / "run" / "store.zarr" / "q" / "0.0.0"))

    monkeypatch.setattr(runlog.RunLogWriter, "write", full)
    status = cli.main(["run", "paper-case-3", *QUICK, "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and "No space left on device" in err[0] and "store.zarr" in err[0], err


def test_an_internal_error_is_one_line_naming_its_traceback(tmp_path, monkeypatch, capsys):
    def bug(*_a, **_k):
        raise ZeroDivisionError("a bug\nover two lines")

    monkeypatch.setattr(api, "run_inproc_to_dir", bug)
    out = tmp_path / "run"
    status = cli.main(["run", "paper-case-3", *QUICK, "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == cli.EXIT_INTERNAL and len(err) == 1, err
    assert "internal error" in err[0] and "ZeroDivisionError: a bug over two lines" in err[0]
    trace = out / "logs" / "traceback.txt"
    assert f"traceback in {trace}" in err[0]
    assert "Traceback (most recent call last)" in trace.read_text() and "ZeroDivisionError" in trace.read_text()

    import zflock.analysis.metrics

    monkeypatch.setattr(zflock.analysis.metrics, "graph_check", bug)  # no run directory: a temporary file
    status = cli.main(["check", "paper-case-3"])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == cli.EXIT_INTERNAL and len(err) == 1
    path = Path(re.search(r"traceback in (\S+)\)", err[0]).group(1))
    try:
        assert "ZeroDivisionError" in path.read_text()
    finally:
        path.unlink()


# ----------------------------------------------------------------------------- conventions


def _rounds_stored(run_dir) -> int:
    from zflock.store import StoreError, open_run

    try:
        return open_run(run_dir).rounds
    except StoreError:  # not created yet
        return 0


@pytest.mark.slow
def test_ctrl_c_on_an_inprocess_run_exits_130_and_keeps_its_rounds(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "orchestrator", "run", "paper-case-3", "--inproc", "--quiet", "--rerun", "off",
           "--out", str(out)]
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while _rounds_stored(out) < 2000:
            assert time.monotonic() < deadline and p.poll() is None, p.communicate()
            time.sleep(0.05)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err
    assert "interrupted by SIGINT" in err and "Traceback" not in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["rounds"] > 0
    assert "figures" not in summary  # Ctrl-C means stop now: no seconds spent on figures


def test_version_matches_the_package():
    r = zflock("--version")
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert r.returncode == 0 and r.stdout.strip() == f"zflock {version}"


def test_help_is_whole_and_names_the_real_files():
    run = " ".join(zflock("run", "--help", env=WIDE).stdout.split())
    assert "monitor.rrd" in run and "run.rrd" not in run.replace("monitor.rrd", "")
    zc = run.split("--zenoh-config FILE", 2)[-1].split(" --", 1)[0].strip()
    assert zc.endswith(")") or zc.endswith("."), zc  # the sentence is finished
    assert "process's Zenoh configuration" in zc
    for command in ("compare", "view"):
        text = zflock(command, "--help", env=WIDE).stdout
        positional = text.split("positional arguments:")[1].split("options:")[0]
        for line in (ln for ln in positional.splitlines() if ln.strip()):
            assert len(line.split()) > 1, (command, line)  # every argument has its help


def test_tables_show_their_units():
    text = zflock("scenarios", env=WIDE).stdout
    assert "duration [s]" in text and "dt [s]" in text and "paper-case-1" in text
    row = {"followers": 4, "mode": "zenoh-floor", "security": "on", "rounds_per_s": 4000.0, "peak_rss_mb": 50.0}
    r = subprocess.run([sys.executable, "-c", f"from orchestrator.bench import print_table; print_table([{row!r}])"],
                       cwd=ROOT, env=WIDE, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "round [ms]" in r.stdout, r.stdout + r.stderr


def test_scenarios_are_readable_at_80_columns():
    """At 80 columns every line fits, no cell is cut short with an ellipsis, and each
    scenario's name and whole description are there (wrapped, the words kept whole)."""
    from zflock.core.scenario import load_scenario, scenario_names

    text = zflock("scenarios", env=dict(os.environ, COLUMNS="80")).stdout
    assert "…" not in text, text
    assert max(len(ln) for ln in text.splitlines()) <= 80, text
    assert "duration [s]" in text and "dt [s]" in text
    words = text.split()
    for name in scenario_names():
        assert name in words or f"{name}:" in words, name
        desc = load_scenario(name).description.split()
        assert any(words[i:i + len(desc)] == desc for i in range(len(words))), (name, text)


def test_a_duration_between_rounds_prints_what_runs(tmp_path):
    r = zflock("run", "paper-case-3", "--inproc", "--quiet", "--rerun", "off", "--no-figures", "--duration", "0.015",
               "--out", str(tmp_path / "run"), env=WIDE)
    assert r.returncode == 0, r.stderr
    assert "2 × dt 0.01 s = 0.02 s" in r.stdout
    assert "scenario.duration_s = 0.015 s is 1.5 rounds of dt = 0.01 s: the run is 2 rounds = 0.02 s" in r.stderr


@pytest.mark.slow
def test_a_run_that_cannot_start_leaves_no_run_directory(tmp_path):
    """A user error found after the directory was made (no display for the viewer, a busy
    port) must not leave a 'run' behind that the corrected command would be refused."""
    import socket

    from zflock.net.transport import loopback

    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    out = tmp_path / "run"
    line = _one_line_error(zflock("run", "paper-case-3", "--inproc", "--quiet", "--duration", "0.5", "--rerun", "spawn",
                                  "--out", str(out), env=env))
    assert line.count("--rerun spawn") == 1 and "display" in line
    assert not out.exists()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        line = _one_line_error(zflock("run", "paper-case-3", "--rerun", "off", "--quiet", "--duration", "0.1",
                                      "--out", str(out), "--listen", loopback(s.getsockname()[1], scheme="tls"),
                                      timeout=60))
    assert "address already in use" in line and not out.exists()
    assert zflock("run", "paper-case-3", *QUICK, "--out", str(out)).returncode == 0


@pytest.mark.slow
def test_serve_prints_the_summary_before_it_waits_and_does_not_time_the_wait(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "orchestrator", "run", "paper-case-3", "--inproc", "--quiet", "--no-figures",
           "--rerun", "serve", "--duration", "0.5", "--out", str(out)]
    t_start = time.monotonic()
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        before = []
        for line in p.stdout:
            if line.startswith("the run is over"):
                break
            before.append(line)
        time.sleep(1.5)  # the user looks at the viewer, then presses Ctrl-C
        t_sig = time.monotonic()
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err  # the run itself was complete
    assert any("status" in ln and "ok" in ln for ln in before), before  # the summary came first
    assert json.loads((out / "summary.json").read_text())["wall_s"] < t_sig - t_start - 1.4  # not the 1.5 s wait
