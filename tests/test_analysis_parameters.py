"""The analysis classes check their parameters when constructed (as HOOMD-blue does), like the
command line checks `siloflow analyze`'s options: a value no analysis can use is a ValueError (a
ParameterError, also an InputError) naming the class, the parameter and the value, raised before
any frame is read; valid values behave as before.

What a trajectory brings is checked when it is computed, rather than giving a wrong number or a
bare IndexError / AttributeError: frames out of time order, component 1 of a 2D trajectory (its
height), a mean field not yet computed or of the other dimension, an item that is no analysis.
``discharge_from_counts`` and ``collapse`` check their arrays and labels likewise."""

import math

import numpy as np
import pytest

from analysis_synthetic import box_of, falling, frame
from siloflow.analysis import (Diffusion, Discharge, MeanField, NeighbourPersistence, Options, Packing,
                               VelocityCorrelation, VelocityProfile, Window, check_options, collapse,
                               discharge_from_counts)
from siloflow.analysis.checks import MAX_BINS, ParameterError
from siloflow.errors import InputError
from siloflow.io.h5md import H5MDWriter
from siloflow.io.lammps_dump import LammpsDump, write_dump
from siloflow.io.trajectory import open_trajectory

nan, inf = math.nan, math.inf

# (constructor, what the message must contain): each bad value, and its siblings
BAD = [
    (lambda: VelocityProfile(heights=[nan]), "VelocityProfile: heights must be finite numbers (got [nan])"),
    (lambda: VelocityProfile(heights=[5.0, inf]), "heights must be finite numbers (got [5.0, inf])"),
    (lambda: VelocityProfile(heights=[]), "heights must be one or more"),
    (lambda: VelocityProfile(heights="5"), "heights must be finite numbers (got '5')"),
    (lambda: VelocityProfile([5.0], thickness=nan), "VelocityProfile: thickness must be a positive finite number (got nan)"),
    (lambda: VelocityProfile([5.0], thickness=0), "thickness must be a positive finite number (got 0)"),
    (lambda: VelocityProfile([5.0], bin_width=nan), "VelocityProfile: bin_width must be a positive finite number (got nan)"),
    (lambda: VelocityProfile([5.0], bin_width=1e-9, x_range=(-10.0, 10.0)), f"bins over x_range (-10.0, 10.0), more than {MAX_BINS}"),
    (lambda: VelocityProfile([5.0], x_range=(3.0, -3.0)), "x_range must be (lo, hi) with lo < hi (got (3.0, -3.0))"),
    (lambda: VelocityProfile([5.0], y_range=(nan, 2.0)), "y_range must be (lo, hi) with lo < hi (got (nan, 2.0))"),
    (lambda: VelocityProfile([5.0], blocks=0), "VelocityProfile: blocks must be a whole number >= 1 (got 0)"),
    (lambda: VelocityProfile([5.0], blocks=-3), "VelocityProfile: blocks must be a whole number >= 1 (got -3)"),
    (lambda: VelocityProfile([5.0], blocks=2.5), "blocks must be a whole number >= 1 (got 2.5)"),
    (lambda: VelocityProfile([5.0], start=nan), "VelocityProfile: start must be a time"),
    (lambda: VelocityProfile([5.0], start=5.0, stop=1.0), "VelocityProfile: start 5.0 is after stop 1.0"),
    (lambda: Discharge(blocks=0), "Discharge: blocks must be a whole number >= 1 (got 0)"),
    (lambda: Discharge(stop=nan), "Discharge: stop must be a time"),
    (lambda: discharge_from_counts([0.0, 1.0], [0, 3], blocks=0), "discharge_from_counts: blocks must be a whole number >= 1 (got 0)"),
    (lambda: MeanField(cell=nan), "MeanField: cell must be a positive finite number (got nan)"),
    (lambda: MeanField(cell=-1.0), "MeanField: cell must be a positive finite number (got -1.0)"),
    (lambda: MeanField(mirror="x"), "MeanField: mirror must be True, False or a tuple"),
    (lambda: MeanField(box=[[0.0, 1.0]]), "MeanField: box must be (dim, 2) finite bounds"),
    (lambda: VelocityCorrelation((nan, 10.0)), "VelocityCorrelation: centre must be 2 finite numbers (got (nan, 10.0))"),
    (lambda: VelocityCorrelation((10.0,)), "VelocityCorrelation: centre must be 2 finite numbers (got (10.0,))"),
    (lambda: VelocityCorrelation((0.0, 10.0), r_max=1e9),
     f"VelocityCorrelation: r_max 1000000000.0 gives 4e+09 bins of bin_width 0.25, more than {MAX_BINS}"),
    (lambda: VelocityCorrelation((0.0, 10.0), r_max=nan), "r_max must be a positive finite number (got nan)"),
    (lambda: VelocityCorrelation((0.0, 10.0), bin_width=0.0), "bin_width must be a positive finite number (got 0.0)"),
    (lambda: VelocityCorrelation((0.0, 10.0), side=inf), "side must be a positive finite number (got inf)"),
    (lambda: VelocityCorrelation((0.0, 10.0), component=3), "component must be 0 (x) or 1 (y, in 3D) (got 3)"),
    (lambda: VelocityCorrelation((0.0, 10.0), blocks=0), "VelocityCorrelation: blocks must be a whole number >= 1 (got 0)"),
    (lambda: VelocityCorrelation((0.0, 10.0), subtract="all"), "subtract must be 'field', 'region' or 'none' (got 'all')"),
    (lambda: Diffusion(window=()), "Diffusion: window must be (lo, hi) with lo < hi (got ())"),
    (lambda: Diffusion(window=(0.0, inf)), "Diffusion: window must be (lo, hi) with finite ends (got (0.0, inf))"),
    (lambda: Diffusion((10.0, 50.0), x_range=(nan, 1.0)), "Diffusion: x_range must be (lo, hi) with lo < hi (got (nan, 1.0))"),
    (lambda: Diffusion((10.0, 50.0), blocks=0), "Diffusion: blocks must be a whole number >= 1 (got 0)"),
    (lambda: Diffusion((10.0, 50.0), bins=0), "Diffusion: bins must be a whole number >= 1 (got 0)"),
    (lambda: Diffusion((10.0, 50.0), max_lag=-1), "Diffusion: max_lag must be a whole number >= 1 (got -1)"),
    (lambda: Diffusion((10.0, 50.0), detrend="quadratic"), "Diffusion: detrend must be"),
    (lambda: NeighbourPersistence((10.0, 50.0), cutoff=nan), "NeighbourPersistence: cutoff must be a positive finite number (got nan)"),
    (lambda: NeighbourPersistence((10.0, 50.0), min_drop=nan), "NeighbourPersistence: min_drop must be a finite number at least 0 (got nan)"),
    (lambda: NeighbourPersistence((10.0, 50.0), blocks=0), "NeighbourPersistence: blocks must be a whole number >= 1 (got 0)"),
    (lambda: NeighbourPersistence(()), "NeighbourPersistence: window must be (lo, hi)"),
    (lambda: Window(z=(0.0, 10.0), x=(-inf, inf)), "Window: x must be (lo, hi) with finite ends (got (-inf, inf))"),
    (lambda: Packing(start=nan), "Packing: start must be a time"),
    (lambda: Packing(blocks=0), "Packing: blocks must be a whole number >= 1 (got 0)"),
    (lambda: Packing(every=0.5), "Packing: every must be a whole number >= 1 (got 0.5)"),
    (lambda: Packing(threshold=-1.0), "Packing: threshold must be a finite number at least 0 (got -1.0)"),
    (lambda: Packing(g_bin=0.0), "Packing: g_bin must be a positive finite number (got 0.0)"),
    (lambda: Packing(r_max=1e9), "Packing: r_max 1000000000.0 gives 2e+10 bins of g_bin 0.05, more than 100000"),
    # sums that would exhaust the memory (30 GiB and more, which would be allocated before any frame)
    (lambda: VelocityProfile([5.0], blocks=10**9), "VelocityProfile: blocks must be at most 1000 (got 1000000000)"),
    (lambda: Diffusion((10.0, 50.0), bins=10**5),
     "Diffusion: bins = 100000, max_lag = 200 and blocks = 10 would keep 7.76 GiB of sums, more than 1 GiB"),
    (lambda: Diffusion((10.0, 50.0), max_lag=10**9), "max_lag = 1000000000 and blocks = 10 would keep 7.75e+04 GiB"),
    (lambda: NeighbourPersistence((10.0, 50.0), bins=10**8), "NeighbourPersistence: bins = 100000000 and blocks = 10 would keep 238 GiB"),
    (lambda: MeanField(cell=1e-5, box=[[-5.0, 5.0], [0.0, 20.0]]),
     "MeanField: cell 1e-05 over the box [10.0, 20.0] d (2e+12 cells) would keep 7.45e+04 GiB of sums, more than 1 GiB"),
]


@pytest.mark.parametrize("make, message", BAD, ids=[m for _, m in BAD])
def test_a_bad_parameter_is_refused_naming_it(make, message):
    with pytest.raises(ValueError) as info:
        make()
    assert message in str(info.value)
    assert isinstance(info.value, ParameterError) and isinstance(info.value, InputError)


def test_every_problem_at_once():
    with pytest.raises(ValueError) as info:
        VelocityProfile([nan], thickness=0.0, blocks=0, start=nan)
    text = str(info.value)
    assert text.startswith("VelocityProfile: ")
    for name in ("heights", "thickness", "blocks", "start"):
        assert f"{name} must be" in text, text


@pytest.mark.parametrize("make", [
    lambda: VelocityProfile(5.0, blocks=np.int64(3), x_range=(-10, 10), y_range=(3.2, inf)),
    lambda: VelocityProfile(h for h in (5.0, 10.0)),
    lambda: Discharge(blocks=1),
    lambda: discharge_from_counts([0.0, 1.0, 2.0], [0, 3, 5], blocks=1),
    lambda: MeanField(cell=0.5, mirror=(0,), box=[[-5.0, 5.0], [0.0, 20.0]]),
    lambda: MeanField(mirror=False),
    lambda: VelocityCorrelation((0.0, 10.0), y_range=(3.2, inf), r_max=7.0, component=1, blocks=40),
    lambda: VelocityCorrelation([0, 10], r_max=MAX_BINS * 0.25, subtract="none"),
    lambda: Diffusion(Window(z=(10.0, 50.0), x=(-5.0, 5.0), y=(-inf, 2.0)), min_samples=0, blocks=4.0),
    lambda: NeighbourPersistence((10.0, 50.0), x_range=(-8.5, 8.5), min_drop=0.0, start=0.0, stop=0.0),
])
def test_valid_parameters_are_accepted(make):
    make()


def test_counts_are_stored_as_integers():
    assert VelocityProfile([5.0], blocks=np.int64(3)).blocks == 3
    assert Diffusion((10.0, 50.0), blocks=4.0).blocks == 4 and type(Diffusion((10.0, 50.0), blocks=4.0).blocks) is int


def test_a_box_without_x_extent_needs_an_x_range():
    n = 4
    pos = np.column_stack([np.linspace(-1, 1, n), np.full(n, 5.0)])
    box = np.array([[nan, nan], [0.0, 10.0]])
    frames = [frame(k, float(k), pos, box, velocities=np.zeros((n, 2))) for k in range(3)]
    with pytest.raises(ValueError, match="VelocityProfile: x_range must be given"):
        VelocityProfile([5.0]).compute(frames)
    assert VelocityProfile([5.0], x_range=(-2.0, 2.0)).compute(frames).counts.sum() == 3 * n


def test_a_too_fine_bin_over_the_box_is_refused_before_allocating():
    pos = np.array([[0.0, 5.0], [1.0, 5.0]])
    frames = [frame(0, 0.0, pos, box_of(2), velocities=np.zeros((2, 2)))]
    with pytest.raises(ValueError, match=r"VelocityProfile: bin_width 1e-07 gives 4e\+08 bins over the box"):
        VelocityProfile([5.0], bin_width=1e-7).compute(frames)


def test_a_mean_field_too_fine_for_the_box_is_refused_before_allocating():
    pos = np.array([[0.0, 5.0], [1.0, 5.0]])
    frames = [frame(k, float(k), pos, box_of(2), velocities=np.zeros((2, 2))) for k in range(2)]
    with pytest.raises(ParameterError, match=r"MeanField: cell 1e-06 over the box \[40.0, 60.0\] d \(2.4e\+15 cells\)"):
        MeanField(cell=1e-6).compute(frames)
    with pytest.raises(ParameterError, match=r"MeanField: cell 1e-06 over the box"):     # through the correlation
        VelocityCorrelation((0.0, 5.0), cell=1e-6).compute(frames)
    assert MeanField(cell=0.05, mirror=False).compute(frames).counts.sum() == 4


def test_the_command_line_checks_share_the_words():
    with pytest.raises(InputError) as info:
        check_options(Options(r_max=1e9, blocks=1, heights=[nan], slab=nan))
    text = str(info.value)
    assert "--r-max: 1000000000.0 gives 4e+09 bins of 0.25 d (C(r)'s bin width), more than 100000" in text
    assert "--blocks: must be a whole number >= 2 (got 1)" in text
    with pytest.raises(InputError, match="--blocks: must be at most 1000 "):
        check_options(Options(blocks=10**6))
    assert "--heights: must be finite heights (got [nan])" in text
    assert "--slab: must be a positive finite number (got nan)" in text


def _frames(n_frames=4, n=5):
    box = box_of(2)
    return [frame(k, 0.5 * k, np.column_stack([np.linspace(-3, 3, n), np.full(n, 10.0 - k)]), box)
            for k in range(n_frames)]


def test_h5md_trajectories_slice_like_lammps_dumps(tmp_path):
    frames = _frames()
    with H5MDWriter(tmp_path / "trajectory.h5", ids=frames[0].ids, species=frames[0].species,
                    box=frames[0].box) as w:
        for f in frames:
            w.write(step=f.step, time=f.time, positions=f.positions, discharge=0)
    write_dump(frames, tmp_path / "dump.silo")
    h5, dump = open_trajectory(tmp_path), LammpsDump([tmp_path / "dump.silo"])
    for index in (slice(1, 3), slice(None), slice(None, None, 2), slice(-2, None), slice(5, 9), slice(3, 0, -1)):
        got, want = h5[index], dump[index]
        assert type(got) is type(want) is list
        assert [f.time for f in got] == [f.time for f in want] == [f.time for f in frames[index]]
        for a, b in zip(got, want):
            np.testing.assert_allclose(a.positions, b.positions)
    assert h5[np.int64(1)].time == h5[-3].time == frames[1].time
    with pytest.raises(IndexError):
        h5[4]
    with pytest.raises(TypeError, match="integer or a slice"):
        h5[1.0]
    h5.close()


def test_frames_out_of_time_order_are_refused():
    # Reversed frames would give "no frame interval in the time window", shuffled ones other
    # numbers for the same frames.
    traj = falling()
    good = Discharge().compute(traj)
    assert np.isfinite(good.rate)
    for bad in (traj[::-1], [traj[0], traj[3], traj[1], traj[2], traj[4], traj[5]]):
        for analysis in (Discharge(), VelocityProfile([20.0]), Diffusion((10.0, 30.0)), Packing()):
            with pytest.raises(ParameterError, match="time order"):
                analysis.compute(bad)
    # frames at one time (a repeated snapshot) are taken
    VelocityProfile([20.0]).compute([traj[0], traj[0], *traj[1:]])


def test_component_1_of_a_2d_trajectory_is_refused():
    # 2D positions are (x, z): component 1 is the height, which would give C(r) of the vertical
    # velocity and a "lateral" displacement equal to minus the drop.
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
    # MeanField.at on a 2D field takes (n, 2): a 3-column array would be read as (x, y), a single
    # point would raise IndexError
    with pytest.raises(ParameterError, match=r"\(n, 2\)"):
        mf2.at(np.array([[0.0, 0.0, 5.0]]))
    with pytest.raises(ParameterError, match=r"\(n, 2\)"):
        mf2.at(np.array([0.0, 5.0]))
    vz = mf2.at(np.array([[0.0, 20.0]]))[0, 1]
    assert vz == pytest.approx(-1.0)                   # every particle falls at 1 d/tau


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


def test_what_is_no_analysis_and_no_dimension_are_refused():
    # compute_all([5], ...) would die in AttributeError on the first frame, and
    # fit_spot_radius(dimension=4) give NaNs as if the data were too thin.
    from siloflow.analysis import compute_all
    traj = falling()
    with pytest.raises(TypeError, match="1: int"):
        compute_all([Discharge(), 5], traj)
    vc = VelocityCorrelation((0.0, 20.0), subtract="region").compute(traj)
    with pytest.raises(ParameterError, match="dimension must be 2 or 3"):
        vc.fit_spot_radius(dimension=4)
    assert len(vc.fit_spot_radius()) == 4


def test_measure_takes_a_path_and_its_default_options(tmp_path):
    """``measure(source, Options())``, as the package's docstring writes it: the options' defaults
    are filled in from the source's geometry (they raised "heights must be finite numbers (got
    None)"), a path is opened as open_source opens it, and an unknown analysis is named."""
    from siloflow.analysis.suite import measure
    from siloflow.cli import main
    run = tmp_path / "void"
    assert main(["run", "void-quick", "--out", str(run), "--quiet", "--no-figures",
                 "--set", "run.duration=4", "--set", "run.snapshot_interval=1"]) == 0
    res = measure(str(run), Options(), only=("profile", "discharge"))
    assert res.profile is not None and np.isfinite(res.discharge.rate)
    with pytest.raises(ValueError, match="only: no analysis named 'bogus'"):
        measure(str(run), only=("bogus",))


def test_results_read_before_compute_say_so_and_neighbours_are_bounded():
    """A result read before compute() names the analysis and compute (it was a bare "no
    attribute 'variance'"); max_neighbours = 1e6 passed and then exhausted the memory."""
    with pytest.raises(AttributeError, match=r"VelocityProfile has no 'variance' yet: its results are set by compute"):
        VelocityProfile([5.0]).variance
    with pytest.raises(ParameterError, match="max_neighbours must be at most 256"):
        NeighbourPersistence(window=(1.0, 5.0), max_neighbours=10**6)


def test_mean_field_axes_must_be_the_trajectorys():
    """On 2D frames, mirror=(1,) folded the field along z (upward flow at the top) and a 3D box
    gridded z over the y range: both are refused, naming the parameter."""
    traj = falling(dimension=2)
    with pytest.raises(ParameterError, match="mirror axis 1 is not a horizontal axis of a 2D trajectory"):
        MeanField(mirror=(1,)).compute(traj)
    with pytest.raises(ParameterError, match="box must give \\[lo, hi\\] for each of the trajectory's 2 axes"):
        MeanField(box=[[-15, 15], [-3, 3], [0, 40]]).compute(traj)
