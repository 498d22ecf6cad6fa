"""The compiled kernels (zflock/core/kernels.py) against the Python/numpy forms they stand
in for: the follower's step bit for bit (every law, sign, model and potential), the
plant's RK4 to within a few ulp (numpy's log1p/expm1 are not the C library's), the
neighbour search edge for edge and float for float; the in-process run's batched step
equal to each follower's own step; bad buffers refused, not written past."""
import os
import subprocess
import sys
import zlib

import numpy as np
import pytest

from agent.law import (AgentParams, CompiledLaw, FollowerGroup, FollowerLaw, PythonLaw, agent_init,
                       agent_params_from_scenario, agent_step, flat_measurement, follower_law)
from conftest import ROOT, make_scenario
from plant.dynamics import integrate_numpy, measure, measure_numpy, plant_init
from leader.trajectories import leader_params_from_scenario, leader_state
from zflock.core import kernels
from zflock.core.graph import adjacency, adjacency_numpy
from zflock.core.models import make_model, TwoLinkArm
from zflock.core.potentials import PaperPotential, SmoothPotential
from zflock.core.scenario import LawSpec
from zflock.core.types import LeaderState, Measurement, PlantState, output_floats

if not kernels.AVAILABLE:
    if os.environ.get("ZFLOCK_REQUIRE_KERNELS") == "1":
        raise RuntimeError(f"ZFLOCK_REQUIRE_KERNELS=1 but {kernels.STATUS}")
    pytest.skip(f"compiled kernels not in use: {kernels.STATUS}", allow_module_level=True)

RNG = np.random.default_rng(20260)
MODELS = {"lvlh": {}, "double_integrator": {"dof": 3}, "damped_point_mass": {"dof": 2}, "two_link_arm": {}}


def _params(model_kind, potential, law_kind, sign, n=6, follower_id=3, deadzone=0.0):
    model = make_model(model_kind, **MODELS[model_kind])
    p, pt = model.dof, model.n_params
    G = RNG.normal(size=(pt, pt))
    law = LawSpec(kind=law_kind, gamma=0.04, alpha=0.05, sign=sign, tanh_gain=1000.0 if sign == "tanh" else 1.0,
                  deadzone=deadzone)
    return AgentParams(follower_id=follower_id, n_followers=n, model=model, potential=potential, law=law,
                       Gamma=G @ G.T + pt * np.eye(pt), gamma1=0.003, gamma2=0.004, dt_s=0.01,
                       v0=RNG.normal(size=p) * 0.1, theta_hat0=RNG.uniform(1.0, 30.0, size=pt),
                       alpha0=0.2, beta0=0.1)


def _meas(params, k, rng):
    n, p, fid = params.n_followers, params.model.dof, params.follower_id
    others = [j for j in range(n + 1) if j != fid]
    ids = np.sort(rng.choice(others, size=rng.integers(0, len(others) + 1), replace=False)).astype(np.int64)
    direction = rng.normal(size=(ids.size, p))
    d = rng.uniform(10.0, 195.0, size=ids.size)  # both sides of d̄ = 80 m, inside R = 200 m
    rel_q = direction / np.linalg.norm(direction, axis=1, keepdims=True) * d[:, None]
    scale = 60.0 if params.model.name != "two_link_arm" else 1.0
    return Measurement(k, fid, rng.normal(size=p) * scale, rng.normal(size=p) * 0.2, ids, rel_q,
                       rng.normal(size=(ids.size, p)) * rng.choice([1e-4, 1e-2, 0.3]))


CASES = [(m, pot, law, sign) for m in MODELS for pot in ("paper", "smooth") for law in "ABC"
         for sign in (("tanh", "sgn") if law != "A" else ("tanh",))]


@pytest.mark.parametrize("model_kind, pot, law_kind, sign", CASES)
def test_compiled_law_is_the_python_law_bit_for_bit(model_kind, pot, law_kind, sign):
    """Twelve rounds of random measurements (neighbours come and go, the round-0 ones fix
    the barrier family): the compiled step's every output and state float equals the
    float implementation's."""
    potential = PaperPotential() if pot == "paper" else SmoothPotential()
    params = _params(model_kind, potential, law_kind, sign, deadzone=0.02 if law_kind == "C" else 0.0)
    compiled, python = CompiledLaw(params), PythonLaw(params)
    sc, sp = compiled.initial_state(), python.initial_state()
    rng = np.random.default_rng(zlib.crc32(f"{model_kind} {pot} {law_kind} {sign}".encode()))
    for k in range(12):
        m = _meas(params, k, rng)
        sc, oc = compiled.step(sc, m)
        sp, op = python.step(sp, m)
        assert np.isfinite(output_floats(oc)).all()
        assert np.array(output_floats(oc)).tobytes() == np.array(output_floats(op)).tobytes(), (k, oc, op)
        for name in ("v", "theta_hat", "alpha"):
            assert np.asarray(getattr(sc, name)).tobytes() == np.asarray(getattr(sp, name), dtype=float).tobytes()
        assert sc.beta == sp.beta and sc.initial_neighbours == sp.initial_neighbours and sc.round == sp.round


def test_flat_step_of_a_python_law_is_the_compiled_one():
    """``FollowerLaw.step_flat`` (the wire-block form, which a plugged-in Python law gets
    from its ``step``) gives the compiled law's ctrl block, from an array or from bytes."""
    params = _params("lvlh", PaperPotential(), "C", "tanh")
    compiled, python = CompiledLaw(params), PythonLaw(params)
    sc, sp = compiled.initial_state(), python.initial_state()
    for k in range(5):
        m = _meas(params, k, RNG)
        ids, block = flat_measurement(m)
        if k % 2:
            ids, block = ids.tolist(), block.tobytes()
        sc, oc = compiled.step_flat(sc, k, ids, block)
        sp, op = FollowerLaw.step_flat(python, sp, k, ids, block)
        assert type(oc) is bytes and oc == op


def test_wire_tuples_and_numpy_measurements_step_alike():
    """A follower process steps on the wire's tuples, the in-process run on numpy views:
    the same floats, the same answer."""
    params = _params("two_link_arm", SmoothPotential(), "B", "tanh")
    law = CompiledLaw(params)
    s1 = s2 = law.initial_state()
    for k in range(4):
        m = _meas(params, k, RNG)
        t = Measurement(k, m.follower_id, tuple(m.q.tolist()), tuple(m.qd.tolist()), tuple(m.neighbour_ids.tolist()),
                        tuple(map(tuple, m.rel_q.tolist())), tuple(map(tuple, m.rel_qd.tolist())))
        s1, o1 = law.step(s1, m)
        s2, o2 = law.step(s2, t)
        assert o1 == o2 and s1.buf == s2.buf


@pytest.mark.parametrize("name", ["paper-case-2", "swarm-16"])
def test_batched_followers_equal_each_followers_own_step(name):
    """The in-process run steps every follower in one compiled call; each follower process
    calls ``agent_step`` on its own measurement.  Same numbers, bit for bit."""
    sc = make_scenario(name, ["scenario.duration_s=0.5", "scenario.dt_s=0.01"])
    aps = [agent_params_from_scenario(sc, i) for i in range(1, sc.n_followers + 1)]
    group = FollowerGroup(aps)
    assert group.batched
    gs = group.initial_states()
    own = [agent_init(p) for p in aps]
    plant, lp = plant_init(sc), leader_params_from_scenario(sc)
    from plant.dynamics import plant_params_from_scenario, plant_step
    pp = plant_params_from_scenario(sc)
    for k in range(sc.rounds):
        meas = measure(plant, leader_state(lp, k), sc.sensing_radius_m)
        gs, controls = group.step(gs, meas)
        outs = []
        for i0, p in enumerate(aps):
            own[i0], o = agent_step(own[i0], meas[i0], p)
            outs.append(o)
        assert controls.flat.tobytes() == np.array([list(o.u + o.v + o.v_dot + o.s + o.theta_hat + o.alpha)
                                                    + [o.beta] for o in outs]).tobytes()
        assert all(a.buf == b.buf for a, b in zip(group.states(gs), own))
        plant = plant_step(plant, controls.u, pp)


def test_a_group_of_python_laws_steps_them_one_by_one():
    sc = make_scenario("paper-case-1", ["scenario.duration_s=0.1"])
    aps = [agent_params_from_scenario(sc, i) for i in range(1, sc.n_followers + 1)]
    py = FollowerGroup(aps, [PythonLaw(p) for p in aps])
    co = FollowerGroup(aps)
    assert not py.batched and co.batched
    s_py, s_co = py.initial_states(), co.initial_states()
    plant, leader = plant_init(sc), leader_state(leader_params_from_scenario(sc), 0)
    meas = measure(plant, leader, sc.sensing_radius_m)
    s_py, c_py = py.step(s_py, meas)
    s_co, c_co = co.step(s_co, list(meas))  # a plain list of measurements is stacked first
    assert c_py.flat.tobytes() == c_co.flat.tobytes()


@pytest.mark.parametrize("model_kind", list(MODELS))
def test_compiled_rk4_is_numpys_to_a_few_ulp(model_kind):
    model = make_model(model_kind, **MODELS[model_kind])
    n, p = 40, model.dof
    rng = np.random.default_rng(7)
    if model_kind == "two_link_arm":
        theta = np.array([TwoLinkArm.theta_from_physical(1.0 + rng.random(), 1.0, 1.0, 0.5, 0.5, 0.1, 0.1)
                          for _ in range(n)])
        q, qd, u = rng.normal(size=(n, p)), rng.normal(size=(n, p)), rng.normal(size=(n, p)) * 5
    else:
        theta = rng.uniform(20.0, 60.0, size=(n, model.n_params))
        q, qd, u = rng.normal(size=(n, p)) * 300, rng.normal(size=(n, p)) * 0.2, rng.normal(size=(n, p))
    code, mp = kernels.model_form(model)
    for substeps in (1, 3):
        qn, qdn = np.empty_like(q), np.empty_like(qd)
        kernels.plant_rk4(code, mp, q, qd, u, theta, 0.01 / substeps, substeps, qn, qdn)
        qr, qdr = integrate_numpy(model, q, qd, u, theta, 0.01 / substeps, substeps)
        np.testing.assert_allclose(qn, qr, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(qdn, qdr, rtol=1e-13, atol=1e-15)
        assert not np.array_equal(qn, q)


@pytest.mark.parametrize("model_kind", list(MODELS))
def test_the_plants_one_call_step_is_plant_rk4_bit_for_bit(model_kind):
    """``plant_step_rk4`` (plant_step's compiled path: u checked finite, RK4 into new
    arrays) gives plant_rk4's floats exactly, on a strided u as the plant's Controls.u is;
    a non-finite u anywhere gives None (plant_step then names it); bad shapes are refused."""
    model = make_model(model_kind, **MODELS[model_kind])
    n, p = 9, model.dof
    rng = np.random.default_rng(11)
    theta = rng.uniform(1.0, 3.0, size=(n, model.n_params))
    q, qd = rng.normal(size=(n, p)) * 50, rng.normal(size=(n, p))
    wide = rng.normal(size=(n, p + 5))
    u = wide[:, 2:2 + p]  # a view with row stride p + 5, not C-contiguous
    assert not u.flags.c_contiguous
    code, mp = kernels.model_form(model)
    for substeps in (1, 4):
        qn, qdn = np.empty_like(q), np.empty_like(qd)
        kernels.plant_rk4(code, mp, q, qd, np.ascontiguousarray(u), theta, 0.01 / substeps, substeps, qn, qdn)
        got = kernels.plant_step_rk4(code, mp, q, qd, u, theta, 0.01 / substeps, substeps)
        assert got[0].tobytes() == qn.tobytes() and got[1].tobytes() == qdn.tobytes()
    for bad in (np.nan, np.inf, -np.inf):
        for i, c in ((0, 0), (n - 1, p - 1), (n // 2, 1)):
            ub = u.copy()
            ub[i, c] = bad
            assert kernels.plant_step_rk4(code, mp, q, qd, ub, theta, 0.01, 1) is None
    with pytest.raises(ValueError):
        kernels.plant_step_rk4(code, mp, q, qd, u[:-1], theta, 0.01, 1)
    with pytest.raises(ValueError):
        kernels.plant_step_rk4(code, mp, q, qd[:, :-1], u, theta, 0.01, 1)
    for wrong in (0, 99, kernels.MODEL_ARM if model_kind != "two_link_arm" else kernels.MODEL_LVLH):
        with pytest.raises(ValueError, match="does not fit"):
            kernels.plant_step_rk4(wrong, mp, q, qd, u, theta, 0.01, 1)
        with pytest.raises(ValueError, match="does not fit"):
            kernels.plant_step_sense(wrong, mp, q, qd, u, theta, 0.01, 1, q[0], qd[0], 200.0, False)


@pytest.mark.parametrize("n", [4, 64])  # 64: the cell search (GRID_MIN_AGENTS)
def test_the_plants_step_and_next_measurement_in_one_call_are_the_two_calls_bit_for_bit(n):
    """plant/dynamics.py ``plant_step_and_measure`` (the plant process's serial path)
    against ``plant_step`` then ``measure``: the same state and measurements, array for
    array; None (so the plant takes the two calls, which name the problem) for a
    non-finite u, an actuator limit or impaired links."""
    from orchestrator.bench import scaled_scenario
    from plant.dynamics import plant_params_from_scenario, plant_step, plant_step_and_measure

    sc = scaled_scenario(n, 10)
    params, state = plant_params_from_scenario(sc), plant_init(sc)
    lp = leader_params_from_scenario(sc)
    rng = np.random.default_rng(n)
    for k in range(3):
        u = rng.normal(size=state.q.shape) * 0.5
        got = plant_step_and_measure(state, u, leader_state(lp, k + 1), params)
        nxt = plant_step(state, u, params)
        meas = measure(nxt, leader_state(lp, k + 1), params.sensing_radius_m)
        assert got is not None and got[0].round == nxt.round == k + 1 and got[0].t == nxt.t
        assert got[0].q.tobytes() == nxt.q.tobytes() and got[0].qd.tobytes() == nxt.qd.tobytes()
        for f in ("q", "qd", "offsets", "cols", "rel_q", "rel_qd"):
            a, b = getattr(got[1], f), getattr(meas, f)
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes() and not a.flags.writeable
        assert got[1].round == meas.round and got[1].cols.size > 0
        state = got[0]
    bad = u.copy()
    bad[n // 2, 1] = np.nan
    assert plant_step_and_measure(state, bad, leader_state(lp, 4), params) is None
    assert plant_step_and_measure(state, u, leader_state(lp, 5), params) is None  # not the next round's leader
    # the two calls apply these
    for extra in (["plant.u_max_N=0.1"], ["network.drop_probability=0.2", "network.seed=3"]):
        sc2 = make_scenario("paper-case-3", extra)
        st2, lp2 = plant_init(sc2), leader_params_from_scenario(sc2)
        assert plant_step_and_measure(st2, np.zeros(st2.q.shape), leader_state(lp2, 1),
                                      plant_params_from_scenario(sc2)) is None


def _flock(n, spread, rng, p=3):
    q = rng.uniform(-spread, spread, size=(n, p))
    q[: n // 4] = q[0] + rng.normal(size=(n // 4, p)) * 30  # a dense cluster too
    return q


@pytest.mark.parametrize("n, spread", [(3, 150.0), (20, 300.0), (120, 900.0), (200, 700.0), (300, 2500.0), (300, 50.0)])
def test_neighbour_search_is_numpys_edge_for_edge(n, spread):
    """Both searches (every pair below ``GRID_MIN_AGENTS``, cells above) against numpy's
    pairwise distances / cKDTree: the same neighbours in the same order and the same
    relative states."""
    rng = np.random.default_rng(n)
    q, qd = _flock(n, spread, rng), rng.normal(size=(n, 3))
    state = PlantState(4, 0.04, q, qd)
    leader = LeaderState(4, 0.04, rng.normal(size=3) * 100, rng.normal(size=3), np.zeros(3))
    a, b = measure(state, leader, 200.0), measure_numpy(state, leader, 200.0)
    for x, y in zip((a.q, a.qd, a.offsets, a.cols, a.rel_q, a.rel_qd),
                    (b.q, b.qd, b.offsets, b.cols, b.rel_q, b.rel_qd)):
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes()
        assert x.flags.c_contiguous and not x.flags.writeable and not y.flags.writeable  # both read-only
    assert a.round == b.round == 4 and type(a.round) is int
    assert state.q.flags.writeable and not np.shares_memory(a.q, state.q)  # the plant's own state is not frozen
    assert np.array_equal(adjacency(q, leader.q, 200.0), adjacency_numpy(q, leader.q, 200.0))
    for grid in (False, True):  # and the two compiled searches against each other
        got = kernels._ext.neighbour_csr(q, qd, leader.q, leader.qd, 200.0, grid)
        assert all(x.tobytes() == y.tobytes() for x, y in zip(got, (a.offsets, a.cols, a.rel_q, a.rel_qd)))


def test_neighbour_search_is_strict_and_survives_odd_positions():
    """d = R exactly is not an edge; non-finite or far-flung positions fall back to every
    pair instead of overflowing the cell keys; p ≠ 3 works too."""
    R = 200.0
    q = np.array([[0.0, 0.0, 0.0], [200.0, 0.0, 0.0], [0.0, 199.999, 0.0]])
    off, cols, _, _ = kernels._ext.neighbour_csr(q, q, np.array([1e9, 0, 0.0]), np.zeros(3), R, True)
    assert off.tolist() == [0, 1, 1, 2] and cols.tolist() == [3, 1]
    far = np.array([[0.0, 0.0, 0.0], [1e300, 0.0, 0.0], [1.0, 0.0, 0.0], [np.nan, 0.0, 0.0]])
    for grid in (False, True):
        off, cols, _, _ = kernels._ext.neighbour_csr(far, far, np.zeros(3), np.zeros(3), R, grid)
        assert cols.tolist() == [0, 3, 0, 1] and off.tolist() == [0, 2, 2, 4, 4]
    rng = np.random.default_rng(3)
    q2 = rng.uniform(-600, 600, size=(150, 2))
    a = [kernels._ext.neighbour_csr(q2, q2, np.zeros(2), np.zeros(2), R, g) for g in (False, True)]
    assert all(x.tobytes() == y.tobytes() for x, y in zip(*a))


def test_kernels_refuse_buffers_of_the_wrong_size():
    """A wrong size, dtype or neighbour id is an error, never a read or write past a buffer."""
    params = _params("lvlh", PaperPotential(), "C", "tanh", n=4, follower_id=2)
    law = CompiledLaw(params)
    st = law.initial_state().buf
    ids = np.array([0, 3], dtype=np.int64)
    block = np.zeros(2 * 3 + 2 * 2 * 3)
    law.kernel.step(0, 2, ids, block, st)
    law.kernel.step(0, 2, [0, 3], block.tobytes(), st)
    bad = [(ids, block[:-1], st), (ids, block, st[:-8]), (ids, block.astype(np.float32), st),
           (ids.astype(np.int32), block, st), (np.array([0, 5]), block, st), ([2, 3], block, st),
           ([0, 1, 3, 4, 0], np.zeros(2 * 3 + 2 * 5 * 3), st)]
    for args in bad:
        with pytest.raises(ValueError):
            law.kernel.step(0, 2, *args)
    with pytest.raises(ValueError):
        law.kernel.step_fields(0, 2, [0], (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), ((1.0, 2.0),), ((1.0, 2.0, 3.0),), st)
    with pytest.raises(ValueError):
        kernels.plant_rk4(kernels.MODEL_LVLH, np.zeros(4), np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 2)),
                          np.ones((2, 1)), 0.01, 1, np.empty((2, 2)), np.empty((2, 2)))


def test_the_built_in_law_is_compiled_and_a_model_without_a_compiled_form_is_not():
    sc = make_scenario("paper-case-3")
    assert type(follower_law(agent_params_from_scenario(sc, 1))) is CompiledLaw

    class MyModel(type(sc.model)):  # a subclass may change the formulas: no compiled form
        pass

    params = agent_params_from_scenario(sc, 1)
    from dataclasses import replace
    mine = replace(params, model=MyModel())
    assert kernels.model_form(mine.model) is None and type(follower_law(mine)) is PythonLaw


def test_python_forms_when_asked_and_the_same_run_to_a_few_ulp(tmp_path):
    """``ZFLOCK_KERNELS=python`` runs the Python/numpy forms: the followers' numbers are the
    compiled ones bit for bit, so over a short run the records differ only by the plant's
    last bits."""
    code = ("import json, sys, numpy as np\n"
            "from zflock.core import kernels\n"
            "from orchestrator.run.inproc import iter_rounds\n"
            "from conftest import make_scenario\n"
            "sc = make_scenario('swarm-16', ['scenario.duration_s=0.3'])\n"
            "recs = list(iter_rounds(sc))\n"
            "np.save(sys.argv[1], np.stack([r['q'] for r in recs]))\n"
            "print(kernels.AVAILABLE)\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "tests")])}
    out = {}
    for mode in ("compiled", "python"):
        e = dict(env)
        if mode == "python":
            e["ZFLOCK_KERNELS"] = "python"
        r = subprocess.run([sys.executable, "-c", code, str(tmp_path / f"{mode}.npy")], capture_output=True, text=True,
                           env=e, cwd=ROOT, timeout=120)
        assert r.returncode == 0, r.stderr
        assert r.stdout.strip() == str(mode == "compiled")
        out[mode] = np.load(tmp_path / f"{mode}.npy")
    np.testing.assert_allclose(out["compiled"], out["python"], rtol=0, atol=1e-9)


def test_a_follower_with_its_compiled_law_pickles():
    """Parameters that have built their compiled law still pickle (a sweep sends work to
    other processes); the copy steps alike."""
    import pickle

    params = _params("lvlh", PaperPotential(), "C", "tanh")
    st = agent_init(params)
    m = _meas(params, 0, np.random.default_rng(1))
    copy = pickle.loads(pickle.dumps(params))
    assert type(copy.implementation) is CompiledLaw
    assert agent_step(st, m, params)[1] == agent_step(st, m, copy)[1]
