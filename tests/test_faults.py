"""Modelled impairments (zflock/core/faults.py, plant/dynamics.py ``sense``/``plant_step``):
each model against what it parameterises (loss rate, Gilbert–Elliott burst length, delayed
state, noise moments, saturation bound), the draws keyed per link, runs a function of the
scenario and its seed, no impairment = today's bytes, and the distributed run equal to the
in-process one with every impairment on."""
from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import make_scenario
from distributed_helpers import distributed_run, inproc_run
from orchestrator.run.inproc import iter_rounds
from zflock.analysis.compare import compare_runs
from zflock.store import open_run, read_records
from orchestrator.run.runner import summarise_run
from plant.dynamics import measure, plant_init, plant_params_from_scenario, plant_step, sense, sensing_init
from zflock.core import faults
from zflock.core.graph import adjacency
from zflock.core.record import make_record
from zflock.core.scenario import ScenarioError, load_scenario
from zflock.core.types import Controls, LeaderState, PlantState
from zflock.net import wire
from zflock.net.wire import pack_record

ALL_ON = ["network.seed=7", "network.drop_probability=0.25", "network.burst_mean_rounds=3",
          "network.delay_rounds=2", "network.delay_jitter_rounds=2", "network.noise_position_m=0.2",
          "network.noise_velocity_m_s=0.002", "plant.u_max_N=0.05"]


def short(name="paper-case-3", rounds=100, extra=()):
    return make_scenario(name, [f"scenario.duration_s={rounds * 0.02}", "scenario.dt_s=0.02", *extra])


def cluster(n=12, network=None, spacing=30.0):
    """n followers on a compact grid (every pair and the leader within R = 200 m), so every
    directed link is a candidate every round."""
    fl = [{"id": i, "q0_m": [spacing * ((i - 1) % 3), spacing * (((i - 1) // 3) % 2), spacing * ((i - 1) // 6)],
           "theta": [30.0 + 5 * i]} for i in range(1, n + 1)]
    tables = {"followers": fl}
    if network is not None:
        tables["network"] = network
    sc = make_scenario("paper-case-3", ["leader.q0_m=[30.0, 60.0, 20.0]"], tables=tables)
    A = adjacency(np.vstack([f.q0_m for f in sc.followers]), sc.leader.q0_m, sc.sensing_radius_m)
    assert A.sum() == n * n  # every follower hears the n − 1 others and the leader
    return sc


def sense_rounds(sc, rounds, states=None):
    """``sense`` over ``rounds`` rounds; the true state is ``states(k)`` -> (q, qd, q0, qd0)
    (default: the scenario's initial state, held)."""
    pp = plant_params_from_scenario(sc)
    p0 = plant_init(sc)
    sensing = sensing_init(pp)
    out = []
    for k in range(rounds):
        if states is None:
            q, qd, q0, qd0 = p0.q, p0.qd, sc.leader.q0_m, np.zeros(sc.dof)
        else:
            q, qd, q0, qd0 = states(k)
        plant = PlantState(round=k, t=k * sc.dt_s, q=q, qd=qd)
        leader = LeaderState(round=k, t=k * sc.dt_s, q=q0, qd=qd0, qdd=np.zeros(sc.dof))
        meas, sensing, rf = sense(plant, leader, sensing, pp)
        out.append((plant, leader, meas, rf))
    return out


# ----------------------------------------------------------------------------- scenario


@pytest.mark.parametrize("overrides, field, value", [
    (["network.seed=1", "network.drop_probability=1.5"], "network.drop_probability", 1.5),
    (["network.drop_probability=0.1"], "network.seed", None),
    (["network.seed=3"], "network.seed", 3),
    (["network.seed=3", "network.delay_rounds=2"], "network.seed", 3),
    (["network.seed=-1", "network.drop_probability=0.1"], "network.seed", -1),
    (["network.seed=1.5", "network.drop_probability=0.1"], "network.seed", 1.5),
    (["network.burst_mean_rounds=3.0"], "network.burst_mean_rounds", 3.0),
    (["network.seed=1", "network.drop_probability=0.1", "network.burst_mean_rounds=0.5"],
     "network.burst_mean_rounds", 0.5),
    (["network.seed=1", "network.drop_probability=0.9", "network.burst_mean_rounds=2.0"],
     "network.burst_mean_rounds", 2.0),
    (["network.seed=1", "network.drop_probability=1.0", "network.burst_mean_rounds=20.0"],
     "network.burst_mean_rounds", 20.0),
    (["network.delay_rounds=-1"], "network.delay_rounds", -1),
    (["network.delay_rounds=1.5"], "network.delay_rounds", 1.5),
    (["network.seed=1", "network.delay_jitter_rounds=20000"], "network.delay_jitter_rounds", 20000),
    (["network.seed=1", "network.noise_position_m=-0.1"], "network.noise_position_m", -0.1),
    (["network.seed=1", "network.noise_velocity_m_s='x'"], "network.noise_velocity_m_s", "x"),
    (["network.drop_rate=0.1"], "network.drop_rate", 0.1),
    (["plant.u_max_N=0.0"], "plant.u_max_N", 0.0),
    (["plant.u_saturation='norm'"], "plant.u_saturation", "norm"),
    (["plant.u_max_N=1.0", "plant.u_saturation='box'"], "plant.u_saturation", "box"),
    (["plant.u_limit=1.0"], "plant.u_limit", 1.0),
])
def test_bad_fault_field_is_named(overrides, field, value):
    with pytest.raises(ScenarioError) as exc:
        load_scenario("paper-case-3", overrides)
    assert exc.value.field == field and field in str(exc.value)
    if value is not None:
        assert repr(value) in str(exc.value)


def test_fault_fields_load_and_apply():
    sc = load_scenario("paper-case-3", ALL_ON + ["plant.u_saturation='norm'"])
    net = sc.network
    assert (net.seed, net.drop_probability, net.burst_mean_rounds, net.delay_rounds, net.delay_jitter_rounds,
            net.noise_position_m, net.noise_velocity_m_s) == (7, 0.25, 3.0, 2, 2, 0.2, 0.002)
    assert net.impaired and (sc.plant.u_max_N, sc.plant.u_saturation) == (0.05, "norm")
    plain = load_scenario("paper-case-3")
    assert not plain.network.impaired and plain.plant.u_max_N is None
    assert plain.digest != sc.digest  # the processes of a run agree on its impairments too
    zero = load_scenario("paper-case-3", ["network.seed=4", "network.drop_probability=0.0", "network.delay_rounds=0"])
    assert not zero.network.impaired


# ----------------------------------------------------------------------------- reproducibility


def _log_bytes(sc) -> bytes:
    return b"".join(pack_record(r) for r in iter_rounds(sc))


def test_same_seed_same_log_other_seed_other_drops():
    a = _log_bytes(short(extra=ALL_ON))
    assert a == _log_bytes(short(extra=ALL_ON))
    recs7 = list(iter_rounds(short(extra=ALL_ON)))
    recs8 = list(iter_rounds(short(extra=[*ALL_ON[1:], "network.seed=8"])))
    d7 = np.stack([r["dropped"] for r in recs7[:-1]])
    d8 = np.stack([r["dropped"] for r in recs8[:-1]])
    assert d7.any() and d8.any() and not np.array_equal(d7, d8)


def test_no_impairment_is_todays_run_byte_for_byte():
    """A ``[network]`` table whose impairments are all zero, and no ``[plant]`` limit, log
    the bytes of today's round loop (``measure`` + ``make_record`` + ``plant_step``,
    written out here) — no extra key, no changed value."""
    zero = ["network.seed=5", "network.drop_probability=0.0", "network.delay_rounds=0",
            "network.delay_jitter_rounds=0", "network.noise_position_m=0.0", "network.noise_velocity_m_s=0.0"]
    for name in ("paper-case-1", "swarm-16"):
        sc = short(name, 60, zero)
        from agent.law import agent_init, agent_params_from_scenario, agent_step
        from leader.trajectories import leader_params_from_scenario, leader_state
        from zflock.core.record import make_final_record

        pp, lp = plant_params_from_scenario(sc), leader_params_from_scenario(sc)
        aps = [agent_params_from_scenario(sc, i) for i in range(1, sc.n_followers + 1)]
        agents = [agent_init(p) for p in aps]
        plant, leader = plant_init(sc), leader_state(lp, 0)
        today = []
        for k in range(sc.rounds):
            meas = measure(plant, leader, sc.sensing_radius_m)
            outs = []
            for i0, p in enumerate(aps):
                agents[i0], out = agent_step(agents[i0], meas[i0], p)
                outs.append(out)
            controls = Controls.from_outputs(outs)
            today.append(pack_record(make_record(plant, leader, meas, controls)))
            plant, leader = plant_step(plant, controls.u, pp), leader_state(lp, k + 1)
        today.append(pack_record(make_final_record(plant, leader, sc.sensing_radius_m)))
        assert _log_bytes(sc) == b"".join(today)
        assert _log_bytes(short(name, 60)) == b"".join(today)


# ----------------------------------------------------------------------------- loss


def _lost_series(sc, rounds):
    """(rounds − 1, links) bool: every candidate link's loss, rounds 1.. (round 0 is whole)."""
    out = sense_rounds(sc, rounds)
    d0 = out[0][3].fields["dropped"]
    assert not d0.any() and out[0][3].fields["delivered"].sum() == sc.n_followers ** 2
    lost = np.stack([rf.fields["dropped"] for _, _, _, rf in out[1:]])
    got = np.stack([rf.fields["delivered"] for _, _, _, rf in out[1:]])
    cand = lost | got
    assert cand.all(axis=0).sum() == sc.n_followers ** 2 and not (lost & got).any()
    mask = cand[0]
    return lost[:, mask]


def test_independent_loss_rate_matches_drop_probability():
    p = 0.3
    lost = _lost_series(cluster(network={"seed": 11, "drop_probability": p}), 1500)
    N = lost.size
    assert abs(lost.mean() - p) < 4.5 * np.sqrt(p * (1 - p) / N), lost.mean()
    # independent in time: P(lost | lost the round before) is p too
    both = (lost[1:] & lost[:-1]).sum() / lost[:-1].sum()
    assert abs(both - p) < 4.5 * np.sqrt(p * (1 - p) / lost[:-1].sum()), both


def _runs(col: np.ndarray) -> list[int]:
    """Lengths of the runs of True in a bool series that start and end inside it."""
    x = np.concatenate([[False], col, [False]]).astype(np.int8)
    starts, ends = np.flatnonzero(np.diff(x) == 1), np.flatnonzero(np.diff(x) == -1)
    return [e - s for s, e in zip(starts, ends) if s > 0 and e < col.size]


def test_gilbert_elliott_rate_and_mean_burst_match_their_parameters():
    p, b = 0.2, 5.0
    lost = _lost_series(cluster(network={"seed": 3, "drop_probability": p, "burst_mean_rounds": b}), 2000)
    r = 1 / b
    s = r * p / (1 - p)
    lam = 1 - r - s
    N = lost.size
    se_rate = np.sqrt(p * (1 - p) / N * (1 + lam) / (1 - lam))  # autocorrelated samples
    assert abs(lost.mean() - p) < 4.5 * se_rate, lost.mean()
    runs = np.array([n for col in lost.T for n in _runs(col)])
    se_burst = np.sqrt((1 - r) / r ** 2 / runs.size)  # geometric burst lengths
    assert abs(runs.mean() - b) < 4.5 * se_burst, (runs.mean(), runs.size)
    # and the gaps between bursts have mean 1/s
    gaps = np.array([n for col in lost.T for n in _runs(~col)])
    assert abs(gaps.mean() - 1 / s) < 4.5 * np.sqrt((1 - s) / s ** 2 / gaps.size), gaps.mean()


def test_gilbert_elliott_gap_transition_is_the_chains_g_step():
    """A chain not advanced for g rounds (its link out of range) moves by P^g."""
    p, b, g = 0.2, 4.0, 3
    sc = cluster(network={"seed": 2, "drop_probability": p, "burst_mean_rounds": b})
    model = plant_params_from_scenario(sc).links
    r = 1 / b
    s = r * p / (1 - p)
    P3 = np.linalg.matrix_power(np.array([[1 - s, s], [r, 1 - r]]), g)
    m = 200_000
    rows, cols = np.zeros(m, dtype=np.int64), np.zeros(m, dtype=np.int64)
    rng = np.random.default_rng(0)
    u = rng.random(m)
    for prev in (False, True):
        state = faults.SensingState(round=10, bad=np.full((m, 1), prev), since=np.full((m, 1), 10 - g))
        lost, _ = faults.gilbert_elliott_lost(model, state, np.arange(m), cols, u, 10)
        want = P3[int(prev), 1]
        assert abs(lost.mean() - want) < 4.5 * np.sqrt(want * (1 - want) / m), (prev, lost.mean(), want)
    del rows


# ----------------------------------------------------------------------------- delay


def moving(sc, v):
    """True states of followers moving at constant velocities v (n, p): pairs come into and
    leave range over the rounds."""
    q0 = np.vstack([f.q0_m for f in sc.followers])

    def states(k):
        t = k * sc.dt_s
        return q0 + t * v, np.broadcast_to(v, q0.shape).copy(), sc.leader.q0_m, np.zeros(sc.dof)
    return states


def _line(network):
    fl = [{"id": i, "q0_m": [150.0 * (i - 1), 0.0, 0.0], "theta": [35.0]} for i in range(1, 6)]
    sc = make_scenario("paper-case-3", ["leader.q0_m=[0.0, 120.0, 0.0]", "scenario.dt_s=1.0",
                                        "scenario.duration_s=200.0"], tables={"followers": fl, "network": network})
    v = np.array([[0.2, 0.1, 0], [1.5, 0, 0], [-1.0, 0, 0], [0.5, 0.3, 0], [-2.0, 0, 0]])  # all different
    return sc, moving(sc, v)


def _true_rel(out, k, i, j):
    plant, leader = out[k][0], out[k][1]
    q_all = np.vstack([leader.q[None], plant.q])
    qd_all = np.vstack([leader.qd[None], plant.qd])
    return plant.q[i - 1] - q_all[j], plant.qd[i - 1] - qd_all[j]


def _in_range(out, k, i, j, R):
    return bool(adjacency(out[k][0].q, out[k][1].q, R)[i - 1, j])


def test_delayed_measurement_is_the_relative_state_of_round_k_minus_d():
    d = 4
    sc, states = _line({"delay_rounds": d})
    out = sense_rounds(sc, 150, states)
    R = sc.sensing_radius_m
    appeared = vanished = 0
    for k, (plant, _, meas, rf) in enumerate(out):
        a = min(d, k)  # before round d the history is the initial state
        for m in meas:
            i = m.follower_id
            want = [j for j in range(sc.n_followers + 1) if j != i and _in_range(out, k - a, i, j, R)]
            assert m.neighbour_ids.tolist() == want, (k, i)
            for j, rq, rv in zip(m.neighbour_ids, m.rel_q, m.rel_qd):
                tq, tv = _true_rel(out, k - a, i, j)
                assert np.array_equal(rq, tq) and np.array_equal(rv, tv), (k, i, j)
            np.testing.assert_array_equal(m.q, plant.q[i - 1])  # the follower's own state is never late
            now = {j for j in range(sc.n_followers + 1) if j != i and _in_range(out, k, i, j, R)}
            appeared += len(now - set(want))
            vanished += len(set(want) - now)
        assert rf.fields["delayed"].tolist() == [len(m.neighbour_ids) if a > 0 else 0 for m in meas]
        assert rf.neighbours() == [sorted(j for j in range(sc.n_followers + 1) if j != m.follower_id
                                          and _in_range(out, k, m.follower_id, j, R)) for m in meas]
    assert appeared > 0 and vanished > 0  # links did appear and vanish while a measurement was in flight


def test_jittered_delay_is_one_of_the_rounds_in_its_window():
    d, J = 2, 3
    sc, states = _line({"seed": 5, "delay_rounds": d, "delay_jitter_rounds": J})
    out = sense_rounds(sc, 200, states)
    R = sc.sensing_radius_m
    seen = np.zeros(J + 1, dtype=np.int64)
    for k, (_, _, meas, rf) in enumerate(out):
        if k <= d + J:
            continue
        for m in meas:
            i = m.follower_id
            for j, rq in zip(m.neighbour_ids.tolist(), m.rel_q):
                ages = [a for a in range(d, d + J + 1) if np.array_equal(rq, _true_rel(out, k - a, i, j)[0])]
                assert len(ages) == 1, (k, i, j, ages)
                assert _in_range(out, k - ages[0], i, j, R)  # measured while in range
                seen[ages[0] - d] += 1
            assert rf.fields["delayed"][i - 1] == len(m.neighbour_ids)
    # every age of the window occurs, about equally often (candidates differ a little by age)
    assert seen.min() > 0.8 * seen.mean(), seen


# ----------------------------------------------------------------------------- noise


def test_noise_has_the_configured_deviation_and_zero_mean():
    sq, sv = 0.5, 0.02
    sc = cluster(network={"seed": 9, "noise_position_m": sq, "noise_velocity_m_s": sv})
    out = sense_rounds(sc, 400)
    plant, leader = out[0][0], out[0][1]
    q_all = np.vstack([leader.q[None], plant.q])
    qd_all = np.vstack([leader.qd[None], plant.qd])
    errs = {"rel_q": [], "rel_qd": [], "q": [], "qd": []}
    for _, _, meas, rf in out:
        assert rf.fields["noisy"].all() and not rf.fields["dropped"].any()
        for m in meas:
            ids = m.neighbour_ids
            errs["rel_q"].append(m.rel_q - (plant.q[m.follower_id - 1] - q_all[ids]))
            errs["rel_qd"].append(m.rel_qd - (plant.qd[m.follower_id - 1] - qd_all[ids]))
            errs["q"].append(m.q - plant.q[m.follower_id - 1])
            errs["qd"].append(m.qd - plant.qd[m.follower_id - 1])
    for key, sigma in (("rel_q", sq), ("rel_qd", sv), ("q", sq), ("qd", sv)):
        e = np.concatenate([np.atleast_2d(x) for x in errs[key]]).ravel()
        N = e.size
        assert abs(e.mean()) < 4.5 * sigma / np.sqrt(N), (key, e.mean())
        assert abs(e.std() / sigma - 1) < 4.5 / np.sqrt(2 * N), (key, e.std())
        within = np.mean(np.abs(e) < sigma)  # Gaussian: P(|z| < 1) = 0.6827
        assert abs(within - 0.682689) < 4.5 * np.sqrt(0.2166 / N), (key, within)
    # components and links are independent: position noise of two links uncorrelated
    a = np.array([np.atleast_2d(x)[0, 0] for x in errs["rel_q"]])
    b = np.array([np.atleast_2d(x)[1, 0] for x in errs["rel_q"]])
    assert abs(np.corrcoef(a, b)[0, 1]) < 4.5 / np.sqrt(a.size)


# ----------------------------------------------------------------------------- saturation


@pytest.mark.parametrize("mode", ["axis", "norm"])
def test_saturation_never_exceeds_u_max_and_leaves_the_rest_untouched(mode):
    u_max = 0.7
    spec = load_scenario("paper-case-3", ["plant.u_max_N=0.7", f"plant.u_saturation='{mode}'"]).plant
    rng = np.random.default_rng(1)
    u = rng.normal(scale=0.6, size=(5000, 3))
    applied, sat = faults.saturate(u, spec)
    if mode == "axis":
        assert np.all(np.abs(applied) <= u_max)
        want = (np.abs(u) > u_max).any(axis=1)
        np.testing.assert_array_equal(np.sign(applied), np.sign(u))
        inside = np.abs(u) <= u_max
        assert np.array_equal(applied[inside], u[inside])  # components within the limit, bit for bit
    else:
        norm = np.linalg.norm(applied, axis=1)
        assert np.all(norm <= u_max * (1 + 1e-15))
        want = np.linalg.norm(u, axis=1) > u_max
        cos = np.einsum("ij,ij->i", applied, u) / (norm * np.linalg.norm(u, axis=1))
        assert np.all(cos > 1 - 1e-12)  # the direction is kept
        np.testing.assert_allclose(norm[want], u_max, rtol=1e-14)
    np.testing.assert_array_equal(sat, want)
    assert 0 < want.sum() < len(u)
    assert np.array_equal(applied[~want], u[~want])  # unsaturated inputs untouched, bit for bit


def test_plant_integrates_the_saturated_input_and_the_record_says_so():
    sc = short(extra=["plant.u_max_N=0.05"])
    free = short()
    pp, pp_free = plant_params_from_scenario(sc), plant_params_from_scenario(free)
    state = plant_init(sc)
    u = np.array([[0.01, -0.2, 0.03], [0.0, 0.0, 0.0], [0.06, 0.0, 0.0], [-0.04, 0.04, 0.049]])
    applied, sat = faults.saturate(u, sc.plant)
    assert sat.tolist() == [True, False, True, False]
    nxt = plant_step(state, u, pp)
    assert np.array_equal(nxt.q, plant_step(state, applied, pp_free).q)
    assert not np.array_equal(nxt.q, plant_step(state, u, pp_free).q)
    recs = list(iter_rounds(sc))
    r = recs[10]
    assert set(faults.ACTUATION_KEYS) <= set(r) and not set(faults.SENSING_KEYS) & set(r)
    assert np.array_equal(r["saturated"], faults.saturate(np.asarray(r["u"]), sc.plant)[1])
    assert np.all(np.abs(r["u_applied"]) <= 0.05) and np.abs(r["u"]).max() > 0.05  # u is the commanded one
    assert not set(faults.FAULT_KEYS) & set(recs[-1])  # the final record has none


# ----------------------------------------------------------------------------- per-link keys


def test_adding_a_follower_changes_no_existing_links_draws():
    for purpose in (faults.LOSS, faults.AGE, faults.NOISE):
        small, big = faults.link_keys(42, purpose, 6), faults.link_keys(42, purpose, 7)
        assert np.array_equal(small, big[:6, :7])
    assert not np.array_equal(faults.link_keys(42, faults.LOSS, 6), faults.link_keys(42, faults.NOISE, 6))
    assert not np.array_equal(faults.link_keys(42, faults.LOSS, 6), faults.link_keys(43, faults.LOSS, 6))
    # end to end: a follower added far away (it hears no one, no one hears it) leaves every
    # existing link's losses, ages and noise as they were
    net = {"seed": 4, "drop_probability": 0.3, "burst_mean_rounds": 2.0, "delay_rounds": 1,
           "delay_jitter_rounds": 2, "noise_position_m": 0.1}
    a = cluster(6, net)
    fl = list(a.raw["followers"]) + [{"id": 7, "q0_m": [5000.0, 0.0, 0.0], "theta": [70.0]}]
    b = make_scenario("paper-case-3", ["leader.q0_m=[30.0, 60.0, 20.0]"], tables={"followers": fl, "network": net})
    for (_, _, ma, ra), (_, _, mb, rb) in zip(sense_rounds(a, 120), sense_rounds(b, 120)):
        assert np.array_equal(ra.fields["dropped"], rb.fields["dropped"][:6, :7])
        assert not rb.fields["dropped"][6].any() and not rb.fields["dropped"][:, 7].any()
        for x, y in zip(ma, mb[:6]):
            assert np.array_equal(x.neighbour_ids, y.neighbour_ids)
            assert np.array_equal(x.rel_q, y.rel_q) and np.array_equal(x.q, y.q)


# ----------------------------------------------------------------------------- the log and the summary


def test_record_keeps_the_true_graph_and_the_summary_counts_the_records(tmp_path):
    sc = short("swarm-16", 80, ["network.seed=3", "network.drop_probability=0.4", "network.delay_rounds=1",
                                "plant.u_max_N=0.02"])
    run = inproc_run(sc, tmp_path / "run")
    recs = read_records(run)
    for r in recs[:-1]:
        A = adjacency(np.asarray(r["q"]), np.asarray(r["q0"]), sc.sensing_radius_m)
        assert r["neighbours"] == [np.flatnonzero(row).tolist() for row in A]  # Ḡ(t_k), not the delivered graph
    dropped = np.stack([r["dropped"] for r in recs[:-1]])
    delivered = np.stack([r["delivered"] for r in recs[:-1]])
    adj = np.stack([adjacency(np.asarray(r["q"]), np.asarray(r["q0"]), sc.sensing_radius_m) for r in recs[:-1]])
    assert dropped[1:].any() and not np.array_equal(delivered, adj)
    store = open_run(run)
    for key in faults.FAULT_KEYS:
        assert store.array(key).shape[0] == sc.rounds
    s = summarise_run(store, sc, "inproc", 1.0, None)
    f = s["faults"]
    assert f["per_follower"]["dropped"] == dropped.sum(axis=(0, 2)).tolist()
    assert f["per_follower"]["rounds_with_drop"] == dropped.any(axis=2).sum(axis=0).tolist()
    assert f["totals"]["dropped"] == int(dropped.sum())
    assert f["per_follower"]["delayed"] == delivered[1:].sum(axis=(0, 2)).tolist()  # every one late from round 1
    sat = np.stack([r["saturated"] for r in recs[:-1]])
    assert f["per_follower"]["saturated_rounds"] == sat.sum(axis=0).tolist() and sat.any()
    assert f["drop_rate"] == dropped.sum() / (dropped.sum() + delivered.sum())
    assert s["edges_lost"] == summarise_run(store, sc, "inproc", 1.0, None)["edges_lost"]
    assert "faults" not in summarise_run(open_run(inproc_run(short("swarm-16", 5), tmp_path / "plain")),
                                         short("swarm-16", 5), "inproc", 1.0, None)


def test_compare_reports_the_fault_keys(tmp_path):

    a = inproc_run(short(rounds=40, extra=ALL_ON), tmp_path / "a")
    b = inproc_run(short(rounds=40, extra=[*ALL_ON[1:], "network.seed=8"]), tmp_path / "b")
    same = compare_runs(a, inproc_run(short(rounds=40, extra=ALL_ON), tmp_path / "a2"))
    assert not same.differs(0.0) and set(faults.FAULT_KEYS) <= set(same.max_abs)
    other = compare_runs(a, b)
    assert other.max_abs["dropped"] == 1.0 and other.max_abs["u_applied"] > 0
    plain = compare_runs(inproc_run(short(rounds=5), tmp_path / "p"), inproc_run(short(rounds=5), tmp_path / "q"))
    assert not set(faults.FAULT_KEYS) & set(plain.max_abs)


def test_the_wire_validates_and_keeps_the_fault_keys():
    sc = short(extra=ALL_ON)
    dims = wire.Dims.of(sc)
    rec = next(r for r in iter_rounds(sc) if r["k"] == 5)
    back = wire.unpack_record(wire.pack_record(rec), dims)
    for key in faults.FAULT_KEYS:
        assert isinstance(back[key], np.ndarray) and back[key].dtype == np.asarray(rec[key]).dtype
        assert np.array_equal(back[key], rec[key]), key
    bad = dict(rec, dropped=np.zeros((dims.n, dims.n), dtype=bool))
    with pytest.raises(wire.WireError, match="dropped"):
        wire.unpack_record(wire.pack_record(bad), dims)
    with pytest.raises(wire.WireError, match="saturated"):
        wire.unpack_record(wire.pack_record(dict(rec, saturated=np.zeros(dims.n))), dims)


def test_monitor_shows_the_faults(tmp_path):
    pytest.importorskip("pyarrow")
    from conftest_viewer import rrd_rows
    from orchestrator.monitor import Monitor
    from orchestrator.run.runner import make_meta
    from test_monitor import _column

    sc = short(rounds=60, extra=ALL_ON)
    recs = list(iter_rounds(sc))
    with Monitor("save", tmp_path, make_meta(sc, "inproc", "mon"), flush_interval_s=0) as mon:
        for i in range(0, len(recs), 20):
            mon.log_records(recs[i:i + 20])
    rows = rrd_rows(mon.rrd_path)
    for path in ("/faults/lost", "/series/graph/lambda_min_H_delivered"):
        assert rows[path] == sc.rounds, path
    ks, vals = _column(mon.rrd_path, "/faults/lost", "Scalars:scalars")
    want = [float(np.asarray(r["dropped"]).sum()) for r in recs[:-1]]  # every follower's, per round
    assert ks == list(range(sc.rounds)) and [v[0] for v in vals] == want
    _, bars = _column(mon.rrd_path, "/faults/lost_by_follower", "BarChart:values")
    assert bars and sum(bars[-1][0]["buffer"]) == sum(want)  # what was lost so far, by follower
    saturated = [k for k, r in enumerate(recs[:-1]) if np.asarray(r["saturated"])[0]]
    ks, states = _column(mon.rrd_path, "/faults/state/F1", "StateChange:state")
    assert saturated and ("saturated" in [s[0] for s in states]) and ks[[s[0] for s in states].index("saturated")] \
        == saturated[0]
    _, texts = _column(mon.rrd_path, "/events", "TextLog:text")
    texts = [t[0] for t in texts]
    assert any(t.startswith(f"{int(sum(want)):,} measurements lost in t = 0") for t in texts), texts
    assert any("saturated" in t for t in texts)
    plain = short(rounds=10)
    with Monitor("save", tmp_path / "plain", make_meta(plain, "inproc", "p"), flush_interval_s=0) as mon:
        mon.log_records(list(iter_rounds(plain)))
    assert not any("faults" in p for p in rrd_rows(mon.rrd_path))


# ----------------------------------------------------------------------------- distributed


@pytest.mark.slow
def test_distributed_equals_inproc_bit_for_bit_with_every_impairment_on(tmp_path, run_ids):
    sc = short(rounds=60, extra=ALL_ON)
    res = distributed_run(sc, tmp_path / "dist", run_ids("faults"))
    assert res.error is None, res.error
    ref = inproc_run(sc, tmp_path / "ref")
    assert not compare_runs(tmp_path / "dist", ref).differs(0.0)  # every stored number, bit for bit
    assert set(faults.FAULT_KEYS) <= set(open_run(tmp_path / "dist").quantities())
    recs = read_records(tmp_path / "dist")
    assert all(set(faults.FAULT_KEYS) <= set(r) for r in recs[:-1])
    assert np.stack([r["dropped"] for r in recs[:-1]]).any()
    assert np.stack([r["saturated"] for r in recs[:-1]]).any()
    assert json.loads(json.dumps(summarise_run(open_run(ref), sc, "x", 1.0, None)["faults"])) == \
        summarise_run(open_run(tmp_path / "dist"), sc, "x", 1.0, None)["faults"]
