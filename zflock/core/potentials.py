"""Pairwise potentials V_ij(||q_i − q_j||) and their gradients ∂V_ij/∂q_i.

Paper §III-A (conditions i–iv) and §IV (the example).  d = ||q_i − q_j|| [m].
Which family a pair uses is fixed by the pair's distance at t = 0:

* ``initially_connected = False`` (||q_i(0) − q_j(0)|| ≥ R): a potential whose gradient
  vanishes for d ≥ R, so a pair that meets later only repels/attracts while in range;
* ``initially_connected = True`` (||q_i(0) − q_j(0)|| < R): a barrier, V → ∞ as d → R,
  which keeps the initial edge for all time (the proof of Theorem 1).

All families share ∂V/∂q_i = (q_i − q_j) · dV/dd / d and ∂V_ij/∂q_j = −∂V_ij/∂q_i.

``PaperPotential`` is the paper's example (§IV), with its constants as parameters
(d̄ = 80 m, R = 200 m, k_far = 1/250, k_bar = 1/25, wavenumber 0.1π rad/m):

    not initially connected:
        dV/dd = 0                                    d > R
              = k_far · cos(w (d − d̄))               d̄ < d ≤ R
              = k_far · (d − d̄) / d                  d ≤ d̄
    initially connected:
        dV/dd = k_bar · (d − d̄) / (d − R)²           d̄ < d < R
              = k_far · (d − d̄) / d                  d ≤ d̄

Implemented as written, including the jump of the first family's gradient at d = R and its
oscillation in (d̄, R).  Values are the antiderivatives, anchored so that V(d̄) = 0:

    d ≤ d̄:        V = k_far (d − d̄ − d̄ ln(d / d̄))                 (→ ∞ as d → 0)
    d̄ < d ≤ R:    V = k_far sin(w (d − d̄)) / w                       (far family)
    d > R:        V = k_far sin(w (R − d̄)) / w                       (far family, constant)
    d̄ < d < R:    V = k_bar (ln((R − d)/(R − d̄)) + (R − d̄)/(R − d) − 1)  (barrier)

``SmoothPotential`` is a C¹ alternative for comparison: one formula on (0, R),

    dV/dd = k (d − d̄)(R − d)² / (d (R − d̄)²)     d < R,      0 for d ≥ R (far family)

so the gradient and its derivative vanish at R (no jump when an edge appears), with the
paper's barrier for initially connected pairs.  V ≥ 0 with its unique minimum at d̄ for
both families of ``SmoothPotential``; the paper's far family has V(d̄) = 0 but (because of
the cosine) local minima every 2π/w in (d̄, R) — reported, not fixed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from zflock.errors import UsageError


class PotentialError(UsageError):
    """A potential's parameters are inconsistent (names the field and the value)."""


def _check_positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise PotentialError(f"potential.{name} must be a positive finite number, got {value!r}")


def _barrier_slope(d: float, d_bar: float, R: float, k_far: float, k_barrier: float) -> float:
    """dV/dd of the paper's barrier family (initially connected pairs) at one distance d."""
    e = d - d_bar
    if e <= 0.0:
        return k_far * e / d if d != 0.0 else -math.inf
    y = d - R
    return k_barrier * e / (y * y) if y < 0.0 else math.inf


@dataclass(frozen=True)
class PaperPotential:
    """The paper's example potentials (§IV).  Vectorised over d (any shape)."""

    d_bar_m: float = 80.0
    sensing_radius_m: float = 200.0
    k_far: float = 1.0 / 250.0
    k_barrier: float = 1.0 / 25.0
    wavenumber_rad_per_m: float = 0.1 * math.pi

    kind = "paper"

    def __post_init__(self) -> None:
        for name in ("d_bar_m", "sensing_radius_m", "k_far", "k_barrier", "wavenumber_rad_per_m"):
            _check_positive(name, getattr(self, name))
        if not self.d_bar_m < self.sensing_radius_m:
            raise PotentialError(
                f"potential.d_bar_m must be below the sensing radius {self.sensing_radius_m}, got {self.d_bar_m!r}"
            )

    # --- dV/dd -------------------------------------------------------------
    def slope(self, d: float, initially_connected: bool) -> float:
        """dV/dd at one distance d [m] (plain floats: the follower's per-round path)."""
        db = self.d_bar_m
        e = d - db
        if e <= 0.0:
            return self.k_far * e / d if d != 0.0 else -math.inf
        y = d - self.sensing_radius_m
        if initially_connected:
            return self.k_barrier * e / (y * y) if y < 0.0 else math.inf
        return self.k_far * math.cos(self.wavenumber_rad_per_m * e) if y <= 0.0 else 0.0

    def dvdd(self, d, initially_connected):
        """``slope`` over an array of distances (and flags, broadcast)."""
        return _map_slope(self, d, initially_connected)

    # --- V -----------------------------------------------------------------
    def value(self, d: np.ndarray, initially_connected: np.ndarray | bool) -> np.ndarray:
        d = np.asarray(d, dtype=float)
        ic = np.broadcast_to(np.asarray(initially_connected, dtype=bool), d.shape)
        db, R, kf, kb, w = self.d_bar_m, self.sensing_radius_m, self.k_far, self.k_barrier, self.wavenumber_rad_per_m
        with np.errstate(divide="ignore", invalid="ignore"):
            near = kf * (d - db - db * np.log(d / db))
            far = kf * np.sin(w * (np.minimum(d, R) - db)) / w
            # ∫_{d̄}^{d} (x − d̄)/(x − R)² dx with y = R − x:  ln(y0/y) + (R−d̄)(1/y0 − 1/y)·(−1)
            y = R - d
            y0 = R - db
            barrier = np.where(
                d < R, kb * (np.log(y / y0) + (R - db) / y - (R - db) / y0), np.inf
            )
        return np.where(d <= db, near, np.where(ic, barrier, far))

    def gradient(self, rel_q: np.ndarray, initially_connected: np.ndarray) -> np.ndarray:
        """∂V_ij/∂q_i for rel_q = q_i − q_j of shape (..., p)."""
        return _gradient(self, rel_q, initially_connected)


@dataclass(frozen=True)
class SmoothPotential:
    """A C¹ alternative to the paper's far family (see module docstring); the barrier
    family is the paper's, so initial edges are still kept."""

    d_bar_m: float = 80.0
    sensing_radius_m: float = 200.0
    k_far: float = 1.0 / 250.0
    k_barrier: float = 1.0 / 25.0

    kind = "smooth"

    def __post_init__(self) -> None:
        for name in ("d_bar_m", "sensing_radius_m", "k_far", "k_barrier"):
            _check_positive(name, getattr(self, name))
        if not self.d_bar_m < self.sensing_radius_m:
            raise PotentialError(
                f"potential.d_bar_m must be below the sensing radius {self.sensing_radius_m}, got {self.d_bar_m!r}"
            )

    def _barrier(self) -> PaperPotential:
        return PaperPotential(self.d_bar_m, self.sensing_radius_m, self.k_far, self.k_barrier)

    def _far_antiderivative(self, d: np.ndarray | float) -> np.ndarray | float:
        db, R = self.d_bar_m, self.sensing_radius_m
        # (d − d̄)(R − d)²/d = d² − (2R + d̄) d + (R² + 2R d̄) − d̄ R²/d
        return d**3 / 3 - (2 * R + db) * d**2 / 2 + (R**2 + 2 * R * db) * d - db * R**2 * np.log(d)

    def slope(self, d: float, initially_connected: bool) -> float:
        """dV/dd at one distance d [m] (plain floats: the follower's per-round path)."""
        if initially_connected:
            return _barrier_slope(d, self.d_bar_m, self.sensing_radius_m, self.k_far, self.k_barrier)
        R = self.sensing_radius_m
        if d >= R:
            return 0.0
        db = self.d_bar_m
        r, r0 = R - d, R - db  # squares as products (the compiled kernel's, bit for bit)
        return self.k_far * (d - db) * (r * r) / (d * (r0 * r0)) if d != 0.0 else -math.inf

    def dvdd(self, d, initially_connected):
        """``slope`` over an array of distances (and flags, broadcast)."""
        return _map_slope(self, d, initially_connected)

    def value(self, d: np.ndarray, initially_connected: np.ndarray | bool) -> np.ndarray:
        d = np.asarray(d, dtype=float)
        ic = np.broadcast_to(np.asarray(initially_connected, dtype=bool), d.shape)
        db, R, k = self.d_bar_m, self.sensing_radius_m, self.k_far
        scale = k / (R - db) ** 2
        with np.errstate(divide="ignore", invalid="ignore"):
            far = scale * (self._far_antiderivative(np.minimum(d, R)) - self._far_antiderivative(np.float64(db)))
        return np.where(ic, self._barrier().value(d, True), far)

    def gradient(self, rel_q: np.ndarray, initially_connected: np.ndarray) -> np.ndarray:
        return _gradient(self, rel_q, initially_connected)


def _map_slope(pot, d, initially_connected):
    d = np.asarray(d, dtype=float)
    ic = np.broadcast_to(np.asarray(initially_connected, dtype=bool), d.shape)
    out = np.empty(d.shape)
    for idx in np.ndindex(*d.shape):
        out[idx] = pot.slope(float(d[idx]), bool(ic[idx]))
    return out if out.ndim else float(out)


def _gradient(pot, rel_q: np.ndarray, initially_connected: np.ndarray) -> np.ndarray:
    """∂V_ij/∂q_i = rel_q · slope(d) / d, d = ||rel_q|| (batched over leading dims)."""
    rel_q = np.asarray(rel_q, dtype=float)
    d = np.sqrt((rel_q * rel_q).sum(axis=-1))
    return rel_q * (pot.dvdd(d, initially_connected) / d)[..., None]


Potential = PaperPotential | SmoothPotential
POTENTIAL_KINDS = {"paper": PaperPotential, "smooth": SmoothPotential}
