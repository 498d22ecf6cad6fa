"""Pace, pause and step: ``zflock run --pace X``, the keys on a terminal,
the plant's controls, and the health samples.

The pacer is checked on a fake clock; the wire's control message and health stats round
trip and refuse what they must; a paced run takes at least its simulated time / X and its
numbers are the unpaced run's bit for bit, in both modes; a pause longer than the round
timeout loses no one; only the run's own orchestrator may pause the plant; the keys are
sent through a real pseudo-terminal.
"""
from __future__ import annotations

import json
import math
import os
import re
import select
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

import pytest

from conftest import ROOT, make_scenario, zflock
from orchestrator.run.console import MAX_PACE, MIN_PACE, actions_for_key
from zflock.core.pacing import Pacer, PacingError, RoundTimes, check_pace, quantile
from zflock.net import wire


class Clock:
    def __init__(self, t: float = 100.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


# ----------------------------------------------------------------------------- the pacer


def test_an_unpaced_pacer_never_waits_and_a_paused_one_never_starts():
    clock = Clock()
    p = Pacer(0.01, clock=clock)
    assert p.free and p.due(0) and p.wait_s(10 ** 6) == 0.0
    p.pause()
    assert p.halted and not p.free and not p.due(0) and p.wait_s(0) is None
    clock.t += 1e6  # a pause of any length
    assert not p.due(0) and p.wait_s() is None
    assert p.resume(at=7) and p.due(7) and p.free
    assert not p.resume() and not Pacer(0.01, clock=clock).resume()  # nothing to resume: nothing changed


def test_a_paced_pacer_starts_round_k_at_k_dt_over_pace():
    clock = Clock(50.0)
    p = Pacer(0.02, pace=2.0, clock=clock)  # a round every 10 ms of wall time
    p.reanchor(0)
    assert p.due(0) and not p.due(1) and p.wait_s(1) == pytest.approx(0.01)
    assert p.wait_s(100) == pytest.approx(1.0)
    for k in range(5):
        clock.t = 50.0 + k * 0.01
        assert p.due(k) and not p.due(k + 1), k
        p.started(k)
    clock.t += 0.0049
    assert p.wait_s() == pytest.approx(0.0051)
    # late by less than max_lag_s: caught up (the rounds after it are due at once)
    clock.t = 50.0 + 0.3
    assert all(p.due(k) for k in range(5, 31)) and not p.due(31)
    p.started(5)
    assert p.due(6)


def test_resume_and_a_new_pace_re_anchor_at_the_round_so_no_burst_follows_a_pause():
    clock = Clock(0.0)
    p = Pacer(0.01, pace=1.0, clock=clock)
    p.reanchor(0)
    for k in range(10):
        clock.t = k * 0.01
        p.started(k)
    p.pause()
    clock.t = 60.0  # a minute later
    p.resume()
    assert p.next_round == 10 and p.due(10) and not p.due(11)  # one round now, not 6000 at once
    assert p.wait_s(11) == pytest.approx(0.01)
    p.started(10)
    clock.t += 0.005
    p.set_pace(4.0)  # from round 11 on, four times real time, anchored now
    assert p.due(11) and p.wait_s(12) == pytest.approx(0.0025)
    p.set_pace(None)
    assert p.free and p.due(10 ** 9)


def test_a_pacer_far_behind_its_schedule_is_re_anchored_not_bursting():
    clock = Clock(0.0)
    p = Pacer(0.01, pace=1.0, clock=clock, max_lag_s=1.0)
    p.reanchor(0)
    clock.t = 5.0  # round 1 starts 4.99 s late (a debugger, a loaded machine)
    p.started(1)
    assert p.due(1) and not p.due(2) and p.wait_s(2) == pytest.approx(0.01)


def test_steps_run_that_many_rounds_then_pause_again_and_add_up():
    clock = Clock(0.0)
    p = Pacer(0.01, paused=True, clock=clock)
    assert p.halted and not p.due(0)
    p.step(2, at=0)
    assert p.paused and not p.halted and p.stepping == 2 and p.due(0)
    p.started(0)
    p.step(1)  # another key press while stepping
    assert p.stepping == 2
    p.started(1)
    p.started(2)
    assert p.halted and not p.due(3) and p.wait_s(3) is None
    assert p.pause() is False  # already paused: nothing changed
    p.step(1)
    p.started(3)
    assert p.halted
    running = Pacer(0.01, clock=clock)
    running.step(3)  # from a running pacer: pause after three more rounds
    for k in range(3):
        assert running.due(k)
        running.started(k)
    assert running.halted
    assert running.pause() is False and repr(running).startswith("Pacer(halted")
    # a paced step keeps the pace
    paced = Pacer(0.01, pace=1.0, paused=True, clock=clock)
    paced.step(2, at=5)
    assert paced.due(5) and not paced.due(6)
    paced.started(5)
    clock.t += 0.01
    assert paced.due(6)


def test_a_paced_loop_of_k_rounds_takes_at_least_k_dt_over_pace():
    """The loop both modes run: round k starts when due, the end (round K) too."""
    clock = Clock(0.0)
    dt, pace, rounds = 0.01, 4.0, 200
    p = Pacer(dt, pace=pace, clock=clock)
    p.reanchor(0)
    t0 = clock.t
    for k in range(rounds + 1):
        wait = p.wait_s(k)
        clock.t += wait + 0.0001  # the waiting, then the round's own work
        assert p.due(k)
        if k < rounds:
            p.started(k)
    assert clock.t - t0 >= rounds * dt / pace - 1e-9


@pytest.mark.parametrize("bad", [0, -1, 0.0, float("nan"), float("inf"), -float("inf"), True, "2", [1.0]])
def test_a_bad_pace_is_refused_naming_the_value(bad):
    with pytest.raises(PacingError, match=re.escape(repr(bad))):
        check_pace(bad)
    with pytest.raises(PacingError):
        Pacer(0.01, pace=bad)
    with pytest.raises(PacingError):
        Pacer(0.01).set_pace(bad)


def test_bad_steps_and_periods_are_refused():
    p = Pacer(0.01)
    for bad in (0, -3, 1.5, True, None):
        with pytest.raises(PacingError, match="rounds"):
            p.step(bad)
    for dt in (0, -0.01, float("nan"), float("inf"), "0.01"):
        with pytest.raises(PacingError, match="dt_s"):
            Pacer(dt)
    assert check_pace(None) is None and check_pace(3) == 3.0


def test_round_times_give_the_rate_and_the_busy_spans_of_the_rounds_since_the_last_reading():
    clock = Clock(0.0)
    rt = RoundTimes(size=8, clock=clock)
    for k in range(5):  # spans 1, 2, 3, 4, 5 ms
        rt.starts[k & rt.mask], rt.ends[k & rt.mask] = k * 1.0, k * 1.0 + (k + 1) / 1000
    rate, p50, p99 = rt.read(4, 2.0)
    assert rate == pytest.approx(2.5) and p50 == pytest.approx(3.0) and p99 == pytest.approx(4.96)
    assert rt.read(4, 3.0) == (0.0, None, None)  # nothing ended since
    for k in range(5, 30):  # more than the ring holds: the last 8 count
        rt.starts[k & rt.mask], rt.ends[k & rt.mask] = 0.0, 0.001
    rate, p50, _ = rt.read(29, 8.0)
    assert rate == pytest.approx(5.0) and p50 == pytest.approx(1.0)
    assert quantile([1.0], 0.99) == 1.0
    with pytest.raises(ValueError):
        RoundTimes(size=6)


# ----------------------------------------------------------------------------- the keys


def test_what_each_key_does():
    def act(ch, paused=False, pace=None, rate=None, dt=0.01):
        return actions_for_key(ch, paused=paused, pace=pace, rate=rate, dt_s=dt)

    assert act(" ") == [("pause", None)] and act(" ", paused=True) == [("resume", None)]
    assert act("n") == [] and act("n", paused=True) == [("step", 1)] == act(".", paused=True)
    assert act("s", paused=True) == [("step", 100)] and act("s", paused=True, dt=0.3) == [("step", 3)]
    assert act("s", paused=True, dt=5.0) == [("step", 1)] and act("s") == []
    assert act("+") == [] and act("+", pace=2.0) == [("pace", 4.0)] == act("=", pace=2.0)
    assert act("+", pace=MAX_PACE) == [] and act("+", pace=1e300) == [] and act("+", pace=0.75 * MAX_PACE) == [
        ("pace", MAX_PACE)]
    assert act("-", pace=2.0) == [("pace", 1.0)] and act("-", pace=MIN_PACE) == [] and act("-", pace=1e-300) == []
    # from "as fast as it goes": the largest power of two below the rate now, or × 1 before one is known
    assert act("-", rate=23.0) == [("pace", 16.0)] and act("-", rate=16.0) == [("pace", 8.0)]
    assert act("-", rate=0.7) == [("pace", 0.5)] and act("-") == [("pace", 1.0)] == act("_", rate=float("nan"))
    assert act("1", pace=4.0) == [("pace", 1.0)] and act("1", pace=1.0) == []
    assert act("0", pace=4.0) == [("pace", None)] and act("0") == []
    assert act("x") == [] and act("\n") == []


# ----------------------------------------------------------------------------- the wire


def test_controls_round_trip():
    run = "r-ctl"
    for cmd, kw, want in [("pause", {}, {}), ("resume", {}, {}), ("step", {"rounds": 100}, {"rounds": 100}),
                          ("pace", {"pace": 0.25}, {"pace": 0.25}), ("pace", {"pace": None}, {"pace": None})]:
        c = wire.decode_control(wire.encode_control(cmd, run=run, seq=7, k=42, **kw), run=run)
        assert (c.cmd, c.seq, c.k) == (cmd, 7, 42) and all(getattr(c, f) == v for f, v in want.items()), c
    assert wire.has_header(wire.encode_control("pause", run=run, seq=1), (wire.header_prefix("control", run),))
    lim = wire.Limits.of(make_scenario("paper-case-3"), run)
    assert len(wire.encode_control("step", run=run, seq=(1 << 62), k=(1 << 62), rounds=1 << 40)) < lim.control
    with pytest.raises(wire.WireError, match="names its rounds"):  # not a TypeError from int(None)
        wire.encode_control("step", run=run, seq=1)


def _control(**fields) -> bytes:
    import msgpack

    msg = {"v": wire.SCHEMA_VERSION, "type": "control", "run": "r-ctl", "k": 0, "from": "orchestrator",
           "cmd": "pause", "seq": 1}
    msg.update(fields)
    return msgpack.packb({k: v for k, v in msg.items() if v is not ...}, use_bin_type=True)


@pytest.mark.parametrize("fields,why", [
    ({"cmd": "faster"}, "unknown control 'faster'"),
    ({"cmd": 3}, "field 'cmd' is int"),
    ({"seq": 0}, "field 'seq' = 0 is outside"),
    ({"seq": ...}, "field 'seq' is NoneType"),
    ({"seq": True}, "field 'seq' is bool"),
    ({"cmd": "step"}, "field 'rounds' is NoneType"),
    ({"cmd": "step", "rounds": 0}, "field 'rounds' = 0 is outside"),
    ({"cmd": "step", "rounds": 2.0}, "field 'rounds' is float"),
    ({"cmd": "pace"}, "without the field 'pace'"),
    ({"cmd": "pace", "pace": 0.0}, "field 'pace' = 0.0 is outside"),
    ({"cmd": "pace", "pace": -2.0}, "field 'pace' = -2.0 is outside"),
    ({"cmd": "pace", "pace": float("nan")}, "not finite"),
    ({"cmd": "pace", "pace": float("inf")}, "not finite"),
    ({"cmd": "pace", "pace": "2"}, "field 'pace' is str"),
    ({"from": "agent-2"}, "sender 'agent-2' may not send on this key"),
    ({"type": "event"}, "a 'event' message where a 'control' message belongs"),
    ({"run": "other"}, "message of run 'other'"),
    ({"v": 2}, "schema version 2"),
])
def test_bad_controls_are_refused_naming_the_reason(fields, why):
    with pytest.raises(wire.WireError, match=re.escape(why)):
        wire.decode_control(_control(**fields), run="r-ctl")


def _health(**over) -> dict:
    st = {"k": 10, "t": 0.1, "rounds_per_s": 900.5, "round_ms_p50": 0.4, "round_ms_p99": 1.2, "paused": False,
          "pace": None, "telemetry_waiting": 0, "rejected": 0, "cpu_s": 1.5, "rss_mb": 80.0}
    st.update(over)
    return st


def test_health_events_are_checked_field_by_field():
    run = "r-h"
    ev = wire.decode_event(wire.encode_event("health", "h", run=run, sender="plant", stats=_health(extra=1)), run=run)
    assert ev.kind == "health" and ev.stats == _health() and "extra" not in ev.stats
    ok = wire.decode_event(wire.encode_event("health", "h", run=run, sender="plant",
                                             stats=_health(rounds_per_s=None, round_ms_p50=None, round_ms_p99=None,
                                                           pace=2, cpu_s=3)), run=run)
    assert ok.stats["pace"] == 2.0 and type(ok.stats["pace"]) is float and type(ok.stats["cpu_s"]) is float
    for bad, why in [({"k": -1}, "'k' = -1"), ({"k": True}, "'k' is bool"), ({"t": float("nan")}, "not finite"),
                     ({"rounds_per_s": float("inf")}, "not finite"), ({"round_ms_p99": -1.0}, "out of range"),
                     ({"paused": 1}, "'paused' is int"), ({"pace": 0.0}, "out of range"),
                     ({"pace": -1.0}, "out of range"), ({"telemetry_waiting": 0.5}, "is float"),
                     ({"rss_mb": 1e300}, "out of range"), ({"cpu_s": "1"}, "is str")]:
        payload = wire.encode_event("health", "h", run=run, sender="plant", stats=_health(**bad))
        with pytest.raises(wire.WireError, match=re.escape(why)):
            wire.decode_event(payload, run=run)
    st = _health()
    del st["rss_mb"]
    with pytest.raises(wire.WireError, match="'rss_mb' missing"):
        wire.decode_event(wire.encode_event("health", "h", run=run, sender="plant", stats=st), run=run)


def test_the_plant_takes_a_control_once_and_refuses_replayed_and_bad_ones(capsys):
    from plant.process import Plant
    from zflock.net.keys import RunKeys
    from zflock.net.roleproc import ProcessLog
    from zflock.net.transport import ZenohOptions

    sc = make_scenario("paper-case-3", ["scenario.duration_s=1"])
    rid = "r-plant-ctl"
    plant = Plant(sc, RunKeys(rid), ZenohOptions())
    plant.log = ProcessLog("plant", rid)
    pause = wire.encode_control("pause", run=rid, seq=1)
    plant._on_control(pause)
    assert plant.pacer.halted and plant._held and plant.log.rejected == 0
    plant._on_control(pause)  # the same bytes again
    plant._on_control(wire.encode_control("resume", run=rid, seq=1))  # an old seq, another command
    assert plant.pacer.halted and plant.log.rejected == 2
    plant._on_control(b"\x80")
    plant._on_control(wire.encode_control("step", run=rid, seq=5, rounds=3))
    assert plant.pacer.stepping == 3 and plant.log.rejected == 3
    plant._on_control(wire.encode_control("pace", run=rid, seq=6, pace=0.5))
    plant._on_control(wire.encode_control("resume", run=rid, seq=7))
    assert not plant.pacer.paused and plant.pacer.pace == 0.5 and plant._held
    plant._on_control(wire.encode_control("pace", run=rid, seq=8, pace=None))
    assert plant.pacer.free and not plant._held
    plant.log.close()
    err = capsys.readouterr().err
    assert "not newer than the last one taken (1): a replayed or reordered control" in err


def test_only_the_orchestrator_may_send_controls_and_only_the_plant_receives_them():
    from zflock.net.keys import RunKeys
    from zflock.net.security import Identity, access_control, flows

    k = RunKeys("r-acl-ctl")
    (flow,) = [f for f in flows(k, 3) if f.key == k.control]
    assert flow.sender == "orchestrator" and flow.receivers == ("plant",)
    for name in ("leader", "agent-1", "monitor"):
        acl = json.dumps(access_control(Identity(name, k.run_id, 3)))
        assert k.control not in acl, name  # no one else may send or read it


# ----------------------------------------------------------------------------- runs


def _scenario(duration_s: float, *extra: str):
    return make_scenario("paper-case-3", [f"scenario.duration_s={duration_s}", "scenario.dt_s=0.01", *extra])


def _samples(run_dir: Path) -> list[dict]:
    lines = (run_dir / "logs" / "health.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines]


def _check_samples(samples: list[dict], sc, *, process: str, pace=None) -> None:
    from orchestrator.run.health import SAMPLE_KEYS

    assert samples
    for s in samples:
        assert tuple(s) == SAMPLE_KEYS, s
        assert 0 <= s["k"] <= sc.rounds and s["t"] == pytest.approx(s["k"] * sc.dt_s) and s["wall_s"] >= 0
        assert s["kernels"] in ("compiled", "python") and s["pace"] == pace and s["paused"] in (True, False)
        assert process in s["processes"] and s["processes"][process]["rss_mb"] > 10
        assert all(p["cpu_pct"] >= 0 for p in s["processes"].values())
        for f in ("rounds_per_s", "round_ms_p50", "round_ms_p99"):
            assert s[f] is None or (math.isfinite(s[f]) and s[f] >= 0), (f, s)
    assert samples[-1]["k"] == sc.rounds - 1


@pytest.fixture(scope="module")
def unpaced(tmp_path_factory):
    """The unpaced in-process run of the paced runs' scenario."""
    import zflock

    sc = _scenario(1.5)
    out = tmp_path_factory.mktemp("unpaced") / "run"
    zflock.run(sc, "inproc", out, figures=False).close()
    return out


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["inproc", "distributed"])
def test_a_paced_run_takes_its_simulated_time_over_the_pace_and_gives_the_same_numbers(tmp_path, mode, unpaced,
                                                                                      run_ids):
    import zflock
    from zflock.analysis.compare import compare_runs

    sc = _scenario(1.5)
    pace = 2.0
    kw = {"run_id": run_ids("pace")} if mode == "distributed" else {}
    with zflock.run(sc, mode, tmp_path / "run", figures=False, pace=pace, **kw) as res:
        assert res.ok, res.error
        loop_s = res.summary["loop_s"]
        assert res.meta["pace"] == pace
    simulated = sc.rounds * sc.dt_s
    assert loop_s >= simulated / pace - 0.02, (loop_s, simulated)
    assert loop_s < simulated / pace + 30  # (a loaded machine may be slower, never faster)
    cmp = compare_runs(tmp_path / "run", unpaced)
    assert not cmp.differs(0.0), (cmp.max_abs, cmp.problems)
    samples = _samples(tmp_path / "run")
    _check_samples(samples, sc, process="zflock" if mode == "inproc" else "plant", pace=pace)
    if mode == "distributed":
        # each process reports once a second: the first sample may precede a child's first
        seen = set().union(*(set(s["processes"]) for s in samples))
        assert {"plant", "leader", "agent-1", "orchestrator"} <= seen, [sorted(s["processes"]) for s in samples]
        s = samples[-1]
        assert s["telemetry_waiting"] is not None and s["rejected"]["plant"] == 0
        assert not any("health" in line for line in (tmp_path / "run" / "logs" / "events.log").read_text().splitlines())


@pytest.mark.slow
def test_a_pause_longer_than_the_round_timeout_loses_no_one_and_a_step_runs_one_round(tmp_path, run_ids):
    """A distributed run paused for several round timeouts (and the orchestrator's own
    watchdog limit), stepped while paused, then resumed: it ends ok with every round, its
    numbers the unpaused run's; the plant said where it paused, stepped and resumed."""
    from distributed_helpers import distributed_run, inproc_run
    from zflock.analysis.compare import compare_runs

    sc = _scenario(20.0, "runtime.round_timeout_s=0.5")  # orchestrator's limit: 0.5 + 2 s
    plan = []

    def on_round(run, rounds):
        if not plan and rounds >= 50:
            plan.append(rounds)
            run.control("pause")
            threading.Timer(1.5, run.control, ("step", 1)).start()
            threading.Timer(4.0, run.control, ("resume",)).start()

    rid = run_ids("pause")
    res = distributed_run(sc, tmp_path / "run", rid, on_round=on_round)
    assert res.error is None, res.error
    assert res.rounds == sc.rounds and not res.outages
    assert not compare_runs(tmp_path / "run", inproc_run(sc, tmp_path / "ref")).differs(0.0)
    log = (tmp_path / "run" / "logs" / "events.log").read_text()
    paused = [int(k) for k in re.findall(r"\[plant\] info: paused at round (\d+)", log)]
    assert len(paused) == 2 and paused[1] == paused[0] + 1, log[-3000:]
    assert f"1 round from round {paused[0]}" in log and f"resumed at round {paused[1]}" in log
    assert "asked the plant to pause (control 1)" in log and "did not answer" not in log
    samples = _samples(tmp_path / "run")
    held = [s for s in samples if s["paused"]]
    assert len(held) >= 2 and {s["k"] for s in held} <= {paused[0] - 1, paused[1] - 1}, held
    # (the first may hold rounds from before the pause, one the stepped round)
    assert all(s["rounds_per_s"] <= 1.5 for s in held[1:]) and sum(s["rounds_per_s"] == 0.0 for s in held) >= 1, held


@pytest.mark.slow
def test_a_forged_pause_with_security_off_is_named_by_the_orchestrator(tmp_path, run_ids):
    from attack_helpers import Outsider
    from distributed_helpers import distributed_run

    sc = _scenario(30.0, "runtime.round_timeout_s=0.5")
    rid = run_ids("forged-pause")
    out = Outsider(rid)
    sent = []

    def on_round(run, rounds):
        if not sent and rounds >= 50:
            out.wait_linked()
            out.put(out.keys.control, wire.encode_control("pause", run=rid, seq=1000, k=rounds))
            sent.append(rounds)

    t0 = time.monotonic()
    try:
        res = distributed_run(sc, tmp_path / "run", rid, on_round=on_round, **out.run_kw())
    finally:
        out.close()
    assert sent and res.error is not None and res.rounds < sc.rounds
    assert re.search(r"the plant says it was paused at round \d+ by a control this orchestrator did not send",
                     res.error), res.error
    assert res.failed_process is None and time.monotonic() - t0 < 60
    assert "by a control this orchestrator did not send" in (tmp_path / "run" / "logs" / "events.log").read_text()


@pytest.mark.slow
def test_with_security_on_another_roles_certificate_cannot_pause_the_plant(tmp_path, run_ids):
    """agent-2's certificate (and the read-only monitor's) publishing pauses on the control
    key: access control drops them before the plant sees them — no pause, nothing rejected."""
    import zenoh

    from distributed_helpers import distributed_run
    from zflock.net.keys import RunKeys
    from zflock.net.security import tls_config, tls_files
    from zflock.net.transport import ZenohOptions, free_port, loopback

    sc = _scenario(16.0)
    rid = run_ids("insider-pause")
    keys = RunKeys(rid)
    p_port, o_port = free_port(), free_port()
    eps = [loopback(p_port, "tls"), loopback(o_port, "tls")]
    stolen = tmp_path / "stolen"
    done = {}

    def attacker(tls):
        c = zenoh.Config()
        for key, value in (("mode", "peer"), ("scouting/multicast/enabled", False),
                           ("scouting/gossip/enabled", False), ("listen/endpoints", []), ("connect/endpoints", eps),
                           ("connect/exit_on_failure", False), ("scouting/delay", 0)):
            c.insert_json5(key, json.dumps(value))
        c.insert_json5("transport/link/tls", json.dumps(tls))
        return zenoh.open(c)

    def body(run):
        stolen.mkdir(mode=0o700)
        for f in ("ca.pem", "agent-2.pem", "agent-2.key"):
            shutil.copy2(run.net.credentials.key_dir / f, stolen / f)
        sessions = [attacker(tls_config(tls_files(stolen, "agent-2"))),
                    attacker(tls_config(tls_files(run.net.credentials.bundle_dirs["monitor"], "monitor")))]
        try:
            time.sleep(0.3)
            done["peers"] = [len(s.info.peers_zid()) for s in sessions]
            for seq in range(1, 200):
                for s in sessions:
                    s.put(keys.control, wire.encode_control("pause", run=rid, seq=10 ** 6 + seq, k=0))
                time.sleep(0.005)
            done["sent"] = True
            done["rounds_at_end"] = run.telemetry.rounds_logged
        finally:
            for s in sessions:
                s.close()

    threads = []

    def on_round(run, rounds):
        if not threads and rounds >= 20:
            threads.append(threading.Thread(target=body, args=(run,), daemon=True))
            threads[0].start()

    # paced (×4: 4 s), so that the attack runs while the rounds do
    res = distributed_run(sc, tmp_path / "run", rid, plant_listen=[eps[0]], opts=ZenohOptions(listen=(eps[1],)),
                          external=["monitor"], on_round=on_round, pace=4.0)
    threads[0].join(30)
    assert done.get("sent") and done["peers"] == [2, 2] and done["rounds_at_end"] < sc.rounds, done
    assert res.error is None, res.error
    assert res.rounds == sc.rounds and res.rejected.get("plant", 0) == 0
    log = (tmp_path / "run" / "logs" / "events.log").read_text()
    assert "paused" not in log and "rejected" not in log
    assert not any(s["paused"] for s in _samples(tmp_path / "run"))


# ----------------------------------------------------------------------------- the monitor's health hook


def test_the_monitor_feed_hands_health_to_a_monitor_that_has_it_and_survives_one_that_fails():
    from zflock.api import LiveMonitor
    from orchestrator.run.distributed import _MonitorFeed

    class Shows:
        def __init__(self):
            self.got = []

        def log_records(self, records):
            pass

        def event(self, text, level):
            pass

        def health(self, sample):
            self.got.append(sample)

    class Fails(Shows):
        def health(self, sample):
            raise RuntimeError("no")

    class Old:  # a monitor from before health samples
        def log_records(self, records):
            pass

        def event(self, text, level):
            pass

    shows, fails = Shows(), Fails()
    for mon in (shows, fails, Old()):
        feed = _MonitorFeed(mon)
        for j in range(3):
            feed.health({"k": j})
        feed.records([{"k": 0}])
        feed.close()
        assert feed.failed is None  # its records still go
    assert shows.got == [{"k": 0}, {"k": 1}, {"k": 2}]
    got = []
    live = LiveMonitor.__new__(LiveMonitor)
    live._monitor = type("M", (), {"health": lambda self, s: got.append(s)})()
    live.health({"k": 5})
    live._monitor = Old()
    live.health({"k": 6})  # no health on the wrapped monitor: nothing
    assert got == [{"k": 5}]


@pytest.mark.slow
def test_the_in_process_run_gives_the_monitor_its_health_samples(tmp_path):
    from zflock.api import run_inproc_to_dir
    from orchestrator.run.runner import make_meta

    class Mon:
        def __init__(self):
            self.samples, self.records = [], 0

        def log_records(self, records):
            self.records += len(records)

        def event(self, text, level="info"):
            pass

        def health(self, sample):
            self.samples.append(sample)

    sc = _scenario(1.5)
    mon = Mon()
    out = run_inproc_to_dir(sc, tmp_path, make_meta(sc, "inproc", "h"), monitor=mon, pace=1.5)
    assert out.error is None and mon.records == sc.rounds + 1
    assert len(mon.samples) >= 1 and mon.samples == _samples(tmp_path)
    _check_samples(mon.samples, sc, process="zflock", pace=1.5)


# ----------------------------------------------------------------------------- the orchestrator's watchdog


def test_the_watchdog_knows_the_pause_it_asked_for_and_the_pace(tmp_path):
    from orchestrator.run.distributed import DistributedRun

    sc = _scenario(10.0, "runtime.round_timeout_s=1")

    class Ready:
        cond = threading.Lock()
        present = {"plant", "leader", "agent-1", "agent-2", "agent-3", "agent-4"}

    run = DistributedRun(sc, tmp_path, "zt-stall", {}, pace=0.01)  # a round every second of wall time
    run._last_progress = time.monotonic() - 3.5  # 1 + 2 s margin + 1 s paced round: not yet
    assert run._stalled(Ready()) is None
    run._last_progress = time.monotonic() - 4.5
    assert "pace ×0.01" in run._stalled(Ready())
    run.steer.paused_asked = True  # paused as asked: never a stall
    run._last_progress = time.monotonic() - 1e6
    assert run._stalled(Ready()) is None
    run.steer.on_plant({"paused": True, "k": 7, "control": {"cmd": "pause", "seq": 55}})  # not ours
    run._last_progress = time.monotonic() - 1e6
    assert run._stalled(Ready()) is None  # (paused as asked, whoever else asked too)
    run.steer.paused_asked = False
    assert "the plant says it was paused at round 7 by a control this orchestrator did not send" in \
        run._stalled(Ready())
    run.steer.sent[3] = "resume"
    run.steer.paused_asked = False
    run.steer.on_plant({"paused": True, "k": 9, "control": {"cmd": "pause", "seq": 3}})  # a resume's seq: not ours
    run._last_progress = time.monotonic() - 10
    assert "paused at round 9 by a control this orchestrator did not send" in run._stalled(Ready())
    run.steer.sent[4] = "pause"
    run.steer.on_plant({"paused": True, "k": 11, "control": {"cmd": "pause", "seq": 4}})  # ours, resume not taken
    run._last_progress = time.monotonic() - 10
    assert "paused at round 11, and the resume this orchestrator sent was not taken" in run._stalled(Ready())
    started = DistributedRun(sc, tmp_path, "zt-stall2", {})  # a plant started paused by hand, no keys here
    started.steer.on_plant({"paused": True, "k": 0, "control": {"cmd": "start", "seq": 0}})
    started._last_progress = time.monotonic() - 10
    assert "started paused at round 0 (--start-paused by hand)" in started._stalled(Ready())


# ----------------------------------------------------------------------------- the command line


@pytest.mark.slow
@pytest.mark.parametrize("value", ["0", "nan", "-1", "inf", "fast"])
def test_a_bad_pace_is_one_line_naming_the_flag(tmp_path, value):
    r = zflock("run", "paper-case-3", "--inproc", "--pace", value, "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and f"--pace {value}" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "x").exists()
    r = zflock("plant", "--run", "r1", "--scenario", "paper-case-3", "--pace", value, "--security", "off")
    assert r.returncode == 2 and f"--pace {value}" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


@pytest.mark.slow
def test_start_paused_off_a_terminal_is_refused(tmp_path):
    for mode in (["--inproc"], []):
        r = zflock("run", "paper-case-3", *mode, "--start-paused", "--out", str(tmp_path / "x"))
        assert r.returncode == 2 and "--start-paused" in r.stderr and "terminal" in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "x").exists()


# ----------------------------------------------------------------------------- keys on a real terminal


_ANSI = re.compile(r"\x1b\[[0-9;?]*[ -/]*[@-~]|\x1b[()][0-9A-Za-z]|\x1b[=>]")


class Terminal:
    """``zflock ARGS`` in a pseudo-terminal of its own (its controlling terminal, in its
    foreground): what it prints, and keys typed into it."""

    def __init__(self, *args: str, cols: int = 220):
        import fcntl
        import pty
        import struct
        import termios

        env = dict(os.environ, TERM="xterm-256color", COLUMNS=str(cols), PYTHONPATH=str(ROOT))
        env.pop("NO_COLOR", None)
        self.pid, self.fd = pty.fork()
        if self.pid == 0:  # the child: on the terminal
            os.chdir(ROOT)
            os.execvpe(sys.executable, [sys.executable, "-m", "orchestrator", *args], env)
        fcntl.ioctl(self.fd, termios.TIOCSWINSZ, struct.pack("HHHH", 50, cols, 0, 0))
        self.out = b""
        self.status = None

    def text(self) -> str:
        """What it printed, without the terminal's control sequences (colours, cursor moves)."""
        return _ANSI.sub("", self.out.decode("utf-8", errors="replace"))

    def read(self, timeout: float) -> None:
        ready, _, _ = select.select([self.fd], [], [], timeout)
        if ready:
            try:
                data = os.read(self.fd, 65536)
            except OSError:  # the child is gone (EIO)
                data = b""
            self.out += data

    def expect(self, pattern: str, timeout: float = 60.0, since: int = 0) -> re.Match:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = re.search(pattern, self.text()[since:])
            if m:
                return m
            if self.poll() is not None:
                self.read(0.2)
                m = re.search(pattern, self.text()[since:])
                if m:
                    return m
                raise AssertionError(f"exited {self.status} before {pattern!r}:\n{self.text()[-3000:]}")
            self.read(0.1)
        raise AssertionError(f"no {pattern!r} within {timeout} s:\n{self.text()[-3000:]}")

    def send(self, keys: str) -> int:
        """Type ``keys``; returns where the output stood (for ``expect(since=...)``)."""
        here = len(self.text())
        os.write(self.fd, keys.encode())
        return here

    def restored(self) -> bool:
        """The terminal's line mode and echo are on again (as before the run)."""
        import termios

        lflag = termios.tcgetattr(self.fd)[3]
        return bool(lflag & termios.ECHO) and bool(lflag & termios.ICANON)

    def poll(self):
        if self.status is None:
            pid, st = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.status = os.waitstatus_to_exitcode(st)
        return self.status

    def wait(self, timeout: float = 120.0) -> int:
        deadline = time.monotonic() + timeout
        while self.poll() is None and time.monotonic() < deadline:
            self.read(0.1)
        if self.status is None:
            self.kill()
            raise AssertionError(f"still running after {timeout} s:\n{self.text()[-3000:]}")
        for _ in range(20):  # what is left in the terminal
            self.read(0.05)
        return self.status

    def kill(self) -> None:
        if self.poll() is None:
            try:
                os.killpg(self.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            time.sleep(1.0)
            if self.poll() is None:
                os.killpg(self.pid, signal.SIGKILL)
                os.waitpid(self.pid, 0)

    def close(self) -> None:
        self.kill()
        os.close(self.fd)


def _paused_at(term: Terminal, since: int, timeout: float = 60.0) -> int:
    return int(term.expect(r"paused at round (\d+)", timeout, since).group(1))


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["inproc", "distributed"])
def test_keys_on_a_terminal_pause_step_and_resume_the_run(tmp_path, mode, run_ids):
    """Space pauses (the progress line says where, the live view's logs too), n runs one
    round, space resumes, and the run ends ok with the unpaused run's numbers."""
    from distributed_helpers import inproc_run
    from zflock.analysis.compare import compare_runs

    out = tmp_path / "run"
    extra = ["--inproc"] if mode == "inproc" else ["--run-id", run_ids("keys")]
    term = Terminal("run", "paper-case-3", "--duration", "6", "--pace", "2", "--rerun", "off", "--no-figures",
                    "--out", str(out), *extra)
    try:
        term.expect(r"keys: space pause/resume", 60)
        term.expect(r"round\s+\d+/600", 60)
        time.sleep(0.3)
        first = _paused_at(term, term.send(" "))
        time.sleep(1.3)  # a health sample while paused
        here = term.send("n")
        second = first + 1
        term.expect(rf"paused at round {second}\b", 30, since=here)
        time.sleep(1.0)  # one round only: still paused there
        assert not re.search(rf"paused at round {second + 1}\b|round\s+\d+/600", term.text()[here:]), \
            term.text()[-2000:]
        here = term.send(" ")
        term.expect(r"round\s+\d+/600", 30, since=here)
        assert term.wait(120) == 0, term.text()[-3000:]
        assert term.restored()
    finally:
        term.close()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ok" and summary["rounds"] == 600
    assert summary["loop_s"] >= 3.0 + 1.3  # 6 s at ×2, and the pause
    held = [s for s in _samples(out) if s["paused"]]
    assert held and all(s["k"] in (first - 1, second - 1) for s in held), held
    if mode == "distributed":
        log = (out / "logs" / "events.log").read_text()
        assert f"paused at round {first}" in log and f"1 round from round {first}" in log
        assert f"paused at round {second}" in log and f"resumed at round {second}" in log
    sc = make_scenario("paper-case-3", ["scenario.duration_s=6.0"])
    assert not compare_runs(out, inproc_run(sc, tmp_path / "ref")).differs(0.0)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["inproc", "distributed"])
def test_ctrl_c_while_paused_interrupts_the_run_and_gives_the_terminal_back(tmp_path, mode, run_ids):
    out = tmp_path / "run"
    extra = ["--inproc"] if mode == "inproc" else ["--run-id", run_ids("ctrl-c")]
    term = Terminal("run", "paper-case-3", "--duration", "5", "--start-paused", "--rerun", "off", "--no-figures",
                    "--out", str(out), *extra)
    try:
        term.expect(r"paused at round 0\b", 60)
        assert not term.restored()  # cbreak: keys one by one, no echo
        time.sleep(0.3)
        term.send("\x03")  # Ctrl-C: the terminal's own SIGINT, as before
        assert term.wait(60) == 130, term.text()[-2000:]
        assert term.restored()
    finally:
        term.close()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["rounds"] == 0 and "interrupted by SIGINT" in summary["error"]
