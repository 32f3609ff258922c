"""Diffusion on random walks of known variance per distance dropped.

Particles fall at a constant speed and take independent lateral Gaussian steps of variance
2 b_p per d dropped, so <dx^2> = 2 b_p dh exactly; a periodic run puts them back at the top.
Bounds are 4 block errors; blocks hold whole tracks, which are independent here. The time
curve's lags come from the frames' actual spacing (the median of the first intervals), so
unevenly spaced frames give the curve of evenly spaced ones; ``Diffusion()`` detrends as the
analysis suite does for the model that wrote the trajectory.
"""

import dataclasses

import numpy as np
import pytest

from siloflow.analysis import Diffusion, Window, collapse
from siloflow.io.h5md import H5MDTrajectory
from siloflow.run import run
from siloflow.scenario import load_scenario
from analysis_synthetic import frame

B_P = 0.05
WINDOW = (30.0, 70.0)


def falling(n_frames, speed, seed, beta=0.0, gamma=0.0, n=3000, height=100.0, dimension=2,
            periodic=True, converge=False, ramp=0):
    """Frames of particles falling at ``speed`` d per frame (dt = 1 tau). Inside the window a
    particle also drifts sideways by ``-beta x_e (z_e - z) (1 + gamma (z_e - 50) / 20)``, where
    ``(x_e, z_e)`` is where it was first seen inside: a drift set by the entry position. With
    ``converge`` it drifts instead with the converging flow of a point orifice at the origin,
    ``dx/dh = -x / (2 z)`` (streamlines x ~ sqrt(z), the kinematic model's): a drift set by where
    the particle is. With ``ramp`` the fall speeds up from nothing to ``speed`` over the first
    ``ramp`` frames, as a silo's discharge does once the orifice opens."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-20, 20, n)
    y = rng.uniform(-3, 3, n)
    z = rng.uniform(0, height, n)
    box = np.array([[-20.0, 20.0]] + ([[-4.0, 4.0]] if dimension == 3 else []) + [[0.0, height]])
    tracking = np.zeros(n, bool)
    xe, ze = np.zeros(n), np.zeros(n)
    gone = np.zeros(n, bool)
    frames = []
    full = speed
    for k in range(n_frames):
        speed = full * min(1.0, (k + 1) / ramp) if ramp else full
        pos = np.column_stack([x, y, z] if dimension == 3 else [x, z])
        pos[gone] = np.nan
        frames.append(frame(k, float(k), pos, box))
        inside = (z > WINDOW[0]) & (z < WINDOW[1]) & ~gone
        new = inside & ~tracking
        xe[new], ze[new] = x[new], z[new]
        tracking = inside
        z = z - speed
        x = x + rng.normal(0, np.sqrt(2 * B_P * speed), n)
        x[tracking] -= beta * xe[tracking] * speed * (1 + gamma * (ze[tracking] - 50) / 20)
        if converge:
            x -= x * speed / (2 * (z + speed))      # the drift at the step's start height
        y = y + rng.normal(0, 0.1, n)
        out = z < 0
        if periodic:
            z[out] += height
        else:
            gone |= out
    return frames


def test_recovers_b_p_and_pe():
    dif = Diffusion(WINDOW, bins=100).compute(falling(500, 0.41, seed=1))
    assert abs(dif.b_p - B_P) < 4 * dif.b_p_err and dif.b_p_err < 0.05 * B_P
    assert abs(dif.Pe - 1 / B_P) < 4 * dif.Pe_err
    # The curve itself: <dx^2> = 2 b_p dh, bin by bin.
    ok = dif.samples > 100
    pull = (dif.variance[ok] - 2 * B_P * dif.dh[ok]) / dif.variance_err[ok]
    assert np.all(np.abs(pull) < 4.5), np.round(pull, 1)
    # Against time: the particles drop 0.41 d per tau, so D_t = 0.41 b_p.
    assert abs(dif.D_t - 0.41 * B_P) < 4 * dif.D_t_err
    assert dif.tracks > 5000


def test_local_mean_drift_is_removed():
    # A drift towards the axis, set by where each particle entered, dwarfs the diffusion; the
    # linear detrend in the entry position removes it, the raw <dx^2> does not.
    frames = falling(500, 0.41, seed=2, beta=0.02, gamma=0.5)
    dif = Diffusion(WINDOW, bins=100, detrend="linear").compute(frames)
    assert abs(dif.b_p - B_P) < 4 * dif.b_p_err and dif.b_p_err < 0.05 * B_P
    raw = Diffusion(WINDOW, bins=100, detrend="none").compute(frames)
    assert raw.b_p > 3 * B_P


def test_converging_flow_is_followed_along_each_path():
    """In a converging flow the mean flow also squeezes each particle's diffusive spread: the
    lateral variance about the streamline grows as 2 b_p z ln(z0 / z), not 2 b_p dh, so a drift
    fitted on the entry position leaves <dx^2>/(2 dh) low (by ~20 % over this window). The
    default ("flow") fits the drift per drop on the one-interval steps and subtracts it
    along each particle's own path: b_p comes back, and so does the steps' own b_p_step."""
    frames = falling(500, 0.41, seed=7, converge=True, n=4000)
    flow = Diffusion(WINDOW, bins=100).compute(frames)
    assert abs(flow.b_p - B_P) < 4 * flow.b_p_err and flow.b_p_err < 0.05 * B_P
    assert abs(flow.b_p_step - B_P) < 0.03 * B_P
    linear = Diffusion(WINDOW, bins=100, detrend="linear").compute(frames)
    assert B_P - linear.b_p > 4 * linear.b_p_err, (linear.b_p, linear.b_p_err)


def test_converging_flow_that_speeds_up():
    """The drift is fitted per distance dropped, not per time: while the flow speeds up (over
    the first 150 of 500 frames here) the streamlines keep their shape, and b_p comes back."""
    flow = Diffusion(WINDOW, bins=100).compute(falling(500, 0.41, seed=8, converge=True, n=4000, ramp=150))
    assert abs(flow.b_p - B_P) < 4 * flow.b_p_err and flow.b_p_err < 0.05 * B_P


def test_collapse_onto_distance_dropped_not_time():
    slow = Diffusion(WINDOW, bins=100).compute(falling(400, 0.41, seed=3))
    fast = Diffusion(WINDOW, bins=50).compute(falling(400, 0.82, seed=4))
    check = collapse([slow, fast], ["slow", "fast"])
    assert check["collapses_on_distance"] and not check["collapses_on_time"]
    assert check["time"]["p"] < 1e-6
    assert fast.D_t == pytest.approx(2 * slow.D_t, rel=0.1)


def test_the_linear_detrend_of_y_is_in_y():
    """3D, the walk and its drift (set by the entry position) in y, x only jittering: the
    linear detrend of component 1 fits the drift against the entry y (it took the entry x,
    left the drift in and read b_p twelve times too high)."""
    frames = []
    for f in falling(500, 0.41, seed=2, beta=0.02, gamma=0.5, dimension=3):
        frames.append(dataclasses.replace(f, positions=f.positions[:, [1, 0, 2]], box=f.box[[1, 0, 2]]))
    dif = Diffusion(WINDOW, bins=100, detrend="linear", component=1).compute(frames)
    assert abs(dif.b_p - B_P) < 4 * dif.b_p_err and dif.b_p_err < 0.05 * B_P
    # a depth range open at both ends is the whole depth: the same fit as no range (its centre
    # and scale were infinite, the drift terms NaN)
    open_y = Diffusion(Window(z=WINDOW, y=(-np.inf, np.inf)), bins=100, detrend="linear", component=1).compute(frames)
    assert np.isfinite(open_y.b_p) and open_y.b_p == pytest.approx(dif.b_p, rel=1e-9)


def test_3d_window_with_x_range_and_particles_that_leave():
    # Non-periodic: particles that reach the floor leave (NaN) and their tracks end.
    frames = falling(300, 0.41, seed=5, dimension=3, periodic=False)
    assert np.isnan(frames[-1].positions).any()
    dif = Diffusion(Window(z=WINDOW, x=(-10.0, 10.0), y=(-2.0, 2.0)), bins=100).compute(frames)
    assert abs(dif.b_p - B_P) < 4 * dif.b_p_err


def test_empty_window_and_single_frame():
    frames = falling(5, 0.41, seed=6, n=200)
    empty = Diffusion((500.0, 600.0)).compute(frames)
    assert empty.tracks == 0 and np.isnan(empty.b_p) and np.all(empty.samples == 0)
    one = Diffusion(WINDOW).compute(frames[:1])
    assert one.tracks > 0 and np.isnan(one.b_p) and np.isnan(one.Pe)
    with pytest.raises(ValueError, match="no frame"):
        Diffusion(WINDOW, start=100.0).compute(frames)
    with pytest.raises(ValueError, match="lo < hi"):
        Diffusion((70.0, 30.0))


def void_window_b_p(seed, orifice_width, duration=200.0):
    """Window b_p of a void-quick run that keeps flowing (drained particles are reinserted at the
    surface, so the fill, the flow and the window stay the same all run), analysed as the suite
    analyses void runs: the window 0.4-0.9 of the fill high and 0.6 of the width wide, with
    default_detrend("void")."""
    from siloflow.analysis.diffusion import default_detrend
    from siloflow.models import build_model
    from siloflow.run import frames
    from siloflow.scenario import load_scenario

    scn = load_scenario("void-quick", [f"seed={seed}", f"run.duration={duration}", "run.reinsert=true",
                                       f"orifice.width={orifice_width}"])
    c = scn.container
    model = build_model(scn)
    dif = Diffusion(Window(z=(0.4 * c.fill_height, 0.9 * c.fill_height), x=(-0.3 * c.width, 0.3 * c.width)),
                    detrend=default_detrend(model.name))
    return dif.compute(frames(model, np.arange(0.0, duration + 1.0, 1.0)))


def test_the_void_lattices_window_b_p_is_its_b():
    """The void model's tracers diffuse with the voids' b = d_x^2 / (2 h) = 0.1443 d
    (docs/physics.md §2.3), and the window analysis gives it back where the flow does not
    converge: an orifice as wide as the silo feeds voids uniformly, so eta is flat, there is no
    drift and <dx^2> = 2 b dh exactly (independent +-d_x steps). 20 seeds of 200 tau (~5 s).

    Statistics: each run's b_p carries a block error of 0.003-0.005 d (2-3.5 % of b); the
    seeds are independent, so the mean over 20 of them has standard error sd / sqrt(20),
    ~0.0006 d (0.4 % of b; the block errors give the same, 0.0007 d). Require each run precise
    (b_p_err < 5 % of b), the mean to within 4 of its standard errors of b (t with 19 degrees of
    freedom: P(|t| > 4) = 8e-4), and that standard error below 1.25 % of b so that 4 of them
    stay under 5 %: a b off by 5 % or more fails. Seeds 1-30 give 0.1440 +- 0.0005 d."""
    from siloflow import theory

    b = theory.lattice_b()
    runs = [void_window_b_p(seed, orifice_width=30.0) for seed in range(1, 21)]
    b_p = np.array([r.b_p for r in runs])
    err = np.array([r.b_p_err for r in runs])
    mean, sem = b_p.mean(), b_p.std(ddof=1) / np.sqrt(len(b_p))
    assert np.all(err < 0.05 * b), err
    assert sem < 0.0125 * b, sem
    assert abs(mean - b) < 4 * sem, (mean, sem, b)


def test_a_converging_void_flow_puts_the_window_b_p_below_b():
    """Through void-quick's 3 d orifice the flow converges, and the mean flow squeezes each
    tracer's spread: about its mean path x0 z / z0 the variance is the bridge's
    2 b dh (z0 - dh) / z0 < 2 b dh (docs/physics.md §2.3), which a detrend on the entry position
    cannot undo. So there the window b_p is not the lattice's b but below it: seeds 1-6 give
    0.129 +- 0.001 d, 0.89 b, 15 standard errors (as in the test above) below b. Its size is
    not predicted here (no closed form for this window's weighting of the bridge yet), only
    its sign, to 4 standard errors."""
    from siloflow import theory

    b = theory.lattice_b()
    runs = [void_window_b_p(seed, orifice_width=3.0) for seed in range(1, 7)]
    b_p = np.array([r.b_p for r in runs])
    mean, sem = b_p.mean(), b_p.std(ddof=1) / np.sqrt(len(b_p))
    assert np.all(np.array([r.b_p_err for r in runs]) < 0.05 * b)
    assert b - mean > 4 * sem, (mean, sem, b)


def test_a_shorter_last_interval_joins_no_lag_bin():
    """A run whose duration falls between snapshots ends with a shorter interval: its last frame's
    times since entry lie between the lag bins, and go into none (rounded, t + 0.5 went into the
    bin of t or t + 1). The drop curve keeps them."""
    frames = falling(12, 1.0, seed=3)
    short = frames[:-1] + [frames[-1].__class__(**{**frames[-1].__dict__, "time": frames[-2].time + 0.5})]
    whole, cut = Diffusion(WINDOW, detrend="none").compute(frames[:-1]), Diffusion(WINDOW, detrend="none").compute(short)
    np.testing.assert_array_equal(cut.lag, whole.lag)
    np.testing.assert_array_equal(cut.lag_samples, whole.lag_samples)
    assert cut.samples.sum() > whole.samples.sum()


def test_a_bed_that_hardly_moves_has_no_b_p():
    """Particles that drop a few thousandths of a bin (a jammed silo: ~0.001 d over the run) give
    no b_p: NaN, not a number from that first bin's variance over its tiny drop."""
    frames = falling(30, 0.002, seed=4)
    d = Diffusion(WINDOW, detrend="none").compute(frames)
    assert d.tracks > 0 and np.count_nonzero(d.samples >= d.min_samples) == 1 and d.dh[0] < 0.1
    assert np.isnan(d.b_p) and np.isnan(d.Pe)
    moving = Diffusion(WINDOW, detrend="none").compute(falling(30, 1.0, seed=4))
    assert np.isfinite(moving.b_p)


def test_diffusion_chooses_the_detrend_of_the_model_that_wrote_the_trajectory(tmp_path):
    """``Diffusion()`` on a void run's trajectory detrends as the analysis suite does ("linear":
    the "flow" fit puts the lattice's b_p at ~1.5 b, docs/measurements.md §5.4), and keeps "flow"
    where the model is not known (frames without a file, dumps)."""
    out = tmp_path / "void"
    run(load_scenario("void-quick", ["run.duration=20"]), out, progress=False)
    traj = H5MDTrajectory(out / "trajectory.h5")
    assert traj.model == "void"
    auto = Diffusion((5.0, 15.0)).compute(traj)
    linear = Diffusion((5.0, 15.0), detrend="linear").compute(traj)
    assert auto.detrend == "linear" and auto.b_p == linear.b_p
    assert Diffusion((5.0, 15.0)).compute(list(traj)).detrend == "flow"
    # (b_p against the lattice's b, with statistical bounds, is the void tests' below: this
    # run's orifice makes the flow converge, b_p ~0.9 b, which a bound here would only blur)
    assert np.isfinite(auto.b_p) and 0 < auto.b_p_err < 0.2 * auto.b_p


def _retimed(frames, times):
    """The frames at other times."""
    return [dataclasses.replace(f, time=float(t)) for f, t in zip(frames, times)]


def test_diffusion_lags_come_from_the_frames_actual_spacing():
    """Unevenly spaced frames (a repeated first frame, dumps that start at another spacing, a
    first interval off the others' grid) give the time curve of the evenly spaced ones; with the
    first interval as the unit they would give no curve, only the even lags, or every 13th."""
    frames = falling(60, 1.0, seed=5)
    even = Diffusion(WINDOW, detrend="none").compute(frames)
    assert np.allclose(even.lag[:5], [1, 2, 3, 4, 5]) and abs(even.D_t - 0.05) < 4 * even.D_t_err

    repeated = Diffusion(WINDOW, detrend="none").compute([frames[0]] + frames)
    np.testing.assert_allclose(repeated.lag, even.lag)
    np.testing.assert_array_equal(repeated.lag_samples, even.lag_samples)
    np.testing.assert_allclose(repeated.time_variance, even.time_variance, rtol=1e-12)

    coarse_first = Diffusion(WINDOW, detrend="none").compute([frames[0]] + frames[2:])   # intervals 2, 1, 1, ...
    assert np.allclose(coarse_first.lag[:5], [1, 2, 3, 4, 5])
    assert coarse_first.lag_samples.sum() > 0.95 * even.lag_samples.sum()
    assert abs(coarse_first.D_t - even.D_t) < 0.01 * even.D_t

    # the first interval 1.3 where the others are 1: the tracks that entered in frame 0 are off
    # the grid (k + 0.3 tau) and join no bin; the others keep theirs
    off = Diffusion(WINDOW, detrend="none").compute(_retimed(frames, [-0.3] + list(range(1, 60))))
    assert np.allclose(off.lag[:5], [1, 2, 3, 4, 5])
    assert off.lag_samples.sum() > 0.5 * even.lag_samples.sum()
    assert abs(off.D_t - 0.05) < 4 * off.D_t_err

    # varying intervals all along (1, 2 and 3 tau: the frames a sampler kept): the lags that
    # the frames have, at whole intervals; with "flow" too
    keep = np.r_[0, 2, np.flatnonzero(np.random.default_rng(1).random(60) < 0.6)]
    keep = np.unique(keep[keep != 1])
    some = [frames[k] for k in keep]
    for detrend in ("none", "flow"):
        d = Diffusion(WINDOW, detrend=detrend).compute(some)
        assert np.allclose(d.lag, np.rint(d.lag)) and d.lag[0] == 1.0
        assert abs(d.D_t - 0.05) < 4 * d.D_t_err, (detrend, d.D_t, d.D_t_err)
