"""Audit s18b: inputs the analysis library used to take without a word (or with a bare
IndexError/AttributeError), and the bounded memory of the block accumulator."""

import numpy as np
import pytest

from siloflow.analysis import (Diffusion, Discharge, MeanField, Packing, ParameterError, VelocityCorrelation,
                               VelocityProfile, collapse, discharge_from_counts)
from siloflow.analysis.blocking import Blocks
from analysis_synthetic import box_of, frame


def falling(dimension=2, n_frames=6, n=400, seed=0):
    """Particles falling at 1 d/tau with a random lateral jitter, in time order."""
    rng = np.random.default_rng(seed)
    box = box_of(dimension, width=20.0, depth=6.0, height=40.0)
    lo, hi = box[:, 0] + 0.5, box[:, 1] - 0.5
    pos = rng.uniform(lo, hi, size=(n, dimension))
    out = []
    for k in range(n_frames):
        out.append(frame(k, float(k), pos.copy(), box))
        pos = pos.copy()
        pos[:, -1] -= 1.0
        pos[:, 0] += rng.normal(0.0, 0.1, n)
    return out


def test_frames_out_of_time_order_are_refused():
    # Reversed frames gave "no frame interval in the time window"; shuffled ones other numbers
    # for the same frames.
    traj = falling()
    good = Discharge().compute(traj)
    assert np.isfinite(good.rate)
    for bad in (traj[::-1], [traj[0], traj[3], traj[1], traj[2], traj[4], traj[5]]):
        for analysis in (Discharge(), VelocityProfile([20.0]), Diffusion((10.0, 30.0)), Packing()):
            with pytest.raises(ParameterError, match="time order"):
                analysis.compute(bad)
    # frames at one time (a repeated snapshot) are still taken, as before
    VelocityProfile([20.0]).compute([traj[0], traj[0], *traj[1:]])


def test_component_1_of_a_2d_trajectory_is_refused():
    # 2D positions are (x, z): component 1 was the height, so C(r) of the vertical velocity and
    # a "lateral" displacement equal to minus the drop.
    traj = falling(2)
    with pytest.raises(ParameterError, match="component"):
        Diffusion((10.0, 30.0), component=1).compute(traj)
    with pytest.raises(ParameterError, match="component"):
        VelocityCorrelation((0.0, 20.0), component=1, subtract="none").compute(traj)
    # in 3D it is y, and measured
    Diffusion((10.0, 30.0), component=1).compute(falling(3))


def test_mean_field_is_checked():
    traj2, traj3 = falling(2), falling(3)
    with pytest.raises(ParameterError, match="mean_field must be a MeanField"):
        VelocityCorrelation((0.0, 20.0), mean_field=5)
    with pytest.raises(ParameterError, match="not been computed"):
        VelocityCorrelation((0.0, 20.0), mean_field=MeanField()).compute(traj2)
    mf2 = MeanField().compute(traj2)
    with pytest.raises(ParameterError, match="2D, the trajectory 3D"):
        VelocityCorrelation((0.0, 20.0), mean_field=mf2).compute(traj3)
    # MeanField.at read a 3-column array on a 2D field as (x, y); a single point raised IndexError
    with pytest.raises(ParameterError, match=r"\(n, 2\)"):
        mf2.at(np.array([[0.0, 0.0, 5.0]]))
    with pytest.raises(ParameterError, match=r"\(n, 2\)"):
        mf2.at(np.array([0.0, 5.0]))
    vz = mf2.at(np.array([[0.0, 20.0]]))[0, 1]
    assert vz == pytest.approx(-1.0)                   # every particle falls at 1 d/tau


def test_field_subtraction_needs_two_passes_not_a_one_shot_iterator():
    traj = falling()
    with pytest.raises(ParameterError, match="one-shot iterator"):
        VelocityCorrelation((0.0, 20.0)).compute(iter(traj))
    # with the mean field given, one pass is enough, also from an iterator
    mf = MeanField().compute(traj)
    a = VelocityCorrelation((0.0, 20.0), mean_field=mf).compute(iter(traj))
    b = VelocityCorrelation((0.0, 20.0)).compute(traj)
    np.testing.assert_allclose(a.C, b.C, equal_nan=True)


@pytest.mark.parametrize("kw, name", [
    (dict(region=[(0.0, 1.0)]), "region"),                       # one axis: broadcast against x and z
    (dict(region=[(5.0, -5.0), (30.0, 2.0)]), "region"),         # lo > hi: volume > 0, fraction 0
    (dict(regions=[(0.0, 1.0)]), "regions"),
    (dict(regions={"a": [(0.0, 1.0)]}), r"regions\['a'\]"),
    (dict(seed="x"), "seed"),
])
def test_packing_boxes_and_seed_are_checked(kw, name):
    with pytest.raises(ParameterError, match=name):
        Packing(**kw)


def test_packing_box_of_other_dimension_is_refused_and_a_good_one_measures():
    traj = falling(2)
    with pytest.raises(ParameterError, match="3 axes, the trajectory is 2D"):
        Packing(region=[(-5.0, 5.0), (-1.0, 1.0), (5.0, 20.0)]).compute(traj)
    region = [(-5.0, 5.0), (5.0, 20.0)]
    pk = Packing(region=region, regions={"all": [(-np.inf, np.inf), (-np.inf, np.inf)]}).compute(traj)
    pos = traj[0].positions
    # Each disk by its area inside the region (session 20: counting centres aliased on lattices),
    # here by integrating the chord of each disk that an edge cuts.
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


def test_discharge_from_counts_checks_its_arrays():
    with pytest.raises(ParameterError, match="counts must be one count per time"):
        discharge_from_counts([0.0, 1.0, 2.0], [0.0, 5.0])
    with pytest.raises(ParameterError, match="times must be finite and in increasing order"):
        discharge_from_counts([0.0, 2.0, 1.0], [0.0, 5.0, 10.0])
    q = discharge_from_counts([0.0, 1.0, 3.0], [0.0, 5.0, 9.0])
    assert q.rate == pytest.approx(3.0)


def test_collapse_labels_name_every_run():
    runs = [Diffusion((10.0, 30.0)).compute(falling(seed=s)) for s in (1, 2)]
    with pytest.raises(ParameterError, match="labels"):
        collapse(runs, ["only one"])
    assert [r["label"] for r in collapse(runs, ["a", "b"])["runs"]] == ["a", "b"]


def test_blocks_memory_stays_bounded_and_sums_exact():
    # After the first merge, a new chunk was never full on opening, so the merge never ran again:
    # 5000 samples kept 2500 partial sums instead of at most 16 x blocks.
    acc = Blocks(10)
    n = 5000
    for i in range(n):
        acc.add(np.array([float(i)]), np.array([1.0]))
        assert len(acc.sums) <= 16 * 10 + 1
    sums, counts = acc.total()
    assert sums[0] == n * (n - 1) / 2 and counts[0] == n
    s, c = acc.grouped()
    assert c.sum() == n and len(c) == 10
    # blocks stay consecutive: each block's samples are one run of indices
    starts = np.concatenate([[0], np.cumsum(c[:, 0])[:-1]])
    for (bs,), (bc,), a in zip(s, c, starts):
        assert bs == sum(range(int(a), int(a + bc)))


def test_g_peak_errors_come_from_the_blocks_that_sampled_g():
    # A core with centres in one frame only (a narrow silo): the other nine blocks are empty and
    # leaving one out changes nothing, so the jackknife said +- 0 for a g(r) of one block.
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


def test_profile_bins_do_not_depend_on_an_earlier_compute():
    # compute() replaced bin_width by the width that fits the box (1.4 d: one bin), and a later
    # compute() on another trajectory started from that: 14 bins of 1.43 d over 20 d, not 20.
    a = falling()
    for f in a:
        f.box = np.array([[-0.7, 0.7], [0.0, 40.0]])
    b = falling(seed=5)
    reused = VelocityProfile([20.0], bin_width=1.0).compute(a).compute(b)
    fresh = VelocityProfile([20.0], bin_width=1.0).compute(b)
    np.testing.assert_array_equal(reused.x, fresh.x)
    np.testing.assert_allclose(reused.v_down, fresh.v_down)
    assert fresh.bin_width == 1.0 and len(fresh.x) == 20


def test_what_is_no_analysis_and_no_dimension_are_refused():
    # compute_all([5], ...) died in AttributeError on the first frame; fit_spot_radius(dimension=4)
    # gave NaNs as if the data were too thin.
    from siloflow.analysis import compute_all
    traj = falling()
    with pytest.raises(TypeError, match="1: int"):
        compute_all([Discharge(), 5], traj)
    vc = VelocityCorrelation((0.0, 20.0), subtract="region").compute(traj)
    with pytest.raises(ParameterError, match="dimension must be 2 or 3"):
        vc.fit_spot_radius(dimension=4)
    assert len(vc.fit_spot_radius()) == 4
