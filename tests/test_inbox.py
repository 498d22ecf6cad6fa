"""The inbound path of every process (zflock/net/inbox.py) and what it checks before a
payload is queued (zflock/net/wire/: Limits, header prefixes, printable texts), without
Zenoh: a fake session hands samples to the callback the way Zenoh does."""
import queue
import threading

import numpy as np
import pytest

from conftest import make_scenario
from zflock.core.types import AgentOutput, LeaderState, Measurement
from zflock.net import wire
from zflock.net.inbox import CONTROL, WAKE, Gate, Inbox, RejectLog

RUN = "inbox-run"


class FakePayload:
    def __init__(self, data: bytes | None, size: int | None = None):
        self.data, self.size = data, len(data) if size is None else size
        self.copied = False

    def __len__(self):
        return self.size

    def to_bytes(self):
        if self.data is None:
            raise AssertionError("copied out of Zenoh")
        self.copied = True
        return self.data


class FakeSample:
    def __init__(self, key, payload):
        self.key_expr, self.payload = key, payload


class FakeSession:
    def __init__(self):
        self.callbacks = {}

    def declare_subscriber(self, key, cb, **_):
        self.callbacks[key] = cb

        class Sub:
            def undeclare(self):
                pass

        return Sub()


def inbox_with(gate, key="k/1"):
    lines = []
    rejects = RejectLog(lambda text, total: lines.append(text))
    inbox = Inbox(rejects)
    session = FakeSession()
    inbox.subscribe(session, key, gate)
    return inbox, session.callbacks[key], rejects, lines


def test_a_payload_larger_than_the_limit_is_dropped_on_its_length_never_copied():
    gate = Gate("ctrl", max_bytes=600, prefixes=(wire.header_prefix("ctrl", RUN, 5),))
    inbox, cb, rejects, lines = inbox_with(gate)
    huge = FakePayload(None, size=50 * 1024 * 1024)
    cb(FakeSample("k/1", huge))
    with pytest.raises(queue.Empty):
        inbox.get(timeout=0.01)
    assert rejects.total == 1
    rejects.flush(force=True)
    assert "a 52428800-byte payload, larger than the 600 bytes" in lines[0]


def test_only_headers_of_the_rounds_admitted_are_queued_and_the_reason_is_kept():
    sc = make_scenario("paper-case-3")
    dims = wire.Dims.of(sc)
    out = AgentOutput(round=5, follower_id=2, u=(0.0,) * 3, v=(0.0,) * 3, v_dot=(0.0,) * 3, s=(0.0,) * 3,
                      theta_hat=(1.0,), alpha=(0.0,) * (dims.n + 1), beta=0.0)
    good = wire.encode_output(out, RUN)
    stale = wire.encode_output(out._replace(round=2), RUN)
    other_run = wire.encode_output(out, "another")
    window = [5, 4]
    gate = Gate("ctrl", max_bytes=wire.Limits.of(sc, RUN).ctrl, prefixes=wire.header_prefixes("ctrl", RUN, window),
                explain=lambda d: wire.explain_header(d, "ctrl", RUN, window))
    inbox, cb, rejects, lines = inbox_with(gate)
    for data in (b"", b"\x93\x01\x02\x03", b"junk" * 10, stale, other_run, good):
        cb(FakeSample("k/1", FakePayload(data)))
    assert inbox.get(timeout=0.1) == (gate, "k/1", good)
    with pytest.raises(queue.Empty):
        inbox.get(timeout=0.01)
    gate.seen.add(("k/1", good))
    cb(FakeSample("k/1", FakePayload(good)))  # a replay of what was taken: dropped before queueing
    with pytest.raises(queue.Empty):
        inbox.get(timeout=0.01)
    rejects.flush(force=True)
    text = "\n".join(lines)
    assert rejects.total == 6
    for reason in ("not msgpack", "message is a msgpack list", "stale message: round 2, expected round 5",
                   "message of run 'another'", "an exact copy of a message already taken"):
        assert reason in text, reason


def test_a_gates_fast_hook_runs_first_after_the_size_check_and_what_it_leaves_gets_every_check():
    """``Gate.fast`` (the receiver's compiled parse of the one message it waits for) takes
    a message before the header and replay checks, which it makes unnecessary; a message
    it leaves goes through ``refresh`` and then every check as before; a payload over the
    size limit never reaches it (nor is it copied); a hook that raises ends the process
    through a CONTROL error, as a handler does."""
    expected = wire.encode_event("log", "the one waited for", run=RUN, sender="plant")
    admitted = wire.encode_event("log", "another, admitted", run=RUN, sender="plant")
    taken, handled, refreshed = [], [], []

    def fast(key, data):
        if data == b"boom":
            raise RuntimeError("a bug in the fast path")
        if data == expected:
            taken.append((key, data))
            return True
        return False

    gate = Gate("meas", max_bytes=600, prefixes=(), fast=fast, refresh=lambda: refreshed.append(1),
                explain=lambda d: "header not admitted", handler=lambda key, data: handled.append(data))
    inbox, cb, rejects, lines = inbox_with(gate)
    cb(FakeSample("k/1", FakePayload(expected)))  # no prefix admits it: only the hook can take it
    assert taken == [("k/1", expected)] and not handled and not refreshed and rejects.total == 0
    cb(FakeSample("k/1", FakePayload(admitted)))  # left by the hook, refused by the (stale) checks
    assert len(refreshed) == 1 and not handled and rejects.total == 1
    # brings the window up to date
    gate.refresh = lambda: setattr(gate, "prefixes", (wire.header_prefix("event", RUN),))
    cb(FakeSample("k/1", FakePayload(admitted)))
    assert handled == [admitted]
    gate.seen.add(("k/1", admitted))
    cb(FakeSample("k/1", FakePayload(admitted)))  # a replay the hook leaves is still dropped as one
    assert handled == [admitted] and rejects.total == 2
    huge = FakePayload(None, size=50 * 1024 * 1024)
    cb(FakeSample("k/1", huge))  # the size check comes first: never copied, never parsed
    assert not huge.copied and len(taken) == 1 and rejects.total == 3
    cb(FakeSample("k/1", FakePayload(b"boom")))
    kind, what, exc = inbox.get(timeout=0.1)
    assert kind is CONTROL and what == "error" and isinstance(exc, RuntimeError)
    rejects.flush(force=True)
    assert "header not admitted" in lines[0] and "an exact copy of a message already taken" in "\n".join(lines)


def test_a_gate_holds_at_most_its_capacity_and_counts_the_rest_and_wakes_are_never_dropped():
    prefix = wire.header_prefix("event", RUN)
    gate = Gate("events", max_bytes=wire.MAX_EVENT_BYTES, prefixes=(prefix,), capacity=3)
    inbox, cb, rejects, lines = inbox_with(gate)
    msgs = [wire.encode_event("log", f"line {i}", run=RUN, sender="agent-1") for i in range(10)]
    for m in msgs:
        cb(FakeSample("k/1", FakePayload(m)))
    inbox.wake()
    inbox.put("left", "agent-3")
    got = [inbox.get(timeout=0.1) for _ in range(5)]
    assert [g[2] for g in got[:3]] == msgs[:3] and got[3][0] is WAKE and got[4] == (CONTROL, "left", "agent-3")
    assert rejects.total == 7 and gate.queued == 0
    cb(FakeSample("k/1", FakePayload(msgs[9])))  # room again once taken
    assert inbox.get(timeout=0.1)[2] == msgs[9]


def test_rejections_are_reported_a_count_per_reason_per_period_with_the_first_examples():
    lines = []
    log = RejectLog(lambda text, total: lines.append((text, total)), period_s=3600, examples=2)
    threads = [threading.Thread(target=lambda j=j: [log.note(f"k/{j}", f"stale message: round {i}, expected round "
                                                                   f"{i + 3}") for i in range(1000)])
               for j in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    log.note("k/x", "not msgpack (ExtraData)")
    assert not log.due() and lines == []  # the period is not over: nothing reported yet
    log.flush(force=True)
    assert len(lines) == 2 and lines[0][1] == 4001
    assert (lines[0][0].startswith("rejected 4000 messages in")
            and "stale message: round 0, expected round 3" in lines[0][0])
    assert lines[1][0].startswith("rejected a message on k/x: not msgpack")
    for i in range(100):  # distinct reasons beyond max_reasons fall into one bucket
        log.note("k", f"message of run 'r{chr(65 + i % 26)}{chr(65 + i // 26)}{i}', this is run 'x'")  # 100 kinds
    log.flush(force=True)
    assert len(lines) == 2 + log.max_reasons + 1 and "for still other reasons" in lines[-1][0]


def test_limits_admit_the_largest_real_messages_and_nothing_larger():
    """The largest message of each type this scenario can produce — a measurement with
    every other agent in range, a full leader batch, a full telemetry part — fits."""
    sc = make_scenario("swarm-16", ["runtime.leader_batch_rounds=64"])
    dims, lim = wire.Dims.of(sc), wire.Limits.of(sc, RUN)
    n, p = dims.n, dims.p
    big = 1 << 62
    rng = np.random.default_rng(1)
    m = Measurement(round=0, follower_id=n, q=rng.standard_normal(p), qd=rng.standard_normal(p),
                    neighbour_ids=np.arange(n), rel_q=rng.standard_normal((n, p)), rel_qd=rng.standard_normal((n, p)))
    assert len(wire.encode_measurement(m, RUN, sc.digest)) + 8 <= lim.meas
    m_late = m._replace(round=big)
    assert len(wire.encode_measurement(m_late, RUN)) <= lim.meas
    states = [LeaderState(round=big + j, t=1e9, q=rng.standard_normal(p), qd=rng.standard_normal(p),
                          qdd=rng.standard_normal(p)) for j in range(64)]
    assert len(wire.encode_leader_states(states, RUN)) <= lim.leader_state
    part = wire.encode_telemetry([b"x" * 100_000], big, big, big, RUN)[0]
    assert len(part) <= lim.telemetry
    assert lim.meas < 2000 and lim.ctrl < 1000 and lim.leader_state < 6000  # sized to the scenario, not 48 KB


def test_printable_escapes_what_could_forge_a_log_line():
    assert wire.printable("plain text, with ünïcode ✓") == "plain text, with ünïcode ✓"
    assert wire.printable("a\nb\rc\x1b[31md\u2028e\u202ef\x00") == "a\\x0ab\\x0dc\\x1b[31md\\u2028e\\u202ef\\x00"
    ev = wire.decode_event(wire.encode_event("log", "x\n12:00:00 [plant] info: y", run=RUN, sender="agent-1"), run=RUN)
    assert "\n" not in ev.text and ev.text == "x\\x0a12:00:00 [plant] info: y"


def test_an_event_is_cut_to_its_limit():
    data = wire.encode_event("log", "€" * 100_000, run=RUN, sender="agent-1", stats={"a": 1})
    assert len(data) <= wire.MAX_EVENT_BYTES
    assert wire.decode_event(data, run=RUN).text.startswith("€" * 100)
