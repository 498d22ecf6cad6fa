"""The follower's step (agent/law.py) against the paper's formulas, computed by hand,
and the plant's measurements against the paper's rule of what a follower may know."""
import numpy as np
import pytest

from agent.law import AgentError, agent_init, agent_params_from_scenario, agent_step
from leader.trajectories import leader_params_from_scenario, leader_state
from plant.dynamics import measure, plant_init
from zflock.core.potentials import PaperPotential
from zflock.core.scenario import load_scenario
from zflock.core.types import Measurement

RNG = np.random.default_rng(11)


def _meas(k, i, q, qd, ids, rel_q, rel_qd):
    return Measurement(k, i, np.asarray(q, float), np.asarray(qd, float), np.asarray(ids, np.int64),
                       np.asarray(rel_q, float).reshape(-1, 3), np.asarray(rel_qd, float).reshape(-1, 3))


@pytest.mark.parametrize("case", ["paper-case-1", "paper-case-2", "paper-case-3"])
def test_step_matches_paper_formulas(case):
    sc = load_scenario(case, ["init.alpha0=0.3", "init.beta0=0.2"] if case == "paper-case-3" else [])
    params = agent_params_from_scenario(sc, 2)
    st = agent_init(params)
    q, qd = RNG.normal(size=3) * 50, RNG.normal(size=3) * 0.1
    ids = [0, 1, 3]
    rel_q = RNG.normal(size=(3, 3)) * 60
    rel_qd = RNG.normal(size=(3, 3)) * 0.05
    meas = _meas(0, 2, q, qd, ids, rel_q, rel_qd)
    new, out = agent_step(st, meas, params)
    initial = np.zeros(sc.n_followers + 1, bool)
    initial[ids] = True
    P = sum(sc.potential.gradient(rel_q[r], True) for r in range(3))
    law = sc.law
    sgn = (lambda x: np.tanh(law.tanh_gain * x)) if law.sign == "tanh" else np.sign
    s = qd - st.v
    if law.kind == "A":
        v_dot = -P - law.gamma * rel_qd.sum(0)
        u_hat = v_dot
    elif law.kind == "B":
        v_dot = -P - law.alpha * sgn(rel_qd).sum(0)
        u_hat = v_dot - law.alpha * sgn(s)
    else:
        v_dot = -P - 0.3 * sgn(rel_qd).sum(0)
        u_hat = v_dot - 0.2 * sgn(s)
    m = sc.model
    # Y θ̂ computed from the model's matrices, not its regressor
    th = st.theta_hat
    Y_theta = m.inertia(q, th) @ v_dot + m.coriolis(q, qd, th) @ st.v + m.gravity(q, th)
    np.testing.assert_allclose(out.v_dot, v_dot, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(out.u, u_hat + Y_theta, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(out.s, s)
    Y = m.regressor(q, qd, v_dot, st.v)
    dt = sc.dt_s
    np.testing.assert_allclose(new.theta_hat, th - dt * params.Gamma @ Y.T @ s, rtol=1e-12)
    np.testing.assert_allclose(new.v, st.v + dt * v_dot, rtol=1e-12)
    if law.kind == "C":
        # the corrected law (docs/reproduction.md): α̇_ij uses the relative velocity to neighbour j
        exp_alpha = np.full(sc.n_followers + 1, 0.3)
        exp_alpha[ids] += dt * params.gamma1 * np.abs(rel_qd).sum(1)
        np.testing.assert_allclose(new.alpha, exp_alpha, rtol=1e-12)
        assert new.beta == pytest.approx(0.2 + dt * params.gamma2 * np.abs(s).sum(), rel=1e-12)
    else:
        np.testing.assert_array_equal(new.alpha, st.alpha)


def test_deadzone_stops_gain_growth():
    sc = load_scenario("paper-case-3", ["law.deadzone=1.0"])
    params = agent_params_from_scenario(sc, 1)
    st = agent_init(params)
    meas = _meas(0, 1, [0, 0, 0], [0.01, 0, 0], [2], [[-90, 0, 0]], [[0.02, 0.01, 0]])
    new, _ = agent_step(st, meas, params)
    assert np.all(np.asarray(new.alpha) == 0.0) and new.beta == 0.0
    sc2 = load_scenario("paper-case-3")
    new2, _ = agent_step(agent_init(agent_params_from_scenario(sc2, 1)), meas, agent_params_from_scenario(sc2, 1))
    assert new2.alpha[2] > 0 and new2.beta > 0


def test_pair_family_fixed_at_round_zero():
    """A neighbour met after round 0 gets the far family; one present at round 0 the barrier."""
    sc = load_scenario("paper-case-1")
    params = agent_params_from_scenario(sc, 1)
    st = agent_init(params)
    st, _ = agent_step(st, _meas(0, 1, [0, 0, 0], [0, 0, 0], [2], [[-120, 0, 0]], [[0, 0, 0]]), params)
    rel = np.array([[-120.0, 0, 0], [0, -150.0, 0]])
    _, out = agent_step(st, _meas(1, 1, [0, 0, 0], [0, 0, 0], [2, 3], rel, np.zeros((2, 3))), params)
    pot = PaperPotential()
    P = pot.gradient(rel[0], True) + pot.gradient(rel[1], False)
    np.testing.assert_allclose(out.v_dot, -P - 0.0, atol=1e-15)


def test_wrong_round_or_follower_is_refused():
    sc = load_scenario("paper-case-1")
    params = agent_params_from_scenario(sc, 1)
    st = agent_init(params)
    with pytest.raises(AgentError, match="round"):
        agent_step(st, _meas(3, 1, [0, 0, 0], [0, 0, 0], [], [], []), params)
    with pytest.raises(AgentError, match="follower"):
        agent_step(st, _meas(0, 2, [0, 0, 0], [0, 0, 0], [], [], []), params)
    with pytest.raises(AgentError):
        agent_params_from_scenario(sc, 5)


def test_agent_params_hold_no_true_parameters():
    sc = load_scenario("paper-case-1", ["followers.1.theta=[123.456]"])
    params = agent_params_from_scenario(sc, 1)
    for name, value in vars(params).items():
        arr = np.asarray(value, dtype=object).ravel() if not hasattr(value, "__dict__") else []
        assert 123.456 not in [x for x in arr if isinstance(x, float)], name


def test_measurements_are_range_gated_and_relative():
    sc = load_scenario("paper-case-1")
    plant = plant_init(sc)
    leader = leader_state(leader_params_from_scenario(sc), 0)
    ms = measure(plant, leader, sc.sensing_radius_m)
    pts = np.vstack([leader.q, plant.q])
    vel = np.vstack([leader.qd, plant.qd])
    for m in ms:
        i = m.follower_id
        d = np.linalg.norm(pts[i] - pts, axis=1)
        expected = [j for j in range(len(pts)) if j != i and d[j] < sc.sensing_radius_m]
        assert m.neighbour_ids.tolist() == expected
        np.testing.assert_array_equal(m.rel_q, pts[i] - pts[expected])
        np.testing.assert_array_equal(m.rel_qd, vel[i] - vel[expected])
        np.testing.assert_array_equal(m.q, plant.q[i - 1])
    # the paper's layout: the leader is in range of follower 1 only
    assert [0 in m.neighbour_ids for m in ms] == [True, False, False, False]
