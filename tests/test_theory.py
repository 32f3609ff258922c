"""The closed forms themselves: normalisation, limits, and independent Monte Carlo."""

import numpy as np
import pytest
from scipy import integrate

from siloflow import theory


def test_void_density_is_normalised_with_and_without_walls():
    x = np.linspace(-60, 60, 24001)
    for walls in (None, 10.0):
        eta = theory.void_density(x, 30.0, b=0.5, sources=[-1.0, 0.0, 1.0], walls=walls)
        lo, hi = (-60, 60) if walls is None else (-walls, walls)
        keep = (x >= lo) & (x <= hi)
        assert integrate.trapezoid(eta[keep], x[keep]) == pytest.approx(1.0, abs=1e-6)
    # Point orifice: the variance is 2 b z (docs/physics.md §2, corrected sign of Eq. 2.1).
    eta = theory.void_density(x, 20.0, b=0.25)
    assert integrate.trapezoid(eta * x * x, x) == pytest.approx(2 * 0.25 * 20.0, rel=1e-6)


def test_reflecting_walls_make_a_flat_profile_high_up():
    x = np.linspace(-5, 5, 11)
    eta = theory.void_density(x, 500.0, b=1.0, walls=5.0)
    np.testing.assert_allclose(eta, 0.1, rtol=1e-6)


def test_lattice_orifice_sites():
    np.testing.assert_array_equal(theory.lattice_orifice_sites(1.0), [0.0])
    np.testing.assert_array_equal(theory.lattice_orifice_sites(5.333), [-2.0, -1.0, 0.0, 1.0, 2.0])


def test_tracer_variance_shape_and_lattice_limit():
    z0, b = 10.0, 0.3
    z = np.linspace(0, z0, 101)
    var = theory.tracer_variance(z, z0, b)
    assert var[0] == 0 and var[-1] == 0
    assert var.max() == pytest.approx(b * z0 / 2) and z[np.argmax(var)] == pytest.approx(z0 / 2)
    assert theory.tracer_mean(2.0, z0, 5.0) == pytest.approx(1.0)
    # The lattice bridge tends to the continuum as n0 grows with x0/z0 -> 0.
    h = theory.LATTICE_H
    for n0, tol in ((100, 0.02), (10_000, 2e-4)):
        zz = np.array([0.3, 0.5, 0.8]) * n0 * h
        ratio = theory.tracer_variance_lattice(zz, n0 * h, 0.0) / theory.tracer_variance(zz, n0 * h, theory.lattice_b())
        np.testing.assert_allclose(ratio, 1.0, atol=tol)


def test_lattice_bridge_against_direct_enumeration():
    # Random +-1 walks of n0 steps conditioned on their end point m0: exact hypergeometric variance.
    rng = np.random.default_rng(0)
    n0, m0, n = 12, 4, 5
    walks = rng.choice([-1, 1], size=(400_000, n0))
    ends = walks.sum(axis=1)
    cond = walks[ends == m0]
    pos = cond[:, :n].sum(axis=1) * theory.LATTICE_DX
    want = theory.tracer_variance_lattice(n * theory.LATTICE_H, n0 * theory.LATTICE_H, m0 * theory.LATTICE_DX)
    se = want * np.sqrt(2.0 / len(pos))
    assert abs(pos.var() - want) < 4 * se


@pytest.mark.parametrize("dimension", [2, 3])
def test_spot_correlation_is_the_overlap_of_two_spots(dimension):
    # C(r) is the fraction of one spot-sized region (disk or sphere of radius R) that also
    # lies within R of a point a distance r away: estimate it by Monte Carlo.
    rng = np.random.default_rng(dimension)
    R = 2.5
    pts = rng.uniform(-R, R, size=(400_000, dimension))
    pts = pts[(pts**2).sum(axis=1) < R * R]
    for r in (0.0, 1.0, 2.5, 4.0, 4.9, 5.5):
        shift = np.zeros(dimension)
        shift[0] = r
        frac = np.mean(((pts - shift) ** 2).sum(axis=1) < R * R)
        se = np.sqrt(frac * (1 - frac) / len(pts)) + 1e-12
        assert abs(theory.spot_correlation(r, R, dimension) - frac) < 4 * se + 1e-9, r
    assert theory.spot_correlation(0.0, R, dimension) == pytest.approx(1.0)
    assert theory.spot_correlation(2 * R, R, dimension) == 0.0
