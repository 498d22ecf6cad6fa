"""What a run reports as it goes and at its end: plain progress lines when stdout is not a
terminal, the rounds loop's rate apart from start-up, and an events.log in the order things
happened with every process's leave."""
import io
import json
import os
import re

import pytest

from conftest import zflock
from orchestrator.run.progress import PLAIN_INTERVAL_S, RunProgress

PLAIN = re.compile(r"^round (\d+)/(\d+) \((\d+) %\)  t = [\d.]+ s  \d+ rounds/s  elapsed [\d.]+ s")
NOT_A_TERMINAL = {k: v for k, v in os.environ.items() if k not in ("FORCE_COLOR", "TTY_COMPATIBLE")}


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_plain_progress_every_tenth_or_every_interval():
    clock, out = Clock(), io.StringIO()
    p = RunProgress(1000, 0.01, True, stream=out, terminal=False, clock=clock)
    p.start("in-process run")
    for k in range(1, 1001):  # 1000 rounds in 70 s: one line per 10 % (every 7 s)
        clock.now = 0.07 * k
        p.update_rounds(k, 0.0)
    p.update_rounds(1000, 0.0, final=True)
    lines = out.getvalue().splitlines()
    assert lines[0] == "in-process run"
    done = [int(PLAIN.match(ln).group(1)) for ln in lines[1:]]
    assert done == list(range(100, 1001, 100)), lines
    assert "left ~" in lines[2] and "left" not in lines[-1]

    clock, out = Clock(), io.StringIO()
    p = RunProgress(1000, 0.01, True, stream=out, terminal=False, clock=clock)
    p.start("in-process run")
    for k in range(1, 1001):  # 1000 rounds in 10 s: a tenth each second, a line at most every 5 s
        clock.now = 0.01 * k
        p.update_rounds(k, 0.0)
    p.update_rounds(1000, 0.0, final=True)
    done = [int(PLAIN.match(ln).group(1)) for ln in out.getvalue().splitlines()[1:]]
    assert done == [500, 1000], done

    clock, out = Clock(), io.StringIO()
    p = RunProgress(100_000, 0.01, True, stream=out, terminal=False, clock=clock)
    for k in range(1, 3101):  # a slow run: 3100 rounds in 62 s, far from 10 %: a line each interval
        clock.now = 0.02 * k
        p.update_rounds(k, 0.0)
    times = [float(re.search(r"elapsed ([\d.]+) s", ln).group(1)) for ln in out.getvalue().splitlines()]
    assert len(times) == 7 and all(abs(b - a - PLAIN_INTERVAL_S) < 0.05 for a, b in zip(times[1:], times[2:])), times


def test_disabled_progress_prints_nothing():
    out = io.StringIO()
    p = RunProgress(10, 0.1, False, stream=out, terminal=False)
    p.start("x")
    p.update_rounds(10, 0.0, final=True)
    assert out.getvalue() == ""


@pytest.mark.slow
def test_inprocess_run_off_a_terminal_prints_plain_progress_and_the_loop_rate(tmp_path):
    out = tmp_path / "run"
    r = zflock("run", "paper-case-3", "--inproc", "--rerun", "off", "--no-figures", "--duration", "3",
               "--out", str(out), env=NOT_A_TERMINAL)
    assert r.returncode == 0, r.stderr
    rounds = [PLAIN.match(ln) for ln in r.stdout.splitlines() if PLAIN.match(ln)]
    assert rounds and rounds[-1].group(1) == rounds[-1].group(2) == "300" and "━" not in r.stdout
    s = json.loads((out / "summary.json").read_text())
    assert 0 < s["loop_s"] < s["wall_s"] and 0 <= s["startup_s"] < s["wall_s"]
    assert s["rounds_per_s"] == s["rounds"] / s["loop_s"]


@pytest.mark.slow
def test_distributed_run_reports_the_loop_rate_progress_and_every_leave(tmp_path, run_ids):
    out = tmp_path / "run"
    r = zflock("run", "paper-case-3", "--rerun", "off", "--no-figures", "--duration", "2", "--out", str(out),
               "--run-id", run_ids("report"), env=NOT_A_TERMINAL)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0] == "starting 6 processes" and any(re.match(r"all 6 processes ready after", ln) for ln in lines)
    last = [PLAIN.match(ln) for ln in lines if PLAIN.match(ln)][-1]
    assert last.group(1) == last.group(2) == "200"

    s = json.loads((out / "summary.json").read_text())
    report = json.loads((out / "logs" / "distributed.json").read_text())
    assert s["loop_s"] == report["loop_s"]  # the plant's own timing of its rounds loop
    assert 0 < report["warm_loop_s"] < report["loop_s"]  # ... and of it after the floor's warm-up (zflock bench)
    assert s["rounds_per_s"] == s["rounds"] / report["loop_s"]
    assert s["startup_s"] >= report["startup_s"] and s["wall_s"] > s["startup_s"] + s["loop_s"]

    events = (out / "logs" / "events.log").read_text().splitlines()
    text = [ln.split(" ", 1)[1] for ln in events]  # without the clock
    ready = next(i for i, ln in enumerate(text)
                 if ln.startswith("[plant] info: all 6 processes and the orchestrator ready"))
    # the console and the log count the same processes
    console_n = next(m.group(1) for ln in lines if (m := re.match(r"all (\d+) processes ready after", ln)))
    log_n = re.match(r"\[plant\] info: all (\d+) processes", text[ready]).group(1)
    assert console_n == log_n == "6", (console_n, log_n)
    assert text.index("[plant] info: joined the run (liveliness token declared)") < ready
    names = ["plant", "leader"] + [f"agent-{i}" for i in range(1, 5)]
    for name in names:
        assert text.count(f"[{name}] info: joined the run (liveliness token declared)") == 1, (name, events)
        assert text.count(f"[{name}] info: left the run (liveliness token gone)") == 1, (name, events)
    assert not [ln for ln in text if "warning" in ln or "error" in ln], events
