"""orchestrator/monitor/ and orchestrator/monitor/replay.py without a viewer.

The derived series are checked against plain loops; the layout's plan per flock size
against its rules (no time-series view with more than 16 series, bands beyond 8
followers); a short synthetic run's .rrd is read back with Rerun's own reader
(rerun.chunk.RrdReader) for its entity paths, its row counts and a few values; the
modes' errors must be one clear line and quick.  tests/test_viewer.py looks at the
same layouts in a real viewer.
"""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
import types
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from zflock.analysis import metrics
from orchestrator import monitor as mon_mod
from orchestrator.monitor import Monitor, MonitorError, MonitorMeta, derive, layout
from orchestrator.monitor.replay import replay_records, replay_run

from conftest_viewer import N_FOLLOWERS, R_M, ROUNDS, rrd_entities, rrd_rows, synthetic_meta, synthetic_records

pytest.importorskip("pyarrow")

N = N_FOLLOWERS
PAGE = "/series/{}/followers"  # N = 4: one line per follower, one page

PER_ROUND = (  # one row per record carrying the true state (rounds + final)
    ["/world/leader", "/world/followers", "/world/velocities", "/world/sensing/focus", "/world/sensing/all",
     "/world/edges/leader", "/world/edges/follower", "/world/edges/added", "/series/distances/min_pair",
     "/series/distances/nn_max", "/series/distances/nn_median", "/series/graph/lambda_min_H",
     PAGE.format("velocity_error")])
PER_AGENT_ROUND = (  # one row per record carrying the followers' telemetry (rounds only)
    ["/series/lyapunov", PAGE.format("u_norm"), PAGE.format("theta_error"), PAGE.format("theta_drift"),
     PAGE.format("gains"), "/series/gains/alpha", "/series/alpha_focus"])
CONSTANT = {  # reference lines: a row every CONSTANT_EVERY rounds and the final one
    path: len([k for k in range(ROUNDS + 1) if k % mon_mod.CONSTANT_EVERY == 0 or k == ROUNDS])
    for path in ("/series/distances/R", "/series/distances/d_bar", "/series/distances/collision", "/series/graph/zero")}


def _save(tmp_path: Path, records, batch: int = 7, meta=None, **kw) -> Path:
    with Monitor("save", tmp_path, meta or synthetic_meta(), flush_interval_s=0, **kw) as mon:
        for i in range(0, len(records), batch):
            mon.log_records(records[i:i + batch])
    return mon.rrd_path


def _column(path: Path, entity: str, component: str) -> tuple[list[int], list]:
    """(round, value) pairs of one component of one entity, sorted by round."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    (store,) = reader.recordings()
    out = []
    for ch in reader.stream(store=store).to_chunks():
        if ch.entity_path != entity or ch.is_static:
            continue
        rb = ch.to_record_batch()
        name = [c for c in rb.schema.names if c.endswith(component)][0]
        out.extend(zip(rb.column("round").to_pylist(), rb.column(name).to_pylist()))
    out.sort(key=lambda x: x[0])
    return [k for k, _ in out], [v for _, v in out]


def _meta(n: int, **kw) -> MonitorMeta:
    base = {"run_id": "m", "n_followers": n, "sensing_radius_m": 200.0, "dt_s": 0.01, "duration_s": 60.0,
            "theta_true": [[1.0]] * n, "param_names": ["mass_kg"], "law": "C"}
    return MonitorMeta.from_dict(base | kw)


# --------------------------------------------------------------------------- derived series


def _loops(rec: dict) -> dict:
    """The derived quantities of one record by plain loops."""
    P = [np.asarray(rec["q0"])] + list(np.asarray(rec["q"]))
    m = len(P)
    d = min(np.linalg.norm(P[a] - P[b]) for a in range(m) for b in range(a + 1, m))
    A = np.zeros((N, N + 1), dtype=bool)
    for i in range(1, N + 1):
        for j in range(N + 1):
            A[i - 1, j] = j != i and np.linalg.norm(P[i] - P[j]) < R_M
    H = np.zeros((N, N))
    for i in range(1, N + 1):
        for j in range(1, N + 1):
            if i != j and A[i - 1, j]:
                H[i - 1, j - 1] -= 1
                H[i - 1, i - 1] += 1
        H[i - 1, i - 1] += A[i - 1, 0]
    verr = [np.linalg.norm(np.asarray(rec["qd"])[i] - np.asarray(rec["qd0"])) for i in range(N)]
    return {"min_distance": d, "A": A, "lambda_min": min(np.linalg.eigvalsh(H)), "verr": verr}




def test_derived_series_match_plain_loops():
    recs = synthetic_records(final=False)
    q = np.stack([r["q"] for r in recs])
    q0 = np.stack([r["q0"] for r in recs])
    qd = np.stack([r["qd"] for r in recs])
    qd0 = np.stack([r["qd0"] for r in recs])
    D = metrics.pair_distances_of(metrics.agent_positions(q0, q))
    A = mon_mod.adjacency_from_positions(D, R_M)
    A_nb = mon_mod.adjacency_from_neighbours([r["neighbours"] for r in recs], N)
    dmin = metrics.min_pair_distance(D)
    lam = mon_mod.lambda_min_h(A)
    verr = metrics.velocity_errors(qd, qd0)
    nearest = derive.nearest_distances(D)
    for k, rec in enumerate(recs):
        ref = _loops(rec)
        np.testing.assert_array_equal(A[k], ref["A"])
        np.testing.assert_array_equal(A_nb[k], ref["A"])
        assert dmin[k] == pytest.approx(ref["min_distance"], rel=1e-12)
        assert lam[k] == pytest.approx(ref["lambda_min"], abs=1e-12)
        np.testing.assert_allclose(verr[k], ref["verr"], rtol=1e-12)
        P = [np.asarray(rec["q0"])] + list(np.asarray(rec["q"]))
        for i in range(1, N + 1):
            want = min(np.linalg.norm(P[i] - P[j]) for j in range(N + 1) if j != i)
            assert nearest[k, i - 1] == pytest.approx(want, rel=1e-12)


def test_lambda_min_of_a_chain():
    # leader -> F1 -> F2: H = [[2, -1], [-1, 1]], λmin = (3 − √5) / 2
    A = np.zeros((1, 2, 3), dtype=bool)
    A[0, 0, 0] = A[0, 0, 2] = A[0, 1, 1] = True
    assert mon_mod.lambda_min_h(A)[0] == pytest.approx((3 - 5 ** 0.5) / 2)
    A[0, 0, 0] = False  # no path from the leader: H singular
    assert mon_mod.lambda_min_h(A)[0] == pytest.approx(0.0, abs=1e-12)


def test_lambda_min_cache_holds_graphs_that_change_every_round():
    """λmin(H) once per distinct graph, cached across batches; a graph of lost measurements
    changes every round, and the cache, pruned, still gives every round's own value."""
    rng = np.random.default_rng(3)
    cache: dict = {}
    for _ in range(4):
        A = rng.random((300, 6, 7)) < 0.4
        got = mon_mod.lambda_min_h(A, cache)
        np.testing.assert_allclose(got, np.linalg.eigvalsh(
            np.stack([np.asarray(_h(a)) for a in A]))[:, 0], atol=1e-12)
        assert len(cache) <= 512 + 300
    same = np.repeat(A[:1], 50, axis=0)  # one graph: one eigenvalue problem
    before = dict(cache)
    np.testing.assert_allclose(mon_mod.lambda_min_h(same, cache), np.full(50, before.get(
        np.packbits(A[0].reshape(1, -1), axis=1)[0].tobytes(), mon_mod.lambda_min_h(A[:1])[0])))


def _h(a: np.ndarray) -> np.ndarray:
    """H of one (n, n+1) graph by loops, the follower block made undirected."""
    n = a.shape[0]
    H = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            if i != j and (a[i, j + 1] or a[j, i + 1]):
                H[i, j] -= 1
                H[i, i] += 1
        H[i, i] += a[i, 0]
    return H


def test_edge_mask_is_undirected_and_enumerates_every_pair():
    n = 3
    pairs = mon_mod.edge_pairs(n)
    assert pairs.tolist() == [[1, 0], [2, 0], [3, 0], [1, 2], [1, 3], [2, 3]]
    A = np.zeros((1, n, n + 1), dtype=bool)
    A[0, 0, 3] = True  # only F1 lists F3
    A[0, 1, 0] = True  # F2 hears the leader
    assert mon_mod.edge_mask(A)[0].tolist() == [False, True, False, False, True, False]


def test_planar_coordinates_draw_in_z0():
    x = np.ones((2, 3, 2))
    y = mon_mod.to_3d(x)
    assert y.shape == (2, 3, 3) and (y[..., 2] == 0).all()


def test_band_pages_and_errors():
    x = np.array([[1.0, 5.0, 3.0], [np.nan, np.nan, np.nan]])
    np.testing.assert_array_equal(derive.band(x)[0], [5.0, 3.0, 1.0])
    assert np.isnan(derive.band(x)[1]).all()
    assert derive.pages(64, 16) == [(1, 16), (17, 32), (33, 48), (49, 64)]
    assert derive.pages(5, 16) == [(1, 5)] and derive.pages(7, 3) == [(1, 3), (4, 6), (7, 7)]
    err, rel = derive.theta_errors(np.array([[[30.0, 1.0]]]), np.array([[40.0, 0.0]]))
    np.testing.assert_allclose(err[0, 0], [-25.0, 1.0])  # per cent of θ; θ = 0: the plain difference
    assert rel.tolist() == [[True, False]]
    M = derive.alpha_heat(np.arange(6.0).reshape(2, 3))
    assert np.isnan(M[0]).all() and np.isnan(M[1, 1]) and np.isnan(M[2, 2]) and M[1, 0] == 0 and M[2, 1] == 4


# --------------------------------------------------------------------------- the layout's plan


@pytest.mark.parametrize("n", [1, 4, 8, 9, 16, 64, 100])
def test_no_time_series_view_holds_more_than_16_series(n):
    p = layout.plan(_meta(n))
    assert p.aggregate == (n > mon_mod.LINES_MAX)
    views = p.timeseries_views()
    assert views and max(views.values()) <= mon_mod.PAGE_SERIES, views
    for key in p.quantities:  # every follower is on exactly one page
        covered = [i for a, b in p.follower_pages[key] for i in range(a, b + 1)]
        assert covered == list(range(1, n + 1))


def test_many_parameters_page_by_follower():
    p = layout.plan(_meta(8, theta_true=[[1.0] * 5] * 8, param_names=[f"c{j}" for j in range(5)]))
    assert p.follower_pages["theta_error"] == [(1, 3), (4, 6), (7, 8)]
    assert max(p.timeseries_views().values()) <= 16


def test_the_plan_follows_the_flock_size():
    small, large = layout.plan(_meta(4)), layout.plan(_meta(64))
    assert small.labels_all and not large.labels_all and large.point_radius_ui < small.point_radius_ui
    assert small.page_path("u_norm", 1, 4) == "/series/u_norm/followers"
    assert large.page_path("u_norm", 17, 32) == "/series/u_norm/F17-F32"
    assert large.page_every > 1 == small.page_every  # the lines beside a band: fewer rows
    assert "gains" in small.quantities and "gains" not in layout.plan(_meta(4, law="A")).quantities
    assert small.trail_s == 30.0  # the last half of the 60 s horizon
    eye, target = layout.plan(_meta(2, initial_positions_m=[[0, 0, 0], [100, 0, 0], [0, 100, 0]])).eye
    assert np.linalg.norm(np.subtract(eye, target)) > 100.0
    ids = {layout.plan(_meta(4)).app_id, large.app_id, layout.plan(_meta(4, impairments={"network": True})).app_id}
    assert len(ids) == 3 and all(i.replace(" ", "").replace("-", "").isalnum() for i in ids)


# --------------------------------------------------------------------------- the recording


def test_saved_recording_has_the_expected_entities_and_rows(tmp_path):
    t0 = time.perf_counter()
    path = _save(tmp_path, synthetic_records())
    elapsed = time.perf_counter() - t0
    assert path == tmp_path / "monitor.rrd"
    rows = rrd_rows(path)
    expected = (set(PER_ROUND) | set(PER_AGENT_ROUND) | set(CONSTANT)
                | {"/world/trails", "/world/edges/new", "/world/edges/lost", "/gains/alpha", "/events", "/status"})
    assert set(rows) == expected, set(rows) ^ expected
    assert expected <= rrd_entities(path)
    for e in PER_ROUND:
        assert rows[e] == ROUNDS + 1, e  # the final record carries the state too
    for e in PER_AGENT_ROUND:
        assert rows[e] == ROUNDS, e
    for e, n_rows in CONSTANT.items():
        assert rows[e] == n_rows, e
    assert rows["/world/trails"] == ROUNDS + 1  # every round here (trail_every = 1 at dt = 2 s)
    assert elapsed < 5.0


def test_rows_do_not_depend_on_batching(tmp_path):
    recs = synthetic_records()
    one = rrd_rows(_save(tmp_path / "a", recs, batch=1))
    many = rrd_rows(_save(tmp_path / "b", recs, batch=len(recs)))
    one.pop("/status"), many.pop("/status")  # the status line: one row per batch
    assert one == many


def test_file_is_complete_for_rerun_rrd_verify(tmp_path):
    path = _save(tmp_path, synthetic_records())
    exe = mon_mod.rerun_executable()
    if exe is None:
        pytest.skip("no rerun executable")
    res = subprocess.run([exe, "rrd", "verify", str(path)], capture_output=True, text=True,
                         timeout=60, env={**os.environ, "HOME": str(tmp_path)})
    assert res.returncode == 0, res.stderr[-500:]


def test_values_read_back(tmp_path):
    recs = synthetic_records()
    recs[5]["min_distance"] = 12.5  # a value carried by the record wins
    path = _save(tmp_path, recs)
    ks, dmin = _column(path, "/series/distances/min_pair", "Scalars:scalars")
    assert ks == list(range(ROUNDS + 1))
    ref = [_loops(r)["min_distance"] for r in recs]
    ref[5] = 12.5
    np.testing.assert_allclose([v[0] for v in dmin], ref, rtol=1e-12)

    theta = np.asarray(synthetic_meta()["theta_true"], dtype=float)
    ks, err = _column(path, PAGE.format("theta_error"), "Scalars:scalars")
    np.testing.assert_allclose([v[2] for v in err],
                               [100 * (r["theta_hat"][2, 0] - theta[2, 0]) / theta[2, 0] for r in recs[:ROUNDS]])
    _, drift = _column(path, PAGE.format("theta_drift"), "Scalars:scalars")
    np.testing.assert_allclose([v[1] for v in drift],
                               [r["theta_hat"][1, 0] - recs[0]["theta_hat"][1, 0] for r in recs[:ROUNDS]])
    _, u = _column(path, PAGE.format("u_norm"), "Scalars:scalars")
    np.testing.assert_allclose([v[3] for v in u], [np.linalg.norm(r["u"][3]) for r in recs[:ROUNDS]])
    _, beta = _column(path, PAGE.format("gains"), "Scalars:scalars")
    np.testing.assert_allclose(beta[-1], recs[ROUNDS - 1]["beta"])
    _, alpha = _column(path, "/series/gains/alpha", "Scalars:scalars")
    assert alpha[-1][0] == pytest.approx(recs[ROUNDS - 1]["alpha"].max())
    _, ve = _column(path, PAGE.format("velocity_error"), "Scalars:scalars")
    np.testing.assert_allclose(ve[17], _loops(recs[17])["verr"], rtol=1e-12)

    ks, pos = _column(path, "/world/followers", "Points3D:positions")
    assert all(len(p) == N for p in pos)
    np.testing.assert_allclose(pos[17][1], recs[17]["q"][1], rtol=1e-6)  # follower 2, stored as f32
    _, heat = _column(path, "/gains/alpha", "Tensor:data")
    assert heat, "the α heat map has rows"


def test_edges_are_split_by_class_and_changes_become_events(tmp_path):
    recs = synthetic_records()
    path = _save(tmp_path, recs)
    nb = [[set(ids) for ids in r["neighbours"]] for r in recs]

    def edges(k):
        out = set()
        for i in range(1, N + 1):
            for j in nb[k][i - 1]:
                out.add((min(i, j), max(i, j)))
        return out

    e0 = edges(0)
    _, added = _column(path, "/world/edges/added", "LineStrips3D:strips")
    _, leader = _column(path, "/world/edges/leader", "LineStrips3D:strips")
    _, follower = _column(path, "/world/edges/follower", "LineStrips3D:strips")
    for k in range(len(recs)):
        now = edges(k)
        assert len(added[k]) == len(now - e0)
        assert len(leader[k]) == len({e for e in now & e0 if e[0] == 0})
        assert len(follower[k]) == len({e for e in now & e0 if e[0] > 0})
    assert len(added[-1]) > 0, "the synthetic run should add edges"
    ks_new, new = _column(path, "/world/edges/new", "LineStrips3D:strips")
    ks_lost, lost = _column(path, "/world/edges/lost", "LineStrips3D:strips")
    assert ks_new == [k for k in range(1, len(recs)) if edges(k) - edges(k - 1)]  # rows only where it happened
    assert ks_lost == [k for k in range(1, len(recs)) if edges(k - 1) - edges(k)]
    assert [len(x) for x in new] == [len(edges(k) - edges(k - 1)) for k in ks_new]

    ks, texts = _column(path, "/events", "TextLog:text")
    texts = [t[0] for t in texts]
    changes = [(k, a, b) for k in range(1, len(recs)) for (a, b) in edges(k) ^ edges(k - 1)]
    edge_events = [(k, t) for k, t in zip(ks, texts) if t.startswith("edge ")]
    assert len(edge_events) == len(changes)
    assert any(" lost " in t for _, t in edge_events) and any(" added " in t for _, t in edge_events)
    assert texts[0].startswith("graph at t = 0")
    assert any(t.startswith("run ended at round 50") for t in texts)


def test_event_lands_at_the_last_round_with_its_level(tmp_path):
    with Monitor("save", tmp_path, synthetic_meta(), flush_interval_s=0) as mon:
        mon.log_records(synthetic_records(20, final=False))
        mon.event("follower 3 timed out", "warn")
        mon.event("at a chosen round", k=3)
    ks, texts = _column(mon.rrd_path, "/events", "TextLog:text")
    _, levels = _column(mon.rrd_path, "/events", "TextLog:level")
    got = {t[0]: (k, lv[0]) for k, t, lv in zip(ks, texts, levels)}
    assert got["follower 3 timed out"] == (19, "WARN")
    assert got["at a chosen round"] == (3, "INFO")


def test_events_that_differ_only_in_their_sender_are_one_line(tmp_path):
    with Monitor("save", tmp_path, synthetic_meta(), flush_interval_s=3600) as mon:
        mon.log_records(synthetic_records(5, final=False))
        for i in range(1, 17):
            mon.event(f"[agent-{i}] left the run (liveliness token gone)")
        mon.event("[plant] left the run (liveliness token gone)", "warn")  # another level: its own line
        mon.event("[leader] stopping after 5 requests: run finished")
    _, texts = _column(mon.rrd_path, "/events", "TextLog:text")
    texts = [t[0] for t in texts]
    assert "[16 processes: agent-1, agent-2, agent-3 … agent-16] left the run (liveliness token gone)" in texts
    assert "[plant] left the run (liveliness token gone)" in texts
    assert "[leader] stopping after 5 requests: run finished" in texts
    assert not any(t.startswith("[agent-") for t in texts)


def test_health_samples_and_the_status_line(tmp_path):
    sample = {"k": 20, "t": 40.0, "wall_s": 1.0, "rounds_per_s": 2000.0, "round_ms_p50": 0.41,
              "round_ms_p99": 0.9, "paused": False, "pace": None, "telemetry_waiting": 2, "monitor_waiting": 10,
              "rejected": {"plant": 3}, "kernels": "compiled",
              "processes": {"plant": {"cpu_pct": 60.0, "rss_mb": 70.0}, "leader": {"cpu_pct": 5.0, "rss_mb": 30.0},
                            "orchestrator": {"cpu_pct": 30.0, "rss_mb": 200.0},
                            **{f"agent-{i}": {"cpu_pct": 10.0 * i, "rss_mb": 39.0} for i in range(1, 5)}}}
    with Monitor("save", tmp_path, synthetic_meta(), flush_interval_s=0) as mon:
        mon.log_records(synthetic_records(21, final=False))
        mon.health({"k": 19, "processes": [1, 2], "rejected": None})  # junk fields: drawn as NaN
        mon.health(sample)
        mon.health(dict(sample, k=21, t=42.0, wall_s=2.0, rejected={"plant": 13}, paused=True))
        mon.health({"k": "junk", "processes": [1, 2]})  # no round to place it at: skipped, not an error
        text = mon.status_text()
    assert ("**paused** after **21** of 50 rounds · t = 42.00 of 100 s" in text
            and "2,000 rounds/s (round 0.41 ms, p99 0.90 ms)" in text)
    assert "kernels: compiled" in text and "on follower loss: abort" in text and "ETA" not in text
    ks, cpu = _column(mon.rrd_path, "/health/cpu", "Scalars:scalars")
    assert ks == [19, 20, 21] and cpu[1] == [60.0, 5.0, 30.0, 40.0, 25.0]  # plant, leader, orchestrator, max, median
    _, queues = _column(mon.rrd_path, "/health/queues", "Scalars:scalars")
    assert queues[2] == [2.0, 10.0, 10.0]  # 10 more rejected in one second
    ks, status = _column(mon.rrd_path, "/status", "TextDocument:text")
    assert status and "round" in status[-1][0]


def test_buffered_records_are_all_sent_by_close(tmp_path):
    recs = synthetic_records()
    with Monitor("save", tmp_path, synthetic_meta(), flush_interval_s=3600) as mon:
        threads = [threading.Thread(target=lambda part=part: [mon.log_records([r]) for r in part])
                   for part in (recs[0::2], recs[1::2])]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
    rows = rrd_rows(mon.rrd_path)
    assert rows["/world/leader"] == ROUNDS + 1 and rows[PAGE.format("gains")] == ROUNDS


def test_worker_sends_in_the_background_and_survives_a_bad_batch(tmp_path, caplog):
    recs = synthetic_records()
    with Monitor("save", tmp_path, synthetic_meta(), flush_interval_s=0.05) as mon:
        t0 = time.perf_counter()
        for r in recs[:30]:
            mon.log_records([r])
        queued = time.perf_counter() - t0
        bad = dict(recs[30])
        del bad["qd"]
        mon.log_records([bad])
        end = time.monotonic() + 5
        while mon._inbox.records or not mon.errors:
            assert time.monotonic() < end, "the worker did not send"
            time.sleep(0.01)
        mon.log_records(recs[31:])
    assert queued < 0.05, f"queueing 30 records took {queued * 1e3:.1f} ms"
    assert len(mon.errors) == 1 and "lacks qd" in str(mon.errors[0])
    assert "monitor dropped a record" in caplog.text
    rows = rrd_rows(mon.rrd_path)
    assert rows["/world/leader"] == ROUNDS  # all but the bad one


def test_planar_model_with_two_parameters(tmp_path):
    meta = synthetic_meta() | {"dof": 2, "theta_true": [[1.0, 2.0]] * N, "param_names": ["m1", "l1"],
                               "initial_positions_m": [[0.0, 0.0]] * (N + 1)}
    recs = []
    for r in synthetic_records(10, final=False):
        r = dict(r, q=r["q"][:, :2], qd=r["qd"][:, :2], q0=r["q0"][:2], qd0=r["qd0"][:2],
                 u=r["u"][:, :2], theta_hat=np.ones((N, 2)))
        del r["neighbours"]  # the monitor derives them from positions
        recs.append(r)
    with Monitor("save", tmp_path, meta, flush_interval_s=0) as mon:
        mon.log_records(recs)
    rows = rrd_rows(mon.rrd_path)
    assert rows[PAGE.format("theta_error")] == 10
    _, err = _column(mon.rrd_path, PAGE.format("theta_error"), "Scalars:scalars")
    assert len(err[0]) == 2 * N and err[0][:2] == [0.0, -50.0]  # θ̂ = 1 against θ = (1, 2)
    _, pos = _column(mon.rrd_path, "/world/leader", "Points3D:positions")
    assert pos[0][0][2] == 0.0


def test_off_is_a_no_op(tmp_path):
    with Monitor("off", tmp_path / "run", {}) as mon:
        mon.log_records(synthetic_records())
        mon.event("ignored")
        assert mon.address is None and mon.rrd_path is None
    assert not (tmp_path / "run").exists()


# --------------------------------------------------------------------------- mode errors


def test_unknown_mode_and_bad_meta(tmp_path):
    with pytest.raises(MonitorError, match="unknown --rerun mode 'web'"):
        Monitor("web", tmp_path, synthetic_meta())
    with pytest.raises(MonitorError, match="sensing_radius_m"):
        Monitor("save", tmp_path, {"run_id": "x", "n_followers": 4})
    with pytest.raises(MonitorError, match="theta_true"):
        Monitor("save", tmp_path, synthetic_meta() | {"theta_true": [[1.0]] * 3})
    with pytest.raises(MonitorError, match="lacks q0"):
        with Monitor("save", tmp_path, synthetic_meta(), flush_interval_s=0) as mon:
            rec = dict(synthetic_records(1, final=False)[0])
            del rec["q0"]
            mon.log_records([rec])


def test_spawn_without_a_display_fails_fast(tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    t0 = time.perf_counter()
    with pytest.raises(MonitorError, match="no display") as err:
        Monitor("spawn", tmp_path, synthetic_meta())
    assert time.perf_counter() - t0 < 2.0
    assert "\n" not in str(err.value)
    monkeypatch.setenv("DISPLAY", ":97")
    if not Path("/tmp/.X11-unix/X97").exists():
        with pytest.raises(MonitorError, match="no X server socket"):
            Monitor("spawn", tmp_path, synthetic_meta())


def test_connect_needs_a_listening_viewer(tmp_path):
    with pytest.raises(MonitorError, match="needs the viewer's URL"):
        Monitor("connect", tmp_path, synthetic_meta())
    with pytest.raises(MonitorError, match="path /proxy"):
        Monitor("connect", tmp_path, synthetic_meta(), url="http://127.0.0.1:9876/")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # bound, not listening
        t0 = time.perf_counter()
        with pytest.raises(MonitorError, match="no Rerun viewer is listening"):
            Monitor("connect", tmp_path, synthetic_meta(), url=str(port))
        assert time.perf_counter() - t0 < 3.0
    assert mon_mod.normalise_url("9876") == "rerun+http://127.0.0.1:9876/proxy"
    assert mon_mod.normalise_url("host:1") == "rerun+http://host:1/proxy"


def test_serve_on_loopback_prints_an_address_and_stops(tmp_path):
    if mon_mod.rerun_executable() is None:
        pytest.skip("no rerun executable")
    with Monitor("serve", tmp_path, synthetic_meta(), flush_interval_s=0) as mon:
        addr = mon.address
        assert addr.startswith("http://127.0.0.1:") and "url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A" in addr
        with urllib.request.urlopen(addr.split("?")[0], timeout=5) as resp:
            assert resp.status == 200
        mon.log_records(synthetic_records())
        server = mon._server
        assert server is not None and server.poll() is None
        assert "--bind" in server.args and "127.0.0.1" in server.args
    assert server.poll() is not None  # close() stopped it
    assert rrd_rows(mon.rrd_path)["/world/leader"] == ROUNDS + 1


# --------------------------------------------------------------------------- replay


def test_replay_matches_the_live_recording(tmp_path):
    recs = synthetic_records()
    live = rrd_rows(_save(tmp_path / "live", recs))
    out = replay_records(iter(recs), synthetic_meta(), tmp_path / "live", batch_rounds=16)
    assert out == tmp_path / "live" / "replay.rrd"
    replayed = rrd_rows(out)
    live.pop("/status"), replayed.pop("/status")
    assert replayed == live
    from rerun.chunk import RrdReader

    (store,) = RrdReader(out).recordings()
    assert store.recording_id == "test-run-replay"


def test_replay_run_reads_through_runlog(tmp_path, monkeypatch):
    recs = synthetic_records()
    fake = types.ModuleType("zflock.store")

    class FakeReader:
        meta = synthetic_meta("from-runlog")
        complete, rounds = True, ROUNDS

        def iter_records(self):
            return iter(recs)

    fake.StoreError = RuntimeError
    fake.open_run = lambda run_dir: FakeReader()
    monkeypatch.setitem(sys.modules, "zflock.store", fake)
    out = replay_run(tmp_path)
    assert out == tmp_path / "replay.rrd"
    assert rrd_rows(out)["/world/followers"] == ROUNDS + 1
    assert replay_run(tmp_path, mode="off") is None
    with pytest.raises(MonitorError, match="no run directory"):
        replay_run(tmp_path / "missing")


@pytest.mark.slow
def test_replay_of_a_long_run_is_batched(tmp_path):
    """2000 rounds go in a couple of seconds: one send_columns per entity per batch."""
    base = synthetic_records(50, final=False)
    recs = [dict(base[k % 50], k=k, t=2.0 * k) for k in range(2000)]
    t0 = time.perf_counter()
    out = replay_records(recs, synthetic_meta(), tmp_path)
    elapsed = time.perf_counter() - t0
    rows = rrd_rows(out)
    assert rows["/world/followers"] == 2000
    assert elapsed < 10.0, elapsed


@pytest.mark.slow
def test_a_real_short_run_records_and_replays(tmp_path):
    """The real core end to end: ``zflock run --rerun save`` writes monitor.rrd with one row
    per round in every time series and the 3-D scene every world_every-th round (save mode:
    no viewer), and ``replay_run`` of its directory gives every round of both, plus V."""
    pytest.importorskip("zflock.store")
    run_dir = tmp_path / "run"
    res = subprocess.run(
        [sys.executable, "-m", "orchestrator", "run", "paper-case-1", "--inproc", "--quiet", "--no-figures",
         "--rerun", "save", "--duration", "2", "--dt", "0.02", "--out", str(run_dir)],
        capture_output=True, text=True, timeout=120, env={**os.environ, "HOME": str(tmp_path)})
    assert res.returncode == 0, res.stderr[-1000:]
    live = rrd_rows(run_dir / "monitor.rrd")
    rounds = 100
    every = round(1.0 / (mon_mod.SAVE_WORLD_HZ * 0.02))
    assert every == 2
    assert live["/world/leader"] == rounds // every + 1 and live[PAGE.format("u_norm")] == rounds
    assert live["/series/lyapunov"] == rounds  # V is attached live (api.LiveMonitor), one row per round
    assert "/series/gains/alpha" not in live  # law A: no adaptive gains
    replayed = rrd_rows(replay_run(run_dir))
    assert replayed["/series/lyapunov"] == rounds
    assert replayed["/world/leader"] == replayed["/world/followers"] == rounds + 1
    series = lambda rows: {k: v for k, v in rows.items() if k.startswith("/series")}  # noqa: E731
    assert series(replayed) == series(live)


def test_replay_shows_the_runs_health(tmp_path):
    """``zflock view`` gives the live layout's health views from logs/health.jsonl (a line
    that is not a sample is skipped and said)."""
    import json

    logs = tmp_path / "logs"
    logs.mkdir()
    samples = [{"k": k, "t": 2.0 * k, "wall_s": k / 10, "rounds_per_s": 100.0, "round_ms_p50": 1.0,
                "round_ms_p99": 2.0, "processes": {"plant": {"cpu_pct": 50.0, "rss_mb": 70.0}}} for k in (5, 15, 40)]
    (logs / "health.jsonl").write_text("\n".join(json.dumps(s) for s in samples) + "\nnot json\n")
    notes: list[str] = []
    from orchestrator.monitor.replay import read_health

    assert [s["k"] for s in read_health(tmp_path, notes)] == [5, 15, 40] and "1 lines" in notes[0]
    out = replay_records(synthetic_records(), synthetic_meta(), tmp_path, batch_rounds=10,
                         health=read_health(tmp_path, []))
    ks, _ = _column(out, "/health/round_ms", "Scalars:scalars")
    assert ks == [5, 15, 40]


def test_the_viewers_zflock_starts_have_a_memory_limit(tmp_path, monkeypatch):
    """A long live run must not take the machine's memory: ``--rerun spawn`` starts the
    native viewer with ``--memory-limit``, ``--rerun serve`` the web viewer's server with
    ``--server-memory-limit``."""
    from orchestrator.monitor import viewers

    got = {}
    calls = iter([False, True])  # no viewer on the port yet; then it listens
    monkeypatch.setattr(viewers, "display_problem", lambda: None)
    monkeypatch.setattr(viewers, "port_open", lambda *a, **k: next(calls))
    monkeypatch.setattr("rerun.spawn", lambda **kw: got.update(kw))
    assert viewers.spawn_native(None) == "rerun+http://127.0.0.1:9876/proxy"
    assert got["memory_limit"] == viewers.VIEWER_MEMORY_LIMIT and got["connect"] is False
    monkeypatch.undo()
    if mon_mod.rerun_executable() is None:
        pytest.skip("no rerun executable")
    with Monitor("serve", tmp_path, synthetic_meta(), flush_interval_s=0) as mon:
        args = list(mon._server.args)
        assert args[args.index("--server-memory-limit") + 1] == viewers.SERVER_MEMORY_LIMIT


def test_the_focus_follower_is_the_one_drawn(tmp_path):
    """``--focus 3``: the sensing sphere follows F3, the α lines are α_3j; a follower the
    run does not have is refused by name."""
    recs = synthetic_records()
    path = _save(tmp_path, recs, focus=3)
    _, centers = _column(path, "/world/sensing/focus", "Ellipsoids3D:centers")
    np.testing.assert_allclose(centers[0][0], recs[0]["q"][2], rtol=1e-6)
    _, alpha = _column(path, "/series/alpha_focus", "Scalars:scalars")
    assert alpha[-1] == pytest.approx(recs[ROUNDS - 1]["alpha"][2, [j for j in range(N + 1) if j != 3]].tolist())
    with pytest.raises(MonitorError, match=r"focus = 5: the run has followers 1..4"):
        Monitor("save", tmp_path / "x", synthetic_meta(), focus=5)
    import zflock

    with pytest.raises(zflock.UsageError, match="^focus = 0: the run has followers 1..4"):
        zflock.run(zflock.load("paper-case-3", duration_s=0.1), rerun="save", focus=0)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="a thread's own nice value is Linux's")
def test_the_monitors_thread_yields_the_cpu_to_the_rounds(tmp_path):
    """The live view's worker runs at nice 10 (the rounds first, on 2 cores shared with
    every follower); the thread that made the Monitor keeps its priority."""
    from orchestrator.run.procgroup import BACKGROUND_NICE

    mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    with Monitor("save", tmp_path, synthetic_meta(), flush_interval_s=0.05) as mon:
        end = time.monotonic() + 5
        while os.getpriority(os.PRIO_PROCESS, mon._worker.native_id) < BACKGROUND_NICE:
            assert time.monotonic() < end, "the worker's priority was not lowered"
            time.sleep(0.01)
        assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == mine
