"""The spot model against docs/physics.md §3, within statistical error (fixed seeds).

Packings are made once per geometry and shared by the runs of a test (the runs differ in
their spot seeds), so that the statistics, not the packing generator, set the cost. Reinsertion
(§3.8) rains a drained particle back onto the packing into a stable pocket, so a bed drained and
rebuilt from the top keeps a dense top.
"""

from functools import lru_cache

import numpy as np
import pytest

from siloflow import _engine, theory
from siloflow.analysis import VelocityProfile
from siloflow.run.loop import frames

R, DZ = 2.5, 0.2


@lru_cache(maxsize=None)
def packing(dim, width, depth, height):
    phi = 0.58 if dim == 3 else 0.80
    pos, (_, overlap, measured) = _engine.random_packing(
        dimension=dim, width=width, depth=depth, fill_height=height, packing_fraction=phi,
        tolerance=0.01, max_sweeps=4000, seed=11, progress=None)
    assert overlap <= 0.01
    pos.setflags(write=False)
    return pos, measured


def engine(dim, width, height, *, orifice, rule="midpoint", b_s=1.5, w=0.02, reinsert=False,
           depth=10.0, seed=1):
    pos, phi = packing(dim, width, depth, height)
    return _engine.SpotModel(positions=np.array(pos), width=width, depth=depth, orifice_width=orifice,
                             orifice_shape="circle" if dim == 3 else "slit", radius=R, b_s=b_s, dz=DZ, w=w,
                             rule=rule, reinsert=reinsert, relax=None, relax_every=1, relax_every_floor=1, relax_tolerance=0.0,
                             ceiling=2 * height + 4 * R, seed=seed, threads=1), phi


def test_kappa_monte_carlo_reproduces_the_reference_values():
    # SPEC.md's table for R = 2.5, dz = 0.2 (docs/physics.md §3.4), which it gives to ±0.01: the
    # Monte Carlo must land within that plus 4 of its own standard errors (0.0015-0.0025 here,
    # so a kappa 4 % off fails).
    ref = {(3, 0.5): 0.80, (3, 1.5): 0.71, (3, 3.0): 0.67, (2, 0.5): 0.79, (2, 1.5): 0.63, (2, 3.0): 0.53}
    for (dim, b_s), want in ref.items():
        k, se = theory.spot_kappa(R, b_s, DZ, dim, n_spots=1_000_000 if dim == 3 else 4_000_000, seed=dim)
        assert se < 0.0025, (dim, b_s, se)
        assert abs(k - want) < 0.01 + 4 * se, (dim, b_s, k, se)
    for dim in (2, 3):
        k, se = theory.spot_kappa(R, 1.5, DZ, dim, rule="start", n_spots=400_000, seed=5)
        assert abs(k - 1.0) < 4 * se and se < 0.005, (dim, k, se)


def _b_p(dim, rule, seed, b_s=1.5, w=0.02, drop=8.0):
    """b_p from the lateral displacement variance against distance dropped in uniform flow
    (the orifice is the whole floor), away from the walls, floor and surface."""
    # Wide enough that the kept particles are beyond a spot's reach (R + a step) of every wall,
    # where mirrored spot steps would change the statistics the Monte Carlo assumes.
    width, depth, height = (60.0, 1.0, 40.0) if dim == 2 else (24.0, 16.0, 28.0)
    model, phi = engine(dim, width, height, orifice=width, rule=rule, b_s=b_s, w=w, depth=depth, seed=seed)
    p0 = model.positions()
    area = width * (depth if dim == 3 else 1.0)
    n_s = phi * (2 * R) ** dim
    volume = np.pi / 6 if dim == 3 else np.pi / 4
    model.inject(int(drop * area * phi / volume / (n_s * w)))  # each spot drains N_s w particles
    p1 = model.positions()
    keep = (p0[:, -1] > 12) & (p0[:, -1] < height - 6) & np.isfinite(p1[:, -1])
    keep &= np.abs(p0[:, 0]) < width / 2 - 4
    if dim == 3:
        keep &= np.abs(p0[:, 1]) < depth / 2 - 4
    d = (p1 - p0)[keep]
    return (d[:, :-1] ** 2).sum() / (2 * (dim - 1) * (-d[:, -1]).sum())


@pytest.mark.parametrize("dim", [2, pytest.param(3, marks=pytest.mark.slow)])
def test_particle_diffusion_b_p_is_kappa_w_b_s(dim):
    b_s, w, seeds = 1.5, 0.02, range(1, 13)
    for rule in ("midpoint", "start"):
        bp = np.array([_b_p(dim, rule, s, b_s=b_s, w=w) for s in seeds]) / (w * b_s)
        kappa, kappa_se = theory.spot_kappa(R, b_s, DZ, dim, rule=rule, n_spots=200_000, seed=9)
        se = np.hypot(bp.std(ddof=1) / np.sqrt(len(bp)), kappa_se)
        assert abs(bp.mean() - kappa) < 4 * se, (rule, bp.mean(), kappa, se)
        if rule == "midpoint":
            midpoint, midpoint_se = bp.mean(), se
    # The two rules are told apart: the midpoint rule diffuses less.
    assert bp.mean() - midpoint > 4 * np.hypot(se, midpoint_se)


def test_velocity_profile_variance_grows_as_2_b_s_z():
    # A narrow slit in a wide 2D silo: the profile at height z is the spot density (variance
    # 2 b_s z plus the orifice's W^2/12) seen through a spot-sized disk (its chord adds R^2/4).
    # Without the chord (intercept 0.08 - 0.1) the intercept check fails by 6 of its errors.
    b_s, width, height, orifice = 1.0, 80.0, 36.0, 1.0
    model, _ = engine(2, width, height, orifice=orifice, b_s=b_s, w=0.02, reinsert=True, seed=3)

    class Clocked:  # 40 spots per frame interval
        def __init__(self):
            self.box = np.array([[-width / 2, width / 2], [0.0, height]])
            self.ids = np.arange(model.n_particles)
            self.species = np.zeros(model.n_particles, dtype=np.int32)
            self.n = 0

        def advance_to(self, t):
            model.inject(int(40 * t) - self.n)
            self.n = int(40 * t)

        positions = staticmethod(model.positions)
        step = property(lambda self: self.n)

        def velocities(self):
            return None

    heights = np.array([8.0, 12.0, 16.0, 20.0, 24.0])
    Clocked().advance_to(150)  # past the start-up transient
    src = Clocked()
    src.n = int(40 * 150)
    # 1,200 frames: the intercept's error (0.2) is then well below the chord's R^2/4 it checks
    vp = VelocityProfile(heights, thickness=2.0, bin_width=1.0, blocks=10).compute(frames(src, np.arange(150, 1350)))
    slope, icpt = np.polyfit(heights, vp.variance, 1, w=1 / vp.variance_err)
    # Straight-line fit errors from the block errors.
    A = np.vstack([heights, np.ones_like(heights)]).T / vp.variance_err[:, None]
    cov = np.linalg.inv(A.T @ A)
    assert abs(slope - 2 * b_s) < 4 * np.sqrt(cov[0, 0]), (slope, np.sqrt(cov[0, 0]))
    # a step's midpoint lies dz/2 above its start with half a step's lateral variance: - b_s dz/2
    assert abs(icpt - (R**2 / 4 + orifice**2 / 12 - b_s * DZ / 2)) < 4 * np.sqrt(cov[1, 1]), (icpt, np.sqrt(cov[1, 1]))


def test_discharge_matches_the_target():
    """Each spot drains N_s w particles, N_s measured on the packing. Over one silo volume of
    drainage (reinserted particles roll into pockets, docs/physics.md §3.8, so that longer runs
    stay on target too: 6.13 per tau against 6 over the second volume of spot-quick; a top
    that stayed loose had drained 10 % less after two volumes)."""
    from siloflow.run.loop import run, steady_rate
    from siloflow.scenario import load_scenario
    from siloflow.io.h5md import H5MDTrajectory
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        scn = load_scenario("spot-quick", ["spot.discharge=6", "run.reinsert=true", "run.duration=200",
                                            "run.snapshot_interval=2"])
        run(scn, f"{tmp}/r", progress=False)
        times, counts = H5MDTrajectory(f"{tmp}/r/trajectory.h5").discharge()
    steady = times >= 50
    # Per-interval counts, in 10 blocks, for an honest error on the mean rate.
    rates = np.diff(counts[steady]) / np.diff(times[steady])
    blocks = np.array([b.mean() for b in np.array_split(rates, 10)])
    mean, se = blocks.mean(), blocks.std(ddof=1) / np.sqrt(len(blocks))
    assert abs(mean - 6.0) < 4 * se, (mean, se)


@lru_cache(maxsize=None)
def _packing_2d(seed):
    pos = _engine.random_packing(dimension=2, width=40.0, depth=10.0, fill_height=50.0, packing_fraction=0.80,
                                 tolerance=0.01, max_sweeps=4000, seed=100 + seed, progress=None)[0]
    pos.setflags(write=False)
    return pos


def _box_deficit(rule, seed):
    """The fraction of the particles of a fixed box above the orifice (|x| < 8, 12 < z < 28), far
    from it, that are missing while a third of the silo drains with reinsertion (before the
    loosely re-deposited top layer gets down to it): the mean count over the last 15 of 20
    samples against the count before. Each seed its own packing: the material that flows into
    the box comes from above it, so one packing's own heterogeneity would be a bias."""
    width, height = 40.0, 50.0
    model = _engine.SpotModel(positions=np.array(_packing_2d(seed)), width=width, depth=10.0, orifice_width=4.0,
                              orifice_shape="slit", radius=R, b_s=1.5, dz=DZ, w=0.02, rule=rule, reinsert=True,
                              relax=None, relax_every=1, relax_every_floor=1, relax_tolerance=0.0, ceiling=2 * height + 4 * R,
                              seed=seed, threads=1)

    def count():
        p = model.positions()
        return np.sum((np.abs(p[:, 0]) < 8) & (p[:, 1] > 12) & (p[:, 1] < 28))

    before = count()
    samples = []
    for _ in range(20):
        model.inject(75)
        samples.append(count())
    return (before - np.mean(samples[5:])) / before


def test_midpoint_rule_conserves_volume_where_the_start_rule_fails():
    # Ten packings and spot streams; the standard error of the mean deficit from their spread
    # (~0.6 %, mostly the packings' own heterogeneity). Measured: midpoint 1.6 +- 0.6 %, start
    # 17.6 +- 1.0 %. The midpoint rule's loss must be consistent with none at 4 standard errors;
    # the start rule's central column drains faster than it is fed, by far more.
    def deficits(rule):
        d = np.array([_box_deficit(rule, seed) for seed in range(1, 11)])
        return d.mean(), d.std(ddof=1) / np.sqrt(len(d))

    mid, mid_se = deficits("midpoint")
    assert abs(mid) < 4 * mid_se and mid_se < 0.01, (mid, mid_se)
    start, start_se = deficits("start")
    assert start - 4 * start_se > 0.1 and start - mid > 4 * np.hypot(start_se, mid_se), (start, start_se, mid)


def test_density_problem_overlaps_grow_in_the_shear_zone():
    from scipy.spatial import cKDTree

    model, _ = engine(2, 40.0, 40.0, orifice=4.0, b_s=1.5, w=0.003, reinsert=True, seed=4)

    def overlapped(region):
        p = model.positions()
        p = p[np.isfinite(p[:, 0])]
        flag = np.zeros(len(p), dtype=bool)
        flag[cKDTree(p).query_pairs(0.9, output_type="ndarray").ravel()] = True  # overlap > 0.1 d
        return flag[region(p)].mean()

    near = lambda q: (np.abs(q[:, 0]) < 6) & (q[:, 1] < 8)  # noqa: E731  shear zone by the orifice
    far = lambda q: (np.abs(q[:, 0]) > 12) & (q[:, 1] > 16) & (q[:, 1] < 30)  # noqa: E731
    history = [(overlapped(near), overlapped(far))]
    assert history[0] == (0.0, 0.0)  # the generated packing is valid
    for _ in range(4):
        model.inject(600)
        history.append((overlapped(near), overlapped(far)))
    near_f, far_f = np.array(history).T
    assert near_f[1] > 0.3 and far_f[1] < 0.1, history  # first near the orifice...
    assert far_f[-1] > far_f[1] and near_f[-1] > 0.5, history  # ...then spreading with the flow


def _uniform_flow_frames(dim, rule, n_frames, seed=1):
    """Frames of uniform spot flux (the orifice is the whole floor), one spot per frame."""
    from siloflow.io.trajectory import Frame

    width, depth, height = (60.0, 1.0, 40.0) if dim == 2 else (24.0, 16.0, 28.0)
    model, _ = engine(dim, width, height, orifice=width, rule=rule, depth=depth, seed=seed, w=0.01)
    box = np.array([[-width / 2, width / 2]] + ([[-depth / 2, depth / 2]] if dim == 3 else []) + [[0, height]])
    ids = np.arange(model.n_particles)
    species = np.zeros(len(ids), dtype=np.int32)
    for k in range(n_frames):
        model.inject(1)
        yield Frame(k, float(k), model.positions(), ids, species, box)


def test_correlation_monte_carlo_reproduces_the_overlap_formula():
    # The start rule's hits are independent of the path: its two-tracer Monte Carlo must give the
    # closed form, whatever the region's shape, within 4 standard errors (~0.003).
    for dim, region in ((2, (16.0, 16.0)), (3, (16.0, 8.0, 16.0))):
        for r in (1.5, 3.0, 4.5):
            c, se = theory.spot_correlation_mc(r, R, 1.5, DZ, dim, "start", region=region, n_spots=100_000, seed=2)
            assert abs(c - theory.spot_correlation(r, R, dim)) < 4 * se and se < 0.01, (dim, r, c, se)


@pytest.mark.parametrize("dim", [2, pytest.param(3, marks=pytest.mark.slow)])
def test_velocity_correlation_follows_the_overlap_formula(dim):
    """C(r) of displacements over one spot passage against docs/physics.md's 2D and 3D formulas.

    Compared from r = 1.5 d: nearer, pairs pile up at contact (r ~ 1) and a bin's centre is not
    its mean distance. The start rule's increments are independent of the spot path, so C(r) is
    exactly the overlap fraction; the midpoint rule's hit condition correlates successive steps
    of one spot, which adds a small tail (a few hundredths, up to beyond 2 R): checked against a
    two-tracer Monte Carlo of the same rule (`theory.spot_correlation_mc`), whose start-rule
    version reproduces the overlap formula."""
    from siloflow.analysis import VelocityCorrelation

    centre, y_range = ((0.0, 20.0), None) if dim == 2 else ((0.0, 16.0), (-4.0, 4.0))
    region = (16.0, 16.0) if dim == 2 else (16.0, 8.0, 16.0)
    for rule in ("start", "midpoint"):
        vc = VelocityCorrelation(centre, side=16.0, y_range=y_range, r_max=7.0, bin_width=0.25,
                                 subtract="none").compute(_uniform_flow_frames(dim, rule, 300))
        far = vc.r >= 1.5
        if rule == "start":
            want, want_err = theory.spot_correlation(vc.r[far], R, dim), 0.0
        else:  # against the two-tracer Monte Carlo, every second bin (0.5 d apart)
            far &= np.isclose((vc.r - 1.5) % 0.5, 0.0) | np.isclose((vc.r - 1.5) % 0.5, 0.5)
            mc = np.array([theory.spot_correlation_mc(r, R, 1.5, DZ, dim, rule, region=region, seed=k)
                           for k, r in enumerate(vc.r[far])])
            want, want_err = mc[:, 0], mc[:, 1]
            # the tail is real: the overlap formula alone misses it by more than the errors
            tail = want - theory.spot_correlation(vc.r[far], R, dim)
            assert np.any(tail > 4 * want_err), (vc.r[far], tail, want_err)
        dev = np.abs(vc.C[far] - want)
        assert np.all(dev < 4 * np.hypot(vc.C_err[far], want_err)), (rule, vc.r[far], vc.C[far], want, vc.C_err[far])
        # ... and it does decay on the spot scale: strong at one spot radius, gone past 2 R.
        assert vc.C[np.argmin(np.abs(vc.r - R))] > 0.3 and np.all(vc.C[vc.r > 2 * R + 0.5] < 0.06)


# The rebuilt top against deposition: random sequential deposition into stable pockets
# (Visscher & Bolsterli 1972) packs at 0.58 in 3D and 0.82 in 2D; a particle left where it first
# touches (ballistic deposition) at 0.397 and 0.626 (measured with this deposit). A run's scatter
# between seeds is sd 0.009 (3D) and 0.007 (2D) (seeds 1-8). In 3D the top packs as deposition
# does; in 2D the spots then move the deposited disks, below 0.82 (0.78 over the 8 seeds) but far
# above ballistic.
def _top_packing_fraction(dim, seed):
    """phi from the particle centres between 1.5 and 6.5 d below the top (the mean of the
    highest centres), 1.5 d or more from the walls, after a relaxed spot run that drains more
    than the bed (w = 0.02) with reinsertion."""
    width, depth, height, spots = (12.0, 6.0, 20.0, 1500) if dim == 3 else (40.0, 1.0, 24.0, 3500)
    pos, _ = _engine.random_packing(dimension=dim, width=width, depth=depth, fill_height=height,
                                    packing_fraction=0.58 if dim == 3 else 0.80, tolerance=0.05,
                                    max_sweeps=300, seed=seed, progress=None)
    model = _engine.SpotModel(positions=np.array(pos), width=width, depth=depth, orifice_width=4.0,
                              orifice_shape="circle" if dim == 3 else "slit", radius=2.5, b_s=1.5, dz=0.2,
                              w=0.02, rule="midpoint", reinsert=True, relax=(0.8, 1.0), relax_every=10,
                              relax_every_floor=2, relax_tolerance=0.015, ceiling=2 * height + 10,
                              seed=seed, threads=1)
    model.inject(spots)
    assert model.discharged > len(pos), "less than a bed drained"
    p = model.positions()
    assert np.isfinite(p).all() and model.n_inside == len(pos)
    z = p[:, -1]
    top = np.sort(z)[-20 if dim == 3 else -5:].mean()
    box = (z > top - 6.5) & (z < top - 1.5) & (np.abs(p[:, 0]) < width / 2 - 1.5)
    area = width - 3.0
    if dim == 3:
        box &= np.abs(p[:, 1]) < depth / 2 - 1.5
        area *= depth - 3.0
    return box.sum() * (np.pi / 6 if dim == 3 else np.pi / 4) / (area * 5.0)


@pytest.mark.parametrize("dim, lo, hi", [(3, 0.58 - 4 * 0.009, 0.58 + 4 * 0.009),
                                         (2, 0.626 + 4 * 0.007, 0.82 + 4 * 0.007)])
def test_a_bed_rebuilt_by_reinsertion_keeps_a_dense_top(dim, lo, hi):
    phi = _top_packing_fraction(dim, seed=1)
    assert lo < phi < hi, (dim, phi)


def test_the_correlation_monte_carlo_takes_a_test_region_of_its_dimension():
    """Its default region has a side per axis (16 d), in 3D as in 2D; a region of the other
    dimension is refused by name."""
    c, se = theory.spot_correlation_mc(1.0, 2.5, 1.5, DZ, 3, "start", n_spots=40_000, seed=3)
    assert abs(c - theory.spot_correlation(1.0, 2.5, 3)) < 4 * se + 0.01
    with pytest.raises(ValueError, match="region must have 3 sides"):
        theory.spot_correlation_mc(1.0, 2.5, 1.5, DZ, 3, region=(16.0, 16.0))
