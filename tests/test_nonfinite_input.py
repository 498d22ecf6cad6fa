"""A follower whose law answers a non-finite input fails the in-process run, naming the
follower and the round, as the distributed run fails (its plant refuses the message:
zflock/net/wire/ checks every float).  Before, the in-process plant integrated the
inf, and the run ended "ok" with a NaN velocity error and an infinite minimum distance.

The case that found it (docs/robustness.md): the paper's barrier potential is infinite at
R, and with position noise an initially connected pair just inside R can be *measured*
at or beyond R, where the follower's gradient is +inf."""
import numpy as np
import pytest

import zflock
from plant.dynamics import NonFiniteInput, plant_init, plant_params_from_scenario, plant_step


def test_plant_step_refuses_a_non_finite_input_naming_the_follower_and_round():
    sc = zflock.load("paper-case-3", duration_s=0.1)
    params, state = plant_params_from_scenario(sc), plant_init(sc)
    u = np.zeros((sc.n_followers, 3))
    assert np.isfinite(plant_step(state, u, params).q).all()
    u[2, 1] = np.nan
    with pytest.raises(NonFiniteInput,
                       match=r"follower 3's input u at round 0 holds a non-finite number \(nan at element 1\)"):
        plant_step(state, u, params)
    u[2, 1], u[0, 0] = 0.0, -np.inf
    with pytest.raises(NonFiniteInput, match=r"follower 1's input u at round 0 .*-inf at element 0"):
        plant_step(state, u, params)


def test_a_law_that_diverges_fails_the_inproc_run_instead_of_ending_ok():
    # follower 1 at 198.5 m from follower 2 (inside R = 200 m, so the pair is initially
    # connected): 1 m of position noise measures it beyond R in round 0
    sc = zflock.load("paper-case-3", duration_s=0.5, overrides={
        "followers.1.q0_m": [-98.5, 90.0, 0.0], "network.noise_position_m": 1.0, "network.seed": 0})
    with zflock.run(sc) as result:
        assert not result.ok and result.summary["status"] == "failed"
        assert "follower 1's input u at round 0 holds a non-finite number" in result.error
        assert result.summary["rounds"] == 1  # the round whose input it was is logged
    clean = zflock.load("paper-case-3", duration_s=0.5, overrides={"followers.1.q0_m": [-98.5, 90.0, 0.0]})
    with zflock.run(clean) as result:  # without the noise the same flock runs
        assert result.ok and np.isfinite(result.summary["final_velocity_error"])


@pytest.mark.slow
def test_a_law_that_diverges_is_named_when_the_distributed_round_times_out(tmp_path, run_ids):
    """The distributed plant refuses the follower's non-finite answer (zflock/net/wire/);
    the round then times out waiting for it.  The run's error names the refusal, not only
    'did not answer' (before, the cause was only a rate-limited line of events.log)."""
    from conftest import zflock as zflock_cli

    out = tmp_path / "run"
    r = zflock_cli("run", "paper-case-3", "--duration", "0.5", "--run-id", run_ids("nonfinite"),
                   "--set", "followers.1.q0_m=[-98.5, 90.0, 0.0]", "--set", "network.noise_position_m=1.0",
                   "--set", "network.seed=0", "--set", "runtime.round_timeout_s=1.0", "--rerun", "off",
                   "--out", str(out), timeout=120)
    assert r.returncode == 1, r.stderr
    assert "agent-1 did not answer round 0" in r.stderr
    assert "an answer on its key for round 0 was refused: 'u' holds a non-finite number (inf at element 0)" in r.stderr
