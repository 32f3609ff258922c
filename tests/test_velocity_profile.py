"""VelocityProfile on synthetic trajectories with known answers."""

import numpy as np
import pytest

from siloflow.analysis import VelocityProfile
from siloflow.io.trajectory import Frame


def gaussian_flow_frames(n_frames, variance, dimension, with_velocities, seed=0, n=20_000):
    """Particles at random places whose downward speed is a Gaussian of x with given variance,
    plus noise; optionally as stored velocities, otherwise as displacements between frames."""
    rng = np.random.default_rng(seed)
    box = np.array([[-20.0, 20.0]] + ([[-3.0, 3.0]] if dimension == 3 else []) + [[0.0, 40.0]])
    pos = rng.uniform(box[:, 0], box[:, 1], size=(n, dimension))
    ids = np.arange(n)
    species = np.zeros(n, dtype=np.int32)
    dt = 0.5

    def speed(x):
        return 2.0 * np.exp(-x * x / (2 * variance))

    frames = []
    for k in range(n_frames):
        vel = np.zeros_like(pos)
        vel[:, -1] = -(speed(pos[:, 0]) + rng.normal(0, 0.2, n))
        frame_pos = pos.copy()
        frame_pos[rng.random(n) < 0.01] = np.nan  # some particles have left
        frames.append(Frame(k, k * dt, frame_pos, ids, species, box, vel if with_velocities else None))
        if not with_velocities:
            pos = pos + vel * dt
            pos[:, -1] = np.mod(pos[:, -1], 40.0)  # keep the slab populated
    return frames


@pytest.mark.parametrize("with_velocities", [True, False])
@pytest.mark.parametrize("dimension", [2, 3])
def test_recovers_a_prescribed_gaussian_profile(with_velocities, dimension):
    variance = 9.0
    frames = gaussian_flow_frames(40, variance, dimension, with_velocities)
    vp = VelocityProfile([10.0, 30.0], thickness=4.0, bin_width=0.5).compute(frames)
    # Binning a Gaussian in 0.5 d bins adds w^2/12 to its second moment (Sheppard).
    want = variance + 0.5**2 / 12
    for k in range(2):
        assert abs(vp.variance[k] - want) < 4 * vp.variance_err[k] + 0.02 * want
        assert abs(vp.mean_x[k]) < 4 * vp.mean_x_err[k] + 0.05
    centre = np.abs(vp.x) < 1
    assert vp.v_down[:, centre].mean() == pytest.approx(2.0 * np.exp(-0.25**2 / 18), rel=0.05)


def test_y_slice_and_empty_window():
    frames = gaussian_flow_frames(6, 4.0, 3, True)
    vp = VelocityProfile([10.0], y_range=(-1.0, 1.0)).compute(frames)
    assert vp.counts.sum() > 0
    with pytest.raises(ValueError, match="no frame interval"):
        VelocityProfile([10.0], start=100.0).compute(frames)


def test_single_frame_without_velocities_has_no_interval():
    frames = gaussian_flow_frames(1, 4.0, 2, False)
    with pytest.raises(ValueError):
        VelocityProfile([10.0]).compute(frames)
