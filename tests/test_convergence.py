"""The sampled-data run (ZOH inputs, forward-Euler controller states) converges to the
continuous-time closed loop (scipy DOP853 at tight tolerance) at first order in dt."""
import numpy as np
import pytest

from orchestrator.run.inproc import iter_rounds
from zflock.analysis.reference import ClosedLoop
from conftest import make_scenario


@pytest.mark.parametrize(
    "case,extra",
    [
        ("paper-case-1", []),
        ("paper-case-3", ["law.sign='tanh'", "law.tanh_gain=20.0", "init.alpha0=0.05", "init.beta0=0.05"]),
        ("paper-case-1", ["model.kind='damped_point_mass'", "model.dof=3", "followers.1.theta=[35.0, 2.0]",
                          "followers.2.theta=[40.0, 1.0]", "followers.3.theta=[45.0, 0.5]",
                          "followers.4.theta=[50.0, 3.0]", "init.theta_hat0=[20.0, 0.0]", "law.Gamma=[5.0, 1.0]"]),
    ],
    ids=["lawA-lvlh", "lawC-smooth-sign", "lawA-damped"],
)
def test_sampled_run_converges_at_first_order(case, extra):
    T = 20.0
    tables = {"model": {"kind": "damped_point_mass"}} if any("damped" in e for e in extra) else None
    extra = [e for e in extra if not e.startswith("model.")]

    def make(dt):
        return make_scenario(case, [f"scenario.dt_s={dt}", f"scenario.duration_s={T}", *extra], tables)

    cl = ClosedLoop(make(0.01))
    ref = cl.unpack(cl.solve(np.array([T])).y[:, -1])
    errors = []
    for dt in (0.04, 0.02, 0.01):
        final = list(iter_rounds(make(dt)))[-1]
        assert final["final"] and final["t"] == pytest.approx(T)
        errors.append(max(np.abs(final["q"] - ref[0]).max() / 1.0, np.abs(final["qd"] - ref[1]).max() * 10.0))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert errors[-1] < errors[0] / 3
    assert np.all((orders > 0.85) & (orders < 1.3)), (errors, orders)
