"""Leader trajectories: q̇_0 and q̈_0 are the derivatives of q_0 (finite differences)."""
import numpy as np
import pytest

from leader.trajectories import kinematics, leader_params_from_scenario, leader_state, max_accel_norm
from conftest import make_scenario
from zflock.core.scenario import load_scenario


def _waypoint_scenario():
    return make_scenario("paper-case-2", tables={"leader": {
        "kind": "waypoints",
        "q0_m": [-80.0, 200.0, 0.0],
        "times_s": [0.0, 100.0, 250.0],
        "positions_m": [[-80.0, 200.0, 0.0], [0.0, 260.0, 20.0], [60.0, 200.0, 50.0]],
    }})


@pytest.mark.parametrize("make", [lambda: load_scenario("paper-case-1"), lambda: load_scenario("paper-case-2"),
                                  _waypoint_scenario], ids=["constant", "sinusoid", "waypoints"])
def test_derivatives_consistent(make):
    sc = make()
    lp = leader_params_from_scenario(sc)
    h = 1e-4
    for t in [0.3, 17.0, 61.2, 140.0, 240.0]:
        q, qd, qdd = kinematics(lp, t)
        qp, qdp, _ = kinematics(lp, t + h)
        qm, qdm, _ = kinematics(lp, t - h)
        np.testing.assert_allclose(qd, (qp - qm) / (2 * h), rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(qdd, (qdp - qdm) / (2 * h), rtol=1e-5, atol=1e-8)
    np.testing.assert_array_equal(leader_state(lp, 0).q, sc.leader.q0_m)


def test_waypoints_pass_through_points_and_stop():
    sc = _waypoint_scenario()
    lp = leader_params_from_scenario(sc)
    for t, pt in zip(sc.leader.times_s, sc.leader.positions_m):
        np.testing.assert_allclose(kinematics(lp, t)[0], pt, atol=1e-9)
    q, qd, qdd = kinematics(lp, 400.0)
    np.testing.assert_array_equal(qd, 0.0)
    np.testing.assert_allclose(q, sc.leader.positions_m[-1])


def test_paper_sinusoid_velocity_and_bound():
    sc = load_scenario("paper-case-2")
    lp = leader_params_from_scenario(sc)
    for t in [0.0, 7.5, 30.0, 44.0]:
        _, qd, _ = kinematics(lp, t)
        w = 2 * np.pi / 60
        np.testing.assert_allclose(qd, [0.1 * np.sin(w * t), 0.1 * np.cos(w * t), 0.2], atol=1e-15)
    assert max_accel_norm(lp, 600) == pytest.approx(0.1 * 2 * np.pi / 60, rel=1e-6)


@pytest.mark.parametrize("make", [lambda: load_scenario("paper-case-1"), lambda: load_scenario("paper-case-2"),
                                  _waypoint_scenario], ids=["constant", "sinusoid", "waypoints"])
def test_a_batch_of_states_is_each_rounds_state_bit_for_bit(make):
    """``leader_states`` (the leader process's batch) against ``leader_state`` per round (the
    in-process run's): the same floats to the last bit, at rounds early, late and across the
    waypoints' end, and read as the wire sends them."""
    from leader.trajectories import leader_states
    from zflock.net import wire

    sc = make()
    lp = leader_params_from_scenario(sc)
    for first, count in [(0, 16), (1, 1), (4093, 64), (24990, 37), (int(250.0 / sc.dt_s) - 5, 11)]:
        got = leader_states(lp, first, count)
        want = [leader_state(lp, k) for k in range(first, first + count)]
        assert [s.round for s in got] == list(range(first, first + count))
        for a, b in zip(got, want):
            assert a.t == b.t and type(a.t) is float
            for x, y in ((a.q, b.q), (a.qd, b.qd), (a.qdd, b.qdd)):
                assert x.shape == y.shape and x.dtype == y.dtype and x.tobytes() == y.tobytes()
        assert wire.encode_leader_states(got, "r", "d") == wire.encode_leader_states(want, "r", "d")
