"""The store's flush (zflock/store/): a flush before a chunk is full appends the new
rows to the chunk's tail file and rewrites nothing; a writer that stops at any point (killed,
no close) leaves every flushed round readable, through our reader, also when its last append
was cut short; batches written at once (``write_many``, telemetry's path) store the same
bytes as records one by one."""
import os
from pathlib import Path

import numpy as np

from conftest import make_scenario
from orchestrator.run.inproc import iter_rounds
from zflock.store import FLUSH_BYTES, RunLogWriter, open_run, read_records, tail_name
from orchestrator.run.runner import make_meta

SHORT = ["scenario.duration_s=6", "scenario.dt_s=0.02"]  # 300 rounds of paper-case-3


def _same(a, b) -> bool:
    return np.asarray(a).tobytes() == np.asarray(b).tobytes() and np.shape(a) == np.shape(b)


def _files(store: Path) -> dict:
    """Every file of the store but the tail files: (inode, mtime, size)."""
    out = {}
    for p in store.rglob("*"):
        if p.is_file() and not p.name.startswith(".tail."):
            st = p.stat()
            out[str(p.relative_to(store))] = (st.st_ino, st.st_mtime_ns, st.st_size)
    return out


def _assert_rows(run_dir: Path, recs: list, rows: int) -> None:
    run = open_run(run_dir)
    assert run.rounds == rows and not run.complete
    got = list(run.iter_records())
    assert len(got) == rows
    for g, w in zip(got, recs):
        for key in ("k", "t", "q", "qd", "alpha", "theta_hat", "beta"):
            assert _same(g[key], w[key]), (w["k"], key)
        assert g["neighbours"] == [list(map(int, ids)) for ids in w["neighbours"]]


def test_a_flush_appends_to_the_tail_and_rewrites_no_file(tmp_path):
    sc = make_scenario("paper-case-3", SHORT)
    recs = list(iter_rounds(sc))[:-1]
    w = RunLogWriter(tmp_path, make_meta(sc, "inproc", "t"), chunk_rows=128, flush_s=float("inf"))
    store = tmp_path / "store.zarr"
    w.write_many(recs[:40])
    w.flush()
    before = _files(store)
    tail = store / tail_name(0)
    size = tail.stat().st_size
    w.write_many(recs[40:90])
    w.flush()
    assert _files(store) == before  # no chunk file, no metadata written again
    assert tail.stat().st_size > size
    _assert_rows(tmp_path, recs, 90)  # the writer never closed: read back from the tail
    w.write_many(recs[90:200])  # chunk 0 full: its chunk files, the metadata, its tail gone
    assert not tail.exists() and (store / "q" / "0.0.0").exists()
    w.flush()
    assert (store / tail_name(1)).exists()
    _assert_rows(tmp_path, recs, 200)
    w.close()
    assert not list(store.glob(".tail.*"))
    run = open_run(tmp_path)
    assert run.complete and run.rounds == 300 - 100 and run.tail_rows == 0


def test_rows_reach_the_tail_once_flush_bytes_of_them_wait(tmp_path):
    """Not only every ``flush_s``: as soon as ``FLUSH_BYTES`` of rows wait they are appended
    to the tail, so a crash or a full disk loses no more than that (a distributed run's
    first second of rows was more than a small disk held, and none of it was kept)."""
    sc = make_scenario("swarm-16", SHORT)  # (≈ 5 kB a row)
    recs = list(iter_rounds(sc))[:-1]
    w = RunLogWriter(tmp_path, make_meta(sc, "inproc", "t"), chunk_rows=512, flush_s=float("inf"))
    tail = tmp_path / "store.zarr" / tail_name(0)
    w.write_many(recs[:1])
    per_flush = -(-FLUSH_BYTES // w._row_bytes)  # rows that make FLUSH_BYTES
    assert 2 < per_flush < 140, per_flush  # (the test's premise: two flushes in 299 rows)
    for lo in range(1, per_flush - 1, 7):  # below the bound: nothing flushed yet
        w.write_many(recs[lo:min(lo + 7, per_flush - 1)])
    assert not tail.exists()
    w.write_many(recs[per_flush - 1:per_flush])  # the bound reached: appended, with no flush() and no time passed
    assert tail.exists()
    _assert_rows(tmp_path, recs, per_flush)
    w.write_many(recs[per_flush:2 * per_flush + 3])  # a batch past the bound: all of it
    _assert_rows(tmp_path, recs, 2 * per_flush + 3)
    w.close()


def test_a_tail_cut_inside_a_frame_reads_back_to_its_last_whole_frame(tmp_path):
    sc = make_scenario("paper-case-3", SHORT)
    recs = list(iter_rounds(sc))[:-1]
    w = RunLogWriter(tmp_path, make_meta(sc, "inproc", "t"), chunk_rows=256, flush_s=float("inf"))
    for lo, hi in ((0, 70), (70, 75), (75, 150)):
        w.write_many(recs[lo:hi])
        w.flush()
    tail = tmp_path / "store.zarr" / tail_name(0)
    data = tail.read_bytes()
    tail.write_bytes(data[:-100])  # killed inside its last append
    _assert_rows(tmp_path, recs, 75)
    damaged = bytearray(data)
    damaged[-1] ^= 0xFF  # the last frame's payload changed: its CRC no longer matches
    tail.write_bytes(bytes(damaged))
    _assert_rows(tmp_path, recs, 75)
    tail.write_bytes(data[:10])  # cut inside its header: no rows, and no error
    run = open_run(tmp_path)
    assert run.rounds == 0 and "not closed" in run.describe()


def test_batches_store_the_same_bytes_as_records_one_by_one(tmp_path):
    """``write_many`` over chunk boundaries, with ``log_every``, a graph that changes, and
    the final record inside a batch, against ``write`` of each record."""
    sc = make_scenario("paper-case-3", SHORT)
    recs = list(iter_rounds(sc))
    for r in recs[70:75] + recs[130:200:7]:  # graphs that change, for one round or several
        r["neighbours"] = [ids[1:] for ids in r["neighbours"]]
    assert len({str(r["neighbours"]) for r in recs}) > 1
    for every in (1, 3):
        a, b = tmp_path / f"one-{every}", tmp_path / f"many-{every}"
        w = RunLogWriter(a, make_meta(sc, "inproc", "t"), chunk_rows=64, log_every=every)
        for r in recs:
            w.write(r)
        w.close()
        w = RunLogWriter(b, make_meta(sc, "inproc", "t"), chunk_rows=64, log_every=every)
        for i in range(0, len(recs), 50):
            w.write_many(recs[i:i + 50])
        w.close()
        ra, rb = open_run(a), open_run(b)
        assert ra.rounds == rb.rounds == len(range(0, sc.rounds, every)) and rb.complete
        for name in ra.quantities():
            assert _same(ra.array(name), rb.array(name)), name
        assert all(_same(ra.final[k], rb.final[k]) for k in ra.final)
        got = read_records(b)
        assert [g["neighbours"] for g in got] == [[list(map(int, ids)) for ids in r["neighbours"]]
                                                  for r in recs if r["final"] or r["k"] % every == 0]


def test_a_caller_reusing_its_neighbour_lists_gets_each_rounds_own_graph(tmp_path):
    """The writer reuses the a_ij row while the lists stay equal; a caller that mutates one
    list object between records must not get the old row back."""
    sc = make_scenario("paper-case-3", ["scenario.duration_s=0.2", "scenario.dt_s=0.02"])
    recs = list(iter_rounds(sc))[:-1]
    nb = [list(ids) for ids in recs[0]["neighbours"]]
    w = RunLogWriter(tmp_path, make_meta(sc, "inproc", "t"), chunk_rows=64)
    w.write(dict(recs[0], neighbours=nb))
    nb[0] = [] if nb[0] else [0]  # the same list object, changed
    w.write(dict(recs[1], neighbours=nb))
    w.close()
    A = open_run(tmp_path).array("adjacency")
    assert A[0, 0].any() != A[1, 0].any()
    assert os.path.exists(tmp_path / "store.zarr" / ".zmetadata")
