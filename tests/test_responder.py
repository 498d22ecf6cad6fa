"""The answer-the-plant loop's decisions (zflock/net/roleproc.py ``Responder``), without
Zenoh: its requests handed straight to its callbacks, its replies to a publisher that
keeps them.  Replays, conflicts, the plant's stop and a forged one, a digest mismatch, a
rejoiner's first round, and the fast path."""
from __future__ import annotations

import pytest

from zflock.net import wire
from zflock.net.keys import RunKeys
from zflock.net.roleproc import EXIT_ABORTED, EXIT_USAGE, ProcessLog, Responder, RoleProtocol

RUN = "r-responder"
KEYS = RunKeys(RUN)


class Pub:
    def __init__(self):
        self.sent: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.sent.append(payload)


def _role(answered: list, fast=None) -> RoleProtocol:
    """The leader's requests (header k: the first round asked for), answered with the round
    the responder counts and the header's round."""

    def validate(msg, k):
        return wire.decode_leader_request(msg, run=RUN, round=k)

    def answer(msg, k):
        first, count = validate(msg, msg["k"])
        if count == 99:
            raise wire.DigestMismatch("scenario digest 'x', this run's is 'y'")
        answered.append((k, first))
        return f"reply {k} {first}".encode()

    return RoleProtocol(name="leader", alive_key=KEYS.alive("leader"), in_key=KEYS.leader_req,
                        out_key=KEYS.leader_state, request_type="leader_req", max_bytes=4096, answer=answer,
                        validate=validate, expected=lambda k: 4 * k, answer_fast=fast, unit="requests")


@pytest.fixture
def make():
    logs = []

    def new(fast=None, rejoin=False):
        answered: list = []
        log = ProcessLog("leader", RUN)
        logs.append(log)
        r = Responder(_role(answered, fast), log, run_id=RUN, stop_wait_s=2.0, rejoin=rejoin)
        r.pub = Pub()
        r.started = True  # (its token declared: requests may come)
        return r, answered

    yield new
    for log in logs:
        log.close()


def req(first, count=4):
    return wire.encode_leader_request(first, RUN, count)


def stop(text="run finished", level="info"):
    return wire.encode_event("stop", text, run=RUN, sender="plant", level=level)


def test_requests_are_answered_in_order_and_a_replay_is_dropped(make):
    r, answered = make()
    r.on_request(KEYS.leader_req, req(0))
    r.on_request(KEYS.leader_req, req(4))
    assert answered == [(0, 0), (1, 4)] and r.pub.sent == [b"reply 0 0", b"reply 1 4"] and r.k == 2
    r.on_request(KEYS.leader_req, req(4))  # the same bytes again
    assert r.pub.sent == [b"reply 0 0", b"reply 1 4"] and r.log.rejected == 1 and r.done is None
    assert r.window == [8, 0, 4]  # the next one, then those kept for replays and conflicts
    assert r.gate.seen == {(KEYS.leader_req, req(0)), (KEYS.leader_req, req(4))}


def test_a_second_different_request_for_a_round_answered_ends_the_loop(make):
    r, _ = make()
    r.on_request(KEYS.leader_req, req(0))
    r.on_request(KEYS.leader_req, req(0, count=2))
    assert r.done is not None and r.done[0] == EXIT_ABORTED and "two different requests" in r.done[1]
    assert r.pub.sent == [b"reply 0 0"]
    r.on_request(KEYS.leader_req, req(4))  # nothing more is answered
    assert r.pub.sent == [b"reply 0 0"]


def test_a_request_to_reject_is_counted_and_the_loop_waits_for_the_real_one(make):
    r, answered = make()
    r.on_request(KEYS.leader_req, b"\x80")
    r.on_request(KEYS.leader_req, wire.encode_leader_request(0, "another-run", 4))
    assert r.log.rejected == 2 and answered == [] and r.done is None
    r.on_request(KEYS.leader_req, req(0))
    assert answered == [(0, 0)]


def test_a_stop_waits_for_the_plant_to_leave_and_one_followed_by_a_request_was_forged(make, capsys):
    r, _ = make()
    r.on_request(KEYS.leader_req, stop())
    assert r.stop is not None and r.stop[0].text == "run finished" and r.pub.sent == []
    r.on_request(KEYS.leader_req, req(0))  # the plant went on: that stop was not its own
    assert r.stop is None and r.pub.sent == [b"reply 0 0"]
    assert "ignored a 'stop'" in capsys.readouterr().err
    r.on_request(KEYS.leader_req, wire.encode_event("finished", "done", run=RUN, sender="plant"))
    assert r.stop is None and r.log.rejected == 1  # only a stop is acted on


def test_a_digest_mismatch_ends_the_loop_with_a_usage_error(make):
    r, _ = make()
    r.on_request(KEYS.leader_req, req(0, count=99))
    assert r.done is not None and r.done[0] == EXIT_USAGE and "cannot take part in this run" in r.done[1]


def test_a_rejoiner_counts_from_the_round_of_its_first_request(make):
    r, answered = make(rejoin=True)
    assert r.gate.prefixes == (wire.header_prefix("leader_req", RUN), wire.header_prefix("event", RUN))
    r.on_request(KEYS.leader_req, req(28))
    assert answered == [(28, 28)] and r.k == 29 and not r.joining
    assert r.window == [4 * 29, 28]  # from here on, the rounds it expects


def test_the_fast_path_answers_the_expected_request_and_leaves_the_rest(make):
    calls = []

    def fast(payload, hk):
        calls.append(hk)
        return b"fast %d" % hk if payload == req(hk) else None

    r, answered = make(fast=fast)
    assert r.gate.fast == r.on_expected
    assert r.on_expected(KEYS.leader_req, req(0)) is True
    assert r.pub.sent == [b"fast 0"] and r.k == 1 and r.stale and answered == []
    assert r.on_expected(KEYS.leader_req, req(0)) is False  # not the one expected now
    r.refresh()
    assert not r.stale and r.window == [4, 0] and r.gate.seen == {(KEYS.leader_req, req(0))}
    r.on_request(KEYS.leader_req, stop())
    assert r.on_expected(KEYS.leader_req, req(4)) is False  # a stop pending: the general path decides
    r.on_request(KEYS.leader_req, req(4))
    assert r.pub.sent == [b"fast 0", b"fast 4"] and r.stop is None
    r2, _ = make(fast=fast, rejoin=True)
    assert r2.on_expected(KEYS.leader_req, req(0)) is False  # a rejoiner's first request: the general path
