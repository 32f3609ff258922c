"""VelocityProfile on synthetic trajectories with known answers; its bins fitted to each
trajectory's own box, and a bed at rest without a variance to show (nor a b_p), saying why."""

import numpy as np
import pytest
from scipy.special import erf

from siloflow.analysis import VelocityProfile, compute_all
from siloflow.io.trajectory import Frame
from analysis_synthetic import falling


def gaussian_flow_frames(n_frames, variance, dimension, with_velocities, seed=0, n=20_000):
    """Particles at random places whose downward speed is a Gaussian of x with given variance,
    plus noise; optionally as stored velocities, otherwise as displacements between frames.

    Every frame redraws each particle's x (and y): each sample then sees fresh positions, as in a
    well-mixed flow, so the frame blocks' errors hold all the scatter. With x frozen, the few
    particles in a bin would fix its mean speed for the whole run, an error the blocks cannot
    see (at 3 d bins it made mean_x scatter three times its error bar). Heights persist, so the
    displacements between frames are the speeds. Yields the frames one by one."""
    rng = np.random.default_rng(seed)
    box = np.array([[-20.0, 20.0]] + ([[-3.0, 3.0]] if dimension == 3 else []) + [[0.0, 40.0]])
    pos = rng.uniform(box[:, 0], box[:, 1], size=(n, dimension))
    ids = np.arange(n)
    species = np.zeros(n, dtype=np.int32)
    dt = 0.5

    def speed(x):
        return 2.0 * np.exp(-x * x / (2 * variance))

    for k in range(n_frames):
        pos[:, :-1] = rng.uniform(box[:-1, 0], box[:-1, 1], size=(n, dimension - 1))
        vel = np.zeros_like(pos)
        vel[:, -1] = -(speed(pos[:, 0]) + rng.normal(0, 0.2, n))
        frame_pos = pos.copy()
        frame_pos[rng.random(n) < 0.01] = np.nan  # some particles have left
        yield Frame(k, k * dt, frame_pos, ids, species, box, vel if with_velocities else None)
        if not with_velocities:
            pos = pos + vel * dt
            pos[:, -1] = np.mod(pos[:, -1], 40.0)  # keep the slab populated


def gaussian_bin_means(edges, variance):
    """Mean over each bin of the prescribed speed 2 exp(-x^2 / (2 variance))."""
    s = np.sqrt(2 * variance)
    return np.sqrt(2 * np.pi * variance) * np.diff(erf(edges / s)) / np.diff(edges)


@pytest.mark.parametrize("with_velocities", [True, False])
@pytest.mark.parametrize("dimension", [2, 3])
def test_recovers_a_prescribed_gaussian_profile(with_velocities, dimension):
    """The profile's second moment is the Gaussian's variance plus Sheppard's w^2/12 for bins
    of width w (bin means of a Gaussian put at the bin centres; the next terms go as
    exp(-2 pi^2 var / w^2), < 1e-8 d^2 here, and cutting the bins at ±15 d = ±5 sigma takes
    1.3e-4 d^2 off: the erf-exact binned moment is within 2e-4 d^2 of var + w^2/12).

    Statistics: the variance is sum v_i (x_i - m)^2 / sum v_i, so each bin's noise (0.2 d/tau
    per sample) enters with weight ((x_i - m)^2 - var) / sum v, largest in the empty tails:
    sigma ~ 0.2 L sqrt(<(x^2 - var)^2>_L) / (15.0 sqrt(N)) over a span L = 30 d holding N
    samples, whatever w. Here N = 4.5e5 per 10 d slab (40,000 particles x 60 frames, a quarter
    of them in each slab, three quarters of those within ±15 d): sigma = 0.055 d^2, 0.6 % of 9.
    The 30 blocks of two frames estimate it to ~13 %, and match the spread over seeds (rms pull
    1.0 over seeds 0-5). Bounds are 4 of those sigmas (P(|t_29| > 4) = 4e-4), no added slack.

    Sensitivity: at w = 0.5 d the correction, 0.021 d^2, is 0.4 sigma, which these samples
    cannot resolve (it would take a hundred times more): the fine bins pin the variance to
    4 sigma = 2.5 %. At w = 3 d it is 0.75 d^2, about 14 sigma: the test requires it to exceed
    8 sigma, so that no profile can pass against both var + w^2/12 and the uncorrected var, and
    checks that the uncorrected value fails."""
    variance = 9.0
    fine, coarse = (VelocityProfile([10.0, 30.0], thickness=10.0, bin_width=w, x_range=(-15.0, 15.0), blocks=30)
                    for w in (0.5, 3.0))
    compute_all([fine, coarse], gaussian_flow_frames(60, variance, dimension, with_velocities, n=40_000))
    for vp in (fine, coarse):
        want = variance + vp.bin_width**2 / 12
        assert np.all(vp.variance_err < 0.01 * variance), vp.variance_err
        assert np.all(np.abs(vp.variance - want) < 4 * vp.variance_err), (vp.bin_width, vp.variance, vp.variance_err)
        assert np.all(np.abs(vp.mean_x) < 4 * vp.mean_x_err), (vp.bin_width, vp.mean_x, vp.mean_x_err)
    sheppard = coarse.bin_width**2 / 12
    assert np.all(sheppard > 8 * coarse.variance_err), coarse.variance_err
    assert np.all(np.abs(coarse.variance - variance) > 4 * coarse.variance_err)
    # The peak: mean speed over the four 0.5 d bins within 1 d of the axis, against the
    # Gaussian's own bin means; the bins hold different samples, so their errors add in quadrature.
    centre = np.abs(fine.x) < 1
    want = gaussian_bin_means(fine.edges, variance)[centre].mean()
    err = np.sqrt((fine.v_down_err[:, centre] ** 2).sum(axis=1)) / centre.sum()
    assert np.all(err < 0.005 * want), err
    assert np.all(np.abs(fine.v_down[:, centre].mean(axis=1) - want) < 4 * err), (fine.v_down[:, centre], want, err)


def test_y_slice_and_empty_window():
    frames = list(gaussian_flow_frames(6, 4.0, 3, True))
    vp = VelocityProfile([10.0], y_range=(-1.0, 1.0)).compute(frames)
    assert vp.counts.sum() > 0
    with pytest.raises(ValueError, match="no frame interval"):
        VelocityProfile([10.0], start=100.0).compute(frames)


def test_single_frame_without_velocities_has_no_interval():
    frames = gaussian_flow_frames(1, 4.0, 2, False)
    with pytest.raises(ValueError):
        VelocityProfile([10.0]).compute(frames)


def test_profile_bins_do_not_depend_on_an_earlier_compute():
    # compute() fits the bin width to the box (1.4 d: one bin) without keeping it: a later
    # compute() on another trajectory starting from that would give 14 bins of 1.43 d over 20 d.
    a = falling()
    for f in a:
        f.box = np.array([[-0.7, 0.7], [0.0, 40.0]])
    b = falling(seed=5)
    reused = VelocityProfile([20.0], bin_width=1.0).compute(a).compute(b)
    fresh = VelocityProfile([20.0], bin_width=1.0).compute(b)
    np.testing.assert_array_equal(reused.x, fresh.x)
    np.testing.assert_allclose(reused.v_down, fresh.v_down)
    assert fresh.bin_width == 1.0 and len(fresh.x) == 20


def test_a_bed_at_rest_has_no_profile_variance_and_an_unflowed_window_says_why():
    """A bed at rest has no profile variance to print or plot (a zero flux's noise reads like
    "var -242 d²"), and its diffusion's b_p = null comes with the reason."""
    import numpy as np

    from siloflow.analysis import Diffusion, VelocityProfile, compute_all
    from siloflow.io.trajectory import Frame
    from siloflow.plot.analyses import _var_text

    rng = np.random.default_rng(3)
    n, box = 4000, np.array([[-10.0, 10.0], [0.0, 30.0]])
    pos = rng.uniform(box[:, 0], box[:, 1], (n, 2))
    frames = []
    for k in range(12):
        vel = rng.normal(0.0, 1e-3, (n, 2))                  # jiggling, no flow
        frames.append(Frame(k, 0.5 * k, pos + 1e-4 * rng.normal(size=pos.shape), np.arange(n),
                            np.zeros(n, np.int32), box, vel))
    vp, dif = VelocityProfile([5.0, 15.0], thickness=2.0), Diffusion(window=(10.0, 20.0))
    compute_all([vp, dif], frames)
    assert np.all(np.isnan(vp.variance)) and not vp.flowing.any()
    assert _var_text(vp.variance[0]) == "var n/a: no clear flow"
    assert np.isnan(dif.b_p) and dif.b_p_why.startswith("no bin of distance dropped holds")
