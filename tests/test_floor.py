"""The bare Zenoh floor's synthetic work (benchmarks/budget.py): the work asked for is
really spent, where it was asked for; and the budget script's interpolation."""
import importlib.util
from pathlib import Path

import pytest

from orchestrator.bench.floor import run_floor


@pytest.mark.slow
def test_synthetic_work_is_spent_in_the_hub_and_every_follower_echo():
    rounds, warmup = 20, 5
    echo_s, hub_s = 5e-3, 6e-3  # large against the noise of a process's CPU on a busy machine (≈ 10 ms)
    plain = run_floor(2, rounds, warmup=warmup)
    busy = run_floor(2, rounds, warmup=warmup, echo_work_us=echo_s * 1e6, hub_work_us=hub_s * 1e6)
    # CPU seconds: each follower echo spins echo_s in each of its rounds + warm-up rounds
    extra = {i: busy["echo_cpu_s"][i] - plain["echo_cpu_s"][i] for i in (0, 1, 2)}
    assert extra[1] >= 0.9 * (rounds + warmup) * echo_s and extra[2] >= 0.9 * (rounds + warmup) * echo_s, extra
    assert extra[0] < 0.5 * (rounds + warmup) * echo_s, extra  # the leader echo does not spin
    assert busy["hub_loop_cpu_s"] >= rounds * hub_s  # the hub's measured loop spins hub_s a round


def _budget():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "budget.py"
    spec = importlib.util.spec_from_file_location("zflock_budget", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_budget_crossing_interpolates_where_the_ratio_reaches_the_target():
    crossing = _budget().crossing
    assert crossing([(0.0, 1.0), (10.0, 1.2), (20.0, 1.8)]) == pytest.approx(15.0)
    assert crossing([(0.0, 1.0), (10.0, 1.1)]) is None  # never reached
    assert crossing([(0.0, 1.0), (10.0, 1.6), (20.0, 1.4), (30.0, 2.0)]) == pytest.approx(0.0 + 0.5 / 0.6 * 10)
