"""Potentials: gradients against finite differences of the values, and the paper's
formulas (§III-A, §IV; zflock/core/potentials.py) as written."""
import math

import numpy as np
import pytest

from zflock.core.potentials import PaperPotential, PotentialError, SmoothPotential

POTS = [PaperPotential(), SmoothPotential()]


@pytest.mark.parametrize("pot", POTS, ids=lambda p: p.kind)
@pytest.mark.parametrize("initial", [False, True])
def test_dvdd_matches_finite_difference_of_value(pot, initial):
    # avoid the far family's jump at d = R and the barrier's pole
    d = np.concatenate([np.linspace(5.0, 79.0, 40), np.linspace(81.0, 199.0, 60)])
    h = 1e-5
    fd = (pot.value(d + h, initial) - pot.value(d - h, initial)) / (2 * h)
    np.testing.assert_allclose(pot.dvdd(d, initial), fd, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("pot", POTS, ids=lambda p: p.kind)
@pytest.mark.parametrize("initial", [False, True])
def test_gradient_matches_finite_difference_in_q(pot, initial):
    rng = np.random.default_rng(3)
    for _ in range(20):
        rel = rng.normal(size=3)
        rel *= rng.uniform(10, 190) / np.linalg.norm(rel)
        g = pot.gradient(rel, initial)
        fd = np.empty(3)
        for c in range(3):
            e = np.zeros(3)
            e[c] = 1e-5
            fd[c] = (pot.value(np.linalg.norm(rel + e), initial) - pot.value(np.linalg.norm(rel - e), initial)) / 2e-5
        np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-9)


def test_paper_gradient_formulas_as_written():
    pot = PaperPotential()
    rng = np.random.default_rng(0)
    for d in [10.0, 50.0, 80.0, 95.0, 150.0, 199.0, 199.999, 230.0]:
        rel = rng.normal(size=3)
        rel *= d / np.linalg.norm(rel)
        if d > 200:
            far = np.zeros(3)
        elif d > 80:
            far = rel * math.cos(0.1 * math.pi * (d - 80)) / (250 * d)
        else:
            far = rel * (d - 80) / (250 * d**2)
        np.testing.assert_allclose(pot.gradient(rel, False), far, rtol=1e-12, atol=1e-15)
        if d < 200:
            barrier = rel * (d - 80) / (25 * d * (d - 200) ** 2) if d > 80 else rel * (d - 80) / (250 * d**2)
            # near the pole (d → R) the value is ill-conditioned in d: relative 1e-9
            np.testing.assert_allclose(pot.gradient(rel, True), barrier, rtol=1e-9, atol=1e-15)


def test_far_family_jumps_at_R_and_smooth_does_not():
    eps = 1e-9
    paper, smooth = PaperPotential(), SmoothPotential()
    assert paper.dvdd(200.0 - eps, False) == pytest.approx(1 / 250)
    assert paper.dvdd(200.0 + eps, False) == 0.0
    assert abs(smooth.dvdd(200.0 - 1e-3, False)) < 1e-9
    # the smooth far family has a unique minimum at d̄
    d = np.linspace(1, 199.9, 4000)
    v = smooth.value(d, False)
    assert abs(d[np.argmin(v)] - 80.0) < 0.1 and v.min() >= -1e-12


@pytest.mark.parametrize("pot", POTS, ids=lambda p: p.kind)
def test_barrier_and_collision_blow_up(pot):
    assert pot.value(200.0 - 1e-6, True) > 1e3 * pot.value(150.0, True)
    assert np.isinf(pot.value(200.0, True))
    for initial in (False, True):
        assert pot.value(1e-6, initial) > pot.value(1.0, initial) > pot.value(80.0, initial)
        assert pot.value(80.0, initial) == pytest.approx(0.0, abs=1e-12)


def test_bad_parameters_name_the_field():
    with pytest.raises(PotentialError, match="d_bar_m"):
        PaperPotential(d_bar_m=250.0)
    with pytest.raises(PotentialError, match="k_far"):
        SmoothPotential(k_far=-1.0)
