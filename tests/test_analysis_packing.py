"""Packing on crystals, compressed crystals, planted overlaps and an ideal gas."""

import numpy as np
import pytest

from siloflow.analysis import Packing
from analysis_synthetic import fcc_lattice, frame, hex_lattice

HEX_PHI = np.pi / (2 * np.sqrt(3))     # touching disks on a triangular lattice
FCC_PHI = np.pi / (3 * np.sqrt(2))     # touching spheres, face-centred cubic


def hex_frames(scale=1.0, n_frames=2):
    pos = hex_lattice(40.0, 40.0) * scale + [0.0, 0.5]
    box = np.array([[-20.5, 20.5], [0.0, 41.0]])
    return [frame(k, float(k), pos.copy(), box) for k in range(n_frames)]


def test_triangular_crystal():
    pk = Packing(region=[(-15, 15), (5, 30)]).compute(hex_frames())
    assert np.allclose(pk.mean_nn, 1.0) and pk.nn_mean == pytest.approx(1.0)
    assert np.all(pk.overlap_fraction == 0.0) and np.all(pk.max_overlap == pytest.approx(0.0, abs=1e-12))
    assert pk.mean_packing_fraction == pytest.approx(HEX_PHI, rel=0.01)
    # Every nearest-neighbour distance falls in the bins either side of 1 d (rounding).
    near = np.abs(pk.nn_edges[:-1] - 1.0) < 0.015
    assert np.sum(pk.nn_density[near] * np.diff(pk.nn_edges)[near]) == pytest.approx(1.0)
    # Six neighbours at 1 d: the first shell of g(r) holds exactly six.
    first = pk.r < 1.2
    shells = np.pi * np.diff(pk.g_edges ** 2)
    pos = hex_frames(n_frames=1)[0].positions
    rho = np.all((pos >= [-15, 5]) & (pos < [15, 30]), axis=1).sum() / (30 * 25)  # g's density
    assert np.sum(pk.g[first] * rho * shells[first]) == pytest.approx(6.0, rel=1e-9)


def test_fcc_crystal_coordination_and_packing_fraction():
    pos = fcc_lattice(14, 6, 14) + 0.5
    box = np.array([[0.0, pos[:, 0].max() + 0.5], [0.0, pos[:, 1].max() + 0.5], [0.0, pos[:, 2].max() + 0.5]])
    pk = Packing(region=[(3, 17), (2, 7), (3, 17)], r_max=1.5).compute([frame(0, 0.0, pos, box)])
    assert pk.nn_mean == pytest.approx(1.0)
    assert pk.mean_packing_fraction == pytest.approx(FCC_PHI, rel=0.03)
    shells = 4 / 3 * np.pi * np.diff(pk.g_edges ** 3)
    inside = np.all((pos >= [3, 2, 3]) & (pos < [17, 7, 17]), axis=1).sum()
    rho = inside / (14 * 5 * 14)
    assert np.sum(pk.g[pk.r < 1.2] * rho * shells[pk.r < 1.2]) == pytest.approx(12.0, rel=1e-9)


@pytest.mark.parametrize("scale, fraction", [(0.85, 1.0), (0.95, 0.0)])
def test_compressed_crystal_overlaps_beyond_the_threshold(scale, fraction):
    pk = Packing().compute(hex_frames(scale))
    assert np.all(pk.overlap_fraction == fraction)
    assert pk.max_overlap[0] == pytest.approx(1 - scale)


def test_planted_overlaps_fraction_and_map():
    # Move a sparse set of particles 0.15 d towards their right-hand neighbour: each makes one
    # overlapping pair; the map puts them where they are.
    f = hex_frames(n_frames=1)[0]
    pos = f.positions
    chosen = np.flatnonzero((np.abs(pos[:, 0] - np.round(pos[:, 0] / 4) * 4) < 1e-9)
                            & (np.round((pos[:, 1] - 0.5) / (np.sqrt(3) / 2)) % 4 == 0) & (pos[:, 0] < 0)
                            & (pos[:, 0] > -19))
    pos[chosen, 0] += 0.15
    pk = Packing(threshold=0.1, map_cell=20.5, regions={"left": [(-20.5, 0), (0, 41)],
                                                         "right": [(0, 20.5), (0, 41)]}).compute([f])
    assert pk.overlap_fraction[0] == pytest.approx(2 * len(chosen) / len(pos))
    left = pos[:, 0] < 0
    assert pk.region_overlap_fraction["left"][0] == pytest.approx(2 * len(chosen) / left.sum())
    assert pk.region_overlap_fraction["right"][0] == 0.0
    assert pk.max_overlap[0] == pytest.approx(0.15)
    left, right = pk.overlap_map[0], pk.overlap_map[1]
    assert np.all(right == 0) and np.all(left > 0)
    assert pk.overlap_fraction_err[0] > 0


def test_polydisperse_radii():
    box = np.array([[-5.0, 5.0], [0.0, 10.0]])
    pos = np.array([[0.0, 2.0], [0.75, 2.0], [-3.0, 7.0], [-2.35, 7.0]])
    radius = np.array([0.5, 0.3, 0.5, 0.3])   # overlaps 0.05 and 0.15
    pk = Packing(region=[(-4, 4), (1, 9)]).compute([frame(0, 0.0, pos, box, radius=radius)])
    assert pk.overlap_fraction[0] == 0.5
    assert pk.max_overlap[0] == pytest.approx(0.15)


def test_ideal_gas_has_flat_g():
    rng = np.random.default_rng(2)
    box = np.array([[-10.0, 10.0], [-10.0, 10.0], [0.0, 20.0]])
    frames = [frame(k, float(k), rng.uniform(box[:, 0], box[:, 1], size=(8000, 3)), box) for k in range(20)]
    pk = Packing(region=box.tolist(), blocks=20).compute(frames)
    ok = pk.r > 0.5
    pull = (pk.g[ok] - 1.0) / pk.g_err[ok]
    chi2, dof = float(np.sum(pull ** 2)), int(ok.sum())
    assert abs(chi2 - dof) < 4 * np.sqrt(2 * dof), (chi2, dof)
    assert pk.mean_packing_fraction == pytest.approx(8000 * np.pi / 6 / 8000.0, rel=1e-12)


def test_nan_particles_single_and_empty_frames_and_every():
    frames = hex_frames(n_frames=4)
    frames[1].positions[:10] = np.nan
    frames[2].positions[:] = np.nan
    pk = Packing(every=1).compute(frames)
    assert list(pk.n_present) == [len(frames[0].ids), len(frames[0].ids) - 10, 0, len(frames[0].ids)]
    assert np.isnan(pk.overlap_fraction[2]) and pk.overlap_fraction[1] == 0.0
    assert np.isfinite(pk.mean_overlap_fraction)
    sparse = Packing(every=2).compute(frames)
    assert list(sparse.times) == [0.0, 2.0]
    with pytest.raises(ValueError, match="no frame"):
        Packing(start=10.0).compute(frames)
