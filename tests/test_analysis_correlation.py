"""VelocityCorrelation on velocity fields whose C(r) is known exactly.

The synthetic field is a sum of independent random kicks from Poisson-placed balls of radius R
(analysis_synthetic.spot_field): the covariance of two particles' velocities is proportional to
the overlap of the balls around them, so C(r) is the spot-model formula of docs/physics.md §3 in the
positions' dimension. Every frame is independent, so block errors (one frame per block) are
honest standard errors, and the bounds are 4 of them. Subtracting a mean field the
correlation computes itself takes two passes over the frames, so a one-shot iterator is refused.
"""

import numpy as np
import pytest

from siloflow import theory
from siloflow.analysis import MeanField, VelocityCorrelation
from siloflow.analysis.checks import ParameterError
from analysis_synthetic import box_of, falling, frame, spot_field

R = 2.5
CENTRE = (0.0, 30.0)


def bin_theory(vc, dimension):
    """Theory averaged over each r bin with the r^(dim-1) weight of pair distances."""
    out = []
    for lo, hi in zip(vc.edges[:-1], vc.edges[1:]):
        r = np.linspace(lo, hi, 41)[1:]
        w = r ** (dimension - 1)
        out.append(np.sum(w * theory.spot_correlation(r, R, dimension)) / w.sum())
    return np.array(out)


def spot_frames(dimension, n_frames, seed, mean_flow=None, density=None, half=10.0):
    rng = np.random.default_rng(seed)
    box = box_of(dimension)
    lo = np.array([CENTRE[0] - half] + ([-4.0] if dimension == 3 else []) + [CENTRE[1] - half])
    hi = np.array([CENTRE[0] + half] + ([4.0] if dimension == 3 else []) + [CENTRE[1] + half])
    spots = 6.0 / (np.pi * R * R if dimension == 2 else 4 / 3 * np.pi * R ** 3)
    density = density or (2.0 if dimension == 2 else 1.0)
    frames = []
    for k in range(n_frames):
        n = rng.poisson(density * np.prod(hi - lo))
        pos = rng.uniform(lo, hi, size=(n, dimension))
        vel = np.zeros_like(pos)
        vel[:, 0] = spot_field(pos, R, spots, rng, lo, hi)
        vel[:, -1] = rng.normal(size=n)
        if mean_flow is not None:
            vel += mean_flow(pos)
        frames.append(frame(k, float(k), pos, box, velocities=vel))
    return frames


def converging(pos):
    x, z = pos[:, 0], pos[:, -1]
    v = np.zeros_like(pos)
    v[:, 0] = -0.3 * x * (1 + 0.02 * z)
    v[:, -1] = -2.0 * np.exp(-x * x / 50.0)
    return v


def assert_matches_theory(vc, dimension):
    want = bin_theory(vc, dimension)
    ok = vc.pairs > 100
    assert ok.sum() >= 0.9 * len(vc.r)
    pull = (vc.C[ok] - want[ok]) / vc.C_err[ok]
    assert np.all(np.abs(pull) < 4.0), f"pulls {np.round(pull, 2)}"
    # The test has power: the error bars are small against the signal.
    assert np.nanmax(vc.C_err[ok]) < 0.06


@pytest.mark.parametrize("dimension", [2, 3])
def test_recovers_the_spot_correlation(dimension):
    frames = spot_frames(dimension, 40, seed=dimension)
    y = (-2.0, 2.0) if dimension == 3 else None
    vc = VelocityCorrelation(CENTRE, y_range=y, subtract="none", blocks=40).compute(frames)
    assert vc.n_samples == 40
    assert_matches_theory(vc, dimension)
    # Mean pair distance per bin: inside the bin, and for uniform points near the r^(dim-1)
    # weighted mean (edge effects of the square pull it down a little).
    ok = vc.pairs > 100
    inner = vc.edges[1:][ok] > 1.0
    lo, hi = vc.edges[:-1][ok], vc.edges[1:][ok]
    assert np.all((vc.r_mean[ok] >= lo) & (vc.r_mean[ok] < hi))
    want = (dimension / (dimension + 1)) * (hi ** (dimension + 1) - lo ** (dimension + 1)) / (hi ** dimension - lo ** dimension)
    assert np.all(np.abs(vc.r_mean[ok][inner] - want[inner]) < 0.01)
    # The spot radius fitted to C(r) is the one that made the field.
    # Fitted over r >= 1 d, amplitude free: both come back (A = 1 without rattling).
    fit = vc.fit_spot_radius(dimension)
    assert abs(fit.radius - R) < 4 * fit.radius_err and fit.radius_err < 0.1, fit
    assert abs(fit.amplitude - 1.0) < 4 * fit.amplitude_err and fit.amplitude_err < 0.05, fit
    # The fit with C(0) = 1 forced agrees here, where there is no rattling.
    forced = vc.fit_spot_radius(dimension, r_min=0.0, amplitude=False)
    assert abs(forced.radius - R) < 4 * forced.radius_err, forced


def test_subtracting_the_interpolated_mean_field():
    # A converging mean flow much larger than the fluctuations: without subtraction C(r) is
    # dominated by it; the mean field from an independent run removes it.
    frames = spot_frames(2, 40, seed=11, mean_flow=converging)
    field = MeanField().compute(spot_frames(2, 150, seed=12, mean_flow=converging))
    vc = VelocityCorrelation(CENTRE, mean_field=field, blocks=40).compute(frames)
    assert_matches_theory(vc, 2)
    raw = VelocityCorrelation(CENTRE, subtract="none", blocks=40).compute(frames)
    far = raw.r > 2 * R   # where the fluctuations are uncorrelated, the mean flow is not
    assert np.all(raw.C[far] > 4 * raw.C_err[far]) and raw.C[far].mean() > 0.05


def drifting_spot_frames(seed, rattle=False, converge=0.0, n_frames=41):
    """``n_frames`` frames 0.01 apart of 800 disks moved by a spot field while drifting down
    (and in towards x = 0 at ``converge`` times x); with ``rattle``, stored velocities of pure
    noise (uncorrelated) beside the positions."""
    rng = np.random.default_rng(seed)
    box = box_of(2)
    lo, hi = np.array([-10.0, 20.0]), np.array([10.0, 40.0])
    pos = rng.uniform(lo, hi, size=(800, 2))
    spots = 6.0 / (np.pi * R * R)
    frames, dt = [], 0.01
    for k in range(n_frames):
        vel = rng.normal(size=pos.shape) if rattle else None
        frames.append(frame(k, k * dt, pos.copy(), box, velocities=vel))
        u = spot_field(pos, R, spots, rng, lo, hi) - converge * pos[:, 0]
        pos = pos + dt * np.column_stack([u, -np.ones(len(u))])
    return frames


def test_displacements_between_frames_without_velocities():
    # Void and spot trajectories have no velocities: a sample is the displacement over an
    # interval divided by its length, at the interval's start.
    frames = drifting_spot_frames(5)
    vc = VelocityCorrelation(CENTRE, subtract="none", blocks=40).compute(frames)
    assert vc.n_samples == 40
    assert_matches_theory(vc, 2)


def test_empty_region_and_single_frame():
    frames = spot_frames(3, 1, seed=3)
    far = VelocityCorrelation((0.0, 500.0), subtract="none").compute(frames)
    assert np.all(np.isnan(far.C)) and np.all(far.pairs == 0)
    one = VelocityCorrelation(CENTRE, subtract="none").compute(frames)
    assert np.isfinite(one.C[one.pairs > 0]).all() and np.all(np.isnan(one.C_err))
    with pytest.raises(ValueError, match="no velocity sample"):
        VelocityCorrelation(CENTRE, subtract="none").compute([frame(0, 0.0, np.zeros((3, 2)), box_of(2))])


@pytest.mark.parametrize("dim", [2, 3])
def test_engine_pair_sums_match_a_plain_numpy_count(dim):
    """The engine's double loop against every pair by scipy.pdist, bins centred on multiples
    of the width (bin 0 is [0, w/2)); the k-d tree path (larger sets) against the same."""
    from scipy.spatial.distance import pdist

    from siloflow.analysis.base import centred_edges
    from siloflow.analysis.correlation import pair_sums

    rng = np.random.default_rng(dim)
    edges = centred_edges(8.0, 0.25)
    nb = len(edges) - 1
    for n in (900, 3500):                        # below and above the dense limit
        p = rng.uniform(0, 16, (n, dim))
        u = rng.normal(size=n)
        sums, counts = pair_sums(p, u, edges)
        r = pdist(p)
        i, j = np.triu_indices(n, 1)
        b = np.floor(r / 0.25 + 0.5).astype(int)
        keep = b < nb
        want = np.bincount(b[keep], minlength=nb)[:nb]
        assert np.array_equal(counts, want)
        np.testing.assert_allclose(sums[0], np.bincount(b[keep], weights=(u[i] * u[j])[keep], minlength=nb)[:nb],
                                   rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(sums[1], np.bincount(b[keep], weights=(0.5 * (u[i] ** 2 + u[j] ** 2))[keep],
                                                        minlength=nb)[:nb], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(sums[2], np.bincount(b[keep], weights=r[keep], minlength=nb)[:nb], rtol=1e-9)


def test_amplitude_fit_recovers_A_and_R_under_uncorrelated_rattling():
    """DEM-like velocities: the spot field plus independent per-particle noise ("rattling"),
    which adds to <u²> but not to <u(0) u(r)>, so C(r > 0) = A C_spot(r; R) with
    A = var_spot / (var_spot + var_noise). The amplitude fit over r >= 1 d recovers both; forcing
    C(0) = 1 instead pulls the radius far below R."""
    A = 0.3
    frames = spot_frames(3, 40, seed=21)
    var_spot = 6.0                        # Poisson count of covering spots (mean 6) x unit kicks
    rng = np.random.default_rng(22)
    for f in frames:
        f.velocities[:, 0] += rng.normal(0.0, np.sqrt(var_spot * (1 / A - 1)), len(f.ids))
    vc = VelocityCorrelation(CENTRE, y_range=(-2.0, 2.0), subtract="none", blocks=40).compute(frames)
    fit = vc.fit_spot_radius(3)
    assert abs(fit.radius - R) < 4 * fit.radius_err and fit.radius_err < 0.15 * R, fit
    assert abs(fit.amplitude - A) < 4 * fit.amplitude_err and fit.amplitude_err < 0.1 * A, fit
    forced = vc.fit_spot_radius(3, r_min=0.0, amplitude=False)
    assert forced.amplitude == 1.0
    assert forced.radius < 0.7 * R, forced      # the artefact: C(0) = 1 forces a narrow spot


def test_displacement_velocity_of_a_trajectory_with_stored_velocities():
    """Stored velocities that are pure rattling (no correlation), positions that move by a spot
    field: velocity="displacement" measures the displacements' C(r), the spot formula; the
    stored velocities give no correlation beyond contact."""
    frames = drifting_spot_frames(31, rattle=True)
    disp = VelocityCorrelation(CENTRE, subtract="none", blocks=40, velocity="displacement").compute(frames)
    assert disp.n_samples == 40
    assert_matches_theory(disp, 2)
    fit = disp.fit_spot_radius(2)
    assert abs(fit.amplitude - 1.0) < 4 * fit.amplitude_err and abs(fit.radius - R) < 4 * fit.radius_err, fit
    stored = VelocityCorrelation(CENTRE, subtract="none", blocks=40).compute(frames)
    assert stored.n_samples == 41
    ok = (stored.pairs > 100) & (stored.r >= 1.0)
    assert np.all(np.abs(stored.C[ok]) < 4 * stored.C_err[ok])
    with pytest.raises(ValueError, match="velocity"):
        VelocityCorrelation(CENTRE, velocity="instant")


def test_displacement_correlation_subtracts_the_mean_displacement_field():
    """DEM-like frames: stored velocities of pure rattling (mean zero), positions moved by a
    spot field plus a converging drift. C(r) of the displacements must subtract the mean field
    of the displacements: the stored velocities' mean (zero here; in a converging flow, not the
    mean over a snapshot interval) leaves the drift in, correlated at every distance."""
    frames = drifting_spot_frames(37, rattle=True, converge=0.3, n_frames=81)
    disp = VelocityCorrelation(CENTRE, velocity="displacement", cell=2.0, blocks=40).compute(frames)
    assert disp.mean_field.velocity_kind == "displacement"
    assert_matches_theory(disp, 2)
    stored_field = MeanField(cell=2.0).compute(frames)
    wrong = VelocityCorrelation(CENTRE, velocity="displacement", mean_field=stored_field, blocks=40).compute(frames)
    far = (wrong.r > 2 * R) & (wrong.pairs > 100)
    assert np.all(wrong.C[far] > 4 * wrong.C_err[far])
    with pytest.raises(ValueError, match="velocity"):
        MeanField(velocity="instant")


def test_field_subtraction_needs_two_passes_not_a_one_shot_iterator():
    traj = falling()
    with pytest.raises(ParameterError, match="one-shot iterator"):
        VelocityCorrelation((0.0, 20.0)).compute(iter(traj))
    # with the mean field given, one pass is enough, also from an iterator
    mf = MeanField().compute(traj)
    a = VelocityCorrelation((0.0, 20.0), mean_field=mf).compute(iter(traj))
    b = VelocityCorrelation((0.0, 20.0)).compute(traj)
    np.testing.assert_allclose(a.C, b.C, equal_nan=True)
