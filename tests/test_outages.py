"""Lost followers: ``runtime.on_follower_loss`` = abort | drift | restart.

A follower killed (kill −9) or frozen (SIGSTOP past ``runtime.round_timeout_s``) under
"drift" is lost from the round it stopped answering: the run goes on to exit 0 with status
"ok_with_faults", its spacecraft integrated with u = 0, the outage in summary.json; under
"restart" a new process rejoins with a fresh controller and answers rounds; a frozen one
that wakes up cannot disturb later rounds (its answers are dropped and counted).  And the
in-process run replaying the outage schedule gives the distributed run's numbers bit for
bit, so a faulted run stays reproducible."""
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, make_scenario
from distributed_helpers import StartedByHand, distributed_run
from zflock.analysis.compare import compare_runs
from orchestrator.run.inproc import iter_rounds
from zflock.store import RunLogWriter, open_run, read_records
from orchestrator.run.runner import make_meta
from zflock.core.outages import OutageError, OutageSchedule, OutageTracker, load_schedule
from zflock.core.scenario import ScenarioError
from zflock.net.transport import ZenohOptions, free_port, loopback


def _scenario(policy: str, duration_s: float = 20.0, extra=()):
    return make_scenario("paper-case-1", [f"scenario.duration_s={duration_s}", f"runtime.on_follower_loss='{policy}'",
                                          "runtime.round_timeout_s=1.0", "runtime.restart_backoff_s=0.2", *extra])


def _answered(recs) -> np.ndarray:
    return np.stack([np.asarray(r["answered"]) for r in recs if not r["final"]])


def _replay(sc, outages, run_dir: Path) -> Path:
    run_dir.mkdir(parents=True, exist_ok=True)
    writer = RunLogWriter(run_dir, make_meta(sc, "inproc", "replay"))
    for rec in iter_rounds(sc, outages=OutageSchedule(outages, sc.n_followers, sc.rounds)):
        writer.write(rec)
    writer.close()
    return run_dir


def _killer(name: str, after_rounds: int, sig=signal.SIGKILL):
    """An ``on_round`` callback that sends ``sig`` to process ``name`` once ``after_rounds``
    rounds are logged; remembers the pid and the rounds logged then."""
    done = {}

    def on_round(run, rounds_logged):
        if rounds_logged >= after_rounds and not done:
            done["pid"], done["logged"] = run.children[name].pid, rounds_logged
            os.kill(done["pid"], sig)

    on_round.done = done
    return on_round


# ----------------------------------------------------------------------------- the scenario fields


@pytest.mark.parametrize("field,value", [("on_follower_loss", "'explode'"), ("on_follower_loss", "1"),
                                         ("restart_attempts", "-1"), ("restart_attempts", "1.5"),
                                         ("restart_backoff_s", "-0.1"), ("round_timeout_s", "0")])
def test_a_bad_runtime_field_fails_naming_it(field, value):
    with pytest.raises(ScenarioError) as exc:
        make_scenario("paper-case-1", [f"runtime.{field}={value}"])
    assert exc.value.field == f"runtime.{field}"


def test_a_bad_runtime_field_is_one_line_with_status_2(tmp_path):
    p = subprocess.run([sys.executable, "-m", "orchestrator", "run", "paper-case-1", "--inproc", "--quiet",
                        "--set", "runtime.on_follower_loss='explode'", "--out", str(tmp_path / "r")],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert "runtime.on_follower_loss" in p.stderr and "explode" in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "r").exists()


def test_abort_is_the_default_and_logs_todays_records(tmp_path):
    sc, explicit = make_scenario("paper-case-1", ["scenario.duration_s=1"]), _scenario("abort", 1.0)
    assert sc.runtime.on_follower_loss == "abort" and sc.runtime.restart_attempts == 3
    a, b = list(iter_rounds(sc)), list(iter_rounds(explicit))
    assert all("answered" not in r for r in a + b)
    assert all(np.array_equal(x["q"], y["q"]) and np.array_equal(x.get("u", 0), y.get("u", 0)) for x, y in zip(a, b))
    drift = list(iter_rounds(_scenario("drift", 1.0)))
    assert all(r["answered"].all() for r in drift[:-1])  # drift without a loss: the same numbers, and the flags
    assert all(np.array_equal(x["q"], y["q"]) for x, y in zip(a, drift))


# ----------------------------------------------------------------------------- the schedule and its replay


def test_outage_schedules_are_checked_and_read_from_a_summary(tmp_path):
    with pytest.raises(OutageError, match="followers 1..4"):
        OutageSchedule([{"follower": 5, "from_round": 3, "to_round": None}], 4)
    with pytest.raises(OutageError, match="overlap"):
        OutageSchedule([{"follower": 1, "from_round": 3, "to_round": None},
                        {"follower": 1, "from_round": 9, "to_round": 12}], 4)
    with pytest.raises(OutageError, match="to_round"):
        OutageSchedule([{"follower": 1, "from_round": 3, "to_round": 3}], 4)
    (tmp_path / "summary.json").write_text(json.dumps({"faults": {"outages": [
        {"follower": 2, "from_round": 5, "to_round": 9}]}}))
    assert load_schedule(tmp_path, 4).as_list() == [{"follower": 2, "from_round": 5, "to_round": 9}]
    (tmp_path / "x.json").write_text(json.dumps({"status": "ok"}))
    with pytest.raises(OutageError, match="no faults.outages"):
        load_schedule(tmp_path / "x.json", 4)
    t = OutageTracker(3)
    for k, a in enumerate([[1, 1, 1], [1, 0, 1], [1, 0, 0], [1, 1, 0], [1, 1, 1], [1, 0, 1]]):
        t.feed(k, np.array(a, dtype=bool))
    assert t.outages == [{"follower": 2, "from_round": 1, "to_round": 3}, {"follower": 3, "from_round": 2,
                                                                           "to_round": 4},
                         {"follower": 2, "from_round": 5, "to_round": None}]


def test_replay_integrates_a_lost_follower_with_zero_input_and_restarts_its_controller():
    sc = _scenario("restart", 2.0)
    outages = [{"follower": 2, "from_round": 20, "to_round": 50}]
    recs = list(iter_rounds(sc, outages=OutageSchedule(outages, sc.n_followers)))
    plain = list(iter_rounds(sc))
    ans = _answered(recs)
    assert ans[:20].all() and not ans[20:50, 1].any() and ans[50:].all() and ans[20:50, [0, 2, 3]].all()
    assert all(np.array_equal(r["u"], p["u"]) for r, p in zip(recs[:20], plain[:20]))
    assert all(not np.asarray(r["u"])[1].any() for r in recs[20:50])  # u = 0 while lost
    assert all(np.array_equal(r["theta_hat"][1], recs[19]["theta_hat"][1]) for r in recs[20:50])  # held
    # the true state goes on: the plant integrates u = 0 (a free drift in this model)
    from plant.dynamics import plant_params_from_scenario, plant_step
    from zflock.core.types import PlantState

    r20, r21 = recs[20], recs[21]
    st = PlantState(round=20, t=r20["t"], q=np.asarray(r20["q"]), qd=np.asarray(r20["qd"]))
    nxt = plant_step(st, np.asarray(r20["u"]), plant_params_from_scenario(sc))
    assert np.array_equal(nxt.q, r21["q"]) and not np.array_equal(r21["q"][1], r20["q"][1])
    # the controller that rejoins at round 50 is fresh: v = v0, θ̂ = θ̂0 (its own round 0)
    assert np.array_equal(recs[50]["v"][1], sc.follower(2).v0_m_s) and np.array_equal(recs[50]["theta_hat"][1],
                                                                                     sc.follower(2).theta_hat0)
    assert np.asarray(recs[50]["u"])[1].any()


# ----------------------------------------------------------------------------- processes


@pytest.mark.slow
def test_kill_9_under_drift_finishes_ok_with_faults_and_replays_bit_for_bit(tmp_path, run_ids):
    """The user's path: ``zflock run`` with ``--set runtime.on_follower_loss=drift``, agent-2
    killed mid-run → exit 0, "ok_with_faults", the outage from the first round it did not
    answer; then ``zflock run RUN/scenario.toml --inproc --outages RUN`` gives every number
    of the distributed run bit for bit."""
    from test_failures import pid_of, start_cli_run, wait_for_rounds

    rid, run_dir = run_ids("drift"), tmp_path / "run"
    proc = start_cli_run(run_dir, rid, "--duration", "60", "--set", "runtime.on_follower_loss='drift'")
    try:
        wait_for_rounds(run_dir, proc, 30)
        logged = open_run(run_dir).rounds
        os.kill(pid_of(run_dir, "agent-2"), signal.SIGKILL)
        out, err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, err
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "ok_with_faults" and summary["error"] is None
    (outage,) = summary["faults"]["outages"]
    k = outage["from_round"]
    assert outage["follower"] == 2 and outage["to_round"] is None and k >= logged
    recs = read_records(run_dir)
    assert len(recs) == summary["rounds_planned"] + 1
    ans = _answered(recs)
    assert ans[:k].all() and not ans[k:, 1].any() and ans[:, [0, 2, 3]].all()
    u2 = np.stack([np.asarray(r["u"])[1] for r in recs[:-1]])
    assert u2[:k].any(axis=1).all() and not u2[k:].any()  # its answers until k, then u = 0
    q2 = np.stack([np.asarray(r["q"])[1] for r in recs])
    assert (np.abs(np.diff(q2[k:], axis=0)).sum(axis=1) > 0).all()  # still integrated: it moves
    report = json.loads((run_dir / "logs" / "distributed.json").read_text())
    assert report["exit_codes"]["agent-2"] == -signal.SIGKILL and report["outages"] == summary["faults"]["outages"]
    assert "agent-2 lost from round" in (run_dir / "logs" / "events.log").read_text()
    replay = tmp_path / "replay"
    p = subprocess.run([sys.executable, "-m", "orchestrator", "run", str(run_dir / "scenario.toml"), "--inproc",
                        "--quiet", "--no-figures", "--rerun", "off", "--outages", str(run_dir), "--out", str(replay)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    again = json.loads((replay / "summary.json").read_text())
    assert again["status"] == "ok_with_faults" and again["faults"]["outages"] == summary["faults"]["outages"]
    assert not compare_runs(run_dir, replay).differs(0.0)  # every stored number, bit for bit
    assert again["final_velocity_error"] == summary["final_velocity_error"]


@pytest.mark.slow
def test_a_follower_killed_while_a_paced_plant_waits_between_rounds_is_the_abort_it_names(tmp_path, run_ids):
    """At a slow pace the plant spends most of its time between rounds, the last round
    logged and the next not started: a follower lost then is that next round's abort, and
    the orchestrator takes it as the plant's (an abort dated to a round already logged is
    what a forger would send, and was refuted: "plant exited unexpectedly")."""
    sc = _scenario("abort", 20.0)
    killer = _killer("agent-3", 10)
    res = distributed_run(sc, tmp_path / "run", run_ids("pacedabort"), on_round=killer, pace=0.25)
    assert killer.done
    assert res.failed_process == "agent-3" and "agent-3 exited" in res.error, res.error
    assert res.integrity["refuted_end_events"] == [], res.integrity


def test_kill_9_under_restart_rejoins_and_answers_rounds(tmp_path, run_ids):
    sc = _scenario("restart", 60.0)  # 3000 rounds: the restart (≈ 0.2 s back-off + start-up) comes well before the end
    killer = _killer("agent-2", 30)
    res = distributed_run(sc, tmp_path / "run", run_ids("restart"), on_round=killer)
    assert killer.done and res.error is None, res.error
    (outage,) = res.outages
    k, k2 = outage["from_round"], outage["to_round"]
    assert outage["follower"] == 2 and k2 is not None and k < k2 < sc.rounds
    assert res.restarts == {"agent-2": 1} and res.exit_codes["agent-2"] == 0  # the new process ran to the end
    recs = read_records(tmp_path / "run")
    ans = _answered(recs)
    assert not ans[k:k2, 1].any() and ans[k2:].all() and ans[:k].all()
    u2 = np.stack([np.asarray(r["u"])[1] for r in recs[:-1]])
    assert not u2[k:k2].any() and u2[k2:].any(axis=1).all()  # the rejoined controller answers every round
    assert np.array_equal(recs[k2]["v"][1], sc.follower(2).v0_m_s)  # fresh
    events = (tmp_path / "run" / "logs" / "events.log").read_text()
    assert f"agent-2 rejoined: it answers from round {k2}" in events and "started agent-2 again" in events
    assert (tmp_path / "run" / "logs" / "agent-2.0.err").exists()  # the killed process's log, kept
    ref = _replay(sc, res.outages, tmp_path / "ref")
    assert not compare_runs(tmp_path / "run", ref).differs(0.0)


@pytest.mark.slow
def test_sigstop_past_the_round_timeout_under_drift_and_sigcont_after(tmp_path, run_ids):
    """agent-3 frozen past runtime.round_timeout_s: lost from the round it did not answer;
    woken 200 logged rounds later (rounds go on only once it is lost, so it is lost by
    then, and the run has 1000 rounds more) it answers that round late (dropped, counted)
    and is stopped — every later round is exactly the in-process replay's."""
    sc = _scenario("drift", 30.0, extra=["runtime.round_timeout_s=0.5"])
    frozen = {}

    def freeze(run, rounds_logged):
        if rounds_logged >= 20 and not frozen:
            frozen["pid"], frozen["at"] = run.children["agent-3"].pid, rounds_logged
            os.kill(frozen["pid"], signal.SIGSTOP)
        elif frozen and "woken" not in frozen and rounds_logged >= frozen["at"] + 200:
            frozen["woken"] = rounds_logged
            os.kill(frozen["pid"], signal.SIGCONT)

    try:
        res = distributed_run(sc, tmp_path / "run", run_ids("stop"), on_round=freeze)
    finally:
        if frozen:
            try:
                os.kill(frozen["pid"], signal.SIGCONT)
            except ProcessLookupError:
                pass
    assert frozen.get("woken", sc.rounds) < sc.rounds - 1000, frozen  # woken well before the end
    assert frozen and res.error is None, res.error
    (outage,) = res.outages
    assert outage["follower"] == 3 and outage["to_round"] is None
    assert res.late_answers[2] >= 1 and res.late_answers[:2] == [0, 0] and res.late_answers[3] == 0
    k = outage["from_round"]
    recs = read_records(tmp_path / "run")
    assert len(recs) == sc.rounds + 1
    ans = _answered(recs)
    assert ans[:k].all() and not ans[k:, 2].any()
    assert "did not answer round" in (tmp_path / "run" / "logs" / "events.log").read_text()
    ref = _replay(sc, res.outages, tmp_path / "ref")
    assert not compare_runs(tmp_path / "run", ref).differs(0.0)


def _armed_agent(argv: list[str], go: Path, err: Path) -> subprocess.Popen:
    """``zflock agent ARGV`` as started by hand, its imports done ahead: it waits for the
    file ``go`` and then runs (the CLI's own ``main``), so it joins within a few Zenoh
    round trips of being asked however loaded the machine is."""
    code = ("import pathlib, sys, time\n"
            "import numpy, zenoh\n"
            "import agent.process, orchestrator.cli\n"
            f"go = pathlib.Path({str(go)!r})\n"
            "while not go.exists():\n"
            "    time.sleep(0.01)\n"
            f"sys.exit(orchestrator.cli.main({argv!r}))\n")
    return subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=open(err, "wb"), start_new_session=True)


def _stop(proc) -> None:
    if proc is not None and proc.poll() is None:
        proc.kill()
        proc.wait()


@pytest.mark.slow
def test_a_follower_started_by_hand_with_rejoin_takes_the_place_of_a_lost_one(tmp_path, run_ids):
    """``zflock agent --rejoin`` (as on another host) for agent-2, killed under "drift":
    the plant takes it back at a round boundary and it answers until the end."""
    sc = _scenario("drift", 60.0)
    rid, run_dir = run_ids("rejoin"), tmp_path / "run"
    p_port, o_port = free_port(), free_port()
    go = tmp_path / "go"
    hand = _armed_agent(["agent", "--id", "2", "--rejoin", "--run", rid, "--scenario", str(run_dir / "scenario.toml"),
                         "--security", "off", "--connect", loopback(p_port, "tcp"),
                         "--connect", loopback(o_port, "tcp")], go, tmp_path / "hand.err")

    def kill_then_rejoin(run, rounds_logged):
        if rounds_logged >= 30 and not go.exists():
            os.kill(run.children["agent-2"].pid, signal.SIGKILL)
            go.touch()

    try:
        res = distributed_run(sc, run_dir, rid, on_round=kill_then_rejoin, security=False,
                              plant_listen=[loopback(p_port, "tcp")],
                              opts=ZenohOptions(listen=(loopback(o_port, "tcp"),)))
        assert go.exists() and hand.wait(timeout=20) == 0, (tmp_path / "hand.err").read_text()
    finally:
        _stop(hand)
    assert res.error is None, res.error
    (outage,) = res.outages
    assert outage["follower"] == 2 and outage["to_round"] is not None and res.restarts == {}
    ref = _replay(sc, res.outages, tmp_path / "ref")
    assert not compare_runs(run_dir, ref).differs(0.0)


def test_the_verdict_takes_the_outages_from_the_telemetry_and_rejects_a_different_claim(tmp_path):
    """A drift run is ok only with every round and the final record logged (as any run) and
    the plant's claimed outages equal to those its telemetry shows."""
    from orchestrator.run.distributed import DistributedRun
    from zflock.net import wire

    sc = _scenario("drift", 0.2)
    shown = [{"follower": 2, "from_round": 4, "to_round": None}]

    def verdict(claimed, total, final=True, also_3=False):
        run = DistributedRun(sc, tmp_path, "zt-verdict", {})
        run.telemetry.rounds_logged, run.telemetry.final_logged = sc.rounds, final
        for k in range(sc.rounds):
            run.telemetry.outage_tracker.feed(k, np.array([True, k < 4, k < 4 or not also_3, True]))
        ended = wire.Event("finished", "info", "done", "plant", sc.rounds,
                           stats={"rounds": sc.rounds, "outages": claimed, "outages_total": total})
        return run._verdict(None, ended), run.result.outages

    assert verdict(shown, 1) == (None, shown)
    error, _ = verdict([], 0)  # an outage the plant did not report
    assert error is not None and "outages" in error
    error, _ = verdict([{"follower": 2, "from_round": 5, "to_round": None}], 1)
    assert error is not None and "telemetry shows" in error
    error, _ = verdict(shown, 1, final=False)  # a 'finished' without the final record stays a failure
    assert error is not None and "no final record" in error
    # two lost in one round (a host lost with both): the plant lists them as it lost them
    both = [{"follower": 3, "from_round": 4, "to_round": None}, shown[0]]
    assert verdict(both, 2, also_3=True)[0] is None
    assert verdict(both[:1], 2, also_3=True)[0] is None  # (the plant's list cut short: its first ones)
    assert verdict([both[0], {**shown[0], "from_round": 5}], 2, also_3=True)[0] is not None


@pytest.mark.parametrize("extra,says", [(["--outages", "nowhere"], "in-process run (--inproc)"),
                                        (["--inproc", "--outages", "nowhere"], "cannot read it")])
def test_outages_option_errors_are_one_line(tmp_path, extra, says):
    p = subprocess.run([sys.executable, "-m", "orchestrator", "run", "paper-case-1", "--quiet", "--out",
                        str(tmp_path / "r"), *extra], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and says in p.stderr, p.stderr
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
def test_restarts_are_bounded_per_follower(tmp_path, run_ids):
    """runtime.restart_attempts = 1: agent-2 killed, restarted, rejoins; killed again, it is
    not restarted and drifts to the end (the run still completes).  The second kill waits
    for the telemetry to show the rejoin (a fixed number of rounds after the first kill
    was sometimes shorter than the restart under load, which then killed the restarted
    follower before it had rejoined)."""
    sc = _scenario("restart", 90.0, extra=["runtime.restart_attempts=1"])
    kills: list = []

    def rejoined(run) -> bool:
        seen = run.telemetry.outage_tracker.outages
        return bool(seen) and seen[0]["to_round"] is not None

    def on_round(run, rounds_logged):
        child = run.children["agent-2"]
        if not kills and rounds_logged >= 30:
            kills.append((child.pid, rounds_logged))
            os.kill(child.pid, signal.SIGKILL)
        elif len(kills) == 1 and child.pid != kills[0][0] and rejoined(run) and rounds_logged >= kills[0][1] + 100:
            kills.append((child.pid, rounds_logged))
            os.kill(child.pid, signal.SIGKILL)

    res = distributed_run(sc, tmp_path / "run", run_ids("bounded"), on_round=on_round)
    assert len(kills) == 2 and res.error is None, (kills, res.error)
    first, second = res.outages
    assert first["follower"] == second["follower"] == 2 and first["to_round"] is not None
    assert second["from_round"] > first["to_round"] and second["to_round"] is None
    assert res.restarts == {"agent-2": 1}
    assert "not restarted (1 of runtime.restart_attempts = 1 restarts used)" in \
        (tmp_path / "run" / "logs" / "events.log").read_text()
    assert not compare_runs(tmp_path / "run", _replay(sc, res.outages, tmp_path / "ref")).differs(0.0)


@pytest.mark.slow
def test_an_external_follower_rejoins_by_hand_with_its_certificate_bundle(tmp_path, run_ids):
    """Secured (mutual TLS, access control): agent-2 runs by hand (``--external agent-2``,
    its bundle); killed, it is started again by hand with ``--rejoin`` and the same bundle,
    and the plant takes it back."""
    sc = _scenario("drift", 60.0)
    rid, run_dir = run_ids("extrejoin"), tmp_path / "run"
    run_dir.mkdir()
    p_port, o_port = free_port(), free_port()
    bundle = tmp_path / "bundles" / "agent-2"
    argv = ["agent", "--id", "2", "--run", rid, "--scenario", str(run_dir / "scenario.toml"),
            "--connect", loopback(p_port, "tls"), "--connect", loopback(o_port, "tls"), "--tls-dir", str(bundle)]
    first = StartedByHand([sys.executable, "-m", "orchestrator", *argv], bundle / "agent-2.key",
                          tmp_path / "first.err", cwd=ROOT)
    go = tmp_path / "go"
    again = _armed_agent([*argv, "--rejoin"], go, tmp_path / "again.err")

    def on_round(run, rounds_logged):
        if rounds_logged >= 30 and not go.exists():
            first.proc.kill()
            go.touch()

    try:
        res = distributed_run(sc, run_dir, rid, external=["agent-2"], plant_listen=[loopback(p_port, "tls")],
                              opts=ZenohOptions(listen=(loopback(o_port, "tls"),)), bundles=tmp_path / "bundles",
                              on_round=on_round)
        assert go.exists() and again.wait(timeout=20) == 0, (tmp_path / "again.err").read_text()
    finally:
        first.kill()
        _stop(again)
    assert res.error is None, res.error
    (outage,) = res.outages
    assert outage["follower"] == 2 and outage["to_round"] is not None and res.restarts == {}
    assert not compare_runs(run_dir, _replay(sc, res.outages, tmp_path / "ref")).differs(0.0)


def test_the_monitor_shows_who_is_lost(tmp_path):
    """The followers × time strip: follower 2's lane says "lost" from round 10 and "ok"
    again from round 25 (the replayed schedule, from the records' 'answered' flags); a run
    that aborts on a loss has no strip."""
    pytest.importorskip("pyarrow")
    from conftest_viewer import rrd_rows
    from test_monitor import _column

    from orchestrator.run.inproc import iter_rounds
    from orchestrator.monitor import Monitor
    from orchestrator.run.runner import make_meta
    from zflock.core.outages import OutageSchedule

    sc = make_scenario("paper-case-3", ["scenario.duration_s=0.4", 'runtime.on_follower_loss="drift"'])
    schedule = OutageSchedule([{"follower": 2, "from_round": 10, "to_round": 25}], sc.n_followers, sc.rounds)
    recs = list(iter_rounds(sc, outages=schedule))
    with Monitor("save", tmp_path, make_meta(sc, "inproc", "lost"), flush_interval_s=0) as mon:
        for i in range(0, len(recs), 16):
            mon.log_records(recs[i:i + 16])
    ks, states = _column(mon.rrd_path, "/faults/state/F2", "StateChange:state")
    assert list(zip(ks, [s[0] for s in states])) == [(0, "ok"), (10, "lost"), (25, "ok")]
    ks, states = _column(mon.rrd_path, "/faults/state/F1", "StateChange:state")
    assert list(zip(ks, [s[0] for s in states])) == [(0, "ok")]  # a state is logged where it changes only
    assert "lost" in mon.status_text() and "15 follower-rounds lost" in mon.status_text()
    plain = make_scenario("paper-case-3", ["scenario.duration_s=0.1"])  # abort: no strip
    with Monitor("save", tmp_path / "plain", make_meta(plain, "inproc", "p"), flush_interval_s=0) as mon:
        mon.log_records(list(iter_rounds(plain)))
    assert not any(path.startswith("/faults") for path in rrd_rows(mon.rrd_path))
