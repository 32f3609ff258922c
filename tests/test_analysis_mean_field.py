"""MeanField: exact on lattices, mirror folding, and a prescribed Gaussian flow within errors."""

import numpy as np
import pytest

from siloflow.analysis import MeanField
from analysis_synthetic import box_of, frame


def cell_centres(box, cell=1.0):
    axes = [np.arange(lo + cell / 2, hi, cell) for lo, hi in box]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(box))


@pytest.mark.parametrize("dimension", [2, 3])
def test_linear_field_is_interpolated_exactly(dimension):
    # Samples at the cell centres of a field linear in position: trilinear (bilinear)
    # interpolation reproduces it exactly everywhere between the outer centres.
    box = box_of(dimension, width=12.0, depth=6.0, height=10.0)
    pos = cell_centres(box)
    grad = np.array([[0.3, 0.0, -0.1], [0.0, 0.2, 0.05], [0.1, -0.4, 0.02]])[:dimension, :dimension]
    vel = 1.5 + pos @ grad.T
    mf = MeanField(mirror=False).compute([frame(0, 0.0, pos, box, velocities=vel)])
    rng = np.random.default_rng(0)
    pts = rng.uniform(box[:, 0] + 0.5, box[:, 1] - 0.5, size=(500, dimension))
    np.testing.assert_allclose(mf.at(pts), 1.5 + pts @ grad.T, atol=1e-12)
    assert mf.velocity.shape == tuple(int(hi - lo) for lo, hi in box) + (dimension,)


def test_mirror_folding_keeps_the_symmetric_part():
    # v_x odd in x and v_z even survive the fold; an odd part of v_z averages away.
    box = box_of(2, width=12.0, height=6.0)
    pos = cell_centres(box)
    x = pos[:, 0]
    vel = np.column_stack([0.2 * x, -1.0 - 0.1 * x * x + 0.3 * x])
    mf = MeanField().compute([frame(0, 0.0, pos, box, velocities=vel)])
    want = np.column_stack([0.2 * x, -1.0 - 0.1 * x * x])
    np.testing.assert_allclose(mf.at(pos), want, atol=1e-12)
    assert np.all(mf.counts == 2)  # each cell also holds its mirror image's sample


def test_3d_folds_x_and_y():
    box = box_of(3, width=8.0, depth=4.0, height=4.0)
    pos = cell_centres(box)
    x, y = pos[:, 0], pos[:, 1]
    vel = np.column_stack([0.1 * x + 0.5 * y, 0.2 * y + 0.4 * x, -1.0 + 0.3 * x + 0.3 * y])
    mf = MeanField().compute([frame(0, 0.0, pos, box, velocities=vel)])
    np.testing.assert_allclose(mf.at(pos), np.column_stack([0.1 * x, 0.2 * y, -np.ones(len(x))]), atol=1e-12)
    assert np.all(mf.counts == 4)


def gaussian_flow(pos, b=0.5):
    x, z = pos[:, 0], pos[:, -1]
    var = 2 * b * z
    vz = -2.0 * np.exp(-x * x / (2 * var)) / np.sqrt(var)
    vx = x / (2 * z) * vz    # towards the axis
    v = np.zeros_like(pos)
    v[:, 0], v[:, -1] = vx, vz
    return v


def test_prescribed_gaussian_flow_within_errors():
    # Noisy samples at random positions (and NaN particles) of a Gaussian flow: every cell's mean
    # against the field averaged over the cell, as a chi-square over the cells.
    rng = np.random.default_rng(1)
    box = np.array([[-10.0, 10.0], [4.0, 24.0]])
    frames = []
    for k in range(60):
        pos = rng.uniform(box[:, 0], box[:, 1], size=(1500, 2))
        vel = gaussian_flow(pos) + rng.normal(0, 0.3, pos.shape)
        pos[rng.random(len(pos)) < 0.05] = np.nan
        frames.append(frame(k, float(k), pos, box, velocities=vel))
    mf = MeanField().compute(frames)
    # The field averaged over each cell (a 20 x 20 sub-grid), folded like the measurement.
    sub = (np.arange(20) + 0.5) / 20
    cx, cz = np.meshgrid(mf.centres[0], mf.centres[1], indexing="ij")
    sx, sz = np.meshgrid(sub - 0.5, sub - 0.5, indexing="ij")
    pts = np.column_stack([(cx[..., None, None] + sx).ravel(), (cz[..., None, None] + sz).ravel()])
    truth = gaussian_flow(pts).reshape(cx.shape + (400, 2)).mean(axis=2)
    ok = mf.counts >= 30
    pull = ((mf.velocity - truth) / mf.velocity_err)[ok]
    dof = pull.size
    chi2 = float(np.sum(pull ** 2))
    assert abs(chi2 - dof) < 4 * np.sqrt(2 * dof), (chi2, dof)
    assert ok.sum() == ok.size  # 60 frames x 1500 particles fill every cell


def test_displacements_nan_and_empty_cells():
    # Without velocities the samples are displacements over each interval, at its start; a
    # particle that left (NaN) is dropped; a point next to unvisited cells interpolates from the
    # visited ones only, and one with no visited neighbour gets NaN.
    box = box_of(2, width=10.0, height=10.0)
    pos = cell_centres(box)
    pos = pos[pos[:, -1] < 5]          # the upper half stays empty
    frames = [frame(k, 0.5 * k, pos + [0.0, -0.2 * k], box) for k in range(3)]
    frames[2].positions[0] = np.nan
    mf = MeanField(mirror=False).compute(frames)
    assert mf.n_samples == 2
    got = mf.at(np.array([[0.3, 2.0], [0.0, 5.2], [0.0, 9.0]]))
    np.testing.assert_allclose(got[:2], [[0.0, -0.4], [0.0, -0.4]])
    assert np.isnan(got[2]).all()
    assert np.all(mf.counts[:, 6:] == 0)
    with pytest.raises(ValueError, match="no velocity sample"):
        MeanField().compute(frames[:1])
