"""Tests of zflock.core.models: the Lagrange models (EL-dyn) and their properties P1-P3.

The LVLH model is checked against an independent truth (two inertial two-body problems
rotated into the chief's LVLH frame) and against the Clohessy–Wiltshire closed form.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from zflock.core.models import (
    MODEL_KINDS,
    DampedPointMass,
    DoubleIntegrator,
    LagrangeModel,
    LVLHSpacecraft,
    TwoLinkArm,
    make_model,
)

# ---------------------------------------------------------------------------------
# fixtures: one instance per model (two for the parametric ones), random θ and states
# ---------------------------------------------------------------------------------
MODELS = [
    LVLHSpacecraft(),
    LVLHSpacecraft(r0_m=4.2164e7),  # GEO radius: a different n0
    DoubleIntegrator(),
    DoubleIntegrator(dof=2),
    DampedPointMass(),
    DampedPointMass(dof=5),
    TwoLinkArm(),
]
IDS = [f"{m.name}-p{m.dof}-{i}" for i, m in enumerate(MODELS)]


def sample_theta(model: LagrangeModel, rng: np.random.Generator, lead=()) -> np.ndarray:
    """A physically valid θ (P1 holds) of shape lead + (p_θ,)."""
    if model.name in ("lvlh", "double_integrator"):
        return rng.uniform(20.0, 60.0, lead + (1,))
    if model.name == "damped_point_mass":
        return np.stack(
            [rng.uniform(20.0, 60.0, lead), rng.uniform(0.1, 5.0, lead)], axis=-1
        )
    if model.name == "two_link_arm":
        m1, m2 = rng.uniform(0.5, 3.0, (2,) + lead)
        l1 = rng.uniform(0.3, 1.0, lead)
        lc1 = l1 * rng.uniform(0.2, 0.8, lead)
        lc2 = rng.uniform(0.1, 0.5, lead)
        I1, I2 = rng.uniform(0.01, 0.2, (2,) + lead)
        return np.moveaxis(TwoLinkArm.theta_from_physical(m1, m2, l1, lc1, lc2, I1, I2), 0, -1)
    raise AssertionError(f"no θ sampler for model kind {model.name!r}: add one")


def sample_state(model: LagrangeModel, rng: np.random.Generator, lead=()):
    """Random (q, q̇, x, y) of shape lead + (p,), at the model's natural scale."""
    p = model.dof
    if model.name == "lvlh":  # a few hundred metres from the chief, ~0.3 m/s
        q = rng.uniform(-400.0, 400.0, lead + (p,))
        qd = rng.uniform(-0.3, 0.3, lead + (p,))
        x = rng.uniform(-1e-3, 1e-3, lead + (p,))
        y = rng.uniform(-0.3, 0.3, lead + (p,))
    else:
        q = rng.uniform(-math.pi, math.pi, lead + (p,))
        qd, x, y = rng.uniform(-2.0, 2.0, (3,) + lead + (p,))
    return q, qd, x, y


def matvec(A, v):
    return np.einsum("...ij,...j->...i", A, v)


def lhs_from_matrices(model, q, qd, x, y, theta):
    """M x + C y + g from the model's separate matrix methods (not the regressor)."""
    return (
        matvec(model.inertia(q, theta), x)
        + matvec(model.coriolis(q, qd, theta), y)
        + model.gravity(q, theta)
    )


def term_scale(model, q, qd, x, y, theta):
    """Size of the largest single term of M x + C y + g (for absolute tolerances)."""
    return max(
        np.abs(matvec(model.inertia(q, theta), x)).max(),
        np.abs(matvec(model.coriolis(q, qd, theta), y)).max(),
        np.abs(model.gravity(q, theta)).max(),
        1e-300,
    )


# ---------------------------------------------------------------------------------
# interface
# ---------------------------------------------------------------------------------
def test_model_kinds_registry():
    assert set(MODEL_KINDS) >= {"lvlh", "double_integrator", "damped_point_mass"}
    for kind, cls in MODEL_KINDS.items():
        assert issubclass(cls, LagrangeModel)
        assert cls.name == kind
        assert len(cls.param_names) == cls.n_params >= 1
        assert isinstance(cls.satisfies_p2, bool)
        model = make_model(kind)
        assert type(model) is cls
        assert isinstance(model.dof, int) and model.dof >= 1
        with pytest.raises(dataclasses.FrozenInstanceError):
            model.name = "other"  # type: ignore[misc]


def test_declared_flags_and_names():
    assert LVLHSpacecraft.param_names == ("mass_kg",) and LVLHSpacecraft.dof == 3
    assert LVLHSpacecraft.satisfies_p2 and DoubleIntegrator.satisfies_p2
    assert not DampedPointMass.satisfies_p2
    assert DampedPointMass.param_names == ("mass_kg", "damping_N_s_per_m")
    assert make_model("double_integrator", dof=4).dof == 4


def test_lvlh_mean_motion():
    m = LVLHSpacecraft()
    assert m.mu_m3_s2 == 3.986004418e14 and m.r0_m == 7.0e6
    assert m.mean_motion_rad_s == pytest.approx(math.sqrt(3.986004418e14 / 7.0e6**3), rel=1e-15)
    assert m.mean_motion_rad_s == pytest.approx(1.0780076e-3, rel=1e-7)
    assert m.period_s == pytest.approx(2 * math.pi / m.mean_motion_rad_s, rel=1e-15)
    c0 = m.c0()
    np.testing.assert_array_equal(c0, -c0.T)
    assert c0[1, 0] == 2 * m.mean_motion_rad_s


# ---------------------------------------------------------------------------------
# P3 and EL-dyn: regressor and acceleration against the matrices
# ---------------------------------------------------------------------------------
@pytest.mark.parametrize("model", MODELS, ids=IDS)
@pytest.mark.parametrize("lead", [(), (7,), (2, 3)], ids=["unbatched", "n", "2x3"])
def test_regressor_times_theta_is_lhs(model, lead):
    rng = np.random.default_rng(1)
    q, qd, x, y = sample_state(model, rng, lead)
    theta = sample_theta(model, rng, lead)
    Y = model.regressor(q, qd, x, y)
    assert Y.shape == lead + (model.dof, model.n_params)
    got = matvec(Y, theta)
    want = lhs_from_matrices(model, q, qd, x, y, theta)
    assert got.shape == want.shape == lead + (model.dof,)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * term_scale(model, q, qd, x, y, theta))
    # the generic helper agrees too
    np.testing.assert_allclose(
        model.lhs(q, qd, x, y, theta), want, rtol=0,
        atol=1e-12 * term_scale(model, q, qd, x, y, theta),
    )


@pytest.mark.parametrize("model", MODELS, ids=IDS)
def test_regressor_is_linear_in_x_and_y(model):
    """P3 holds for all x, y: Y(x, y) θ − g is linear in (x, y), Y(0, 0) θ = g."""
    rng = np.random.default_rng(2)
    q, qd, x, y = sample_state(model, rng, (4,))
    _, _, x2, y2 = sample_state(model, rng, (4,))
    theta = sample_theta(model, rng, (4,))
    zero = np.zeros_like(x)
    g = model.gravity(q, theta)
    np.testing.assert_allclose(matvec(model.regressor(q, qd, zero, zero), theta), g,
                               rtol=1e-13, atol=1e-300)
    a, b = 0.7, -1.9
    lin = lambda xx, yy: matvec(model.regressor(q, qd, xx, yy), theta) - g  # noqa: E731
    scale = term_scale(model, q, qd, x, y, theta) + term_scale(model, q, qd, x2, y2, theta)
    np.testing.assert_allclose(
        lin(a * x + b * x2, a * y + b * y2), a * lin(x, y) + b * lin(x2, y2),
        rtol=0, atol=1e-12 * scale,
    )


@pytest.mark.parametrize("model", MODELS, ids=IDS)
@pytest.mark.parametrize("lead", [(), (9,), (2, 3)], ids=["unbatched", "n", "2x3"])
def test_acceleration_solves_el_dyn(model, lead):
    rng = np.random.default_rng(3)
    q, qd, _, _ = sample_state(model, rng, lead)
    theta = sample_theta(model, rng, lead)
    u = rng.normal(size=lead + (model.dof,)) * (0.05 if model.name == "lvlh" else 3.0)
    qdd = model.acceleration(q, qd, u, theta)
    assert qdd.shape == lead + (model.dof,)
    back = lhs_from_matrices(model, q, qd, qdd, qd, theta)
    scale = term_scale(model, q, qd, qdd, qd, theta) + np.abs(u).max()
    np.testing.assert_allclose(back, u, rtol=0, atol=1e-12 * scale)
    # and through the regressor (P3 at x = q̈, y = q̇)
    np.testing.assert_allclose(matvec(model.regressor(q, qd, qdd, qd), theta), u,
                               rtol=0, atol=1e-12 * scale)


@pytest.mark.parametrize("model", MODELS, ids=IDS)
def test_batching_matches_per_sample_and_broadcasts_theta(model):
    """A batched call equals the loop of unbatched calls; one θ (p_θ,) broadcasts."""
    rng = np.random.default_rng(4)
    n = 5
    q, qd, x, y = sample_state(model, rng, (n,))
    theta = sample_theta(model, rng, (n,))
    theta1 = sample_theta(model, rng)
    Yb = model.regressor(q, qd, x, y)
    Ab = model.acceleration(q, qd, x, theta)
    A1 = model.acceleration(q, qd, x, theta1)
    Mb = model.inertia(q, theta1)
    Cb = model.coriolis(q, qd, theta1)
    gb = model.gravity(q, theta1)
    Mdb = model.inertia_dot(q, qd, theta1)
    assert Mb.shape == Cb.shape == Mdb.shape == (n, model.dof, model.dof)
    assert gb.shape == A1.shape == (n, model.dof)
    for k in range(n):
        np.testing.assert_allclose(Yb[k], model.regressor(q[k], qd[k], x[k], y[k]), rtol=1e-15, atol=0)
        np.testing.assert_allclose(Ab[k], model.acceleration(q[k], qd[k], x[k], theta[k]), rtol=1e-14, atol=1e-300)
        np.testing.assert_allclose(A1[k], model.acceleration(q[k], qd[k], x[k], theta1), rtol=1e-14, atol=1e-300)
        np.testing.assert_allclose(Mb[k], model.inertia(q[k], theta1), rtol=1e-15, atol=0)
        np.testing.assert_allclose(Cb[k], model.coriolis(q[k], qd[k], theta1), rtol=1e-15, atol=0)
        np.testing.assert_allclose(gb[k], model.gravity(q[k], theta1), rtol=1e-15, atol=0)
    # unused arguments still broadcast into the result's leading shape
    Y = model.regressor(q[0], qd, x[0], y[0])
    assert Y.shape == (n, model.dof, model.n_params)
    A = model.acceleration(q[0], qd[0], x[0], theta)
    assert A.shape == (n, model.dof)


@pytest.mark.parametrize("model", MODELS, ids=IDS)
def test_shape_errors_name_the_argument(model):
    rng = np.random.default_rng(5)
    q, qd, x, y = sample_state(model, rng)
    theta = sample_theta(model, rng)
    bad = np.zeros(model.dof + 1)
    with pytest.raises(ValueError, match=r"\bq\b"):
        model.regressor(bad, qd, x, y)
    with pytest.raises(ValueError, match=r"\bu\b"):
        model.acceleration(q, qd, bad, theta)
    with pytest.raises(ValueError, match="theta"):
        model.acceleration(q, qd, x, np.zeros(model.n_params + 1))


# ---------------------------------------------------------------------------------
# P1, P2 and inertia_dot
# ---------------------------------------------------------------------------------
@pytest.mark.parametrize("model", MODELS, ids=IDS)
def test_inertia_symmetric_positive_definite(model):
    rng = np.random.default_rng(6)
    q, _, _, _ = sample_state(model, rng, (50,))
    M = model.inertia(q, sample_theta(model, rng, (50,)))
    np.testing.assert_allclose(M, np.swapaxes(M, -1, -2), rtol=0, atol=0)
    assert np.linalg.eigvalsh(M).min() > 0


@pytest.mark.parametrize("model", MODELS, ids=IDS)
def test_inertia_dot_matches_finite_difference(model):
    rng = np.random.default_rng(7)
    q, qd, _, _ = sample_state(model, rng, (6,))
    theta = sample_theta(model, rng, (6,))
    h = 1e-6
    fd = (model.inertia(q + h * qd, theta) - model.inertia(q - h * qd, theta)) / (2 * h)
    Md = model.inertia_dot(q, qd, theta)
    scale = np.abs(model.inertia(q, theta)).max()
    np.testing.assert_allclose(Md, fd, rtol=0, atol=1e-8 * scale)


@pytest.mark.parametrize("model", MODELS, ids=IDS)
def test_p2_flag_is_honest(model):
    """Ṁ − 2C is skew-symmetric exactly when the model claims P2."""
    rng = np.random.default_rng(8)
    q, qd, _, _ = sample_state(model, rng, (20,))
    theta = sample_theta(model, rng, (20,))
    S = model.inertia_dot(q, qd, theta) - 2.0 * model.coriolis(q, qd, theta)
    sym = np.abs(S + np.swapaxes(S, -1, -2)).max()
    scale = np.abs(S).max() + np.abs(model.inertia(q, theta)).max()
    if model.satisfies_p2:
        assert sym <= 1e-14 * scale
    else:
        assert sym > 1e-3 * scale


def test_damped_point_mass_is_not_skew():
    m = DampedPointMass(dof=3)
    theta = np.array([40.0, 2.5])
    S = m.inertia_dot(np.zeros(3), np.ones(3), theta) - 2 * m.coriolis(np.zeros(3), np.ones(3), theta)
    np.testing.assert_allclose(S, -5.0 * np.eye(3))
    assert m.satisfies_p2 is False


def test_arm_p2_is_nontrivial():
    """The arm's Ṁ and C are state dependent, so its P2 check is not vacuous."""
    arm = TwoLinkArm()
    theta = TwoLinkArm.theta_from_physical(1.0, 1.0, 1.0, 0.5, 0.5, 0.1, 0.1)
    q, qd = np.array([0.3, 0.9]), np.array([0.7, 1.3])
    S = arm.inertia_dot(q, qd, theta) - 2 * arm.coriolis(q, qd, theta)
    assert np.abs(arm.inertia_dot(q, qd, theta)).max() > 0.1
    assert abs(S[0, 1]) > 0.1
    np.testing.assert_allclose(S, -S.T, atol=1e-15)


# ---------------------------------------------------------------------------------
# LVLH: the paper's formula, cancellation-free evaluation, independent truth, CW
# ---------------------------------------------------------------------------------
def paper_g0(q, mu, r0):
    """g0 = g/m written literally as in the paper (Section IV)."""
    n0sq = mu / r0**3
    x, y, z = q[..., 0], q[..., 1], q[..., 2]
    r3 = ((r0 + x) ** 2 + y**2 + z**2) ** 1.5
    return np.stack(
        [-n0sq * x + mu * (r0 + x) / r3 - mu / r0**2, -n0sq * y + mu * y / r3, mu * z / r3],
        axis=-1,
    )


@pytest.mark.parametrize("r0", [7.0e6, 4.2164e7])
def test_lvlh_gravity_is_papers_formula(r0):
    m = LVLHSpacecraft(r0_m=r0)
    rng = np.random.default_rng(9)
    q = rng.uniform(-2e4, 2e4, (200, 3))  # up to tens of km from the chief
    mass = rng.uniform(20, 60, (200, 1))
    want = mass * paper_g0(q, m.mu_m3_s2, r0)
    # the literal formula loses ~|μ/r0²| · 1e-16 to cancellation; allow 50 ulps of that
    atol = 50 * mass.max() * m.mu_m3_s2 / r0**2 * np.finfo(float).eps
    np.testing.assert_allclose(m.gravity(q, mass), want, rtol=1e-12, atol=atol)
    # far from the chief (no cancellation left to worry about) agreement is to rounding
    qf = np.array([[-3.0e6, 1.0e6, 2.0e6], [1.0e6, -4.0e6, 0.0]])
    np.testing.assert_allclose(m.g0(qf), paper_g0(qf, m.mu_m3_s2, r0), rtol=1e-13)


def test_lvlh_follower_g0_is_the_plants_within_a_few_ulp():
    """The follower evaluates g0 on plain floats (``_g0_point``, the regressor's), the
    plant with numpy (``_g0``, in ``acceleration``): the same expression term by term,
    so they may differ only by the last bits of log1p/expm1."""
    m = LVLHSpacecraft()
    rng = np.random.default_rng(11)
    q = rng.standard_normal((3000, 3)) * rng.choice([1.0, 100.0, 1e4, 1e5], size=(3000, 1))
    plant = m._g0(q)
    follower = np.array([m._g0_point(row) for row in q.tolist()])
    ulps = np.abs(plant - follower) / np.spacing(np.abs(plant))
    assert ulps.max() <= 4


def test_lvlh_gravity_is_accurate_near_the_chief():
    """At |q| ~ 1 mm the exact g0 equals its CW linearisation n0²[−3x, 0, z] to relative
    O(|q|/r0) ~ 1e-10; the literal formula's cancellation would leave ~1e-6 relative
    error here, so this checks the cancellation-free evaluation."""
    m = LVLHSpacecraft()
    n0sq = m.mean_motion_rad_s**2
    rng = np.random.default_rng(10)
    q = rng.uniform(-1e-3, 1e-3, (100, 3))
    lin = n0sq * np.stack([-3 * q[:, 0], np.zeros(100), q[:, 2]], axis=-1)
    size = n0sq * np.linalg.norm(q, axis=-1)  # the scale of g0 (and of lin)
    err = np.linalg.norm(m.g0(q) - lin, axis=-1)
    print("max relative error vs linearisation:", (err / size).max())
    assert (err <= 1e-9 * size).all()
    literal_err = np.linalg.norm(paper_g0(q, m.mu_m3_s2, m.r0_m) - lin, axis=-1)
    print("median relative error of the literal formula:", np.median(literal_err / size))
    assert np.median(literal_err / size) > 1e-8  # why it matters


RTOL = 1e-12


def _two_body_truth(model: LVLHSpacecraft, rho0, rhod0, t_eval):
    """Chief (circular, radius r0) and deputy propagated together as two inertial
    two-body problems; returns the deputy's LVLH position and velocity at t_eval."""
    mu, r0, n0 = model.mu_m3_s2, model.r0_m, model.mean_motion_rad_s

    def rhs(t, s):
        rc, rd = s[0:3], s[6:9]
        return np.concatenate([
            s[3:6], -mu * rc / np.dot(rc, rc) ** 1.5,
            s[9:12], -mu * rd / np.dot(rd, rd) ** 1.5,
        ])

    # t = 0: LVLH axes coincide with the inertial axes; frame rate ω = n0 ẑ
    rc0 = np.array([r0, 0.0, 0.0])
    vc0 = np.array([0.0, n0 * r0, 0.0])
    omega0 = np.array([0.0, 0.0, n0])
    rd0 = rc0 + rho0
    vd0 = vc0 + rhod0 + np.cross(omega0, rho0)
    sol = solve_ivp(rhs, (0.0, t_eval[-1]), np.concatenate([rc0, vc0, rd0, vd0]),
                    method="DOP853", rtol=RTOL, atol=1e-9, t_eval=t_eval)
    assert sol.success
    rho, rhod, chief_r = [], [], []
    for s in sol.y.T:
        rc, vc, rd, vd = s[0:3], s[3:6], s[6:9], s[9:12]
        h = np.cross(rc, vc)
        xh = rc / np.linalg.norm(rc)  # radial
        zh = h / np.linalg.norm(h)  # orbit normal
        yh = np.cross(zh, xh)  # along-track
        R = np.stack([xh, yh, zh])  # inertial → LVLH
        omega = np.array([0.0, 0.0, np.linalg.norm(h) / np.dot(rc, rc)])
        p = R @ (rd - rc)
        rho.append(p)
        rhod.append(R @ (vd - vc) - np.cross(omega, p))
        chief_r.append(np.linalg.norm(rc))
    return np.array(rho), np.array(rhod), np.array(chief_r)


def _propagate_model(model: LVLHSpacecraft, q0, qd0, t_eval, mass=35.0):
    theta = np.array([mass])
    u0 = np.zeros(3)

    def rhs(t, s):
        return np.concatenate([s[3:], model.acceleration(s[:3], s[3:], u0, theta)])

    scale = max(np.abs(q0).max(), 1e-300)
    sol = solve_ivp(rhs, (0.0, t_eval[-1]), np.concatenate([q0, qd0]), method="DOP853",
                    rtol=RTOL, atol=1e-12 * scale, t_eval=t_eval)
    assert sol.success
    return sol.y[:3].T, sol.y[3:].T


def _cw(n, t, q0, qd0):
    """Clohessy–Wiltshire closed form (x radial, y along-track, z normal)."""
    c, s = np.cos(n * t), np.sin(n * t)
    x0, y0, z0 = q0
    u0, v0, w0 = qd0
    x = (4 - 3 * c) * x0 + s / n * u0 + 2 / n * (1 - c) * v0
    y = 6 * (s - n * t) * x0 + y0 + 2 / n * (c - 1) * u0 + (4 * s - 3 * n * t) / n * v0
    z = c * z0 + s / n * w0
    return np.stack([x, y, z], axis=-1)


@pytest.mark.parametrize(
    "rho0, rhod0",
    [
        # a few hundred metres, near the CW no-drift condition ẏ0 = −2 n0 x0
        (np.array([200.0, -300.0, 100.0]), np.array([0.05, -0.43, 0.08])),
        # drifting: along-track separation grows to ~6 km over the orbit
        (np.array([200.0, -300.0, 100.0]), np.array([0.05, -0.10, 0.08])),
    ],
    ids=["bounded", "drifting"],
)
def test_lvlh_matches_inertial_two_body_truth(rho0, rhod0):
    model = LVLHSpacecraft()
    T = model.period_s
    ts = np.linspace(0.0, T, 61)
    rho_true, rhod_true, chief_r = _two_body_truth(model, rho0, rhod0, ts)
    # the numerical chief stays on its circle (sanity of the truth integration)
    assert np.abs(chief_r - model.r0_m).max() < 1e-4
    q, qd = _propagate_model(model, rho0, rhod0, ts)
    # measured over one orbit (bounded / drifting): 3.5e-8 / 2.1e-8 m and
    # 1.9e-11 / 3.5e-11 m/s.  That is the truth's own error (inertial states of 7e6 m at
    # rtol 1e-12; rerunning the truth at rtol 1e-13 moves it by about as much); the
    # chief's radius drifts by 1e-5 m, but chief and deputy share steps so it cancels.
    assert np.abs(q - rho_true).max() < 2e-7
    assert np.abs(qd - rhod_true).max() < 3e-10
    # the check is sensitive to the nonlinear terms: CW misses the truth by far more
    assert np.abs(_cw(model.mean_motion_rad_s, ts, rho0, rhod0) - rho_true).max() > 1e-2


def test_lvlh_reduces_to_clohessy_wiltshire_quadratically():
    model = LVLHSpacecraft()
    n = model.mean_motion_rad_s
    ts = np.linspace(0.0, model.period_s, 61)
    direction = np.array([0.6, -0.5, 0.3])
    vel_direction = n * np.array([0.4, -1.0, 0.5])
    errs = {}
    for sep in (10.0, 100.0):
        q0, qd0 = sep * direction, sep * vel_direction
        q, _ = _propagate_model(model, q0, qd0, ts)
        errs[sep] = np.abs(q - _cw(n, ts, q0, qd0)).max()
    # measured: 1.590e-4 m at 10 m, 1.590e-2 m at 100 m (ratio 100.0000)
    assert errs[10.0] < 2e-5 * 10.0  # relative error ~ sep / r0 × O(10)
    assert errs[10.0] > 1e-6  # and it is the nonlinearity, not zero by accident
    assert errs[100.0] / errs[10.0] == pytest.approx(100.0, rel=1e-3)


def test_lvlh_unforced_equilibrium_at_origin():
    m = LVLHSpacecraft()
    np.testing.assert_array_equal(m.acceleration(np.zeros(3), np.zeros(3), np.zeros(3), [35.0]),
                                  np.zeros(3))
    # a pure force accelerates by u / m
    np.testing.assert_allclose(
        m.acceleration(np.zeros(3), np.zeros(3), np.array([7.0, -3.5, 1.75]), [35.0]),
        [0.2, -0.1, 0.05], rtol=1e-15,
    )


# ---------------------------------------------------------------------------------
# construction errors name the field
# ---------------------------------------------------------------------------------
def test_make_model_unknown_kind():
    with pytest.raises(ValueError, match="'lvhl'") as e:
        make_model("lvhl")
    assert "lvlh" in str(e.value)  # lists the known kinds


def test_make_model_unknown_parameter():
    with pytest.raises(ValueError, match="'r0'") as e:
        make_model("lvlh", r0=7e6)
    assert "r0_m" in str(e.value)
    with pytest.raises(ValueError, match="'dof'"):
        make_model("lvlh", dof=3)
    with pytest.raises(ValueError, match="'mass_kg'"):
        make_model("double_integrator", mass_kg=3.0)


@pytest.mark.parametrize(
    "kind, params, field_name",
    [
        ("lvlh", {"r0_m": -7e6}, "r0_m"),
        ("lvlh", {"r0_m": 0.0}, "r0_m"),
        ("lvlh", {"r0_m": float("nan")}, "r0_m"),
        ("lvlh", {"mu_m3_s2": -1.0}, "mu_m3_s2"),
        ("lvlh", {"mu_m3_s2": float("inf")}, "mu_m3_s2"),
        ("lvlh", {"mu_m3_s2": "3.9e14"}, "mu_m3_s2"),
        ("double_integrator", {"dof": 0}, "dof"),
        ("double_integrator", {"dof": 2.5}, "dof"),
        ("double_integrator", {"dof": True}, "dof"),
        ("damped_point_mass", {"dof": -1}, "dof"),
        ("damped_point_mass", {"dof": "3"}, "dof"),
    ],
)
def test_make_model_bad_values_name_field_and_value(kind, params, field_name):
    with pytest.raises(ValueError, match=field_name) as e:
        make_model(kind, **params)
    assert repr(next(iter(params.values()))) in str(e.value)


def test_make_model_valid_params_are_kept():
    m = make_model("lvlh", r0_m=7_100_000, mu_m3_s2=3.986e14)
    assert isinstance(m.r0_m, float) and m.r0_m == 7.1e6
    assert m.mean_motion_rad_s == pytest.approx(math.sqrt(3.986e14 / 7.1e6**3))
    assert make_model("damped_point_mass", dof=np.int64(2)).dof == 2
