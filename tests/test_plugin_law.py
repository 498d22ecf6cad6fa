"""Plugged-in control laws (zflock/core/lawplugin.py) with the example law of
examples/consensus_law: declared parameters validated like every field, the entry point,
the same numbers in-process and distributed (fork server or not), and the law itself
against an independent computation of its formula."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

import zflock
from conftest import ROOT, make_scenario
from zflock.core.scenario import ScenarioError, load_scenario

EXAMPLE = ROOT / "examples" / "consensus_law"
SCENARIO = EXAMPLE / "paper-case-3-consensus.toml"
KIND = "zflock_consensus:ConsensusFlocking"


@pytest.fixture(autouse=True)
def example_on_path(monkeypatch):
    """The example law importable here and in every process a run starts."""
    monkeypatch.syspath_prepend(str(EXAMPLE))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(EXAMPLE), str(ROOT), os.environ.get("PYTHONPATH", "")]))


def test_the_law_declares_its_parameters_and_they_are_validated_like_every_field():
    sc = load_scenario(SCENARIO)
    assert sc.law.kind == KIND and sc.law.target == KIND and not sc.law.builtin
    assert (sc.law.params.gamma, sc.law.params.leader_gain) == (0.5, 0.5)
    cases = [
        ("law.gamma=-1.0", "law.gamma", "must be > 0"),
        ("law.leader_gain='fast'", "law.leader_gain", "must be a number"),
        ("law.alpha=0.05", "law.alpha", f"does not apply to law {KIND} (it is law B's gain α)"),
        ("law.Gamma=5.0", "law.Gamma", "the law reads theta_hat0"),
        ("init.v0_m_s=[0.0, 0.0, 0.0]", "init.v0_m_s", f"does not apply to law {KIND}"),
        ("followers.2.beta0=0.1", "followers.2.beta0", "does not apply"),
        ("law.gama=0.5", "law.gama",
         "unknown key of law zflock_consensus:ConsensusFlocking (its fields: kind, gamma, leader_gain)"),
        ("law.kind='zflock_consensus:Nope'", "law.kind", "module 'zflock_consensus' has no 'Nope'"),
        ("law.kind='no_such_module:Law'", "law.kind", "cannot import module 'no_such_module'"),
        ("law.kind='D'", "law.kind", "the built-in laws are 'A', 'B' and 'C'"),
    ]
    for override, field, text in cases:
        with pytest.raises(ScenarioError) as exc:
            load_scenario(SCENARIO, [override])
        assert exc.value.field == field and text in str(exc.value), (override, str(exc.value))
    raw = make_scenario("paper-case-3").raw
    raw["law"] = {"kind": KIND, "leader_gain": 0.5}
    with pytest.raises(ScenarioError, match="'law.gamma' = None: is required by law"):
        zflock.load(raw)


def test_a_bad_plugged_in_field_is_one_line_from_the_cli(tmp_path):
    env = dict(os.environ)
    r = subprocess.run([sys.executable, "-m", "orchestrator", "run", str(SCENARIO), "--inproc", "--set",
                        "law.gamma=0", "--out", str(tmp_path / "x")], capture_output=True, text=True, cwd=ROOT, env=env,
                       timeout=60)
    assert r.returncode == 2 and r.stderr.strip() == "zflock: scenario field 'law.gamma' = 0: must be > 0"


@pytest.mark.slow
def test_an_entry_point_name_resolves_to_the_registered_law(tmp_path):
    dist = tmp_path / "zflock_consensus_law-0.1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: zflock-consensus-law\nVersion: 0.1.0\n")
    (dist / "entry_points.txt").write_text(f"[zflock.laws]\nconsensus = {KIND}\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), os.environ["PYTHONPATH"]]))
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "orchestrator", "run", str(SCENARIO), "--inproc", "--quiet", "--rerun",
                        "off", "--no-figures", "--duration", "0.2", "--set", "law.kind='consensus'", "--out", str(out)],
                       capture_output=True, text=True, cwd=ROOT, env=env, timeout=60)
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "summary.json").read_text())["law"] == "consensus"
    code = ("from zflock.core.lawplugin import registered_laws, resolve_law\n"
            "print(registered_laws(), resolve_law('consensus').target)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env=env, timeout=60)
    assert r.stdout.split() == ["['consensus']", KIND], r.stderr


@pytest.mark.slow
@pytest.mark.parametrize("forkserver", [True, False], ids=["forkserver", "fresh-interpreters"])
def test_a_plugged_in_law_runs_distributed_equal_to_inproc_bit_for_bit(run_ids, forkserver):
    sc = zflock.load(SCENARIO, duration_s=0.3)
    with zflock.run(sc, "distributed", run_id=run_ids("plugin"), forkserver=forkserver) as dist, zflock.run(sc) as ref:
        assert dist.ok, dist.error
        assert dist.summary["rounds"] == 30 and dist.summary["law"] == KIND
        for key in ref.arrays:
            assert np.array_equal(np.asarray(dist.arrays[key]), np.asarray(ref.arrays[key])), key


def test_the_example_law_computes_its_formula():
    """u_i = Y_i(q_i, q̇_i, a_i, q̇_i) θ_nom with a_i = −P_i − γ Σ_{j≠0} (q̇_i − q̇_j) − γ_0 (q̇_i − q̇_0),
    recomputed here in numpy from the potential's gradient and the model's batched regressor."""
    from agent.law import agent_init, agent_params_from_scenario, agent_step
    from zflock.core.types import Measurement

    sc = load_scenario(SCENARIO, ["law.gamma=0.3", "law.leader_gain=0.7", "init.theta_hat0=[31.0]"])
    params = agent_params_from_scenario(sc, 1)
    state = agent_init(params)
    rng = np.random.default_rng(3)
    q, qd = np.array([-80.0, 90.0, 0.0]), rng.normal(0, 0.1, 3)
    ids = np.array([0, 2, 4])
    rel_q = np.array([[0.0, -110.0, 0.0], [-180.0, 0.0, 0.0], [0.0, 190.0, 0.0]]) + rng.normal(0, 1, (3, 3))
    rel_qd = rng.normal(0, 0.05, (3, 3))
    meas = Measurement(0, 1, q, qd, ids, rel_q, rel_qd)
    state, out = agent_step(state, meas, params)
    d = np.linalg.norm(rel_q, axis=1)
    P = sum(rel_q[r] * params.potential.slope(d[r], True) / d[r] for r in range(3))  # all within R at t = 0
    a = -P - 0.7 * rel_qd[0] - 0.3 * (rel_qd[1] + rel_qd[2])
    Y = np.asarray(params.model.regressor_point(q.tolist(), qd.tolist(), a.tolist(), qd.tolist()))
    assert np.allclose(out.u, Y @ np.array([31.0]), rtol=1e-12, atol=1e-15)
    assert np.allclose(out.v_dot, a, rtol=1e-12) and out.theta_hat == (31.0,) and out.s == (0.0, 0.0, 0.0)
    assert state.round == 1 and state.initial_neighbours == (True, False, True, False, True)


def test_with_the_true_masses_and_a_constant_leader_the_flock_energy_never_increases():
    """The property the law is built on (Olfati-Saber 2006, Theorem 2): with a constant-velocity
    leader and the exact masses (so the inversion is exact) the closed loop is a
    double-integrator flock, whose energy ½ Σ_i ||q̇_i − q̇_0||² + Σ_pairs V_ij decreases by
    the consensus damping.  The run's logged V (metrics.lyapunov) is that energy for this
    law: it logs v_i = q̇_i (s_i = 0) and θ̂_i = θ_nom = θ_i (no parameter error)."""
    overrides = [f"followers.{i}.theta_hat0=[{30.0 + 5 * i}]" for i in range(1, 5)] + ["scenario.duration_s=100.0"]
    raw = load_scenario(SCENARIO).raw
    raw["leader"] = {"kind": "constant", "q0_m": [-80.0, 200.0, 0.0], "velocity_m_s": [0.1, 0.1, 0.2]}
    with zflock.run(zflock.load(raw, overrides=overrides)) as res:
        s = res.summary
        qd, qd0 = np.asarray(res.arrays["qd"]), np.asarray(res.arrays["qd0"])
    kinetic0 = 0.5 * np.sum((qd[0] - qd0[0]) ** 2)
    assert s["lyapunov_max_increase"] <= 1e-12 * s["lyapunov_initial"]  # never rises, round by round
    assert s["lyapunov_initial"] - s["lyapunov_final"] > 0.5 * kinetic0  # most of the relative kinetic energy is gone
    err0 = np.linalg.norm(qd[0] - qd0[0], axis=-1).max()
    assert s["final_velocity_error"] < 0.25 * err0  # 0.245 -> 0.042 m/s in 100 s (slowly: the paper's potential)
    assert not s["collision"] and s["edges_lost"] == []


@pytest.mark.slow
def test_check_on_a_plugged_in_law_names_no_theorem():
    """``zflock check`` looked the law up in the paper's theorems (KeyError, an internal error)."""
    r = subprocess.run([sys.executable, "-m", "orchestrator", "check", str(SCENARIO), "--json"], capture_output=True,
                       text=True, cwd=ROOT, env=dict(os.environ), timeout=60)
    assert r.returncode == 0, r.stderr
    chk = json.loads(r.stdout)
    assert chk["law"] == KIND and chk["assumptions"] == {"theorem": None, "holds": {}, "warnings": []}
    assert chk["leader_reaches_all"] is True
