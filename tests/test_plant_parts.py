"""The plant's collaborators on their own, without Zenoh (plant/process.py names them):
the outage book's bookkeeping, the leader feed's asks and its conflict rule, the control
intake's replays, conflicts and late answers, the telemetry batches, the pace keeper's
controls, and the truth's step against the step functions it calls."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import make_scenario
from plant.intake import ControlIntake, RoundAnswers
from plant.leader_feed import LeaderFeed
from plant.outages import OutageBook
from plant.pace import PaceKeeper
from plant.process import Abort
from plant.telemetry import TelemetryOut
from zflock.core import kernels
from zflock.core.types import LeaderState
from zflock.net import wire
from zflock.net.keys import RunKeys
from zflock.net.roleproc import ProcessLog

RUN = "r-parts"
KEYS = RunKeys(RUN)


@pytest.fixture(scope="module")
def sc():
    return make_scenario("paper-case-3", ["scenario.duration_s=1", 'runtime.on_follower_loss="drift"'])


@pytest.fixture
def log():
    log = ProcessLog("plant", RUN)  # no session: stderr only, rejections counted
    yield log
    log.close()


class Wakes:
    def __init__(self):
        self.count = 0

    def __call__(self):
        self.count += 1


class Pub:
    """A publisher that keeps what is put."""

    def __init__(self):
        self.sent: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.sent.append(payload)


# ----------------------------------------------------------------------------- outage book


def _book(sc, log, wake=None):
    dims = wire.Dims.of(sc)
    watched = {"leader", "orchestrator"} | {f"agent-{i}" for i in range(1, dims.n + 1)}
    return OutageBook(dims.n, dims, RUN, "drift", watched, log, wake or Wakes())


def test_a_follower_lost_in_a_round_it_has_not_answered_gets_the_lost_row_from_that_round(sc, log):
    book = _book(sc, log)
    n, width, p = sc.n_followers, book.width, sc.dof
    book.rows = np.arange(n * width, dtype=float).reshape(n, width) + 1.0  # the last round's rows
    r = RoundAnswers(7, n, [None] * n)
    book.fill(r)
    assert r.missing == n and book.answered.all()
    assert book.lose(2, 7, "gone", r) == 7
    row = np.frombuffer(r.blocks[1], dtype="<f8")
    assert (row[:p] == 0).all() and (row[p:] == book.rows[1][p:]).all()  # u = 0, the rest held
    assert r.missing == n - 1 and book.answered.tolist() == [True, False, True, True]
    assert book.outages == [{"follower": 2, "from_round": 7, "to_round": None}]
    assert book.late_prefixes == wire.header_prefixes("ctrl", RUN, [7])
    assert book.lose(2, 7, "again", r) is None and r.missing == n - 1  # lost once
    r8 = RoundAnswers(8, n, [None] * n)
    book.fill(r8)  # the next round: its row is there from the start
    assert r8.missing == n - 1 and r8.blocks[1] is not None and r8.blocks[0] is None
    assert book.stats() == {"outages": book.outages, "outages_total": 1, "late_answers": [0] * n}


def test_a_follower_lost_after_its_answer_is_lost_from_the_next_round(sc, log):
    book = _book(sc, log)
    n = sc.n_followers
    r = RoundAnswers(3, n, [None] * n)
    book.fill(r)
    r.blocks[0] = b"its answer"
    assert book.lose(1, 3, "gone", r) == 4
    assert r.blocks[0] == b"its answer" and r.missing == n and book.answered.all()
    assert book.outages == [{"follower": 1, "from_round": 4, "to_round": None}]


def test_a_rejoined_follower_closes_its_outage_and_one_lost_again_before_answering_reopens_it(sc, log):
    book = _book(sc, log)
    n = sc.n_followers
    book.watching = True
    r = RoundAnswers(5, n, [None] * n)
    book.fill(r)
    book.lose(3, 5, "gone", r)
    book.on_join("agent-3")
    book.on_join("agent-2")  # not lost: no news
    assert book.joins == [3]
    book.take_back(9)
    assert 3 not in book.out and book.outages == [{"follower": 3, "from_round": 5, "to_round": 9}]
    assert book.late_prefixes == ()
    r9 = RoundAnswers(9, n, [None] * n)
    book.fill(r9)
    assert r9.missing == n  # it is waited for again
    book.lose(3, 9, "never answered", r9)  # taken back at 9, lost at 9: the same outage goes on
    assert book.outages == [{"follower": 3, "from_round": 5, "to_round": None}]
    book.take_back(12)  # no join since: nothing changes
    assert book.outages[0]["to_round"] is None and 3 in book.out


def test_liveliness_counts_only_while_watching_and_a_lost_followers_leaving_is_no_news(sc, log):
    wakes = Wakes()
    book = _book(sc, log, wakes)
    book.on_leave("agent-1")
    assert book.vanished == [] and wakes.count == 0  # not under way yet
    book.watching = True
    book.on_leave("monitor")  # not watched
    book.on_leave("leader")
    assert book.vanished == ["leader"] and wakes.count == 1
    book.lose(2, 0, "gone", None)
    book.on_leave("agent-2")
    assert book.vanished == ["leader"] and wakes.count == 1


def test_two_followers_vanishing_together_under_drift_are_two_losses_not_an_abort():
    """A host lost takes two followers: the liveliness thread appends the second to the
    vanished list while the main thread is losing the first.  Under drift/restart that is
    a second loss (the next check's), never an abort naming it; a watched process that is
    not a follower still ends the run."""
    from plant.process import Plant

    class Stand:
        tolerant = True

        class watchdog:
            @staticmethod
            def expired():
                return False

        def __init__(self):
            self._vanished = ["agent-4"]
            self.lost = []

        def _lose(self, i, k, why):
            self.lost.append(i)
            if i == 4:
                self._vanished.append("agent-3")  # (the other thread, meanwhile)

    st = Stand()
    Plant._check(st, 100, None, None)  # would raise Abort("agent-3 exited ...") before
    assert st.lost == [4] and st._vanished == ["agent-3"]
    Plant._check(st, 100, None, None)
    assert st.lost == [4, 3] and st._vanished == []
    st._vanished.append("leader")
    with pytest.raises(Abort, match="leader exited"):
        Plant._check(st, 101, None, None)


# ----------------------------------------------------------------------------- leader feed


def _states(first, count, p=3, shift=0.0):
    return [LeaderState(round=j, t=0.01 * j, q=np.full(p, j + shift), qd=np.zeros(p), qdd=np.zeros(p))
            for j in range(first, first + count)]


def _feed(sc, log, batch=4, rounds=10):
    return LeaderFeed(run_id=RUN, digest=sc.digest, dims=wire.Dims.of(sc), rounds=rounds, batch_rounds=batch,
                      key=KEYS.leader_state, req_key=KEYS.leader_req, max_bytes=10**6, log=log, pub=Pub())


def test_the_leader_feed_asks_a_batch_at_a_time_up_to_the_last_round(sc, log):
    feed = _feed(sc, log, batch=4, rounds=10)  # rounds 0..10: the final record's state too
    feed.ask(0)
    feed.ask(3)  # already asked
    feed.ask(4 + 4)
    feed.ask(100)
    asked = [wire.decode_leader_request(m, run=RUN) for m in feed.pub.sent]
    assert asked == [(0, 4), (4, 4), (8, 3)]
    assert list(feed.pending) == asked and feed.asked == 11 and feed.putting is None


def test_the_leader_feed_takes_the_batch_asked_for_drops_a_replay_and_aborts_on_a_different_one(sc, log):
    feed = _feed(sc, log)
    feed.ask(4)
    first = wire.encode_leader_states(_states(0, 4), RUN, sc.digest)
    feed.take(first, 0)
    assert sorted(feed.states) == [0, 1, 2, 3] and feed.taken == {0: first} and log.rejected == 0
    feed.take(first, 2)  # the same bytes again
    assert log.rejected == 1
    feed.take(wire.encode_leader_states(_states(20, 4), RUN), 2)  # a batch no one asked for
    assert log.rejected == 2
    feed.take(wire.encode_leader_states(_states(4, 3), RUN), 2)  # the batch asked next, of the wrong size
    assert log.rejected == 3 and 4 not in feed.states
    with pytest.raises(Abort, match="two different leader batches for rounds from 0") as err:
        feed.take(wire.encode_leader_states(_states(0, 4, shift=0.5), RUN, sc.digest), 2)
    assert err.value.who is None and err.value.k == 2


def test_the_leader_feed_ends_the_run_for_a_leader_of_another_scenario(sc, log):
    feed = _feed(sc, log)
    feed.ask(0)
    with pytest.raises(Abort, match="the leader cannot take part in this run") as err:
        feed.take(wire.encode_leader_states(_states(0, 4), RUN, "f" * 16), 0)
    assert err.value.who == "leader"


# ----------------------------------------------------------------------------- control intake


def _intake(sc, log):
    dims = wire.Dims.of(sc)
    book = _book(sc, log)
    completed: list = []
    wakes = Wakes()
    intake = ControlIntake(n=dims.n, run_id=RUN, digest=sc.digest, dims=dims, keys=KEYS, max_bytes=10**6,
                           book=book, log=log, complete=completed.append, wake=wakes)
    return intake, book, completed, wakes


def _answer(sc, k, i, scale=1.0):
    dims = wire.Dims.of(sc)
    block = (np.arange(4 * dims.p + dims.n_params + dims.n + 2, dtype=float) + i) * scale
    return wire.encode_output_block(k, i, block, dims, RUN, sc.digest)


def test_the_intake_takes_each_answer_once_and_completes_the_round_with_the_last(sc, log):
    intake, _, completed, _ = _intake(sc, log)
    n = sc.n_followers
    r = intake.open_round(3)
    for i in range(1, n + 1):
        payload = _answer(sc, 3, i)
        if not intake.expected(KEYS.ctrl(i), payload):  # the fast path (compiled), else the general one
            assert not kernels.AVAILABLE
            intake.on_ctrl(KEYS.ctrl(i), payload)
        assert r.missing == n - i
    assert completed == [r] and intake.abort is None and log.rejected == 0
    assert r.blocks[0] == wire.decode_output_block(_answer(sc, 3, 1), run=RUN, follower_id=1, dims=wire.Dims.of(sc),
                                                   round=3)
    assert not intake.expected(KEYS.ctrl(1), _answer(sc, 3, 1))  # taken: left to the general path


def test_the_intake_drops_a_replay_and_posts_an_abort_for_a_different_answer(sc, log):
    intake, _, completed, wakes = _intake(sc, log)
    intake.open_round(3)
    intake.on_ctrl(KEYS.ctrl(2), _answer(sc, 3, 2))
    intake.on_ctrl(KEYS.ctrl(2), _answer(sc, 3, 2))  # the same bytes
    assert log.rejected == 1 and intake.abort is None and wakes.count == 0
    intake.on_ctrl(KEYS.ctrl(2), _answer(sc, 3, 2, scale=2.0))
    assert isinstance(intake.abort, Abort) and intake.abort.k == 3 and wakes.count == 1
    assert "two different answers on" in intake.abort.text and intake.abort.who is None
    first = intake.abort
    intake.on_ctrl(KEYS.ctrl(2), _answer(sc, 3, 2, scale=3.0))
    assert intake.abort is first and wakes.count == 1 and completed == []  # (nothing more is taken)


def test_a_second_answer_for_a_round_already_taken_is_a_conflict_or_a_replay(sc, log):
    intake, _, _, _ = _intake(sc, log)
    r3 = intake.open_round(3)
    for i in range(1, sc.n_followers + 1):
        intake.on_ctrl(KEYS.ctrl(i), _answer(sc, 3, i))
    assert r3.missing == 0
    intake.open_round(4)
    intake.on_ctrl(KEYS.ctrl(1), _answer(sc, 3, 1))  # last round's again
    assert log.rejected == 1 and intake.abort is None
    intake.on_ctrl(KEYS.ctrl(1), _answer(sc, 3, 1, scale=-1.0))  # last round's, different
    assert intake.abort is not None and intake.abort.k == 3


def test_the_intake_counts_a_lost_followers_answer_as_late_and_names_a_refused_one(sc, log):
    intake, book, _, _ = _intake(sc, log)
    r = intake.open_round(5)
    book.fill(r)
    book.lose(3, 5, "gone", r)
    intake.on_ctrl(KEYS.ctrl(3), _answer(sc, 5, 3))
    assert not intake.expected(KEYS.ctrl(3), _answer(sc, 5, 3))
    intake.on_ctrl(KEYS.ctrl(3), _answer(sc, 4, 3))  # of the round it was lost in: late too, not refused
    assert book.late == [0, 0, 2, 0] and log.rejected == 0
    # lost while its answer was being checked: the loss and the taking hold the same lock
    block = wire.decode_output_block(_answer(sc, 5, 3), run=RUN, follower_id=3, dims=wire.Dims.of(sc), round=5)
    intake._take(r, 3, KEYS.ctrl(3), _answer(sc, 5, 3), block)
    assert book.late == [0, 0, 3, 0] and r.taken[2] is None and r.missing == sc.n_followers - 1
    intake.on_ctrl(KEYS.ctrl(9), _answer(sc, 5, 2))  # no such follower
    intake.on_ctrl(KEYS.ctrl(1), _answer(sc, 9, 1))  # a round not open
    assert log.rejected == 2 and intake.abort is None
    assert intake.refused_note("agent-1", 5).startswith("; an answer on its key for round 5 was refused: ")
    assert intake.refused_note("agent-2", 5) == "" and intake.refused_note("leader", 5) == ""


def test_the_intakes_gate_window_follows_the_open_round_and_the_lost_followers_rounds(sc, log):
    intake, book, _, _ = _intake(sc, log)
    intake.refresh()
    assert intake.gate.prefixes == () and "no round is open" in intake.explain(_answer(sc, 0, 1))
    r = intake.open_round(4)
    intake.refresh()
    assert intake.window == [4, 3, 2]
    book.fill(r)
    book.lose(1, 4, "gone", r)
    intake.open_round(6)
    intake.refresh()
    assert intake.window == [6, 5, 4]
    assert intake.gate.prefixes == wire.header_prefixes("ctrl", RUN, [6, 5, 4]) + book.late_prefixes


# ----------------------------------------------------------------------------- telemetry


class Sender:
    def __init__(self):
        self.batches: list[list[bytes]] = []

    def send(self, parts):
        self.batches.append(parts)
        return True


def test_telemetry_goes_out_in_numbered_batches_of_the_rounds_logged(sc):
    from zflock.core.record import make_final_record
    from plant.dynamics import plant_init

    tel = TelemetryOut(Sender(), RUN, batch_rounds=3, max_age_s=1e9)
    record = make_final_record(plant_init(sc), _states(0, 1)[0], sc.sensing_radius_m)
    for k in range(7):
        tel.log_record({**record, "k": k})
    assert len(tel.sender.batches) == 2 and tel.seq == 2
    tel.flush()
    tel.flush()  # nothing waits: no batch
    parts = [wire.decode_telemetry_part(p, run=RUN) for batch in tel.sender.batches for p in batch]
    assert [(t.seq, t.k, t.last_k, t.n_records) for t in parts] == [(0, 0, 2, 3), (1, 3, 5, 3), (2, 6, 6, 1)]
    old = TelemetryOut(Sender(), RUN, batch_rounds=50, max_age_s=0.0)  # every record is old enough to go
    old.log_record(record)
    assert old.seq == 1


# ----------------------------------------------------------------------------- pace keeper


def test_the_pace_keeper_takes_newer_controls_only_and_says_when_a_pause_must_be_announced(log):
    pk = PaceKeeper(dt_s=0.01, rounds=100, pace=None, start_paused=False, control_key=KEYS.control, run_id=RUN,
                    max_bytes=10**4)
    pk.log = log
    pause = wire.encode_control("pause", run=RUN, seq=1)
    assert pk.take_control(pause, at=3, waiting=None) is False  # a round under way: it pauses at its end
    assert pk.pacer.halted and pk.paused_by == {"cmd": "pause", "seq": 1}
    assert pk.take_control(pause, at=3, waiting=None) is False and log.rejected == 1  # a replay
    assert pk.take_control(wire.encode_control("pause", run=RUN, seq=2), at=3, waiting=3) is True
    pk.say_paused(3)
    assert pk.announced == 3
    pk.take_control(wire.encode_control("resume", run=RUN, seq=3), at=3, waiting=3)
    assert not pk.pacer.paused and pk.announced is None and pk.pacer.free


# ----------------------------------------------------------------------------- truth


def test_the_truth_steps_and_senses_as_the_step_functions_do(sc):
    from plant.dynamics import measure, plant_init, plant_params_from_scenario, plant_step
    from plant.truth import Truth

    params = plant_params_from_scenario(sc)
    dims = wire.Dims.of(sc)
    codec = wire.MeasEncoder(RUN, sc.digest)
    leaders = _states(0, 3)
    truth = Truth(sc, params, dims, codec, leaders[0])
    p0 = plant_init(sc)
    assert truth.measure(0) == codec.encode_all(measure(p0, leaders[0], sc.sensing_radius_m))
    u = np.linspace(-1, 1, dims.n * dims.p).reshape(dims.n, dims.p)
    blocks = [np.concatenate([u[i], np.zeros(3 * dims.p + dims.n_params + dims.n + 2)]).tobytes()
              for i in range(dims.n)]
    done = truth.step(blocks, leaders[1], None)
    assert done[0] is not truth.plant and done[1] is leaders[0] and done[5] is None
    assert np.array_equal(done[3].u, u)
    want = plant_step(p0, u, params)
    assert truth.plant.q.tobytes() == want.q.tobytes() and truth.plant.qd.tobytes() == want.qd.tobytes()
    assert truth.measure(1) == codec.encode_all(measure(want, leaders[1], sc.sensing_radius_m))
