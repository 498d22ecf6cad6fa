"""Lagrange models of the followers: the true M, C, g of the plant and the regressor Y
the followers use, all behind one interface (pure numpy).

Paper symbols (§II, agents and dynamics; equation labels are the paper's):

    (EL-dyn)  M_i(q_i) q̈_i + C_i(q_i, q̇_i) q̇_i + g_i(q_i) = u_i
              ``inertia`` = M_i, ``coriolis`` = C_i, ``gravity`` = g_i,
              ``acceleration(q, qd, u, theta)`` = q̈_i solving (EL-dyn).
    (P1)      k_M I ≤ M_i ≤ k_M̄ I,  ||C_i q̇_i|| ≤ k_C ||q̇_i||,  ||g_i|| ≤ k_g.
              Holds for every model here on bounded sets of q (see each class).
    (P2)      Ṁ_i − 2 C_i is skew-symmetric.  ``inertia_dot`` = Ṁ_i along q̇_i;
              ``satisfies_p2`` says whether the model has the property.
    (P3)      M_i x + C_i y + g_i = Y_i(q_i, q̇_i, x, y) θ_i  for all x, y ∈ R^p.
              ``regressor(q, qd, x, y)`` = Y_i  (p × p_θ); θ_i is the ``theta`` argument.
              The controllers evaluate it at (x, y) = (v̇_i, v_i).

The model object holds only known structure (e.g. μ, r0 of the reference orbit); the
unknown parameters θ_i are always an argument, so the plant passes the true θ_i and a
follower passes its estimate θ̂_i to the same code.

Shapes: every method is batched over leading dimensions: q, qd, x, y, u are (..., p) and
theta is (..., p_θ); leading dimensions broadcast (numpy rules), e.g. q (n, p) with
theta (n, p_θ) evaluates n followers at once, and q (n, p) with theta (p_θ,) shares one θ.
Results are (..., p, p) for matrices, (..., p) for vectors, (..., p, p_θ) for Y, where
``...`` is the broadcast of the leading dimensions of all arguments.

Models (``MODEL_KINDS``, built by ``make_model(kind, **params)``):

    "lvlh"               LVLHSpacecraft: the paper's spacecraft relative translation in the
                         chief's LVLH frame, θ = [m_i]; satisfies P2.
    "double_integrator"  DoubleIntegrator: M = m I, C = 0, g = 0, θ = [m]; satisfies P2.
    "damped_point_mass"  DampedPointMass: M = m I, C = c I, g = 0, θ = [m, c];
                         does NOT satisfy P2 (Ṁ − 2C = −2cI is symmetric).
    "two_link_arm"       TwoLinkArm: planar two-link arm in a vertical plane, θ ∈ R^5
                         (standard base parameters); M depends on q, satisfies P2.
"""
from __future__ import annotations

import abc
import math
import numbers
from dataclasses import dataclass, field, fields
from typing import ClassVar

import numpy as np

__all__ = [
    "LagrangeModel",
    "LVLHSpacecraft",
    "DoubleIntegrator",
    "DampedPointMass",
    "TwoLinkArm",
    "MODEL_KINDS",
    "make_model",
    "MU_EARTH_M3_S2",
]

MU_EARTH_M3_S2 = 3.986004418e14
"""Earth's gravitational parameter μ [m³/s²] (the paper's μ_e)."""

_PERM_C0 = np.array([1, 0, 2])


def _arr(a) -> np.ndarray:
    return np.asarray(a, dtype=np.float64)


def _lead(*arrays: np.ndarray) -> tuple[int, ...]:
    """Broadcast of the leading (all but last) dimensions."""
    first = arrays[0].shape[:-1]
    for a in arrays[1:]:
        if a.shape[:-1] != first:
            return np.broadcast_shapes(*(a.shape[:-1] for a in arrays))
    return first


def _fit(out: np.ndarray, lead: tuple[int, ...], tail: int) -> np.ndarray:
    """Broadcast ``out`` to ``lead + out.shape[-tail:]`` (for arguments a model ignores)."""
    target = lead + out.shape[out.ndim - tail:]
    if out.shape != target:
        out = np.broadcast_to(out, target).copy()
    return out


def _positive_finite(cls: str, name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{cls}.{name} must be a positive real number, got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{cls}.{name} must be positive and finite, got {value!r}")
    return v


def _non_negative_int(cls: str, name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{cls}.{name} must be an integer >= {minimum}, got {value!r}")
    v = int(value)
    if v < minimum:
        raise ValueError(f"{cls}.{name} must be an integer >= {minimum}, got {value!r}")
    return v


class LagrangeModel(abc.ABC):
    """One Lagrange model (EL-dyn) with its linear parameterisation (P3).

    Subclasses are frozen dataclasses.  Class-level attributes:
    ``name`` (the kind string), ``n_params`` (p_θ), ``param_names`` (names and units of
    θ's entries), ``satisfies_p2``; ``dof`` (p) is class-level or a field.
    """

    name: ClassVar[str]
    dof: int
    n_params: ClassVar[int]
    param_names: ClassVar[tuple[str, ...]]
    satisfies_p2: ClassVar[bool]

    # -- shape checks -------------------------------------------------------------
    def _vec(self, a, what: str) -> np.ndarray:
        a = _arr(a)
        if a.ndim == 0 or a.shape[-1] != self.dof:
            raise ValueError(
                f"{self.name}: {what} must have shape (..., {self.dof}), got {a.shape}"
            )
        return a

    def _theta(self, theta) -> np.ndarray:
        t = _arr(theta)
        if t.ndim == 0 or t.shape[-1] != self.n_params:
            raise ValueError(
                f"{self.name}: theta must have shape (..., {self.n_params}) "
                f"{self.param_names}, got {t.shape}"
            )
        return t

    # -- the interface -------------------------------------------------------------
    @abc.abstractmethod
    def inertia(self, q, theta) -> np.ndarray:
        """M_i(q) (EL-dyn), shape (..., p, p)."""

    @abc.abstractmethod
    def coriolis(self, q, qd, theta) -> np.ndarray:
        """C_i(q, q̇) (EL-dyn), shape (..., p, p)."""

    @abc.abstractmethod
    def gravity(self, q, theta) -> np.ndarray:
        """g_i(q) (EL-dyn), shape (..., p)."""

    @abc.abstractmethod
    def inertia_dot(self, q, qd, theta) -> np.ndarray:
        """Ṁ_i = dM_i(q(t))/dt along q̇ = qd (P2), shape (..., p, p)."""

    @abc.abstractmethod
    def regressor_point(self, q, qd, x, y) -> list[list[float]]:
        """Y_i(q, q̇, x, y) at one point, from plain floats: p rows of p_θ floats (P3).

        This is the model's one implementation of its regressor.  It is written with
        Python floats and ``math`` because a follower evaluates it once per round on
        one point, where a numpy expression costs ~10× more (each numpy call is
        ~1 µs, and several times that with the caches a process finds after blocking on
        its next measurement: benchmarks/README.md).  ``q, qd, x, y`` are sequences of p
        floats; nothing is checked here (``regressor`` checks shapes)."""

    def regressor(self, q, qd, x, y) -> np.ndarray:
        """Y_i(q, q̇, x, y) with M x + C y + g = Y θ (P3), shape (..., p, p_θ): the
        batched form of ``regressor_point`` (evaluated point by point)."""
        q = self._vec(q, "q")
        qd = self._vec(qd, "qd")
        x = self._vec(x, "x")
        y = self._vec(y, "y")
        lead = _lead(q, qd, x, y)
        args = [np.broadcast_to(a, lead + (self.dof,)) for a in (q, qd, x, y)]
        Y = np.empty(lead + (self.dof, self.n_params))
        for idx in np.ndindex(*lead):
            Y[idx] = self.regressor_point(*(a[idx].tolist() for a in args))
        return Y

    @abc.abstractmethod
    def acceleration(self, q, qd, u, theta) -> np.ndarray:
        """q̈ solving M q̈ + C q̇ + g = u (EL-dyn), shape (..., p)."""

    # -- conveniences (generic, not on the hot path) --------------------------------
    def lhs(self, q, qd, x, y, theta) -> np.ndarray:
        """M(q) x + C(q, q̇) y + g(q) from the matrices (reference for Y θ, P3)."""
        M = self.inertia(q, theta)
        C = self.coriolis(q, qd, theta)
        g = self.gravity(q, theta)
        return (M @ _arr(x)[..., None])[..., 0] + (C @ _arr(y)[..., None])[..., 0] + g


# ---------------------------------------------------------------------------------
# Spacecraft relative translation in LVLH (the paper's example)
# ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class LVLHSpacecraft(LagrangeModel):
    """Spacecraft relative translation in the LVLH frame of a chief on a circular orbit
    of radius r0 (paper, Section IV).  q = [x, y, z] [m]: x radial (outward), y
    along-track, z orbit normal; u [N]; θ = [m_i] [kg].

        M = m I3,   C = m C0,   C0 = [[0, −2n0, 0], [2n0, 0, 0], [0, 0, 0]]
        g = m g0(q),  g0 = [ −n0² x + μ (r0 + x)/r³ − μ/r0²,
                             −n0² y + μ y / r³,
                              μ z / r³ ]
        r = sqrt((r0 + x)² + y² + z²),  n0 = sqrt(μ / r0³)
        Y(q, q̇, x, y) = x + C0 y + g0(q)    (3 × 1)

    g0 is evaluated in an algebraically identical, cancellation-free form (the paper's
    form subtracts two ~8 m/s² terms to get ~1e-4 m/s²): with
    ε = (2 r0 x + x² + y² + z²)/r0², L = log1p(ε), (r0/r)³ = exp(−1.5 L),

        g0 = n0² [ −x + r0 expm1(log1p(x/r0) − 1.5 L),  y expm1(−1.5 L),  z exp(−1.5 L) ].

    Near q = 0 this tends to the Clohessy–Wiltshire terms n0² [−3x, 0, z].

    P1: M = mI; ||C q̇|| ≤ 2 n0 m ||q̇||; g is bounded on bounded sets of q away from the
    Earth's centre (it grows ~3 n0² m ||q|| near the chief).  P2: M is constant, so
    Ṁ − 2C = −2 m C0, which is skew-symmetric.  P3: linear in m.
    (The paper's z-equation prints u_iy; it is u_iz.)
    """

    mu_m3_s2: float = MU_EARTH_M3_S2
    r0_m: float = 7.0e6
    _n0: float = field(init=False, repr=False, compare=False)
    _n0sq: float = field(init=False, repr=False, compare=False)
    _c0coef: np.ndarray = field(init=False, repr=False, compare=False)

    name: ClassVar[str] = "lvlh"
    dof = 3  # class-level here (the base class allows a field)
    n_params: ClassVar[int] = 1
    param_names: ClassVar[tuple[str, ...]] = ("mass_kg",)
    satisfies_p2: ClassVar[bool] = True

    def __post_init__(self) -> None:
        mu = _positive_finite("LVLHSpacecraft", "mu_m3_s2", self.mu_m3_s2)
        r0 = _positive_finite("LVLHSpacecraft", "r0_m", self.r0_m)
        object.__setattr__(self, "mu_m3_s2", mu)
        object.__setattr__(self, "r0_m", r0)
        object.__setattr__(self, "_n0sq", mu / r0**3)
        object.__setattr__(self, "_n0", math.sqrt(mu / r0**3))
        coef = np.array([-2.0 * self._n0, 2.0 * self._n0, 0.0])
        coef.flags.writeable = False
        object.__setattr__(self, "_c0coef", coef)

    @property
    def mean_motion_rad_s(self) -> float:
        """n0 = sqrt(μ / r0³) [rad/s], the LVLH frame's rotation rate."""
        return self._n0

    @property
    def period_s(self) -> float:
        """Orbital period 2π / n0 of the chief [s]."""
        return 2.0 * math.pi / self._n0

    def c0(self) -> np.ndarray:
        """C0 = C / m (constant, skew-symmetric)."""
        n2 = 2.0 * self._n0
        return np.array([[0.0, -n2, 0.0], [n2, 0.0, 0.0], [0.0, 0.0, 0.0]])

    def g0(self, q) -> np.ndarray:
        """g0(q) = g(q) / m, shape (..., 3) (cancellation-free form, see class doc)."""
        return self._g0(self._vec(q, "q"))

    def _g0(self, q: np.ndarray) -> np.ndarray:
        r0 = self.r0_m
        x = q[..., 0]
        xr = x / r0
        rho2 = (q * q).sum(axis=-1) / (r0 * r0)
        L = np.log1p(2.0 * xr + rho2)  # log((r/r0)^2)
        em = np.expm1(-1.5 * L)  # (r0/r)^3 - 1
        g = q * em[..., None]
        g[..., 2] += q[..., 2]
        g[..., 0] = r0 * np.expm1(np.log1p(xr) - 1.5 * L) - x
        g *= self._n0sq
        return g

    def _c0y(self, y: np.ndarray) -> np.ndarray:
        # C0 y = [-2 n0 y_y, 2 n0 y_x, 0]
        return y.take(_PERM_C0, axis=-1) * self._c0coef

    def inertia(self, q, theta) -> np.ndarray:
        q = self._vec(q, "q")
        m = self._theta(theta)[..., 0]
        lead = np.broadcast_shapes(q.shape[:-1], m.shape)
        return np.broadcast_to(m, lead)[..., None, None] * np.eye(3)

    def coriolis(self, q, qd, theta) -> np.ndarray:
        q = self._vec(q, "q")
        qd = self._vec(qd, "qd")
        m = self._theta(theta)[..., 0]
        lead = np.broadcast_shapes(q.shape[:-1], qd.shape[:-1], m.shape)
        return np.broadcast_to(m, lead)[..., None, None] * self.c0()

    def gravity(self, q, theta) -> np.ndarray:
        q = self._vec(q, "q")
        t = self._theta(theta)
        return self._g0(q) * t[..., 0:1]

    def inertia_dot(self, q, qd, theta) -> np.ndarray:
        q = self._vec(q, "q")
        qd = self._vec(qd, "qd")
        t = self._theta(theta)
        return np.zeros(_lead(q, qd, t) + (3, 3))

    def _g0_point(self, q) -> tuple[float, float, float]:
        """g0 at one point, plain floats: the same expression as ``_g0``, term by term
        (tests/test_models.py holds the two to within a few ulp)."""
        r0 = self.r0_m
        x, y, z = q
        xr = x / r0
        rho2 = (x * x + y * y + z * z) / (r0 * r0)
        L = math.log1p(2.0 * xr + rho2)
        em = math.expm1(-1.5 * L)
        n0sq = self._n0sq
        return ((r0 * math.expm1(math.log1p(xr) - 1.5 * L) - x) * n0sq, y * em * n0sq, (z * em + z) * n0sq)

    def regressor_point(self, q, qd, x, y) -> list[list[float]]:
        # Y = x + C0 y + g0(q),  C0 y = [-2 n0 y_y, 2 n0 y_x, 0]
        g0 = self._g0_point(q)
        n2 = 2.0 * self._n0
        return [[x[0] + -n2 * y[1] + g0[0]], [x[1] + n2 * y[0] + g0[1]], [x[2] + 0.0 * y[2] + g0[2]]]

    def acceleration(self, q, qd, u, theta) -> np.ndarray:
        q = self._vec(q, "q")
        qd = self._vec(qd, "qd")
        u = self._vec(u, "u")
        t = self._theta(theta)
        return u / t[..., 0:1] - self._c0y(qd) - self._g0(q)


@dataclass(frozen=True)
class _PointMass(LagrangeModel):
    """What the point-mass models share: p = ``dof``, M = m I with θ[0] = m, g = 0."""

    dof: int = 3

    def __post_init__(self) -> None:
        object.__setattr__(self, "dof", _non_negative_int(type(self).__name__, "dof", self.dof, 1))

    def inertia(self, q, theta) -> np.ndarray:
        q = self._vec(q, "q")
        m = self._theta(theta)[..., 0]
        lead = np.broadcast_shapes(q.shape[:-1], m.shape)
        return np.broadcast_to(m, lead)[..., None, None] * np.eye(self.dof)

    def gravity(self, q, theta) -> np.ndarray:
        q = self._vec(q, "q")
        t = self._theta(theta)
        return np.zeros(_lead(q, t) + (self.dof,))

    def inertia_dot(self, q, qd, theta) -> np.ndarray:
        """Ṁ = 0 (M = m I is constant)."""
        q = self._vec(q, "q")
        qd = self._vec(qd, "qd")
        t = self._theta(theta)
        return np.zeros(_lead(q, qd, t) + (self.dof, self.dof))


# ---------------------------------------------------------------------------------
# Double integrator
# ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class DoubleIntegrator(_PointMass):
    """Point mass in R^p: M = m I, C = 0, g = 0; θ = [m]; Y(q, q̇, x, y) = x (p × 1).

    P1, P2 (Ṁ − 2C = 0), P3 hold globally.
    """

    name: ClassVar[str] = "double_integrator"
    n_params: ClassVar[int] = 1
    param_names: ClassVar[tuple[str, ...]] = ("mass_kg",)
    satisfies_p2: ClassVar[bool] = True

    def coriolis(self, q, qd, theta) -> np.ndarray:
        q = self._vec(q, "q")
        qd = self._vec(qd, "qd")
        t = self._theta(theta)
        return np.zeros(_lead(q, qd, t) + (self.dof, self.dof))

    def regressor_point(self, q, qd, x, y) -> list[list[float]]:
        return [[float(xc)] for xc in x]

    def acceleration(self, q, qd, u, theta) -> np.ndarray:
        q = self._vec(q, "q")
        qd = self._vec(qd, "qd")
        u = self._vec(u, "u")
        t = self._theta(theta)
        return _fit(u / t[..., 0:1], _lead(q, qd, u, t), 1)


# ---------------------------------------------------------------------------------
# Damped point mass
# ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class DampedPointMass(_PointMass):
    """Point mass with viscous damping in R^p: M = m I, C = c I, g = 0; θ = [m, c].

    The damping force c q̇ enters through the C y slot, so Y(q, q̇, x, y) = [x, y]
    (p × 2) and (P3) holds.  P2 does NOT hold: Ṁ − 2C = −2c I is symmetric, not
    skew-symmetric (``satisfies_p2`` is False); the paper's proofs use P2, so this model
    is for testing what happens outside the theorems' assumptions.
    """

    name: ClassVar[str] = "damped_point_mass"
    n_params: ClassVar[int] = 2
    param_names: ClassVar[tuple[str, ...]] = ("mass_kg", "damping_N_s_per_m")
    satisfies_p2: ClassVar[bool] = False

    def coriolis(self, q, qd, theta) -> np.ndarray:
        q = self._vec(q, "q")
        qd = self._vec(qd, "qd")
        c = self._theta(theta)[..., 1]
        lead = np.broadcast_shapes(q.shape[:-1], qd.shape[:-1], c.shape)
        return np.broadcast_to(c, lead)[..., None, None] * np.eye(self.dof)

    def regressor_point(self, q, qd, x, y) -> list[list[float]]:
        return [[float(xc), float(yc)] for xc, yc in zip(x, y)]

    def acceleration(self, q, qd, u, theta) -> np.ndarray:
        q = self._vec(q, "q")
        qd = self._vec(qd, "qd")
        u = self._vec(u, "u")
        t = self._theta(theta)
        return _fit((u - t[..., 1:2] * qd) / t[..., 0:1], _lead(q, qd, u, t), 1)


# ---------------------------------------------------------------------------------
# Planar two-link arm (SPEC: "Other Lagrange models (a double integrator, a two-link
# arm) must fit the same interface")
# ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class TwoLinkArm(LagrangeModel):
    """Planar two-link revolute arm in a vertical plane (q1 from the horizontal, q2
    relative; gravity along −vertical), in the standard base parameters θ ∈ R^5:

        θ1 = m1 lc1² + m2 (l1² + lc2²) + I1 + I2    θ2 = m2 lc2² + I2    θ3 = m2 l1 lc2
        θ4 = (m1 lc1 + m2 l1) g                     θ5 = m2 lc2 g

        M = [[θ1 + 2θ3 c2, θ2 + θ3 c2], [θ2 + θ3 c2, θ2]]
        C = θ3 s2 [[−q̇2, −(q̇1 + q̇2)], [q̇1, 0]]       (Christoffel symbols)
        g = [θ4 c1 + θ5 c12, θ5 c12]

    (c1 = cos q1, c2 = cos q2, s2 = sin q2, c12 = cos(q1 + q2)).  P1 holds for physical
    parameters (``theta_from_physical``), P2 holds (Ṁ − 2C = θ3 s2 (2q̇1 + q̇2) J,
    J = [[0, 1], [−1, 0]]), P3 holds with the regressor below.
    """

    name: ClassVar[str] = "two_link_arm"
    dof = 2  # class-level here (the base class allows a field)
    n_params: ClassVar[int] = 5
    param_names: ClassVar[tuple[str, ...]] = (
        "theta1_kg_m2",
        "theta2_kg_m2",
        "theta3_kg_m2",
        "theta4_N_m",
        "theta5_N_m",
    )
    satisfies_p2: ClassVar[bool] = True

    @staticmethod
    def theta_from_physical(
        m1: float, m2: float, l1: float, lc1: float, lc2: float, I1: float, I2: float,
        g: float = 9.81,
    ) -> np.ndarray:
        """θ from link masses [kg], length l1, centre-of-mass distances lc1, lc2 [m],
        centroidal inertias I1, I2 [kg m²] and gravity g [m/s²]."""
        return np.array([
            m1 * lc1**2 + m2 * (l1**2 + lc2**2) + I1 + I2,
            m2 * lc2**2 + I2,
            m2 * l1 * lc2,
            (m1 * lc1 + m2 * l1) * g,
            m2 * lc2 * g,
        ])

    def inertia(self, q, theta) -> np.ndarray:
        q = self._vec(q, "q")
        t = self._theta(theta)
        c2 = np.cos(q[..., 1])
        t1, t2, t3 = t[..., 0], t[..., 1], t[..., 2]
        M = np.empty(np.broadcast_shapes(c2.shape, t1.shape) + (2, 2))
        M[..., 0, 0] = t1 + 2.0 * t3 * c2
        M[..., 0, 1] = M[..., 1, 0] = t2 + t3 * c2
        M[..., 1, 1] = t2
        return M

    def coriolis(self, q, qd, theta) -> np.ndarray:
        q = self._vec(q, "q")
        qd = self._vec(qd, "qd")
        t = self._theta(theta)
        h = t[..., 2] * np.sin(q[..., 1])
        C = np.zeros(_lead(q, qd, t) + (2, 2))
        C[..., 0, 0] = -h * qd[..., 1]
        C[..., 0, 1] = -h * (qd[..., 0] + qd[..., 1])
        C[..., 1, 0] = h * qd[..., 0]
        return C

    def gravity(self, q, theta) -> np.ndarray:
        q = self._vec(q, "q")
        t = self._theta(theta)
        c12 = np.cos(q[..., 0] + q[..., 1])
        g = np.empty(_lead(q, t) + (2,))
        g[..., 1] = t[..., 4] * c12
        g[..., 0] = t[..., 3] * np.cos(q[..., 0]) + g[..., 1]
        return g

    def inertia_dot(self, q, qd, theta) -> np.ndarray:
        q = self._vec(q, "q")
        qd = self._vec(qd, "qd")
        t = self._theta(theta)
        d = -t[..., 2] * np.sin(q[..., 1]) * qd[..., 1]  # d/dt (θ3 c2)
        Md = np.zeros(_lead(q, qd, t) + (2, 2))
        Md[..., 0, 0] = 2.0 * d
        Md[..., 0, 1] = Md[..., 1, 0] = d
        return Md

    def regressor_point(self, q, qd, x, y) -> list[list[float]]:
        q1, q2 = q
        qd1, qd2 = qd
        x1, x2 = x
        y1, y2 = y
        c2, s2 = math.cos(q2), math.sin(q2)
        c12 = math.cos(q1 + q2)
        return [
            [x1, x2, c2 * (2.0 * x1 + x2) - s2 * (qd2 * y1 + (qd1 + qd2) * y2), math.cos(q1), c12],
            [0.0, x1 + x2, c2 * x1 + s2 * qd1 * y1, 0.0, c12],
        ]

    def acceleration(self, q, qd, u, theta) -> np.ndarray:
        q = self._vec(q, "q")
        qd = self._vec(qd, "qd")
        u = self._vec(u, "u")
        t = self._theta(theta)
        t1, t2, t3, t4, t5 = (t[..., k] for k in range(5))
        q1, q2 = q[..., 0], q[..., 1]
        qd1, qd2 = qd[..., 0], qd[..., 1]
        c2, s2 = np.cos(q2), np.sin(q2)
        c12 = np.cos(q1 + q2)
        h = t3 * s2
        # right-hand side u − C q̇ − g
        b1 = u[..., 0] + h * (qd2 * qd1 + (qd1 + qd2) * qd2) - t4 * np.cos(q1) - t5 * c12
        b2 = u[..., 1] - h * qd1 * qd1 - t5 * c12
        m11 = t1 + 2.0 * t3 * c2
        m12 = t2 + t3 * c2
        det = m11 * t2 - m12 * m12
        out = np.empty(_lead(q, qd, u, t) + (2,))
        out[..., 0] = (t2 * b1 - m12 * b2) / det
        out[..., 1] = (m11 * b2 - m12 * b1) / det
        return out


MODEL_KINDS: dict[str, type] = {
    cls.name: cls
    for cls in (LVLHSpacecraft, DoubleIntegrator, DampedPointMass, TwoLinkArm)
}
"""kind string → model class (the scenario's ``model.kind``)."""


def make_model(kind: str, **params) -> LagrangeModel:
    """Build the model ``kind`` with constructor ``params``.

    Raises ValueError naming an unknown kind, an unknown parameter, or a parameter
    whose value is invalid.
    """
    try:
        cls = MODEL_KINDS[kind]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown model kind {kind!r}; known kinds: {', '.join(sorted(MODEL_KINDS))}"
        ) from None
    accepted = [f.name for f in fields(cls) if f.init]
    for key in params:
        if key not in accepted:
            raise ValueError(
                f"model {kind!r} has no parameter {key!r}; accepted: "
                f"{', '.join(accepted) if accepted else '(none)'}"
            )
    return cls(**params)
