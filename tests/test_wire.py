"""The wire schema (zflock/net/wire/) and key expressions (zflock/net/keys.py): exact round trips,
and every kind of bad message rejected with a reason before it can reach the math."""
import math

import msgpack
import numpy as np
import pytest

from zflock import store as runlog
from zflock.net import wire
from zflock.net.keys import KeyExprError, RunKeys, check_run_id, parse_process_name, process_name, run_processes
from zflock.core.types import AgentOutput, LeaderState, Measurement
from zflock.net.wire import Dims, WireError

RUN = "test-run-1"
DIMS = Dims(n=4, p=3, n_params=1)
DIGEST = "0123456789abcdef"
rng = np.random.default_rng(7)


def rand(*shape):
    """Awkward float64 values: subnormals, huge, negative zero, many mantissa bits."""
    x = rng.standard_normal(shape) * 10.0 ** rng.integers(-300, 300, size=shape)
    if x.size:
        x.flat[0] = -0.0
    if x.size > 1:
        x.flat[1] = 5e-324
    return x


def meas(k=3, i=2, ids=(0, 1, 3)):
    ids = np.array(ids, dtype=np.int64)
    return Measurement(round=k, follower_id=i, q=rand(3), qd=rand(3), neighbour_ids=ids,
                       rel_q=rand(len(ids), 3), rel_qd=rand(len(ids), 3))


def output(k=3, i=2):
    return AgentOutput(round=k, follower_id=i, u=rand(3), v=rand(3), v_dot=rand(3), s=rand(3),
                       theta_hat=rand(1), alpha=rand(5), beta=float(rand(1)[0]))


def leader(k=4):
    return LeaderState(round=k, t=0.01 * k, q=rand(3), qd=rand(3), qdd=rand(3))


def same_bits(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def tamper(data: bytes, **changes) -> bytes:
    msg = msgpack.unpackb(data, raw=False)
    for k, v in changes.items():
        if v is KeyError:
            del msg[k]
        else:
            msg[k] = v
    return msgpack.packb(msg, use_bin_type=True)


# ----------------------------------------------------------------------------- round trips


def test_measurement_round_trip_is_bit_exact():
    m = meas()
    back = wire.decode_measurement(wire.encode_measurement(m, RUN), run=RUN, follower_id=2, dims=DIMS, round=3)
    assert back.round == 3 and back.follower_id == 2
    for f in ("q", "qd", "rel_q", "rel_qd", "neighbour_ids"):
        assert same_bits(getattr(back, f), getattr(m, f)), f
    # plain floats in a follower's process: tuples, rows of tuples (no numpy on its path)
    assert type(back.q) is tuple and type(back.rel_q[0]) is tuple and type(back.neighbour_ids[0]) is int


def test_measurement_without_neighbours():
    m = meas(ids=())
    back = wire.decode_measurement(wire.encode_measurement(m, RUN), run=RUN, follower_id=2, dims=DIMS)
    assert back.rel_q == () and back.rel_qd == () and back.neighbour_ids == () and same_bits(back.q, m.q)


def test_output_and_leader_round_trips_are_bit_exact():
    o = output()
    back = wire.decode_output(wire.encode_output(o, RUN), run=RUN, follower_id=2, dims=DIMS, round=3)
    for f in ("u", "v", "v_dot", "s", "theta_hat", "alpha"):
        assert same_bits(getattr(back, f), getattr(o, f)), f
    assert back.beta == o.beta and math.copysign(1, back.beta) == math.copysign(1, o.beta)
    batch = [leader(k) for k in range(4, 9)]
    back = wire.decode_leader_states(wire.encode_leader_states(batch, RUN), run=RUN, dims=DIMS, round=4, count=5)
    assert [b.round for b in back] == [4, 5, 6, 7, 8]
    for b, s in zip(back, batch):
        assert b.t == s.t and all(same_bits(getattr(b, f), getattr(s, f)) for f in ("q", "qd", "qdd"))
    assert wire.decode_leader_request(wire.encode_leader_request(7, RUN, 16), run=RUN, round=7) == (7, 16)


def test_leader_batches_are_checked_against_the_request():
    data = wire.encode_leader_states([leader(k) for k in range(16, 32)], RUN)
    with pytest.raises(WireError, match="16 leader states where 8 were asked for"):
        wire.decode_leader_states(data, run=RUN, dims=DIMS, round=16, count=8)
    with pytest.raises(WireError, match="stale message: round 16, expected round 32"):
        wire.decode_leader_states(data, run=RUN, dims=DIMS, round=32, count=16)
    msg = msgpack.unpackb(data, raw=False)
    for change, reason in (({"t": msg["t"][:-1]}, "field 't' is not a list of 16 times"),
                           ({"dims": [3, 15]}, "'dims'"), ({"n": 0}, "field 'n' = 0")):
        with pytest.raises(WireError, match=reason):
            wire.decode_leader_states(msgpack.packb({**msg, **change}, use_bin_type=True), run=RUN, dims=DIMS,
                                      round=16)
    with pytest.raises(WireError, match="field 'n'"):
        wire.decode_leader_request(wire.unpack(wire.encode_leader_request(0, RUN, 0)), run=RUN, round=0)


def test_a_leader_batch_is_bounded_by_the_scenario_s_own_limit():
    """One bound for one meaning: the wire refuses a leader request or batch of more rounds
    than ``runtime.leader_batch_rounds`` may be (zflock.core.scenario.MAX_LEADER_BATCH)."""
    from zflock.core.scenario import MAX_LEADER_BATCH

    assert wire.MAX_LEADER_BATCH == MAX_LEADER_BATCH
    ok = wire.decode_leader_request(wire.unpack(wire.encode_leader_request(0, RUN, MAX_LEADER_BATCH)), run=RUN, round=0)
    assert ok[1] == MAX_LEADER_BATCH
    with pytest.raises(WireError, match="field 'n'"):
        wire.decode_leader_request(wire.unpack(wire.encode_leader_request(0, RUN, MAX_LEADER_BATCH + 1)),
                                   run=RUN, round=0)
    big = wire.encode_leader_states([leader(k) for k in range(MAX_LEADER_BATCH + 1)], RUN)
    with pytest.raises(WireError, match="field 'n'"):
        wire.decode_leader_states(big, run=RUN, dims=DIMS, round=0)


def test_events_round_trip():
    data = wire.encode_event("abort", "agent-3 vanished", run=RUN, sender="plant", k=12, level="error",
                             who="agent-3", stats={"batches": 2})
    ev = wire.decode_event(data, run=RUN)
    assert (ev.kind, ev.level, ev.text, ev.sender, ev.k, ev.who, ev.stats) == (
        "abort", "error", "agent-3 vanished", "plant", 12, "agent-3", {"batches": 2})
    with pytest.raises(WireError, match="sender"):
        wire.decode_event(data, run=RUN, sender="orchestrator")


def test_nan_anywhere_in_a_large_block_is_found():
    o = output()
    alpha = rand(41)  # a block of > 32 floats takes numpy's finiteness check
    alpha[3] = -np.inf
    data = wire.encode_output(AgentOutput(**{**o._asdict(), "alpha": alpha}), RUN)
    with pytest.raises(WireError, match=r"'alpha' holds a non-finite number \(-inf at element 3\)"):
        wire.decode_output(data, run=RUN, follower_id=2, dims=Dims(n=40, p=3, n_params=1), round=3)
    o40 = AgentOutput(**{**o._asdict(), "alpha": rand(41)})
    back = wire.decode_output(wire.encode_output(o40, RUN), run=RUN, follower_id=2, dims=Dims(40, 3, 1))
    assert same_bits(back.alpha, o40.alpha)


def test_unknown_extra_fields_are_ignored():
    data = tamper(wire.encode_output(output(), RUN), link_delay_s=0.01, signature=b"\x00" * 32)
    assert wire.decode_output(data, run=RUN, follower_id=2, dims=DIMS, round=3).round == 3


def test_record_bytes_match_the_run_log_format(tmp_path):
    rec = {"k": 3, "t": 0.03, "final": False, "q": rand(4, 3), "qd": rand(4, 3), "q0": rand(3), "qd0": rand(3),
           "qdd0": rand(3), "neighbours": [[0, 2], [1], [], [3]], "u": rand(4, 3), "v": rand(4, 3),
           "v_dot": rand(4, 3), "s": rand(4, 3), "theta_hat": rand(4, 1), "alpha": rand(4, 5), "beta": rand(4)}
    rec["neighbours"][3] = [2]
    packed = wire.pack_record(rec)
    back = wire.unpack_record(packed, DIMS)
    writer = runlog.RunLogWriter(tmp_path, {"n_followers": 4})  # the orchestrator stores the decoded record
    writer.write(back)
    writer.close()
    (logged,) = runlog.read_records(tmp_path)
    assert (logged["neighbours"] == rec["neighbours"]
            and all(same_bits(logged[k], rec[k]) for k in ("q", "alpha", "beta")))
    for key in ("q", "u", "alpha", "beta", "theta_hat"):
        assert same_bits(back[key], rec[key])
    batch = wire.unpack_records([packed], DIMS)[0]  # the compiled batch decoder, where built
    for key in ("q", "u", "alpha", "beta", "theta_hat"):
        assert not back[key].flags.writeable and not batch[key].flags.writeable and same_bits(batch[key], rec[key])
    final = {k: rec[k] for k in ("k", "t", "q", "qd", "q0", "qd0", "qdd0", "neighbours")} | {"final": True}
    assert wire.unpack_record(wire.pack_record(final), DIMS)["final"] is True
    with pytest.raises(WireError, match="shape"):
        wire.unpack_record(wire.pack_record(rec | {"alpha": rand(4, 4)}), DIMS)
    with pytest.raises(WireError, match="non-finite"):
        wire.unpack_record(wire.pack_record(rec | {"u": np.full((4, 3), np.inf)}), DIMS)
    with pytest.raises(WireError, match="neighbours"):
        wire.unpack_record(wire.pack_record(rec | {"neighbours": [[9]] * 4}), DIMS)
    for key, wrong in (("q", np.ones((4, 3), dtype=np.int64)), ("beta", np.ones(4, dtype=bool))):  # not float64
        with pytest.raises(WireError, match=f"field '{key}' has dtype '.(i8|b1)', expected '<f8'"):
            wire.unpack_record(wire.pack_record(rec | {key: wrong}), DIMS)
        assert [type(r) for r in wire.unpack_records([wire.pack_record(rec | {key: wrong})], DIMS)] == [WireError]


def test_telemetry_is_split_below_the_lowlatency_frame_and_reassembled():
    records = [bytes(rng.integers(0, 256, 20_000, dtype=np.uint8)) for _ in range(7)]  # 140 kB
    parts = wire.encode_telemetry(records, first_k=10, last_k=16, seq=0, run=RUN)
    assert len(parts) > 1 and all(len(p) < wire.MAX_MESSAGE_BYTES for p in parts)
    asm = wire.TelemetryAssembler()
    got = [asm.feed(wire.decode_telemetry_part(p, run=RUN)) for p in parts]
    assert got[:-1] == [[]] * (len(parts) - 1) and got[-1] == [(0, records)] and asm.last_k == 16
    second = wire.encode_telemetry(records[:1], 17, 17, seq=1, run=RUN)
    assert asm.feed(wire.decode_telemetry_part(second[0], run=RUN)) == [(1, records[:1])]
    assert not asm.conflicts and not asm.lost and asm.duplicates == 0


def _batch(seq: int, k: int, fill: int = 0) -> bytes:
    """A one-part telemetry batch of one fake record for round k (``fill`` tells versions apart)."""
    return wire.encode_telemetry([bytes([fill]) * 100], k, k, seq=seq, run=RUN)[0]


def _feed(asm, data: bytes):
    return asm.feed(wire.decode_telemetry_part(data, run=RUN))


def test_a_second_different_telemetry_batch_is_a_conflict_never_a_silent_replacement():
    """A forged batch with the next sequence number, sent before the plant's, must neither
    replace the plant's nor knock it out as "out of order" unnoticed: the first is kept,
    the second is a conflict, and an exact copy is only a duplicate."""
    asm = wire.TelemetryAssembler()
    assert _feed(asm, _batch(0, 0)) == [(0, [bytes(100)])]
    forged, genuine = _batch(1, 1, fill=7), _batch(1, 1, fill=0)
    assert _feed(asm, forged) == [(1, [bytes([7]) * 100])]
    assert _feed(asm, genuine) == [] and len(asm.conflicts) == 1 and "batch 1" in asm.conflicts[0]
    assert _feed(asm, forged) == [] and asm.duplicates == 1 and len(asm.conflicts) == 1
    assert _feed(asm, _batch(2, 2)) == [(2, [bytes(100)])]  # the genuine stream goes on


def test_a_lost_telemetry_batch_is_counted_and_skipped_and_a_gap_can_fill():
    asm = wire.TelemetryAssembler(hold=3)
    _feed(asm, _batch(0, 0))
    assert _feed(asm, _batch(2, 2)) == []  # batch 1 is late: held
    assert _feed(asm, _batch(1, 1)) == [(1, [bytes(100)]), (2, [bytes(100)])] and not asm.lost
    for seq in (4, 5):
        assert _feed(asm, _batch(seq, seq)) == []
    assert [s for s, _ in _feed(asm, _batch(6, 6))] == [4, 5, 6] and asm.lost == [3]  # 3 later ones complete
    assert _feed(asm, _batch(3, 3)) == [] and "counted lost" in asm.conflicts[0]
    assert [s for s, _ in _feed(asm, _batch(8, 8))] == []
    assert [s for s, _ in asm.finish(batches=10)] == [8] and asm.lost == [3, 7, 9]
    with pytest.raises(WireError, match="too far ahead"):
        _feed(wire.TelemetryAssembler(hold=2), _batch(9, 9))


def test_oversized_message_refused_at_encoding():
    m = meas(ids=range(0, 1))
    big = Measurement(round=0, follower_id=1, q=m.q, qd=m.qd, neighbour_ids=np.arange(2, 2002, dtype=np.int64),
                      rel_q=rand(2000, 3), rel_qd=rand(2000, 3))
    with pytest.raises(WireError, match="frame limit"):
        wire.encode_measurement(big, RUN)


# ----------------------------------------------------------------------------- rejections

GOOD_CTRL = wire.encode_output(output(), RUN)


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b"", "not msgpack"),
        (b"\xc1garbage", "not msgpack"),
        (msgpack.packb([1, 2, 3]), "expected a map"),
        (tamper(GOOD_CTRL, v=KeyError), "schema version"),
        (tamper(GOOD_CTRL, v=1), "schema version 1, this build speaks \\[3\\]"),  # v1 leader messages were per round
        (tamper(GOOD_CTRL, v=2), "schema version 2, this build speaks \\[3\\]"),  # v2 ctrl carried α dense
        (tamper(GOOD_CTRL, type="meas"), "'meas' message"),
        (tamper(GOOD_CTRL, run="other-run"), "run 'other-run'"),
        (tamper(GOOD_CTRL, **{"from": "agent-3"}), "sender 'agent-3'"),
        (tamper(GOOD_CTRL, id=3), "follower 3 on follower 2"),
        (tamper(GOOD_CTRL, k=2), "stale message: round 2"),
        (tamper(GOOD_CTRL, k=4), "early message: round 4"),
        (tamper(GOOD_CTRL, k=-1), "not a round number"),
        (tamper(GOOD_CTRL, k=1.5), "not a round number"),
        (tamper(GOOD_CTRL, f=KeyError), "float block"),
        (tamper(GOOD_CTRL, f=[1.0, 2.0]), "float block"),
        (tamper(GOOD_CTRL, f=b"\0" * 16), "16 bytes"),
        (tamper(GOOD_CTRL, dims=[3, 1, 5]), r"'dims' = \[3, 1, 5\], expected \[3, 1, 4, m\] \(0 <= m <= 4\)"),
        (tamper(GOOD_CTRL, dims=[3, 1, 4]), r"'dims' = \[3, 1, 4\], expected \[3, 1, 4, m\]"),  # v2's dims
        (tamper(GOOD_CTRL, dims=[3, 1, 4, 5]), r"'dims' = \[3, 1, 4, 5\]"),
        (tamper(GOOD_CTRL, dims=[3, 1, 4, 3]), "field 'aj' is not a list of 3 integers"),
        (tamper(GOOD_CTRL, aj=[0, 1, 3, 3]), "'aj' = \\[0, 1, 3, 3\\] is not ascending"),
        (tamper(GOOD_CTRL, aj=[0, 1, 2, 4]), "without 2"),
        (tamper(GOOD_CTRL, aj=[0, 1, 3, 5]), "in 0..4"),
        (tamper(GOOD_CTRL, aj=[4, 3, 1, 0]), "is not ascending"),
        (tamper(GOOD_CTRL, aj="0134"), "'aj' is not a list"),
        (tamper(GOOD_CTRL, dims=KeyError), "'dims' = None"),
        (wire.encode_output(AgentOutput(**{**output()._asdict(), "u": np.array([1.0, np.nan, 2.0])}), RUN),
         "'u' holds a non-finite number"),
        (wire.encode_output(AgentOutput(**{**output()._asdict(), "beta": float("inf")}), RUN),
         "'beta' holds a non-finite number"),
        (wire.encode_output(AgentOutput(**{**output()._asdict(), "alpha": np.zeros(4)}), RUN), "'dims'"),
        (wire.encode_output(AgentOutput(**{**output()._asdict(), "u": np.zeros(2)}), RUN), "'dims'"),
    ],
)
def test_bad_control_messages_are_rejected_with_a_reason(payload, reason):
    with pytest.raises(WireError, match=reason):
        wire.decode_output(payload, run=RUN, follower_id=2, dims=DIMS, round=3)


@pytest.mark.parametrize(
    "changes, reason",
    [
        ({"ids": [0, 2]}, "itself"),
        ({"ids": [3, 1, 0]}, "sorted"),
        ({"ids": [0, 7, 8]}, "outside"),
        ({"ids": [0, 1]}, r"'dims' = \[3, 3\], expected \[3, 2\]"),
        ({"ids": "0,1,3"}, "list of integers"),
        ({"from": "agent-1"}, "sender"),
    ],
)
def test_bad_measurements_are_rejected(changes, reason):
    data = tamper(wire.encode_measurement(meas(), RUN), **changes)
    with pytest.raises(WireError, match=reason):
        wire.decode_measurement(data, run=RUN, follower_id=2, dims=DIMS, round=3)


def test_scenario_digest_checked_on_round_zero():
    m0 = meas(k=0)
    ok = wire.encode_measurement(m0, RUN, DIGEST)
    assert wire.decode_measurement(ok, run=RUN, follower_id=2, dims=DIMS, round=0, digest=DIGEST).round == 0
    with pytest.raises(WireError, match="digest"):
        wire.decode_measurement(ok, run=RUN, follower_id=2, dims=DIMS, round=0, digest="ffffffffffffffff")
    with pytest.raises(WireError, match="without the scenario digest"):
        wire.decode_measurement(wire.encode_measurement(m0, RUN), run=RUN, follower_id=2, dims=DIMS, digest=DIGEST)
    # later rounds do not repeat it
    assert "sc" not in msgpack.unpackb(wire.encode_measurement(meas(k=1), RUN, DIGEST))


# ----------------------------------------------------------------------------- keys


def test_keys_live_under_the_run_prefix():
    k = RunKeys("run-7")
    assert k.meas(3) == "zflock/run-7/meas/3" and k.ctrl(3) == "zflock/run-7/ctrl/3"
    assert k.leader_req == "zflock/run-7/leader/req" and k.leader_state == "zflock/run-7/leader/state"
    assert k.telemetry == "zflock/run-7/telemetry" and k.event("plant") == "zflock/run-7/event/plant"
    assert k.event_all == "zflock/run-7/event/*" and k.name_of_event("zflock/run-7/event/agent-3") == "agent-3"
    for bad in ("zflock/run-7/event/agent-03", "zflock/run-7/event/agent", "zflock/run-8/event/plant",
                "zflock/run-7/event/plant/x", "zflock/run-7/event/someone"):
        assert k.name_of_event(bad) is None, bad
    with pytest.raises(KeyExprError):
        k.event("agent-03")
    assert k.alive("agent", 3) == "zflock/run-7/alive/agent/3" and k.everything == "zflock/run-7/**"
    assert k.name_of_alive("zflock/run-7/alive/agent/3") == "agent-3"
    assert k.name_of_alive("zflock/run-7/alive/plant/0") == "plant"
    assert k.name_of_alive("zflock/run-8/alive/plant/0") is None
    assert k.name_of_alive("zflock/run-7/alive/agent/0") is None
    assert k.alive_of("agent-12") == "zflock/run-7/alive/agent/12"
    assert parse_process_name("leader") == ("leader", 0) and process_name("agent", 5) == "agent-5"
    assert run_processes(3) == ["plant", "leader", "agent-1", "agent-2", "agent-3"]
    assert [parse_process_name(n) for n in run_processes(2)] == [("plant", 0), ("leader", 0), ("agent", 1),
                                                                 ("agent", 2)]


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "a$b", "**", "x" * 200, "-lead", "a b", "a..b", 5])
def test_bad_run_ids_fail_clearly(bad):
    with pytest.raises(KeyExprError, match="run id"):
        check_run_id(bad)
    assert check_run_id("paper-case-1-20250101-120000-abc123") .startswith("paper")


def test_a_round_creates_no_reference_cycles():
    """RoundLoopGC (zflock/net/roleproc.py) holds the cyclic collector off during the rounds:
    that is only safe while a round leaves no cyclic garbage, on the in-process path and
    on the messages' encode/decode path.  Counted in a fresh interpreter: the collector's
    count is the whole process's, and threads that earlier tests leave (Dask's event loop,
    Zenoh's callbacks) make garbage of their own inside the window."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    probe = "import sys; sys.path.insert(0, 'tests'); import test_wire; print(test_wire._cycles_of_30_rounds())"
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, cwd=str(root))
    assert r.returncode == 0, r.stderr[-2000:]
    assert int(r.stdout.split()[-1]) == 0


def _cycles_of_30_rounds() -> int:
    """The objects the cyclic collector finds after 30 rounds with it off (0: none)."""
    import gc

    from agent.law import agent_init, agent_params_from_scenario, agent_step
    from orchestrator.run.inproc import iter_rounds
    from plant.dynamics import measure, plant_init
    from leader.trajectories import leader_params_from_scenario, leader_state
    from zflock.core.scenario import load_scenario

    sc = load_scenario("paper-case-3")
    dims = Dims.of(sc)
    params = agent_params_from_scenario(sc, 1)
    m0 = measure(plant_init(sc), leader_state(leader_params_from_scenario(sc), 0), sc.sensing_radius_m)[0]
    gc.collect()
    gc.disable()
    try:
        for rec in iter_rounds(sc, 30):
            wire.pack_record(rec)
        state = agent_init(params)
        for k in range(30):
            m = Measurement(**{**m0._asdict(), "round": k})
            msg = wire.unpack(wire.encode_measurement(m, RUN, DIGEST))
            state, out = agent_step(state, wire.decode_measurement(msg, run=RUN, follower_id=1, dims=dims, round=k,
                                                                   digest=DIGEST), params)
            wire.decode_output(wire.encode_output(out, RUN, DIGEST), run=RUN, follower_id=1, dims=dims, round=k,
                               digest=DIGEST)
        return gc.collect()
    finally:
        gc.enable()


def test_stacked_controls_from_messages_equal_those_from_outputs():
    """The plant stacks the followers' float blocks (Controls.from_blocks); the in-process
    run stacks the AgentOutputs (Controls.from_outputs): the same bits, the same columns."""
    from zflock.core.types import Controls

    outs = [output(k=3, i=i) for i in range(1, 5)]
    blocks = [wire.decode_output_block(wire.encode_output(o, RUN), run=RUN, follower_id=o.follower_id, dims=DIMS,
                                       round=3) for o in outs]
    a = Controls.from_blocks(blocks, DIMS.p, DIMS.n_params)
    b = Controls.from_outputs(outs)
    assert a.flat.tobytes() == b.flat.tobytes()
    for name in ("u", "v", "v_dot", "s", "theta_hat", "alpha"):
        want = np.array([getattr(o, name) for o in outs])
        assert getattr(a, name).tobytes() == np.ascontiguousarray(want).tobytes(), name
    assert a.beta.tolist() == [o.beta for o in outs]
    bad = AgentOutput(**{**outs[0]._asdict(), "s": np.array([0.0, np.inf, 1.0])})
    with pytest.raises(WireError, match="'s' holds a non-finite"):
        wire.decode_output_block(wire.encode_output(bad, RUN), run=RUN, follower_id=1, dims=DIMS, round=3)


# ----------------------------------------------------------------------------- the compiled codec

from zflock.net import codec as net_codec  # noqa: E402  (the compiled wire codec, zflock/net/_codec.pyx)
from zflock.core.types import Measurements, output_floats  # noqa: E402

needs_kernels = pytest.mark.skipif(not net_codec.AVAILABLE, reason=net_codec.STATUS)


def _stacked(k, n, p, rows):
    """Measurements of n followers with neighbour lists ``rows`` and awkward floats."""
    counts = [len(r) for r in rows]
    E = sum(counts)
    return Measurements(k, rand(n, p), rand(n, p), np.concatenate([[0], np.cumsum(counts)]),
                        np.array([j for r in rows for j in r], dtype=np.int64), rand(E, p), rand(E, p))


@needs_kernels
@pytest.mark.parametrize("k, digest", [(0, DIGEST), (0, None), (1, DIGEST), (127, None), (128, None), (70000, DIGEST),
                                       (1 << 40, None)])
def test_compiled_codec_writes_the_bytes_of_the_general_encoders(k, digest):
    """MeasEncoder / FollowerCodec.encode (compiled) give byte for byte what
    encode_measurement / encode_output give, over msgpack's integer, array and bin widths
    (ids past 127 and 255, more than 15 of them, blocks past 255 bytes), and their parsers
    give back what the general decoders give; ``FollowerCodec.heads(k)`` are those
    messages' first bytes."""
    n, p = 300, 3
    rows = [[0, 2], [], list(range(4, 40)), list(range(100, 300)), [1, 2, 3, 299]] + [[0]] * (n - 5)
    meas = _stacked(k, n, p, rows)
    dims = Dims(n=n, p=p, n_params=2)
    got = wire.MeasEncoder(RUN, digest).encode_all(meas)
    want = [wire.encode_measurement(m, RUN, digest) for m in meas]
    assert got == want
    for i in (1, 2, 3, 4, 5, n):
        codec = wire.FollowerCodec(RUN, digest, dims, i)
        ids, f = codec.parse(got[i - 1], k)
        assert (k, ids, f) == wire.decode_measurement_flat(got[i - 1], run=RUN, follower_id=i, dims=dims, round=k,
                                                           digest=digest)
        assert ids == tuple(rows[i - 1])
        alpha = np.full(n + 1, 0.25)
        alpha[list(rows[i - 1])] = rand(len(rows[i - 1]))
        if i == 3:
            alpha[i + 1] = -0.25  # another sign: listed
            alpha[i] = -0.0  # α_ii = -0.0 stands for the +0.0 entries' complement: both kinds listed
            alpha[0] = 0.0
        o = AgentOutput(round=k, follower_id=i, u=rand(p), v=rand(p), v_dot=rand(p), s=rand(p), theta_hat=rand(2),
                        alpha=alpha, beta=float(rand(1)[0]))
        block = np.array(output_floats(o)).tobytes()
        ctrl = codec.encode(k, block)
        assert ctrl == wire.encode_output(o, RUN, digest)
        meas_head, ctrl_head = codec.heads(k)  # what the compiled follower round parses, and writes first
        assert got[i - 1].startswith(meas_head) and ctrl.startswith(ctrl_head)
        assert (meas_head, ctrl_head) == (codec._meas.of(k), codec._ctrl.of(k))
        aj = msgpack.unpackb(ctrl)["aj"]
        # sparse: only the moved α_ij
        assert aj == [j for j in range(n + 1) if alpha[j].tobytes() != alpha[i].tobytes()]
        back = wire.CtrlDecoder(RUN, digest, dims).decode_block(ctrl, i, k)
        assert back == block == wire.decode_output_block(ctrl, run=RUN, follower_id=i, dims=dims, round=k,
                                                         digest=digest)
        assert same_bits(wire.decode_output(ctrl, run=RUN, follower_id=i, dims=dims, round=k, digest=digest).alpha,
                         alpha)


def _bad_ctrl_cases():
    return [c.values[0] for c in test_bad_control_messages_are_rejected_with_a_reason.pytestmark[0].args[1]]


@needs_kernels
def test_the_compiled_parsers_take_nothing_the_general_decoders_reject():
    """Every rejected control message of the table above, and every bad measurement, is
    left to the general decoder by the compiled parse (None), which then rejects it; a
    good message in another layout (an extra field, another order) is left to it too and
    accepted."""
    dec = wire.CtrlDecoder(RUN, None, DIMS)
    for payload in [c[0] for c in test_bad_control_messages_are_rejected_with_a_reason.pytestmark[0].args[1]]:
        assert net_codec._ext.parse_ctrl(payload, dec._head.common(3), dec._senders[2], 2, 4, 3, 1) is None
        with pytest.raises(WireError):
            dec.decode_block(payload, 2, 3)
    # a flipped byte anywhere in a good message: never a different accepted answer
    good = wire.encode_output(output(), RUN)
    block = dec.decode_block(good, 2, 3)
    for pos in range(len(good)):
        for flip in (0x01, 0x80):
            bad = bytearray(good)
            bad[pos] ^= flip
            fast = net_codec._ext.parse_ctrl(bytes(bad), dec._head.common(3), dec._senders[2], 2, 4, 3, 1)
            try:
                general = wire.decode_output_block(bytes(bad), run=RUN, follower_id=2, dims=DIMS, round=3)
            except WireError:
                general = None
            assert fast is None or fast == general, pos
            if fast is not None:
                assert fast != block or bytes(bad) == good
    codec = wire.FollowerCodec(RUN, None, DIMS, 2)
    good_m = wire.encode_measurement(meas(), RUN)
    for changes in ({"ids": [0, 2]}, {"ids": [3, 1, 0]}, {"ids": [0, 7, 8]}, {"ids": [0, 1]}, {"from": "agent-1"},
                    {"id": 3}, {"k": 4}, {"v": 2}, {"f": b"\0" * 8}):
        bad = tamper(good_m, **changes)
        assert codec.parse(bad, 3) is None, changes
        with pytest.raises(WireError):
            codec.decode(bad, 3)
    nan = meas()
    nan.rel_qd[1, 2] = np.nan
    bad = wire.encode_measurement(nan, RUN)
    assert codec.parse(bad, 3) is None
    with pytest.raises(WireError, match="'rel_qd' holds a non-finite number"):
        codec.decode(bad, 3)
    for pos in range(len(good_m)):
        bad = bytearray(good_m)
        bad[pos] ^= 0x01
        fast = codec.parse(bytes(bad), 3)
        if fast is not None:
            assert (3, *fast) == wire.decode_measurement_flat(bytes(bad), run=RUN, follower_id=2, dims=DIMS, round=3)
    extra = tamper(good_m, note="a newer sender's field")
    assert codec.parse(extra, 3) is None and codec.decode(extra, 3) == codec.decode(good_m, 3)
    extra = tamper(good, note="a newer sender's field")
    assert dec.decode_block(extra, 2, 3) == block


def test_a_records_alpha_is_packed_sparse_and_read_back_dense_bit_for_bit():
    """pack_record packs α by rows against each row's own α_ii (which no round changes):
    its bytes grow with the entries that moved, not with n², and unpack_record gives the
    dense α back bit for bit, whatever its values; a malformed sparse α is rejected."""
    n = 40
    dims = Dims(n=n, p=3, n_params=1)
    alpha = np.full((n, n + 1), 0.25)
    alpha[:, 0] = rand(n)  # every follower's α to the leader moved
    alpha[3, 7], alpha[5, 9], alpha[6, 2] = -0.0, 5e-324, 0.0  # another bit pattern of the same values: listed
    alpha[8, 9] = -0.0  # α_ii itself -0.0: the row's +0.25 entries are all listed against it
    rec = {"k": 3, "t": 0.03, "final": False, "q": rand(n, 3), "qd": rand(n, 3), "q0": rand(3), "qd0": rand(3),
           "qdd0": rand(3), "neighbours": [[0]] * n, "u": rand(n, 3), "v": rand(n, 3), "v_dot": rand(n, 3),
           "s": rand(n, 3), "theta_hat": rand(n, 1), "alpha": alpha, "beta": rand(n)}
    packed = wire.pack_record(rec)
    back = wire.unpack_record(packed, dims)
    assert same_bits(back["alpha"], alpha)
    raw = msgpack.unpackb(packed, raw=False)["alpha"]
    E = len(raw["cols"]) // 8
    assert E == n + 3 + (n - 1)  # the leader column of every row, the three odd bits, row 8's other entries
    dense = msgpack.packb(rec | {"alpha": {"nd": 1, "dtype": "<f8", "shape": [n, n + 1], "data": alpha.tobytes()}},
                          default=wire._record_default, use_bin_type=True)
    assert len(packed) < len(dense) - 8 * n * n // 2
    # the reader rejects what is not a valid sparse α
    i8 = lambda *x: np.array(x, dtype="<i8").tobytes()  # noqa: E731
    for change, reason in (({"shape": [n, n]}, "shape"), ({"fill": raw["fill"][:-8]}, "inconsistent"),
                           ({"offsets": i8(1, *range(n))}, "offsets"),
                           ({"vals": np.full(E, np.nan).tobytes()}, "non-finite"),
                           ({"cols": np.full(E, n + 1, dtype="<i8").tobytes()}, "ascending"),
                           ({"cols": np.full(E, 1, dtype="<i8").tobytes()}, "ascending"),  # row 0's own column
                           ({"fill": b"\0" * 7}, "'fill'")):
        bad = msgpack.packb({**msgpack.unpackb(packed, raw=False), "alpha": {**raw, **change}}, use_bin_type=True)
        with pytest.raises(WireError, match=reason):
            wire.unpack_record(bad, dims)


@needs_kernels
def test_the_compiled_follower_round_is_parse_step_and_encode_bit_for_bit():
    """A follower process's fused round (CompiledLaw.step_wire: decode, the law, encode in
    one compiled call) gives the state and the ctrl message of the three calls one after
    another, round after round, and leaves to the general path what parse leaves to it."""
    from agent.law import CompiledLaw, agent_init, agent_params_from_scenario, agent_step_flat
    from leader.trajectories import leader_params_from_scenario, leader_state
    from orchestrator.bench import scaled_scenario
    from plant.dynamics import measure, plant_init

    sc = scaled_scenario(16, 10)
    dims, i = Dims.of(sc), 6
    params = agent_params_from_scenario(sc, i)
    assert type(params.implementation) is CompiledLaw
    codec = wire.FollowerCodec(RUN, sc.digest, dims, i)
    m0 = measure(plant_init(sc), leader_state(leader_params_from_scenario(sc), 0), sc.sensing_radius_m)[i - 1]
    a = b = agent_init(params)
    for k in range(6):
        m = m0._replace(round=k, q=m0.q + 0.01 * k, rel_qd=m0.rel_qd * (1.0 + 0.1 * k))
        payload = wire.encode_measurement(m, RUN, sc.digest)
        a, reply_a = params.implementation.step_wire(a, k, payload, *codec.heads(k), wire.MAX_MESSAGE_BYTES)
        ids, block = codec.parse(payload, k)
        b, out = agent_step_flat(b, k, ids, block, params)
        assert a == b and reply_a == codec.encode(k, out) == wire.encode_output_block(k, i, out, dims, RUN, sc.digest)
    nan = m0._replace(round=6, rel_q=np.where(np.arange(m0.rel_q.size).reshape(m0.rel_q.shape) == 4, np.nan, m0.rel_q))
    for bad in (wire.encode_measurement(nan, RUN, sc.digest), tamper(payload, k=7), payload,
                tamper(payload, k=6, id=5)):
        assert params.implementation.step_wire(a, 6, bad, *codec.heads(6), wire.MAX_MESSAGE_BYTES) is None


@needs_kernels
@pytest.mark.parametrize("n, k", [(1, 0), (4, 3), (20, 127), (40, 70000), (300, 1 << 33)])
def test_the_compiled_record_packer_writes_pack_record_s_bytes(n, k):
    """wire.pack_round (the plant's record of a round, packed in one compiled call) gives
    byte for byte pack_record(make_record(...)): over msgpack's int, array and bin widths,
    non-contiguous control columns, awkward floats and α moved in some rows."""
    from zflock.core.record import make_record
    from zflock.core.types import Controls, LeaderState, PlantState

    p, npar = 3, 2
    rows = [[j for j in range(n + 1) if j != i + 1 and (j * 7 + i) % 5 == 0] for i in range(n)]
    meas = _stacked(k, n, p, rows)
    flat = rand(n, 4 * p + npar + n + 2)
    alpha = flat[:, 4 * p + npar:-1]
    alpha[:] = 0.5
    for i, r in enumerate(rows):
        alpha[i, r] = rand(len(r))
    plant = PlantState(round=k, t=0.01 * k, q=rand(n, p), qd=rand(n, p))
    leader = LeaderState(round=k, t=0.01 * k, q=rand(p), qd=rand(p), qdd=rand(p))
    controls = Controls(flat, p, npar)
    got = wire.pack_round(plant, leader, meas, controls)
    assert got == wire.pack_record(make_record(plant, leader, meas, controls))
    back = wire.unpack_record(got, Dims(n=n, p=p, n_params=npar))
    assert same_bits(back["alpha"], alpha) and same_bits(back["u"], controls.u) and back["neighbours"] == rows


@needs_kernels
@pytest.mark.parametrize("n, k", [(1, 0), (4, 3), (20, 127), (300, 1 << 33)])
def test_the_compiled_record_packer_writes_the_answered_flags_as_pack_record(n, k, monkeypatch):
    """A drift/restart run's record carries who answered (outages.ANSWERED_KEY, last): the
    compiled packer writes pack_record's bytes for it too, over msgpack's int and bin widths
    — so those runs stay on the compiled path (it is taken, not the dict fallback)."""
    from zflock.core.outages import ANSWERED_KEY
    from zflock.core.record import make_record
    from zflock.core.types import Controls, LeaderState, PlantState

    p, npar = 3, 2
    rows = [[j for j in range(n + 1) if j != i + 1 and (j * 3 + i) % 4 == 0] for i in range(n)]
    meas = _stacked(k, n, p, rows)
    flat = rand(n, 4 * p + npar + n + 2)
    flat[:, 4 * p + npar:-1] = 0.25
    plant = PlantState(round=k, t=0.01 * k, q=rand(n, p), qd=rand(n, p))
    leader = LeaderState(round=k, t=0.01 * k, q=rand(p), qd=rand(p), qdd=rand(p))
    controls = Controls(flat, p, npar)
    answered = np.arange(n) % 3 != 1
    rec = make_record(plant, leader, meas, controls)
    rec[ANSWERED_KEY] = answered
    want = wire.pack_record(rec)
    monkeypatch.setattr(wire, "pack_record", None)  # the compiled call alone: no dict fallback behind it
    monkeypatch.setattr(wire.records, "pack_record", None)  # (the name pack_round's fallback calls)
    got = wire.pack_round(plant, leader, meas, controls, answered=answered)
    assert got == want
    back = wire.unpack_record(got, Dims(n=n, p=p, n_params=npar))
    assert back[ANSWERED_KEY].dtype == bool and (back[ANSWERED_KEY] == answered).all()
    assert got != wire.pack_round(plant, leader, meas, controls, answered=~answered)


def test_a_record_takes_measurements_decoded_from_the_wire():
    """make_record over a list of ``Measurement``s whose fields are the wire's tuples (as
    decode_measurement gives them) lists the same neighbours as over numpy arrays."""
    import numpy as np

    from zflock.core.record import make_record
    from zflock.core.types import Controls, LeaderState, Measurement, PlantState

    n, p, npar = 2, 3, 1
    ids = [(0, 2), (1,)]
    tup = [Measurement(round=5, follower_id=i + 1, q=(0.0,) * p, qd=(0.0,) * p, neighbour_ids=ids[i],
                       rel_q=((1.0,) * p,) * len(ids[i]), rel_qd=((0.0,) * p,) * len(ids[i])) for i in range(n)]
    arr = [m._replace(neighbour_ids=np.asarray(m.neighbour_ids, dtype=np.int64)) for m in tup]
    plant = PlantState(round=5, t=0.05, q=rand(n, p), qd=rand(n, p))
    leader = LeaderState(round=5, t=0.05, q=rand(p), qd=rand(p), qdd=rand(p))
    controls = Controls(rand(n, 4 * p + npar + n + 2), p, npar)
    got = make_record(plant, leader, tup, controls)["neighbours"]
    assert got == make_record(plant, leader, arr, controls)["neighbours"] == [[0, 2], [1]]
    assert all(type(j) is int for row in got for j in row)
