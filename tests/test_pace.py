"""Pace, pause and step (issue 22, part 2): ``zflock run --pace X``, the keys on a terminal,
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
                     ({"paused": 1}, "'paused' is int"), ({"pace": 0.0}, "out of range"), ({"pace": -1.0}, "out of range"),
                     ({"telemetry_waiting": 0.5}, "is float"), ({"rss_mb": 1e300}, "out of range"),
                     ({"cpu_s": "1"}, "is str")]:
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
