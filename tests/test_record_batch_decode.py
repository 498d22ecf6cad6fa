"""The compiled decoder of a telemetry batch's records (zflock/net/_codec.pyx
``decode_records``, behind zflock/net/wire/records.py ``unpack_records``) against its oracle,
``wire.unpack_record``: for records packed by the plant's real packer (``wire.pack_round``:
compiled for plain rounds, ``pack_record`` for rounds with fault fields; the final record)
the same dicts — keys in the same order, arrays bit for bit, the same types — and the
compiled path takes them itself; for every record the oracle rejects (a NaN in any field,
a wrong shape, α's parts inconsistent, neighbours out of range, wrong types, every
truncation, random byte flips) the compiled decoder declines (None: it skipped no check)
and ``unpack_records`` gives the oracle's WireError text."""
from __future__ import annotations

import struct

import msgpack
import numpy as np
import pytest

from orchestrator.bench import scaled_scenario
from orchestrator.run.inproc import iter_round_states
from zflock.core.faults import fault_key_shapes
from zflock.core.outages import records_answered
from zflock.core.record import make_final_record
from zflock.core.scenario import apply_overrides, scenario_from_dict
from zflock.net import codec, wire

pytestmark = pytest.mark.skipif(not codec.AVAILABLE, reason=codec.STATUS)

FAULTS = ["network.seed=7", "network.drop_probability=0.25", "network.burst_mean_rounds=3",
          "network.delay_rounds=2", "network.delay_jitter_rounds=2", "network.noise_position_m=0.2",
          "network.noise_velocity_m_s=0.002", "plant.u_max_N=0.01"]


def scenario(n: int, rounds: int = 30, extra=()):
    raw = scaled_scenario(n, rounds).raw
    return scenario_from_dict(apply_overrides(raw, list(extra)))


def packed_run(sc, rounds: int | None = None) -> list[bytes]:
    """Every record of the in-process run of ``sc`` (orchestrator/run/inproc.py
    ``iter_round_states``) packed as the plant packs it (plant/process.py: ``wire.pack_round``
    of each round, ``pack_record`` of the final one), a follower's 'answered' flipped every
    third round."""
    rounds = sc.rounds if rounds is None else rounds
    answered = np.ones(sc.n_followers, dtype=bool) if records_answered(sc.runtime.on_follower_loss) else None
    out = []
    for k, (plant, leader, meas, controls, faults) in enumerate(iter_round_states(sc, rounds)):
        if meas is None:
            out.append(wire.pack_record(make_final_record(plant, leader, sc.sensing_radius_m)))
            break
        if answered is not None and k % 3 == 1:
            answered = answered.copy()
            answered[k % sc.n_followers] = not answered[k % sc.n_followers]
        out.append(wire.pack_round(plant, leader, meas, controls, faults, answered))
    return out


def assert_same(got: dict, want: dict) -> None:
    assert list(got) == list(want)
    for key, w in want.items():
        g = got[key]
        if isinstance(w, np.ndarray):
            assert type(g) is np.ndarray and g.dtype == w.dtype and g.shape == w.shape, key
            assert g.tobytes() == w.tobytes(), key
            if key != "alpha":  # the oracle's arrays are read-only views of the message
                assert not g.flags.writeable, key
        else:
            assert type(g) is type(w) and g == w, key
            if key == "neighbours":
                assert all(type(row) is list and all(type(j) is int for j in row) for row in g)
            if key == "t":
                assert struct.pack("<d", g) == struct.pack("<d", w)


def compiled(packed: list[bytes], dims: wire.Dims) -> list:
    return codec._ext.decode_records(list(packed), dims.n, dims.p, dims.n_params)


def check_batch(packed: list[bytes], dims: wire.Dims, *, all_compiled: bool = True) -> None:
    """unpack_records == the oracle record by record; the compiled pass took every record
    (``all_compiled``) or, where it declined, the oracle's answer stands."""
    direct = compiled(packed, dims)
    batch = wire.unpack_records(packed, dims)
    assert len(direct) == len(batch) == len(packed)
    for data, c, b in zip(packed, direct, batch):
        try:
            want = wire.unpack_record(data, dims)
        except wire.WireError as exc:
            assert c is None  # never accepts what the oracle rejects
            assert type(b) is type(exc) and str(b) == str(exc)
            continue
        if all_compiled:
            assert c is not None
        for got in (b,) if c is None else (c, b):
            assert_same(got, want)


@pytest.mark.parametrize("n", [1, 4, 20])
def test_a_plain_run_decodes_as_the_oracle_does(n):
    sc = scenario(n)
    packed = packed_run(sc)
    assert msgpack.unpackb(packed[-1])["final"] is True
    check_batch(packed, wire.Dims.of(sc))


@pytest.mark.parametrize("n", [1, 4, 20])
@pytest.mark.parametrize("loss", ["drift", "restart"])
def test_records_with_answered_decode_as_the_oracle_does(n, loss):
    sc = scenario(n, extra=[f"runtime.on_follower_loss='{loss}'"])
    packed = packed_run(sc)
    assert "answered" in msgpack.unpackb(packed[0])
    dims = wire.Dims.of(sc)
    check_batch(packed, dims)
    got = wire.unpack_records(packed, dims)
    assert not all(got[2]["answered"]) or n == 1 and not all(got[1]["answered"]) or not all(got[4]["answered"])


@pytest.mark.parametrize("n", [1, 4, 20])
def test_records_with_fault_fields_decode_as_the_oracle_does(n):
    sc = scenario(n, extra=FAULTS + ["runtime.on_follower_loss='drift'"])
    packed = packed_run(sc)
    first = msgpack.unpackb(packed[3])
    assert set(fault_key_shapes(n, 3)) <= set(first)
    dims = wire.Dims.of(sc)
    check_batch(packed, dims)
    got = wire.unpack_records(packed, dims)
    assert any(r["dropped"].any() for r in got[:-1]) and any(r["delayed"].any() for r in got[:-1])
    assert n == 1 or any(r["saturated"].any() for r in got[:-1])  # (the lone follower of n = 1 stays below the limit)


def test_a_batch_mixing_forms_keeps_its_order():
    """Records the compiled pass declines (another layout, an extra key, a bad one) sit
    among the ones it takes; each keeps its place and the rows of the others are theirs."""
    sc = scenario(4)
    dims = wire.Dims.of(sc)
    packed = packed_run(sc)
    rec = wire.unpack_record(packed[5], dims)
    extra = wire.pack_record(dict(rec, extra_field=[1, 2, 3]))
    dense = msgpack.packb(dict(msgpack.unpackb(packed[6]), alpha=wire._record_default(rec["alpha"])), use_bin_type=True)
    mixed = packed[:3] + [extra, b"\x00junk", dense] + packed[3:]
    assert compiled([extra], dims) == [None] and compiled([dense], dims) == [None]
    check_batch(mixed, dims, all_compiled=False)
    got = wire.unpack_records(mixed, dims)
    assert got[3]["extra_field"] == [1, 2, 3] and isinstance(got[4], wire.WireError)
    assert [r["k"] for r in got if isinstance(r, dict)] == [0, 1, 2, 5, 6] + list(range(3, sc.rounds + 1))


def test_alpha_dense_and_sparse_on_the_wire():
    sc = scenario(4)
    dims = wire.Dims.of(sc)
    raw = msgpack.unpackb(packed_run(sc, 3)[2])  # the plant's key order
    rng = np.random.default_rng(3)
    alphas = [rng.normal(size=(4, 5)),  # every α_ij moved: E = n²
              np.zeros((4, 5)),  # nothing moved: E = 0
              np.where(rng.random((4, 5)) < 0.5, -0.0, 0.0)]  # bits, not values
    sparse = [_with(raw, alpha=wire._pack_alpha(a)) for a in alphas]
    check_batch(sparse, dims)
    for a, rec in zip(alphas, wire.unpack_records(sparse, dims)):
        assert rec["alpha"].tobytes() == a.tobytes()
    # α as a dense array map (no packer here writes it; the oracle reads it): left to the oracle
    dense = [_with(raw, alpha=_arr(a)) for a in alphas]
    assert compiled(dense, dims) == [None] * 3
    check_batch(dense, dims, all_compiled=False)


# ----------------------------------------------------------------------------- invalid records


def _plain(n: int = 4, faults: bool = False):
    sc = scenario(n, 8, FAULTS + ["runtime.on_follower_loss='restart'"] if faults else ())
    dims = wire.Dims.of(sc)
    packed = packed_run(sc)
    return dims, packed[5], msgpack.unpackb(packed[5])


def _with(raw: dict, **changes) -> bytes:
    return msgpack.packb(dict(raw, **changes), use_bin_type=True)


def _arr(a) -> dict:
    return wire._record_default(np.asarray(a))


def check_rejected(data: bytes, dims: wire.Dims, text: str | None = None) -> None:
    """The oracle rejects ``data``; the compiled pass declines it; unpack_records gives the
    oracle's exception with its text."""
    with pytest.raises(wire.WireError) as exc:
        wire.unpack_record(data, dims)
    if text is not None:
        assert text in str(exc.value)
    assert compiled([data], dims) == [None]
    got = wire.unpack_records([data], dims)[0]
    assert type(got) is type(exc.value) and str(got) == str(exc.value)


F8_KEYS = ("q", "qd", "q0", "qd0", "qdd0", "u", "v", "v_dot", "s", "theta_hat", "beta")


@pytest.mark.parametrize("key", F8_KEYS + ("u_applied",))
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_non_finite_number_in_any_field(key, bad):
    dims, data, raw = _plain(faults=True)
    for where in (0, -1):
        a = np.frombuffer(raw[key]["data"], dtype="<f8").copy()
        a[where] = bad
        check_rejected(_with(raw, **{key: dict(raw[key], data=a.tobytes())}), dims, f"'{key}' holds a non-finite")


@pytest.mark.parametrize("part", ["fill", "vals"])
def test_a_non_finite_alpha(part):
    dims, data, raw = _plain()
    alpha = dict(raw["alpha"])
    a = np.frombuffer(alpha[part], dtype="<f8").copy()
    assert len(a), part
    a[-1] = np.nan
    check_rejected(_with(raw, alpha=dict(alpha, **{part: a.tobytes()})), dims, "'alpha' holds a non-finite")


@pytest.mark.parametrize("t", [float("nan"), float("inf"), "0.1", None, [0.1]])
def test_a_bad_time(t):
    dims, data, raw = _plain()
    check_rejected(_with(raw, t=t), dims, "'t'")


@pytest.mark.parametrize("k", [-1, 1 << 63, 2 ** 62 + 1, 1.0, "3", None, True])
def test_a_bad_round(k):
    dims, data, raw = _plain()
    check_rejected(_with(raw, k=k), dims, "'k'")


@pytest.mark.parametrize("final", [0, 1, None, "yes"])
def test_a_bad_final(final):
    dims, data, raw = _plain()
    check_rejected(_with(raw, final=final), dims, "'final'")


@pytest.mark.parametrize("key", F8_KEYS + tuple(fault_key_shapes(4, 3)))
def test_a_wrong_shape_or_dtype_in_any_field(key):
    dims, data, raw = _plain(faults=True)
    good = raw[key]
    arr = np.frombuffer(good["data"], dtype=good["dtype"]).reshape(good["shape"])
    check_rejected(_with(raw, **{key: _arr(arr.reshape(-1)[:-1])}), dims, key)  # one value short
    if arr.ndim == 2:
        check_rejected(_with(raw, **{key: _arr(arr.T.copy())}), dims, key)
        check_rejected(_with(raw, **{key: _arr(arr.reshape(-1))}), dims, key)
    check_rejected(_with(raw, **{key: dict(good, data=good["data"][:-1])}), dims, key)  # shape says more
    check_rejected(_with(raw, **{key: dict(good, dtype="<f4")}), dims, key)
    if key in F8_KEYS:  # the oracle reads an int64 or bool array of a float field (the compiled pass declines)
        for other in ("<i8", "|b1"):
            check_batch([_with(raw, **{key: _arr(np.zeros(arr.shape, dtype=other))})], dims, all_compiled=False)
    else:
        other = {"<f8": "<i8", "<i8": "<f8", "|b1": "<f8"}[good["dtype"]]
        check_rejected(_with(raw, **{key: _arr(np.zeros(arr.shape, dtype=other))}), dims, key)
    check_rejected(_with(raw, **{key: arr.tolist()}), dims, key)
    check_rejected(_with(raw, **{key: None}), dims, key)
    missing = dict(raw)
    del missing[key]
    if key in F8_KEYS:  # an optional key may be absent
        check_rejected(msgpack.packb(missing, use_bin_type=True), dims, key)


def _alpha_parts(raw):
    a = raw["alpha"]
    return (np.frombuffer(a["fill"], "<f8").copy(), np.frombuffer(a["offsets"], "<i8").copy(),
            np.frombuffer(a["cols"], "<i8").copy(), np.frombuffer(a["vals"], "<f8").copy())


def _alpha(raw, fill, offsets, cols, vals, **extra):
    return _with(raw, alpha=dict(raw["alpha"], fill=fill.tobytes(), offsets=offsets.tobytes(), cols=cols.tobytes(),
                                 vals=vals.tobytes(), **extra))


def test_alpha_parts_out_of_range_or_inconsistent():
    dims, data, raw = _plain()
    fill, offsets, cols, vals = _alpha_parts(raw)
    n = dims.n
    assert len(cols) >= 2 and np.diff(offsets).max() >= 1
    row = int(np.flatnonzero(np.diff(offsets))[0])  # a row with an entry
    e = int(offsets[row])
    cases = []
    for c in (n + 1, -1, row + 1, 1 << 40):  # out of range, negative, the row's own column
        bad = cols.copy()
        bad[e] = c
        cases.append(_alpha(raw, fill, offsets, bad, vals))
    if offsets[row + 1] - offsets[row] >= 2:  # not ascending
        bad = cols.copy()
        bad[e], bad[e + 1] = bad[e + 1], bad[e]
        cases.append(_alpha(raw, fill, offsets, bad, vals))
    bad = offsets.copy()
    bad[0] = 1
    cases.append(_alpha(raw, fill, bad, cols, vals))
    bad = offsets.copy()
    bad[-1] += 1
    cases.append(_alpha(raw, fill, bad, cols, vals))
    bad = offsets.copy()
    bad[row + 1] = bad[row] - 1  # falling
    cases.append(_alpha(raw, fill, bad, cols, vals))
    cases.append(_alpha(raw, fill, offsets, cols, vals[:-1]))  # vals shorter than cols
    cases.append(_alpha(raw, fill[:-1], offsets, cols, vals))
    cases.append(_alpha(raw, fill, offsets[:-1], cols, vals))
    cases.append(_alpha(raw, fill, offsets, cols, vals, shape=[n, n]))
    cases.append(_alpha(raw, fill, offsets, cols, vals, dtype="<f4"))
    cases.append(_alpha(raw, fill, offsets, cols, vals, sparse="rows"))
    cases.append(_with(raw, alpha=dict(raw["alpha"], cols=raw["alpha"]["cols"][:-1])))  # not a multiple of 8
    cases.append(_with(raw, alpha=dict(raw["alpha"], vals=None)))
    for data in cases:
        check_rejected(data, dims, "alpha")


@pytest.mark.parametrize("nb", [
    lambda nb, n: [[*nb[0], n + 1], *nb[1:]],  # an id beyond n
    lambda nb, n: [[-1], *nb[1:]],
    lambda nb, n: nb[:-1],  # n − 1 lists
    lambda nb, n: nb + [[]],
    lambda nb, n: [[True], *nb[1:]],
    lambda nb, n: [[1.0], *nb[1:]],
    lambda nb, n: [["1"], *nb[1:]],
    lambda nb, n: [1, *nb[1:]],
    lambda nb, n: None,
    lambda nb, n: {"0": [1]},
])
def test_bad_neighbours(nb):
    dims, data, raw = _plain()
    check_rejected(_with(raw, neighbours=nb(raw["neighbours"], dims.n)), dims, "'neighbours'")


def test_neighbours_the_oracle_accepts_are_accepted_alike():
    """The oracle asks for n lists of ids in 0..n, not sorted nor distinct lists."""
    dims, data, raw = _plain()
    n = dims.n
    check_batch([_with(raw, neighbours=[[n, 0, n, 0]] + [list(range(n + 1))] * (n - 1))], dims)


def test_not_a_record():
    dims, data, raw = _plain()
    for junk in (b"", b"\xc1", msgpack.packb([1, 2]), msgpack.packb(3), data + b"\x00", b"\x80"):
        check_rejected(junk, dims)


def test_every_truncation_is_rejected_with_the_oracles_text():
    for faults in (False, True):
        dims, data, raw = _plain(faults=faults)
        for cut in range(len(data)):
            check_rejected(data[:cut], dims)


def test_random_byte_flips_give_the_oracles_answer():
    """Whatever a corrupted record holds, the batch decoder answers as the oracle: the
    same dict, or the same error (the compiled pass declining)."""
    rng = np.random.default_rng(12)
    dims, data, raw = _plain(faults=True)
    final = packed_run(scenario(4, 3))[-1]
    batch = []
    for base in (data, final):
        for _ in range(1500):
            b = bytearray(base)
            for i in rng.integers(0, len(b), size=int(rng.integers(1, 3))):
                b[i] = int(rng.integers(0, 256))
            batch.append(bytes(b))
    check_batch(batch, dims, all_compiled=False)
    assert sum(r is not None for r in compiled(batch, dims)) > 100  # flips in the floats are taken compiled


def test_a_final_record_carries_state_only():
    dims, data, raw = _plain()
    final = dict(raw, final=True)  # a final record with the controls: kept as extra keys by the oracle
    check_batch([msgpack.packb(final, use_bin_type=True)], dims, all_compiled=False)
    assert compiled([msgpack.packb(final, use_bin_type=True)], dims) == [None]
    # a record without controls that is not final: rejected
    plain = {k: v for k, v in raw.items() if k not in ("u", "v", "v_dot", "s", "theta_hat", "alpha", "beta")}
    check_rejected(msgpack.packb(plain, use_bin_type=True), dims, "'u'")


def test_a_duplicated_or_unknown_optional_key():
    dims, data, raw = _plain(faults=True)
    noisy = msgpack.packb(raw, use_bin_type=True)
    assert noisy == data  # msgpack packs the map as the plant did
    # the oracle keeps an unknown key as it is; the compiled pass leaves it to the oracle
    check_batch([_with(raw, noisier=_arr(np.zeros(4, dtype=bool)))], dims, all_compiled=False)
    assert compiled([_with(raw, noisier=_arr(np.zeros(4, dtype=bool)))], dims) == [None]


# ----------------------------------------------------------------------------- the store from the blocks


@pytest.mark.parametrize("log_every,chunk_rows", [(1, 1 << 12), (1, 7), (3, 5)])
def test_the_store_from_the_batch_blocks_is_the_store_from_the_records(tmp_path, log_every, chunk_rows):
    """``write_many(records, columns)`` (the blocks ``unpack_records`` hands out) stores
    what ``write_many(records)`` stores, byte for byte, across chunk boundaries and with
    rounds skipped (``log_every``)."""
    from zflock.store import RunLogWriter, open_run

    sc = scenario(4, 60, FAULTS + ["runtime.on_follower_loss='drift'"])
    dims = wire.Dims.of(sc)
    packed = packed_run(sc)
    meta = {"n_followers": 4, "log_every": log_every}
    stores = []
    for use in (False, True):
        w = RunLogWriter(tmp_path / f"run-{use}", meta, chunk_rows=chunk_rows)
        seen = 0
        for lo in range(0, len(packed), 25):
            columns: dict = {}
            records = wire.unpack_records(packed[lo:lo + 25], dims, columns)
            final = any(r["final"] for r in records)
            assert bool(columns) == (not final)  # every record compiled: the blocks, unless the batch ends the run
            if columns:
                assert set(columns) == set(records[0]) - {"k", "t", "final", "neighbours"}
                seen += 1
            w.write_many(records, columns if use else None)
        assert seen == 2
        w.close()
        stores.append(open_run(tmp_path / f"run-{use}"))
    a, b = stores
    assert a.quantities() == b.quantities() and "u_applied" in a.quantities()
    for name in a.quantities():
        x, y = a.array(name), b.array(name)
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
    assert len(a.array("k")) == len(range(0, sc.rounds, log_every))


def test_columns_only_for_a_batch_decoded_whole():
    sc = scenario(4, 6)
    dims = wire.Dims.of(sc)
    packed = packed_run(sc)
    for batch in (packed[:3] + [b"\x00"], packed[:3] + [wire.pack_record(dict(msgpack.unpackb(packed[3]), x=1))],
                  packed[-3:]):
        columns: dict = {}
        wire.unpack_records(batch, dims, columns)
        assert columns == {}
    columns = {}
    records = wire.unpack_records(packed[:4], dims, columns)
    for key, col in columns.items():
        assert len(col) == 4 and all(col[j].tobytes() == records[j][key].tobytes() for j in range(4))


def test_longer_msgpack_forms_decode_as_the_oracle_does():
    """msgpack allows longer headers than the packers write (an array16 of 4 rows, a uint64
    round, a map16 of 9 keys, a bin32 of a few bytes): what the compiled pass takes, it
    takes right."""
    dims, data, raw = _plain()
    i = data.index(b"\xaaneighbours") + 11
    assert data[i] == 0x90 | dims.n and 0x90 <= data[i + 1] < 0xa0
    cases = [data[:i] + b"\xdc\x00" + bytes([dims.n]) + data[i + 1:],  # the neighbours' header
             data[:i + 1] + b"\xdc\x00" + bytes([data[i + 1] & 0x0f]) + data[i + 2:]]  # its first row's
    j = data.index(b"\xa1k") + 2
    assert data[j] == raw["k"] < 128
    cases.append(data[:j] + b"\xcf" + raw["k"].to_bytes(8, "big") + data[j + 1:])
    b = data.index(b"\xa4beta") + 5
    b = data.index(b"\xa4data", b) + 5
    assert data[b] == 0xc4
    cases.append(data[:b] + b"\xc6\x00\x00\x00" + data[b + 1:])  # beta's bin as bin32
    final = packed_run(scenario(4, 3))[-1]
    assert final[0] == 0x89
    cases.append(b"\xde\x00\x09" + final[1:])
    check_batch(cases, dims, all_compiled=False)
    assert sum(r is not None for r in compiled(cases, dims)) >= 4
