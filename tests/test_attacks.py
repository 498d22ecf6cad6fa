"""Every attack on the runtime's inputs (docs/security.md), replayed by an outsider on plain tcp (``--security off``: no
certificate, no access control), each against a live run (tests/attack_helpers.py links
the outsider to every process).  Each run must either finish with numbers bit for bit
equal to an unattacked run (the in-process reference), or end non-zero with a message that
names what happened — never ``ok`` with wrong numbers, never a hang: every run here is
bounded by the scenario's own timeouts, and the test by its scenario's length.

What plain tcp cannot defend without authentication — a forged answer, leader batch or
telemetry batch that passes every check — is detected as a second, different message for
one round and ends the run (a test asserts that honest outcome); access control (--security
on) keeps such a process off those keys altogether.
"""
import json
import os
import signal
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest

from attack_helpers import Outsider, junk
from conftest import make_scenario
from distributed_helpers import distributed_run, inproc_run
from zflock.analysis.compare import compare_runs
from zflock.core.types import AgentOutput, LeaderState
from zflock.net import wire
from zflock.net.transport import free_port, loopback

pytestmark = pytest.mark.slow  # every test here runs the distributed system under attack


def scenario(rounds: int, *extra: str, name: str = "paper-case-3"):
    return make_scenario(name, [f"scenario.duration_s={rounds * 0.02}", "scenario.dt_s=0.02",
                                "runtime.round_timeout_s=2", *extra])


def attacked_run(tmp_path, run_ids, sc, attack=None, *, tuned: bool = True, **kw):
    """A distributed run with an outsider linked to it; ``attack(outsider, run, rounds)`` is
    called after every telemetry batch the orchestrator takes in."""
    rid = run_ids("attack")
    out = Outsider(rid, tuned=tuned)
    setup = kw.pop("setup", None)
    if setup is not None:
        setup(out)
    on_round = (lambda run, rounds: attack(out, run, rounds)) if attack is not None else None
    try:
        res = distributed_run(sc, tmp_path / "run", rid, on_round=on_round, **out.run_kw(), **kw)
    finally:
        out.close()
    return res, out


def same_as_unattacked(tmp_path, sc) -> bool:
    return not compare_runs(tmp_path / "run", inproc_run(sc, tmp_path / "ref")).differs(0.0)


def events_log(tmp_path) -> str:
    return (tmp_path / "run" / "logs" / "events.log").read_text()


def once(fn):
    """``fn`` run the first time the attack condition holds."""
    done = []

    def attack(out, run, rounds):
        if not done and fn(out, run, rounds):
            done.append(rounds)

    attack.done = done
    return attack


# ----------------------------------------------------------------------------- the end of a run


@pytest.mark.slow
def test_a_forged_finished_neither_ends_the_run_nor_makes_it_ok(tmp_path, run_ids):
    sc = scenario(300)

    def forge(out, run, rounds):
        if rounds < 30:
            return False
        out.wait_linked()
        out.put(out.keys.event("plant"), wire.encode_event(
            "finished", f"{rounds} rounds in 0.1 s", run=out.run_id, sender="plant", k=rounds,
            stats={"rounds": rounds, "batches": 1, "loop_s": 0.1}))
        return True

    attack = once(forge)
    res, _ = attacked_run(tmp_path, run_ids, sc, attack)
    assert attack.done and res.error is None, res.error
    assert res.rounds == sc.rounds and same_as_unattacked(tmp_path, sc)
    assert "a 'finished' on event/plant at round" in events_log(tmp_path)


def test_the_end_awaited_after_the_plant_left_is_its_own_finished_not_a_forged_one_read_first(tmp_path):
    """The plant's token can leave before its last telemetry and its own 'finished' are
    read; a forged 'finished' already claimed must not end the run then, before the final
    record is in (it did: the full suite under load failed the forged-finished run as
    "reported 'finished' after 30 of 300 rounds").
    A claim that stands (a real abort) still ends the wait at once, and a lone forged
    claim is what is returned when nothing more comes."""
    from orchestrator.run.distributed import DistributedRun, _Claim

    sc = scenario(300)
    planned = sc.rounds
    forged = wire.Event("finished", "info", "30 rounds", "plant", 30, stats={"rounds": 30})
    real = wire.Event("finished", "info", f"{planned} rounds", "plant", planned, stats={"rounds": planned})

    run = DistributedRun(sc, tmp_path, "zt-endwait", {})
    run.claims.append(_Claim(forged, time.monotonic(), 30))
    queued = [("tel", None), ("ev", real)]

    def pump(timeout_s):  # the final record, then the plant's own end event
        kind, ev = queued.pop(0) if queued else (None, None)
        if kind == "tel":
            run.telemetry.final_logged, run.telemetry.rounds_logged, run.telemetry.last_k = True, planned, planned - 1
        elif ev is not None:
            run.claims.append(_Claim(ev, time.monotonic(), planned))
        return kind, None, ev

    run._pump = pump
    ended = run._await_end_event(1.0)
    assert run.telemetry.final_logged and ended is not None and run._verdict(None, ended) is None

    lone = DistributedRun(sc, tmp_path, "zt-endwait2", {})
    lone.claims.append(_Claim(forged, time.monotonic(), 30))
    lone._pump = lambda timeout_s: (time.sleep(timeout_s), (None, None, None))[1]
    t0 = time.monotonic()
    assert lone._await_end_event(0.2) is forged and time.monotonic() - t0 >= 0.2

    abort = wire.Event("abort", "error", "agent-2 is gone", "plant", 40, who="agent-2")
    aborted = DistributedRun(sc, tmp_path, "zt-endwait3", {})
    aborted.telemetry.last_k = 39
    aborted.claims.append(_Claim(abort, time.monotonic(), 40))
    aborted._pump = lambda timeout_s: pytest.fail("a standing abort needs no more messages")
    assert aborted._await_end_event(5.0) is abort


@pytest.mark.slow
def test_a_forged_finished_then_a_lost_plant_names_what_is_missing(tmp_path, run_ids):
    """The issue's run: 'finished' after 301 of 6000 rounds, status ok.  Here the plant is
    killed right after the forged end: the run fails naming the rounds that are missing."""
    sc = scenario(2000)

    def forge(out, run, rounds):
        if rounds < 30:
            return False
        out.wait_linked()
        out.put(out.keys.event("plant"), wire.encode_event(
            "finished", f"{rounds} rounds", run=out.run_id, sender="plant", k=rounds,
            stats={"rounds": rounds, "batches": 1}))
        time.sleep(0.3)  # the claim is in before the plant goes
        os.kill(run.children["plant"].pid, signal.SIGKILL)
        return True

    attack = once(forge)
    res, _ = attacked_run(tmp_path, run_ids, sc, attack)
    assert attack.done and res.error is not None
    assert "the plant reported 'finished' after" in res.error and f"of {sc.rounds} rounds" in res.error, res.error
    assert f"{res.rounds} of {sc.rounds} rounds" in res.error and res.rounds < sc.rounds
    summary_like = json.loads((tmp_path / "run" / "logs" / "distributed.json").read_text())
    assert summary_like["error"] == res.error and summary_like["rounds_logged"] == res.rounds


@pytest.mark.slow
def test_a_forged_abort_blaming_a_healthy_agent_is_refuted_by_the_rounds_that_follow(tmp_path, run_ids):
    sc = scenario(400)

    def forge(out, run, rounds):
        if rounds < 30:
            return False
        out.wait_linked()
        out.put(out.keys.event("plant"), wire.encode_event(
            "abort", f"agent-3 did not answer round {rounds} within 2 s (runtime.round_timeout_s)", run=out.run_id,
            sender="plant", k=rounds, level="error", who="agent-3", stats={"rounds": rounds, "batches": 1}))
        return True

    attack = once(forge)
    res, _ = attacked_run(tmp_path, run_ids, sc, attack)
    assert attack.done and res.error is None and res.failed_process is None, res.error
    assert res.rounds == sc.rounds and same_as_unattacked(tmp_path, sc)
    assert "ignored an 'abort' on event/plant" in events_log(tmp_path) and "blaming agent-3" in events_log(tmp_path)
    assert res.integrity["refuted_end_events"]


@pytest.mark.slow
def test_a_forged_stop_to_the_plant_is_named_and_blames_no_one(tmp_path, run_ids):
    sc = scenario(400)

    def forge(out, run, rounds):
        if rounds < 30:
            return False
        out.put(out.keys.event("orchestrator"), wire.encode_event(
            "stop", "agent-3 misbehaves", run=out.run_id, sender="orchestrator", level="error"))
        return True

    attack = once(forge)
    res, _ = attacked_run(tmp_path, run_ids, sc, attack)
    assert attack.done and res.error is not None
    assert "stopped by a 'stop' on event/orchestrator that this orchestrator did not send" in res.error, res.error
    assert res.failed_process is None and res.rounds < sc.rounds


@pytest.mark.slow
def test_a_forged_stop_to_a_follower_is_ignored_when_the_plant_goes_on(tmp_path, run_ids):
    sc = scenario(1500)  # long enough that the plant still goes on when the forged stop arrives (the compiled
    # codec runs 300 rounds in about the time the stop takes to be forged from the telemetry)

    def forge(out, run, rounds):
        if rounds < 30:
            return False
        out.put(out.keys.meas(3), wire.encode_event("stop", "run finished", run=out.run_id, sender="plant",
                                                    k=rounds, level="info"))
        return True

    attack = once(forge)
    res, _ = attacked_run(tmp_path, run_ids, sc, attack)
    assert attack.done and res.error is None, res.error
    assert res.rounds == sc.rounds and same_as_unattacked(tmp_path, sc)
    assert "[agent-3] warning: ignored a 'stop'" in events_log(tmp_path)


# ----------------------------------------------------------------------------- forged data


@pytest.mark.slow
def test_a_forged_telemetry_batch_is_detected_not_logged_as_the_run(tmp_path, run_ids):
    """The issue: a batch with the next sequence number, follower 2 placed 1 m from follower
    1, logged as the run while the plant's own was rejected as out of order.  Now the two
    versions of that batch are a conflict: the run is not ok, and the error says why."""
    sc = scenario(400, "runtime.telemetry_batch_rounds=10")
    state = {"parts": {}, "forged": False}

    def on_telemetry(_key, payload):
        msg = msgpack.unpackb(payload, raw=False)  # the outsider's own reassembly: the wire format only
        parts = state["parts"].setdefault(msg["seq"], {})
        parts[msg["part"]] = msg["data"]
        seq = msg["seq"]
        if state["forged"] or len(parts) < msg["parts"] or seq < 2 or state["out"].to_orch is None:
            return
        packed = msgpack.unpackb(b"".join(parts[j] for j in range(msg["parts"])), raw=False)
        last = msgpack.unpackb(packed[-1], raw=False)
        q = np.frombuffer(last["q"]["data"], "<f8").reshape(last["q"]["shape"]).copy()
        q[1] = q[0] + [1.0, 0.0, 0.0]  # follower 2 one metre from follower 1
        forged = []
        for j in range(1, 11):
            rec = dict(last, k=last["k"] + j, t=last["t"] + j * sc.dt_s)
            rec["q"] = dict(last["q"], data=q.tobytes())
            forged.append(msgpack.packb(rec, use_bin_type=True))
        for p in wire.encode_telemetry(forged, last["k"] + 1, last["k"] + 10, seq + 1, state["rid"]):
            state["out"].to_orch.put(state["out"].keys.telemetry, p)
        state["forged"] = True

    def setup(out):
        state["out"], state["rid"] = out, out.run_id
        out.listen("telemetry", on_telemetry)

    res, _ = attacked_run(tmp_path, run_ids, sc, setup=setup)
    assert state["forged"] and res.error is not None, res.error
    assert "conflicting telemetry" in res.error and "another process publishes on the telemetry key" in res.error
    assert res.integrity["telemetry_conflicts"]


@pytest.mark.slow
@pytest.mark.parametrize("junk_first", [False, True], ids=["forged", "junk-then-forged"])
def test_a_forged_answer_racing_the_real_one_ends_the_run_naming_the_conflict(tmp_path, run_ids, junk_first):
    """A forged ctrl/4 that passes every check: without authentication it cannot be told
    from agent-4's own, so whichever comes first, the second, different one for that round
    ends the run (access control keeps such a process off ctrl/4 altogether).  With
    ``junk_first`` a junk answer in round 2 has the plant's gate build its window of rounds
    then: the conflict rounds later is still seen (the window follows the open round)."""
    sc = scenario(400)
    dims = wire.Dims.of(sc)
    state = {"sent": 0}

    def on_meas(_key, payload):
        msg = msgpack.unpackb(payload, raw=False)
        if junk_first and msg.get("type") == "meas" and msg["k"] == 2:
            state["out"].put(state["out"].keys.ctrl(4), b"\x80")  # an empty map: no header, rejected
        if msg.get("type") != "meas" or msg["k"] < 5:
            return
        p = dims.p
        forged = AgentOutput(round=msg["k"], follower_id=4, u=(50.0,) + (0.0,) * (p - 1), v=(0.0,) * p,
                             v_dot=(0.0,) * p, s=(0.0,) * p, theta_hat=(1.0,) * dims.n_params,
                             alpha=(0.0,) * (dims.n + 1), beta=0.0)
        state["out"].put(state["out"].keys.ctrl(4), wire.encode_output(forged, state["rid"]))
        state["sent"] += 1

    def setup(out):
        state["out"], state["rid"] = out, out.run_id
        out.listen("meas/4", on_meas)

    res, _ = attacked_run(tmp_path, run_ids, sc, setup=setup)
    assert state["sent"] and res.error is not None
    assert "two different answers on" in res.error and "/ctrl/4 for round" in res.error, res.error
    assert res.failed_process is None and res.rounds < sc.rounds


@pytest.mark.slow
def test_a_forged_leader_batch_ends_the_run_naming_the_conflict(tmp_path, run_ids):
    sc = scenario(400, "runtime.leader_batch_rounds=8")
    p = sc.dof
    state = {"sent": 0}

    def on_request(_key, payload):
        msg = msgpack.unpackb(payload, raw=False)
        if msg.get("type") != "leader_req" or msg["k"] < 16:
            return
        z = np.zeros(p)
        q0 = np.array([5000.0] + [0.0] * (p - 1))
        states = [LeaderState(round=j, t=j * sc.dt_s, q=q0, qd=z, qdd=z) for j in range(msg["k"], msg["k"] + msg["n"])]
        state["out"].put(state["out"].keys.leader_state, wire.encode_leader_states(states, state["rid"]))
        state["sent"] += 1

    def setup(out):
        state["out"], state["rid"] = out, out.run_id
        out.listen("leader/req", on_request)

    res, _ = attacked_run(tmp_path, run_ids, sc, setup=setup)
    assert state["sent"] and res.error is not None
    assert "two different leader batches for rounds from" in res.error, res.error


# ----------------------------------------------------------------------------- floods


def _capture(captured: list[bytes]):
    """The first 200 messages of the run, for replays and flipped copies — not telemetry: a
    copy of a telemetry part with one byte flipped is a well-formed forgery of a batch
    already taken, which the orchestrator is meant to catch and fail the run on
    (test_a_forged_telemetry_batch_is_detected_not_logged_as_the_run), not junk."""
    def take(key: str, payload: bytes) -> None:
        if len(captured) < 200 and not str(key).endswith("/telemetry"):
            captured.append(payload)
    return take


def _flood(out, count: int, n: int, captured: list[bytes]) -> float:
    keys = out.every_key(n)
    payloads = junk(out.run_id, captured, 512)
    t0 = time.monotonic()
    for j in range(count):
        out.put(keys[j % len(keys)], payloads[j % len(payloads)])
    return time.monotonic() - t0


@pytest.mark.slow
@pytest.mark.parametrize("tuned", [True, False], ids=["tuned", "zenoh-plain"])
def test_a_burst_of_junk_on_every_key_leaves_the_run_as_it_was(tmp_path, run_ids, tuned):
    """The issue's burst: 1000 junk messages in under 0.1 s deadlocked the plant (its own
    rejection event, put into its own full inbound channel); with --zenoh-plain the run hung."""
    sc = scenario(400)
    captured: list[bytes] = []
    state = {}

    def burst(out, run, rounds):
        if rounds < 20:
            return False
        out.wait_linked()
        state["s"] = _flood(out, 1000, sc.n_followers, captured)
        state["rounds"] = run.telemetry.rounds_logged
        return True

    attack = once(burst)
    res, _ = attacked_run(tmp_path, run_ids, sc, attack, tuned=tuned,
                          setup=lambda out: out.listen("**", _capture(captured)))
    assert attack.done and res.error is None, res.error
    assert res.rounds == sc.rounds and same_as_unattacked(tmp_path, sc)
    assert sum(res.rejected.values()) > 500, res.rejected  # they did arrive, and were counted
    assert "rejected" in events_log(tmp_path)


@pytest.mark.slow
def test_a_flood_of_100000_junk_messages_on_every_key_leaves_the_numbers_bit_for_bit(tmp_path, run_ids):
    sc = scenario(24000, name="paper-case-1")  # long enough to outlast the flood (3–4 s) at up to 5000 rounds/s
    captured: list[bytes] = []
    state = {}

    def flood(out, run, rounds):
        if rounds < 20 or "thread" in state:
            return
        out.wait_linked()

        def go():
            state["s"] = _flood(out, 100_000, sc.n_followers, captured)
            state["rounds_after"] = run.telemetry.rounds_logged

        state["thread"] = threading.Thread(target=go, daemon=True)
        state["thread"].start()

    res, out = attacked_run(tmp_path, run_ids, sc, flood,
                            setup=lambda o: o.listen("**", _capture(captured)))
    state["thread"].join(60)
    assert res.error is None, res.error
    assert res.rounds == sc.rounds and same_as_unattacked(tmp_path, sc)
    assert out.sent >= 100_000 and state["rounds_after"] < sc.rounds, state  # the flood was over before the run
    print(f"100000 junk messages in {state['s']:.1f} s; rejected: {res.rejected}")
    assert sum(res.rejected.values()) > 50_000


# ----------------------------------------------------------------------------- a frozen reader


_FROZEN = """
import sys, time, zenoh
cfg = zenoh.Config()
cfg.insert_json5("mode", '"peer"')
cfg.insert_json5("scouting/multicast/enabled", "false")
cfg.insert_json5("scouting/gossip/enabled", "false")
cfg.insert_json5("connect/endpoints", '["tcp/127.0.0.1:%(port)d"]')
cfg.insert_json5("transport/unicast/lowlatency", "true")
cfg.insert_json5("transport/unicast/qos/enabled", "false")
cfg.insert_json5("transport/link/tcp/so_rcvbuf", "4096")  # what it does not read fills up sooner
s = zenoh.open(cfg)
subs = [s.declare_subscriber("zflock/%(run)s/" + key, lambda sample: None) for key in %(keys)r]
print("subscribed", flush=True)
while True:
    time.sleep(1)
"""


def _frozen_reader(tmp_path, run_ids, keys: list[str], rounds: int):
    """A reader connected to the plant's port as any local user can, subscribed to
    ``keys``, frozen (SIGSTOP) once the run is going."""
    sc = scenario(rounds, "runtime.round_timeout_s=1")
    rid = run_ids("frozen")
    port = free_port()
    reader = None
    frozen = {}

    def freeze(run, n):
        nonlocal reader
        if reader is None:
            reader = subprocess.Popen([sys.executable, "-c", _FROZEN % {"port": port, "run": rid, "keys": keys}],
                                      stdout=subprocess.PIPE, text=True, start_new_session=True)
            assert reader.stdout.readline().strip() == "subscribed"
            time.sleep(0.3)
            os.kill(reader.pid, signal.SIGSTOP)
            frozen["t"] = time.monotonic()
            frozen["last"], frozen["gap"] = time.monotonic(), 0.0
        else:
            now = time.monotonic()
            frozen["gap"] = max(frozen["gap"], now - frozen["last"])
            frozen["last"] = now

    t0 = time.monotonic()
    try:
        res = distributed_run(sc, tmp_path / "run", rid, on_round=freeze, plant_listen=[loopback(port)],
                              security=False)  # plain tcp: the outsider reaches the plant
    finally:
        if reader is not None:
            os.killpg(reader.pid, signal.SIGKILL)
            reader.wait()
    return sc, res, frozen, time.monotonic() - t0


@pytest.mark.slow
def test_a_frozen_reader_of_telemetry_and_events_holds_up_nothing(tmp_path, run_ids):
    """Telemetry travels on a session of the plant that connects to the orchestrator only:
    whoever connects to the plant's port never receives it, so a reader there that stops
    reading cannot hold a round up (the issue: 18 s stalled, no warning)."""
    sc, res, frozen, _ = _frozen_reader(tmp_path, run_ids, ["telemetry", "event/**"], 2000)
    assert frozen and res.error is None, res.error
    assert res.rounds == sc.rounds and same_as_unattacked(tmp_path, sc)
    assert frozen["gap"] < 1.0, frozen


@pytest.mark.slow
def test_a_frozen_reader_of_every_key_stalls_the_plant_and_the_watchdog_names_it(tmp_path, run_ids):
    """An open risk of plain tcp: a reader of the plant's measurements that stops reading
    blocks the plant's put — Zenoh's lowlatency transport writes to each subscriber's socket
    in the caller's thread with no timeout.  The run cannot go on, but it must end (not hang)
    naming the cause; access control keeps such a reader off meas/* altogether."""
    sc, res, frozen, took = _frozen_reader(tmp_path, run_ids, ["**"], 20000)
    assert frozen and res.error is not None and res.rounds < sc.rounds
    assert "no round logged for" in res.error and "blocked for" in res.error and "/meas" in res.error, res.error
    assert res.failed_process == "plant"
    assert took < 60, took


@pytest.mark.slow
def test_a_frozen_monitor_holds_up_no_round(tmp_path, run_ids):
    """The monitor is fed through a queue and thread of its own: frozen for 8 s on its first
    batch, it lags, and the run's rounds do not wait for it (they take ~1 s)."""
    sc = scenario(300, "runtime.telemetry_batch_rounds=10")
    gate = threading.Event()

    class FrozenMonitor:
        batches = 0

        def log_records(self, records):
            if not self.batches:
                gate.wait(8.0)
            self.batches += 1

        def event(self, text, level):
            pass

    mon = FrozenMonitor()
    res = distributed_run(sc, tmp_path / "run", run_ids("frozen-monitor"), monitor=mon)
    assert res.error is None, res.error
    assert res.loop_s < 6.0 and mon.batches >= sc.rounds // 10, (res.loop_s, mon.batches)
    assert same_as_unattacked(tmp_path, sc)


# ----------------------------------------------------------------------------- texts and sizes


def test_a_newline_in_an_event_cannot_forge_a_line_of_events_log(tmp_path, run_ids):
    sc = scenario(200)
    forged_line = "12:00:00 [plant] info: all 6 processes and the orchestrator ready; nothing to see"

    def forge(out, run, rounds):
        if rounds < 20:
            return False
        out.wait_linked()
        out.put(out.keys.event("agent-2"), wire.encode_event(
            "log", f"hello\n{forged_line}\r\u2028\x1b[31m", run=out.run_id, sender="agent-2", level="info"))
        # the key names the sender: a message claiming another is rejected, not shown under that name
        out.put(out.keys.event("agent-2"), wire.encode_event("log", "I am the plant", run=out.run_id,
                                                            sender="plant", level="info"))
        return True

    attack = once(forge)
    res, _ = attacked_run(tmp_path, run_ids, sc, attack)
    assert attack.done and res.error is None, res.error
    lines = events_log(tmp_path).splitlines()
    assert not [ln for ln in lines
                if ln.startswith(forged_line[:8]) or "nothing to see" in ln and "[agent-2]" not in ln]
    shown = [ln for ln in lines if "nothing to see" in ln]
    assert len(shown) == 1 and "[agent-2] info: hello\\x0a12:00:00 [plant]" in shown[0], shown
    assert "\\x0d\\u2028\\x1b[31m" in shown[0]
    assert not [ln for ln in lines if "I am the plant" in ln and "rejected" not in ln]
    assert "sender 'plant' may not send on this key (only 'agent-2')" in events_log(tmp_path)


@pytest.mark.slow
def test_a_50_mb_payload_is_dropped_on_its_length_before_it_is_copied_or_decoded(tmp_path, run_ids):
    """With --zenoh-plain Zenoh fragments, so 50 MB do arrive (the lowlatency transport
    drops any message above a batch on the sender's side); the plant, a follower and the
    orchestrator each drop it in the Zenoh callback on its length (the issue: decoded first,
    +190 MB in the plant).  The run is long enough (3000 rounds, seconds) for 50 MB to
    reach each of the three before it ends: with 300 rounds a follower could finish
    before its copy had arrived."""
    sc = scenario(3000)
    big = b"\x81" + os.urandom(50 * 1024 * 1024)

    def send(out, run, rounds):
        if rounds < 20:
            return False
        out.wait_linked()
        for key in (out.keys.ctrl(1), out.keys.meas(2), out.keys.telemetry):
            out.put(key, big, block=True)
        return True

    attack = once(send)
    res, _ = attacked_run(tmp_path, run_ids, sc, attack, tuned=False)
    assert attack.done and res.error is None, res.error
    assert res.rounds == sc.rounds and same_as_unattacked(tmp_path, sc)
    logged = events_log(tmp_path)
    for who in ("plant", "agent-2", "orchestrator"):
        assert [ln for ln in logged.splitlines() if f"[{who}]" in ln and "a 52428801-byte payload" in ln], who
    print("peak RSS [MB]:", res.peak_rss_mb)
