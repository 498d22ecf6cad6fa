"""The run's store (zflock/store/): what goes in comes back bit for bit, through our
reader and through the users' tools (zarr, xarray); extra record keys are stored; a killed
writer leaves every flushed round readable; the streamed summary equals the one computed
from whole arrays; memory does not depend on the run's length; a full disk is one line."""
import contextlib
import json
import os
import signal
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, make_scenario, zflock
from zflock import store as runlog
from zflock.analysis import figures, metrics
from zflock.analysis.compare import compare_readers, compare_runs
from orchestrator.run.inproc import iter_rounds
from zflock.store import RunLogWriter, StoreError, open_run, read_records, stack_records
from orchestrator.run.runner import SUMMARY_ROOM, finalize, make_meta, prepare_run_dir, summarise_run

SHORT = ["scenario.duration_s=6", "scenario.dt_s=0.02"]  # 300 rounds of paper-case-3


def _same(a, b) -> bool:
    return np.asarray(a).tobytes() == np.asarray(b).tobytes() and np.shape(a) == np.shape(b)


def _write(run_dir: Path, records, sc, **kw) -> Path:
    w = RunLogWriter(run_dir, make_meta(sc, "inproc", "t"), **kw)
    for r in records:
        w.write(r)
    w.close()
    return run_dir


def _assert_records_equal(got, want):
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert set(g) == set(w), (set(g) ^ set(w))
        for key, value in w.items():
            if key == "neighbours":
                assert g[key] == [list(map(int, ids)) for ids in value]
            else:
                assert _same(g[key], value), (w["k"], key)


def test_records_come_back_bit_for_bit_through_the_store_and_zarr(tmp_path):
    sc = make_scenario("paper-case-3", SHORT)
    recs = list(iter_rounds(sc))
    _write(tmp_path, recs, sc, chunk_rows=64, flush_s=0.0)  # 300 rounds over 5 chunks, flushed at every record
    run = open_run(tmp_path)
    assert run.complete and run.rounds == 300 and run.describe() == "300 rounds and the final state"
    _assert_records_equal(read_records(tmp_path), recs)
    assert not list(tmp_path.glob("store.zarr/**/.*.tmp"))
    import zarr  # a user's own tool, no zflock code

    g = zarr.open_group(str(tmp_path / "store.zarr"), mode="r")
    q = np.stack([r["q"] for r in recs[:-1]])
    assert _same(g["q"][:], q) and _same(g["final"]["q"][0], recs[-1]["q"])
    assert _same(g["alpha"][:], np.stack([r["alpha"] for r in recs[:-1]]))
    assert g.attrs["complete"] is True and g["q"].attrs["_ARRAY_DIMENSIONS"] == ["round", "follower", "coord"]


@pytest.mark.slow
def test_xarray_opens_the_store_as_one_dataset(tmp_path):
    xr = pytest.importorskip("xarray")
    sc = make_scenario("paper-case-3", SHORT)
    recs = list(iter_rounds(sc))
    _write(tmp_path, recs, sc, chunk_rows=64)
    ds = xr.open_zarr(tmp_path / "store.zarr", chunks=None)
    assert dict(ds.sizes) == {"round": 300, "follower": 4, "coord": 3, "param": 1, "agent": 5}
    assert _same(ds["qd"].values, np.stack([r["qd"] for r in recs[:-1]]))
    assert _same(ds["t"].values, np.array([r["t"] for r in recs[:-1]]))
    fin = xr.open_zarr(tmp_path / "store.zarr", group="final", chunks=None)
    assert _same(fin["q0"].values[0], recs[-1]["q0"])
    # integers and booleans as they are: round 0 is 0, not NaN, an absent edge False, not NaN
    # (a fill value of 0 / False made xarray mask them: k[0] NaN, adjacency an object array)
    assert ds["k"].dtype == np.int64 and ds["k"].values.tolist() == list(range(300))
    assert ds["adjacency"].dtype == bool
    from zflock.store import open_run as zflock_open

    assert _same(ds["adjacency"].values, zflock_open(tmp_path).array("adjacency"))


def test_extra_fixed_shape_record_keys_are_stored_and_compared(tmp_path):
    """Keys the core adds (e.g. fault counts) reach the store without the writer knowing them."""
    sc = make_scenario("paper-case-3", ["scenario.duration_s=1", "scenario.dt_s=0.02"])
    recs = list(iter_rounds(sc))
    for r in recs[:-1]:
        r["drops"] = np.arange(4, dtype=np.int64) * r["k"]
        r["saturated"] = np.array([r["k"] % 2 == 0] * 4)
        r["burst_state"] = float(r["k"]) / 7.0
    _write(tmp_path / "a", recs, sc)
    run = open_run(tmp_path / "a")
    assert {"drops", "saturated", "burst_state"} <= set(run.quantities())
    assert run.array("drops").dtype == np.int64 and run.array("saturated").dtype == bool
    _assert_records_equal(read_records(tmp_path / "a"), recs)
    recs[10]["drops"] = recs[10]["drops"] + 1
    _write(tmp_path / "b", recs, sc)
    cmp = compare_runs(tmp_path / "a", tmp_path / "b")
    assert cmp.max_abs["drops"] == 1.0 and cmp.differs(0.0)


def test_a_record_that_breaks_the_layout_is_one_clear_error(tmp_path):
    sc = make_scenario("paper-case-3", ["scenario.duration_s=0.1", "scenario.dt_s=0.02"])
    recs = list(iter_rounds(sc))
    w = RunLogWriter(tmp_path, make_meta(sc, "inproc", "t"))
    w.write(recs[0])
    bad = dict(recs[1], q=np.zeros((3, 3)))
    with pytest.raises(StoreError, match=r"'q' has shape \(3, 3\)"):
        w.write(bad)


def test_log_every_keeps_every_mth_round_and_says_so(tmp_path):
    sc = make_scenario("paper-case-3", SHORT)
    recs = list(iter_rounds(sc))
    _write(tmp_path, recs, sc, log_every=7)
    run = open_run(tmp_path)
    assert run.array("k").tolist() == list(range(0, 300, 7)) and int(run.final["k"]) == 300
    assert run.log_every == 7 and "every 7th round" in run.describe()
    s = summarise_run(run, sc, "inproc", 1.0, None)
    assert s["rounds"] == 300 and s["rounds_logged"] == 43 and s["log_every"] == 7
    assert "logged rounds only" in s["metrics_from"]
    ref = _reference_summary(stack_records([r for r in recs if r["final"] or r["k"] % 7 == 0], 4), sc)
    assert {k: s[k] for k in ref} == ref


# --------------------------------------------------------------------------- the summary


def _reference_summary(arrays: dict, sc) -> dict:
    """The summary as it was computed before the store: from whole arrays in memory
    (k = row index there; here the stored k)."""
    k = arrays["k"]
    ve = metrics.velocity_error(arrays)
    dmin = metrics.min_distance_series(arrays)
    e0, added, lost, events = metrics.edge_changes(arrays["adjacency"])
    lam = metrics.lambda_min_series(arrays["adjacency"])
    V = metrics.lyapunov_series(arrays, sc)
    out = {
        "final_velocity_error": float(ve[-1].max()), "final_velocity_error_per_follower": ve[-1].tolist(),
        "min_distance": float(dmin.min()), "min_distance_round": int(k[np.argmin(dmin)]),
        "collision": bool(dmin.min() <= sc.collision_distance_m), "edges_initial": e0, "edges_added": added,
        "edges_lost": lost, "edge_events": [[int(k[r]), kind, e] for r, kind, e in events][:200],
        "lambda_min_H0": float(lam[0]), "lambda_min_H_min": float(lam.min()),
        "lyapunov_initial": float(V[0]), "lyapunov_final": float(V[-1]),
        "lyapunov_max_increase": float(np.max(V - np.minimum.accumulate(V))),
        "theta_hat_final": arrays["theta_hat"][-1].tolist(),
    }
    if sc.law.kind == "C":
        out["beta_final"] = arrays["beta"][-1].tolist()
        out["alpha_max_final"] = float(arrays["alpha"][-1].max())
    return out


@pytest.mark.parametrize("case,overrides", [
    ("paper-case-3", SHORT),
    # law A with edges added within 60 s (followers start 150 m apart, the leader far): edge events
    ("paper-case-1", ["scenario.duration_s=60", "scenario.dt_s=0.05"]),
])
@pytest.mark.slow
def test_streamed_summary_equals_the_one_from_whole_arrays(tmp_path, monkeypatch, case, overrides):
    sc = make_scenario(case, overrides)
    recs = list(iter_rounds(sc))
    _write(tmp_path, recs, sc, chunk_rows=64)
    monkeypatch.setattr(runlog.reader, "BLOCK_BYTES", 20_000)  # many small blocks: every block boundary is crossed
    run = open_run(tmp_path)
    assert len(list(run.iter_blocks(["q", "alpha"]))) > 3
    streamed = summarise_run(run, sc, "inproc", 1.0, None)
    ref = _reference_summary(stack_records(recs, sc.n_followers), sc)
    assert {k: streamed[k] for k in ref} == ref  # identical numbers, not approximately equal
    assert streamed["rounds"] == sc.rounds and streamed["edge_events_total"] == len(streamed["edge_events"])


# --------------------------------------------------------------------------- memory


def _cycled_records(sc, base: list, rounds: int):
    """``rounds`` rounds made of the rounds of ``base`` over and over (k and t counting on),
    then a final record: the same values at any length, so that only the length differs."""
    for k in range(rounds):
        yield dict(base[k % len(base)], k=k, t=k * sc.dt_s)
    yield dict(base[-1], k=rounds, t=rounds * sc.dt_s)


def _traced_peak(tmp_path: Path, rounds: int, trace: bool = True) -> int:
    """Peak traced memory of writing a run of ``rounds`` rounds record by record, then
    summarising it, drawing its figures, comparing it with itself and replaying its records."""
    sc = make_scenario("paper-case-3", [f"scenario.duration_s={rounds * 0.02}", "scenario.dt_s=0.02"])
    base = list(iter_rounds(make_scenario("paper-case-3", ["scenario.duration_s=2", "scenario.dt_s=0.02"])))
    d = tmp_path / str(rounds)
    if trace:
        tracemalloc.start()
    try:
        w = RunLogWriter(d, make_meta(sc, "inproc", "t"), chunk_rows=64)
        for rec in _cycled_records(sc, base[:-1], rounds):
            w.write(rec)
        w.close()
        finalize(d, sc, "inproc", 1.0, None, make_figures=True)
        compare_readers(open_run(d), open_run(d))
        for _ in open_run(d).iter_records():
            pass
        return tracemalloc.get_traced_memory()[1] if trace else 0
    finally:
        tracemalloc.stop()


def _retained_peaks(tmp: str) -> tuple[int, int]:
    """(peak at 256 rounds, peak at 768 rounds), measured in this interpreter."""
    runlog.reader.BLOCK_BYTES = 1
    figures.POINTS = 50
    tmp_path = Path(tmp)
    _traced_peak(tmp_path / "warm", 256, trace=False)  # first-use allocations (imports, caches) untraced
    return _traced_peak(tmp_path, 256), _traced_peak(tmp_path, 768)


@pytest.mark.slow
def test_retained_memory_does_not_depend_on_the_number_of_rounds(tmp_path):
    """Writing, summarising, figures, compare and replay hold a bounded amount whatever the
    run's length: blocks of one chunk (64 rounds here, so that both runs span several),
    figures with at most POINTS points per line.  The runs repeat the same 100 rounds, so
    that the figures' axes (and matplotlib's ticks) are alike.  Keeping every record, as
    before, would add about 3 KB per round at N = 4 (≥ 1.5 MB for the 512 rounds more);
    what is measured stays within ±0.2 MB.  Measured in a fresh interpreter: inside the
    test session, caches other tests filled (matplotlib's, numpy's) move the peaks."""
    code = ("import sys, json; sys.path.insert(0, 'tests'); import test_store; "
            f"print(json.dumps(test_store._retained_peaks({str(tmp_path)!r})))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    short, long_ = json.loads(out.stdout.strip().splitlines()[-1])
    assert long_ - short < 600_000, (short, long_)


# --------------------------------------------------------------------------- kill -9, truncated stores


def _wait_for_store(run_dir: Path, rounds: int, proc, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        if (run_dir / "store.zarr" / ".zmetadata").exists() and open_run(run_dir).rounds >= rounds:
            return
        time.sleep(0.02)
    raise AssertionError(f"the store did not reach {rounds} rounds")


def _assert_prefix_of_reference(run_dir: Path, sc) -> int:
    run = open_run(run_dir)
    assert not run.complete and run.final is None and run.rounds > 0
    assert "not closed" in run.describe()
    got = list(run.iter_records())
    ref = []
    for rec in iter_rounds(sc, rounds=len(got)):
        if not rec["final"]:
            ref.append(rec)
    _assert_records_equal(got, ref)
    return run.rounds


@pytest.mark.slow
def test_kill_9_of_an_inprocess_run_keeps_every_flushed_round(tmp_path):
    run_dir = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "orchestrator", "run", "paper-case-1", "--inproc", "--quiet",
                             "--rerun", "off", "--no-figures", "--out", str(run_dir)],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        _wait_for_store(run_dir, 1500, proc)
        time.sleep(0.3)  # kill at an arbitrary moment between flushes
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    sc = make_scenario("paper-case-1")
    assert _assert_prefix_of_reference(run_dir, sc) >= 1500
    r = zflock("view", str(run_dir))  # says what it holds, replays (into replay.rrd) without error
    assert r.returncode == 0, r.stderr
    assert "rounds, up to its last flush: the store was not closed" in r.stdout


@pytest.mark.slow
def test_kill_9_of_a_distributed_orchestrator_keeps_every_flushed_round(tmp_path, run_ids):
    """... and leaves no private key behind: the fork server removes the secured run's key
    directory when the orchestrator is gone (it was left, 0700, in the temp dir)."""
    rid, run_dir = run_ids("kill9"), tmp_path / "run"
    keys_base = tmp_path / "tmp"  # where the run's key directory goes (TMPDIR, no XDG_RUNTIME_DIR)
    keys_base.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "XDG_RUNTIME_DIR"} | {"TMPDIR": str(keys_base)}
    proc = subprocess.Popen([sys.executable, "-m", "orchestrator", "run", "paper-case-1", "--quiet", "--rerun", "off",
                             "--no-figures", "--out", str(run_dir), "--run-id", rid],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True,
                            env=env)
    try:
        _wait_for_store(run_dir, 300, proc)
        key_dirs = list(keys_base.glob("zflock-*"))
        assert len(key_dirs) == 1 and any(key_dirs[0].glob("*.key")), key_dirs
        time.sleep(0.3)
        os.kill(proc.pid, signal.SIGKILL)  # the orchestrator alone: its children see it gone and stop
        proc.wait()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert _assert_prefix_of_reference(run_dir, make_scenario("paper-case-1")) >= 300
    deadline = time.monotonic() + 10
    while key_dirs[0].exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not key_dirs[0].exists(), sorted(p.name for p in key_dirs[0].iterdir())


@pytest.mark.slow
def test_compare_of_runs_of_different_length_says_so_plainly(tmp_path):
    sc = make_scenario("paper-case-3", SHORT)
    recs = list(iter_rounds(sc))
    _write(tmp_path / "a", recs, sc)
    _write(tmp_path / "b", recs[:120], sc)  # the first 120 rounds, no final record
    cmp = compare_runs(tmp_path / "a", tmp_path / "b")
    assert (cmp.rounds_a, cmp.rounds_b, cmp.common_rounds) == (300, 120, 120)
    assert all(d == 0 for d in cmp.max_abs.values()) and cmp.differs(0.0)
    text = " ".join(cmp.problems)
    assert "A 300, B 120; compared over the 120 they share (k = 0..119)" in text
    assert "only in A: 180 (k = 120..299)" in text and "final state" in text
    for d in ("a", "b"):
        (tmp_path / d / "scenario.toml").write_text("")
    r = zflock("compare", str(tmp_path / "a"), str(tmp_path / "b"))
    assert r.returncode == 1 and "compared over the 120 they share" in r.stdout.replace("\n", " ")


@pytest.mark.slow
def test_compare_of_runs_of_other_scenarios_says_why_they_differ(tmp_path):
    """4 followers against 16 (or another dt): the reason, not a column of inf."""
    a, b = make_scenario("paper-case-3", SHORT), make_scenario("swarm-16", SHORT)
    _write(tmp_path / "a", list(iter_rounds(a)), a)
    _write(tmp_path / "b", list(iter_rounds(b)), b)
    cmp = compare_runs(tmp_path / "a", tmp_path / "b")
    text = " ".join(cmp.problems)
    assert "the runs are not alike: followers 4 in A, 16 in B" in text
    assert "'q' has rows of shape (4, 3) in A and (16, 3) in B" in text and cmp.differs(0.0)
    assert "q" in cmp.other_shape and "t" not in cmp.other_shape
    for d in ("a", "b"):
        (tmp_path / d / "scenario.toml").write_text("")
    r = zflock("compare", str(tmp_path / "a"), str(tmp_path / "b"))
    out = r.stdout.replace("\n", " ")
    assert r.returncode == 1 and "rows of another shape" in out and "inf" not in out
    c = make_scenario("paper-case-3", ["scenario.duration_s=3", "scenario.dt_s=0.01"])  # 300 rounds too
    _write(tmp_path / "c", list(iter_rounds(c)), c)
    assert "dt 0.02 s in A, 0.01 s in B" in " ".join(compare_runs(tmp_path / "a", tmp_path / "c").problems)


@pytest.mark.slow
def test_a_store_with_no_rounds_or_no_store_is_a_clear_statement(tmp_path):
    sc = make_scenario("paper-case-3", SHORT)
    w = RunLogWriter(tmp_path / "empty", make_meta(sc, "inproc", "t"))  # killed before its first record
    (tmp_path / "full").mkdir()
    _write(tmp_path / "full", list(iter_rounds(sc)), sc)
    cmp = compare_runs(tmp_path / "full", tmp_path / "empty")
    assert "B holds no rounds" in " ".join(cmp.problems) and cmp.differs(0.0)
    r = zflock("view", str(tmp_path / "empty"))
    assert r.returncode == 2 and "holds no rounds" in r.stderr and "Traceback" not in r.stderr
    del w
    (tmp_path / "nothing").mkdir()
    r = zflock("compare", str(tmp_path / "full"), str(tmp_path / "nothing"))
    assert r.returncode == 2 and "not a run directory" in r.stderr and "Traceback" not in r.stderr
    r = zflock("view", str(tmp_path / "nothing"))
    assert r.returncode == 2 and "not a run directory" in r.stderr


def test_an_older_run_directory_is_converted_and_a_truncated_log_says_so(tmp_path):
    from zflock.net.wire import pack_record

    sc = make_scenario("paper-case-3", SHORT)
    recs = list(iter_rounds(sc))
    d = tmp_path / "old"
    d.mkdir()
    (d / "meta.json").write_text(json.dumps(make_meta(sc, "inproc", "old")))
    data = b"".join(pack_record(r) for r in recs[:50])
    (d / "log.msgpack").write_bytes(data[:-7])  # cut inside the 50th record
    with pytest.raises(StoreError, match="older run directory"):
        open_run(d)
    line = runlog.convert_legacy(d)
    assert "49 records converted" in line and "ends inside a record" in line
    _assert_records_equal(read_records(d), recs[:49])


# --------------------------------------------------------------------------- disk errors


@pytest.fixture
def small_disk(tmp_path):
    """``small_disk(size)``: a tmpfs of that size (root only; skipped where it cannot be
    mounted), unmounted afterwards."""
    mounted = []

    def mount(size: str) -> Path:
        mnt = tmp_path / f"disk-{size}"
        mnt.mkdir()
        res = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)],
                             capture_output=True, text=True)
        if res.returncode != 0:
            pytest.skip(f"cannot mount a small tmpfs here: {res.stderr.strip()[:100]}")
        mounted.append(mnt)
        return mnt

    yield mount
    for mnt in mounted:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def _assert_full_disk_failure(r, run_dir: Path, sc) -> None:
    err = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr
    line = [ln for ln in err if ln.startswith("zflock: run failed:")]
    assert len(line) == 1 and "No space left on device" in line[0], err
    n = _assert_prefix_of_reference(run_dir, sc)  # what was flushed before the disk filled reads back
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "failed" and "No space left on device" in summary["error"]
    assert summary["rounds"] >= n


@pytest.mark.slow
def test_a_full_disk_in_process_is_one_line_and_keeps_what_was_flushed(small_disk):
    run_dir = small_disk("4m") / "run"  # room for the first flushes (a second of rounds each), not for the run
    r = zflock("run", "paper-case-1", "--inproc", "--quiet", "--rerun", "off", "--no-figures", "--out", str(run_dir),
               "--no-disk-check")  # (the check would refuse it: the run is planned to need 42 MB)
    _assert_full_disk_failure(r, run_dir, make_scenario("paper-case-1"))


@pytest.mark.slow
def test_a_full_disk_distributed_stops_every_process(small_disk, run_ids):
    rid, run_dir = run_ids("disk"), small_disk("1m") / "run"
    r = zflock("run", "paper-case-1", "--quiet", "--rerun", "off", "--no-figures", "--out", str(run_dir),
               "--run-id", rid, "--no-disk-check")
    _assert_full_disk_failure(r, run_dir, make_scenario("paper-case-1"))
    report = json.loads((run_dir / "logs" / "distributed.json").read_text())
    assert report["exit_codes"] and all(code is not None for code in report["exit_codes"].values())


def test_a_store_that_cannot_be_created_is_one_line(tmp_path):
    sc = make_scenario("paper-case-3", SHORT)
    (tmp_path / "store.zarr").mkdir()
    (tmp_path / "store.zarr" / "q").write_text("")
    os.chmod(tmp_path / "store.zarr", 0o555)  # (root ignores the mode: a file in the way does the rest)
    (tmp_path / "meta.json").mkdir()  # meta.json cannot be written either
    with pytest.raises(StoreError, match="cannot create the run's store") as info:
        RunLogWriter(tmp_path, make_meta(sc, "inproc", "t"))
    assert "\n" not in str(info.value)
    os.chmod(tmp_path / "store.zarr", 0o755)


@pytest.mark.slow
def test_figures_keep_stacked_time_axes_aligned_and_fill_every_panel(tmp_path, monkeypatch):
    """swarm-16's colour bar took its room from the top panel only (its time axis no longer
    lined up with the others'); law A's gains panel was an empty 0–1 axis."""
    shown = []
    close = figures.plt.close
    monkeypatch.setattr(figures.plt, "close", lambda fig: shown.append(fig))
    sc = make_scenario("swarm-16", SHORT)
    _write(tmp_path / "s", list(iter_rounds(sc)), sc)
    figures.velocity_errors(open_run(tmp_path / "s"), sc, tmp_path / "v.png")
    panels = [ax for ax in shown[-1].axes if ax.get_label() != "<colorbar>"]
    boxes = [ax.get_position() for ax in panels]
    assert len(boxes) == sc.dof + 1 and len({(round(b.x0, 4), round(b.width, 4)) for b in boxes}) == 1
    a = make_scenario("paper-case-1", SHORT)
    _write(tmp_path / "a", list(iter_rounds(a)), a)
    figures.adaptation(open_run(tmp_path / "a"), a, tmp_path / "ad.png")
    gains = shown[-1].axes[1]
    assert gains.lines and "estimation error" in gains.get_title()
    for fig in shown:
        close(fig)


def test_a_disk_filled_to_the_last_byte_still_gets_a_whole_summary(small_disk):
    """The distributed full-disk run left an empty summary.json about one time in three:
    its processes' logs had taken the last blocks before the summary was written."""
    sc = make_scenario("paper-case-3", SHORT)
    run_dir = prepare_run_dir(small_disk("1m") / "run", sc)
    with open(run_dir.parent / "filler", "wb", buffering=0) as f:  # the disk as a run leaves it: full
        with contextlib.suppress(OSError):
            while True:
                f.write(b"x" * 4096)
    summary = finalize(run_dir, sc, "inproc", 1.0, error="No space left on device", make_figures=False)
    assert "summary_error" not in summary, summary.get("summary_error")
    assert json.loads((run_dir / "summary.json").read_text())["status"] == "failed"
    assert not (run_dir / SUMMARY_ROOM).exists() and not list(run_dir.glob("*.part"))
