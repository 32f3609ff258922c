"""Packing on crystals, compressed crystals, planted overlaps and an ideal gas; regions of the
trajectory's dimension only, and g(r)'s peak errors from the blocks that sampled g."""

import numpy as np
import pytest

from siloflow.analysis import Packing
from siloflow.analysis.checks import ParameterError
from siloflow.analysis.packing import box_fraction, g_peak_estimates
from analysis_synthetic import falling, fcc_lattice, frame, hex_lattice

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
    # Every nearest-neighbour distance falls in the one bin centred on 1 d (bins centred on
    # multiples of nn_bin: a lattice distance is never on an edge, where rounding picks the bin),
    # also with the positions rounded as an export's text rounds them.
    at_one = np.flatnonzero((pk.nn_edges[:-1] < 1.0) & (pk.nn_edges[1:] > 1.0))
    assert len(at_one) == 1 and pk.nn_density[at_one[0]] * np.diff(pk.nn_edges)[at_one[0]] == pytest.approx(1.0)
    rounded = [frame(k, f.time, np.round(f.positions, 10), f.box) for k, f in enumerate(hex_frames())]
    again = Packing(region=[(-15, 15), (5, 30)]).compute(rounded)
    assert np.array_equal(again.nn_density, pk.nn_density)
    # Six neighbours at 1 d: the first shell of g(r) holds exactly six.
    first = pk.r < 1.2
    shells = np.pi * np.diff(pk.g_edges ** 2)
    pos = hex_frames(n_frames=1)[0].positions
    # g's density: the particles the region holds, each by the part of it inside (as for φ)
    rho = box_fraction(pos, 0.5, [(-15, 15), (5, 30)]).sum() / (30 * 25)
    assert np.sum(pk.g[first] * rho * shells[first]) == pytest.approx(6.0, rel=1e-9)


def test_fcc_crystal_coordination_and_packing_fraction():
    pos = fcc_lattice(14, 6, 14) + 0.5
    box = np.array([[0.0, pos[:, 0].max() + 0.5], [0.0, pos[:, 1].max() + 0.5], [0.0, pos[:, 2].max() + 0.5]])
    pk = Packing(region=[(3, 17), (2, 7), (3, 17)], r_max=1.5).compute([frame(0, 0.0, pos, box)])
    assert pk.nn_mean == pytest.approx(1.0)
    assert pk.mean_packing_fraction == pytest.approx(FCC_PHI, rel=0.03)
    shells = 4 / 3 * np.pi * np.diff(pk.g_edges ** 3)
    rho = box_fraction(pos, 0.5, [(3, 17), (2, 7), (3, 17)]).sum() / (14 * 5 * 14)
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


def ideal_gas_g(box, n, seed):
    """Packing of 20 frames of `n` uniform centres half a diameter inside the front and back
    walls of `box` (where unit spheres can be), the region that inner box less a radius at each
    face (so that as much of the gas's spheres reaches into it as sticks out: g's density counts
    each by the part of it inside); and the chi² of g against 1 over r > 0.5 d with its degrees
    of freedom."""
    rng = np.random.default_rng(seed)
    box = np.asarray(box, dtype=float)
    inner = box + [[0, 0], [0.5, -0.5], [0, 0]]
    frames = [frame(k, float(k), rng.uniform(inner[:, 0], inner[:, 1], size=(n, 3)), box) for k in range(20)]
    region = inner + [[0.5, -0.5]]
    pk = Packing(region=region.tolist(), blocks=20).compute(frames)
    ok = pk.r > 0.5
    pull = (pk.g[ok] - 1.0) / pk.g_err[ok]
    pk.test_frames = frames
    return pk, region, ok, float(np.sum(pull ** 2)), int(ok.sum())


def test_ideal_gas_has_flat_g():
    # The shells that reach beyond the walls are normalised by the part of them inside (the
    # region's whole depth is used in 3D).
    pk, region, _, chi2, dof = ideal_gas_g([[-10.0, 10.0], [-10.0, 10.0], [0.0, 20.0]], 8000, seed=2)
    assert abs(chi2 - dof) < 4 * np.sqrt(2 * dof), (chi2, dof)
    # The packing fraction counts each sphere by its volume inside the region (counting centres
    # aliases on lattices; box_fraction is checked against quadrature in
    # test_packing_fraction_maps.py): here the frames' own spheres, to round-off ...
    vol = np.prod(np.diff(region))
    per_frame = [np.sum(box_fraction(f.positions, 0.5, region)) * np.pi / 6 / vol for f in pk.test_frames]
    assert pk.mean_packing_fraction == pytest.approx(np.mean(per_frame), rel=1e-12)
    # ... which for centres uniform a radius beyond the region's faces is the gas's own n v / V
    inner = np.array([[-10.0, 10.0], [-9.5, 9.5], [0.0, 20.0]])
    want = 8000 * np.pi / 6 / np.prod(np.diff(inner))
    assert abs(pk.mean_packing_fraction - want) < 4 * np.std(per_frame, ddof=1) / np.sqrt(len(per_frame))
    # ... and for centres uniform in the region only, that less what sticks out of its faces:
    # E[fraction inside] = int_{|s| < R} prod_k (L_k - |s_k|) ds / (V v), with the ball's
    # moments int |s_z| = pi R^4 / 2, int |s_y s_z| = 8 R^5 / 15, int |s_x s_y s_z| = R^6 / 6.
    rng = np.random.default_rng(4)
    L, R, v = np.diff(inner).ravel(), 0.5, np.pi / 6
    only = [np.sum(box_fraction(rng.uniform(inner[:, 0], inner[:, 1], (8000, 3)), R, inner)) / 8000 for _ in range(20)]
    inside = (np.prod(L) * v - np.pi * R ** 4 / 2 * (L[0] * L[1] + L[1] * L[2] + L[0] * L[2])
              + 8 * R ** 5 / 15 * L.sum() - R ** 6 / 6) / (np.prod(L) * v)
    assert inside < 0.98 and abs(np.mean(only) - inside) < 4 * np.std(only, ddof=1) / np.sqrt(len(only))


def test_g_of_an_ideal_gas_in_a_slab_thinner_than_r_max():
    # A 3 d deep slab (a quasi-2D silo): no centre has its whole shell inside, the edge
    # correction keeps g flat.
    pk, _, ok, chi2, dof = ideal_gas_g([[-15.0, 15.0], [-2.0, 2.0], [0.0, 30.0]], 6000, seed=3)
    assert abs(chi2 - dof) < 4 * np.sqrt(2 * dof), (chi2, dof)
    assert np.all(np.isfinite(pk.g)) and pk.g_err[ok].max() < 0.1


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


def _jittered(pos, sigma, n_frames, seed):
    rng = np.random.default_rng(seed)
    return [pos + rng.normal(0.0, sigma, pos.shape) for _ in range(n_frames)]


def test_g_peaks_of_a_jittered_fcc_crystal():
    """fcc with nearest-neighbour distance 1 and Gaussian jitter sigma per coordinate: the first
    peak sits at 1 d, the second at sqrt(2) d (6 next neighbours). The pair distance of a
    neighbour at r0 is |r0 + delta|, delta ~ N(0, 2 sigma² I), so |r|² / (2 sigma²) is noncentral
    chi² (3 dof, non-centrality r0² / (2 sigma²)): the first peak's bin holds 12 P(bin) pairs per
    centre, which fixes its height g = 12 P / (rho V_shell)."""
    from scipy.stats import ncx2

    sigma = 0.04
    base = fcc_lattice(14, 8, 14) + 0.5
    box = np.array([[0.0, base[:, 0].max() + 0.5], [0.0, base[:, 1].max() + 0.5], [0.0, base[:, 2].max() + 0.5]])
    region = np.array([(3.0, 17.0), (2.0, 9.0), (3.0, 17.0)])
    frames = [frame(k, float(k), p, box) for k, p in enumerate(_jittered(base, sigma, 8, seed=4))]
    pk = Packing(region=region.tolist(), blocks=8).compute(frames)
    first, second = pk.g_peaks()
    assert abs(first.position - 1.0) < max(4 * first.position_err, 0.01), first
    assert abs(second.position - np.sqrt(2)) < max(4 * second.position_err, 0.015), second
    # The height of the first peak's bin, from the noncentral chi² of the pair distance.
    k = int(np.argmin(np.abs(pk.r - 1.0)))
    a, b = pk.g_edges[k], pk.g_edges[k + 1]
    s2 = 2 * sigma ** 2
    p_bin = ncx2.cdf(b * b / s2, 3, 1 / s2) - ncx2.cdf(a * a / s2, 3, 1 / s2)
    rho = np.mean([np.all((f.positions >= region[:, 0]) & (f.positions < region[:, 1]), axis=1).sum()
                   for f in frames]) / np.prod(np.diff(region, axis=1))
    want = 12 * p_bin / (rho * 4 / 3 * np.pi * (b ** 3 - a ** 3))
    assert np.isfinite(first.height_err) and first.height_err < 0.02 * want
    assert abs(first.height - want) < 4 * first.height_err + 0.005 * want, (first, want)


def test_g_peaks_of_a_jittered_triangular_lattice():
    """2D: touching disks on a triangular lattice, jittered: peaks at 1 d and sqrt(3) d."""
    base = hex_lattice(40.0, 40.0) + [0.0, 0.5]
    box = np.array([[-20.5, 20.5], [0.0, 41.0]])
    frames = [frame(k, float(k), p, box) for k, p in enumerate(_jittered(base, 0.03, 6, seed=5))]
    first, second = Packing(region=[(-15, 15), (5, 30)], blocks=6).compute(frames).g_peaks()
    assert abs(first.position - 1.0) < max(4 * first.position_err, 0.01), first
    assert abs(second.position - np.sqrt(3)) < max(4 * second.position_err, 0.015), second
    assert first.height > second.height > 1.0


def test_the_second_peak_of_a_split_shell_is_its_larger_branch():
    """A random packing's g(r) (shape of the 3,000-sphere DEM bed's, noise-free): contact peak,
    a minimum with a small bump below 1 in it, then the second shell split into a sqrt(3) d
    branch that stands out on its own and a larger 2 d branch. The second peak is the 2 d
    branch (the first local maximum beyond the minimum would be the bump or the sqrt(3) one, as
    noise has it), and the same curve with the branches swapped gives sqrt(3) d."""
    r = np.arange(0.0, 3.0, 0.05) + 0.025
    g = np.interp(r, [0.0, 0.95, 1.0, 1.05, 1.2, 1.4, 1.45, 1.5, 1.7, 1.75, 1.85, 1.95, 2.05, 2.3, 3.0],
                  [0.0, 0.0, 9.0, 2.0, 0.6, 0.55, 0.64, 0.6, 1.2, 1.42, 1.26, 1.55, 0.9, 0.95, 1.0])
    r1, h1, r2, h2 = g_peak_estimates(r, g, np.full_like(r, 0.01))
    assert abs(r1 - 1.0) < 0.05 and h1 == g.max()
    assert abs(r2 - 1.95) < 0.05 and h2 == g[r > 1.8].max()
    swapped = g.copy()
    lo, hi = np.flatnonzero(r > 1.65)[0], np.flatnonzero(r < 2.05)[-1]
    swapped[lo:hi + 1] = g[lo:hi + 1][::-1]
    assert abs(g_peak_estimates(r, swapped, np.full_like(r, 0.01))[2] - (r[lo] + r[hi] - 1.95)) < 0.05
    # noise as large as the shell's height above 1: no second peak
    assert np.isnan(g_peak_estimates(r, g, np.full_like(r, 0.2))[2])


def test_g_peaks_of_an_ideal_gas_and_of_a_random_packing_in_lammps():
    """No shells in an ideal gas (no second peak, the first bin of 0.5..1.5 is noise near 1);
    the LAMMPS-settled bed (beds/): contact at 1 d and the second shell between sqrt(3) d
    (two triangles sharing an edge) and 2 d (three spheres in a row), where random sphere
    packings put their split second peak."""
    import lzma
    from pathlib import Path

    from siloflow.io.start_state import load_start_state

    rng = np.random.default_rng(6)
    box = np.array([[-10.0, 10.0], [-10.0, 10.0], [0.0, 20.0]])
    region = (box + [[0.5, -0.5]]).tolist()        # as much of the gas reaches in as sticks out
    gas = Packing(region=region).compute([frame(0, 0.0, rng.uniform(box[:, 0], box[:, 1], (8000, 3)), box)])
    assert np.isnan(gas.g_peaks()[1].position)
    bed = Path(__file__).resolve().parents[1] / "beds" / "settled_20k.data.xz"
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "bed.data"
        data.write_bytes(lzma.decompress(bed.read_bytes()))
        pos = load_start_state(str(data), 3).positions
    box = np.array([[-25.0, 25.0], [-4.0, 4.0], [0.0, 50.0]])
    # The whole depth, so that the core (the region less r_max) holds thousands of centres.
    pk = Packing(region=[(-23, 23), (-4, 4), (2, 40)], r_max=2.5, g_centres=8000)
    first, second = pk.compute([frame(0, 0.0, pos, box)]).g_peaks()
    assert abs(first.position - 1.0) < 0.03, first
    assert np.sqrt(3) - 0.05 < second.position < 2.05, second
    assert first.height > 2.0 and 1.0 < second.height < first.height


def test_packing_box_of_other_dimension_is_refused_and_a_good_one_measures():
    traj = falling(2)
    with pytest.raises(ParameterError, match="3 axes, the trajectory is 2D"):
        Packing(region=[(-5.0, 5.0), (-1.0, 1.0), (5.0, 20.0)]).compute(traj)
    region = [(-5.0, 5.0), (5.0, 20.0)]
    pk = Packing(region=region, regions={"all": [(-np.inf, np.inf), (-np.inf, np.inf)]}).compute(traj)
    pos = traj[0].positions
    # Each disk by its area inside the region (counting centres aliases on lattices), here by
    # integrating the chord of each disk that an edge cuts.
    from scipy.integrate import quad

    def area_inside(x, z):
        def chord(u):
            h = np.sqrt(max(0.25 - (u - x) ** 2, 0.0))
            return max(0.0, min(20.0, z + h) - max(5.0, z - h))
        lo, hi = max(-5.0, x - 0.5), min(5.0, x + 0.5)
        # (the chord has kinks where the circle crosses the edges z = 5 and z = 20)
        kinks = [x + s * np.sqrt(0.25 - (e - z) ** 2) for e in (5.0, 20.0) for s in (-1, 1) if abs(e - z) < 0.5]
        return quad(chord, lo, hi, epsabs=1e-13, limit=200, points=[k for k in kinks if lo < k < hi] or None)[0] \
            if hi > lo else 0.0
    held = sum(area_inside(x, z) for x, z in pos)
    assert pk.packing_fraction[0] == pytest.approx(held / (10.0 * 15.0))


def test_g_peak_errors_come_from_the_blocks_that_sampled_g():
    # A core with centres in one frame only (a narrow silo): the other nine blocks are empty and
    # leaving one out changes nothing, so a jackknife over all ten would say +- 0 for a g(r) of
    # one block.
    from analysis_synthetic import hex_lattice
    rng = np.random.default_rng(3)
    lattice = hex_lattice(30.0, 30.0)
    box = np.array([[-15.5, 15.5], [-0.5, 30.5]])
    frames = []
    for k in range(10):
        pos = lattice + rng.normal(0.0, 0.03, lattice.shape)
        if k:
            pos = pos[np.abs(pos[:, 0]) > 6.5]       # no centre in the core (|x| < 6.03) but in frame 0
        frames.append(frame(k, float(k), pos, box))
    region = [(-9.0, 9.0), (2.0, 28.0)]               # core |x| < 6: only frame 0 has centres there
    pk = Packing(region=region, blocks=10).compute(frames)
    assert (pk._g_blocks[1][:, 0] > 0).sum() == 1
    first, _ = pk.g_peaks()
    assert first.position == pytest.approx(1.0, abs=0.03)
    assert np.isnan(first.position_err) and np.isnan(first.height_err)
    # with every frame sampling g, the errors are finite and not zero
    full = Packing(region=region, blocks=10).compute(
        [frame(k, float(k), lattice + rng.normal(0.0, 0.03, lattice.shape), box) for k in range(10)])
    p1, _ = full.g_peaks()
    assert np.isfinite(p1.height_err) and p1.height_err > 0
