"""Theorem 1's Lyapunov function under law A, computed from true values (metrics.py):
it does not grow, and its decrease matches V̇ = −γ q̃̇ᵀ (H(t) ⊗ I) q̃̇ (lyp-fnc-derivative-const-vel)."""
import numpy as np
import pytest

from orchestrator.run.inproc import iter_rounds
from zflock.analysis.metrics import lyapunov_series
from zflock.store import stack_records
from zflock.core.graph import topology_matrix
from conftest import make_scenario


def _run(dt, duration, extra=(), tables=None):
    sc = make_scenario("paper-case-1", [f"scenario.dt_s={dt}", f"scenario.duration_s={duration}", *extra], tables)
    arrays = stack_records(list(iter_rounds(sc)), sc.n_followers)
    return sc, arrays, lyapunov_series(arrays, sc)


@pytest.mark.parametrize(
    "extra,tables",
    [((), None), (("init.theta_hat0=[60.0]",), {"potential": {"kind": "smooth", "d_bar_m": 80.0}})],
    ids=["paper", "smooth"],
)
def test_V_does_not_grow_under_law_A(extra, tables):
    sc, arrays, V = _run(0.02, 150.0, extra, tables)
    growth = np.max(V - np.minimum.accumulate(V))
    assert growth <= 1e-6 * V[0]
    assert V[-1] < V[0] - 0.1  # it really decreases (velocity errors are dissipated)


def _rate_mismatch(dt):
    """max |ΔV/dt − V̇_theorem| over the run, and max |V̇_theorem|."""
    sc, arrays, V = _run(dt, 60.0)
    K = len(V)
    qt_dot = arrays["qd"][:K] - arrays["qd0"][:K, None, :]  # q̃̇_i
    H = [topology_matrix(arrays["adjacency"][k]) for k in range(K)]
    rate = np.array([-sc.law.gamma * np.einsum("ic,ij,jc->", qt_dot[k], H[k], qt_dot[k]) for k in range(K)])
    mid = 0.5 * (rate[1:] + rate[:-1])
    return np.abs(np.diff(V) / dt - mid).max(), np.abs(mid).max()


def test_V_decrease_matches_theorem_1_rate():
    err1, scale = _rate_mismatch(0.01)
    err2, _ = _rate_mismatch(0.005)
    # the logged V decreases at the theorem's rate up to a first-order sampling error
    assert err1 < 0.05 * scale
    assert 0.4 < err2 / err1 < 0.6
