"""The relaxed spot model against DEM from the same settled bed (issue 11 §2, small version; the
chapter-sized comparison is benchmarks/chapter_comparison.py).

A 16 × 6 d silo with a circular orifice of radius 2.5, ~3,000 spheres: a random packing settled
by DEM with the floor closed, then drained from that same state for 12 tau by DEM and by the
relaxed spot model (the default relaxation, "auto") at DEM's discharge (its rate over
t >= 2 tau), both with periodic reinsertion. The packing is measured over 2 <= t <= 6 tau in the
region over the orifice (|x| < 5, |y| < 2, 3 < z < 20), 10 frames of ~830 centres each; the
discharge over 2 <= t <= 12 tau.
"""

from __future__ import annotations

import numpy as np
import pytest

from siloflow.analysis import Packing
from siloflow.io import open_source
from siloflow.run.loop import run
from siloflow.scenario import load_scenario

pytestmark = pytest.mark.slow

HEIGHT = 30.0
GEOMETRY = ["dimension=3", "container.width=16.0", "container.depth=6.0", f"container.fill_height={HEIGHT}",
            'orifice.shape="circle"', "orifice.width=5.0", "run.reinsert=true"]
REGION = [(-5.0, 5.0), (-2.0, 2.0), (3.0, 20.0)]
#: The runs' length: the discharge is compared over START <= t <= DURATION, ~130 particles a run.
DURATION = 12.0
#: After the start transient: the first particle leaves at 1-1.5 tau (DEM and the spot model alike).
START = 2.0
#: The packing analyses' last frame (and the frame of DEM's the spot_from_dem run starts from).
PACKING_STOP = 6.0
INTERVAL = 0.5


def steady_rate(counts, start: float = START) -> tuple[float, float, float]:
    """``(rate, events, duration)``: particles out per tau over ``t >= start`` from a run's recorded
    cumulative count (``(times, counts)``, H5MD /observables/discharge, one entry per frame)."""
    times, cumulative = (np.asarray(x, dtype=np.float64) for x in counts)
    i = int(np.searchsorted(times, start - 1e-9))
    events, duration = cumulative[-1] - cumulative[i], times[-1] - times[i]
    return float(events / duration), float(events), float(duration)


def rate_comparison(dem_counts, spot_counts, start: float = START) -> tuple[float, float, float]:
    """``(dem rate, spot rate, sigma of their difference)`` over ``t >= start``, each rate's error
    Poisson, sqrt(events) / duration. Poisson errs on the safe side here: the counts per 0.5 tau
    frame interval are sub-Poisson (variance / mean 0.5 for DEM, 0.3-1.0 for the spot run, in a
    14 tau trial run of this set-up), and block errors from ~10 blocks are themselves uncertain
    by ~25 %."""
    (q_dem, n_dem, t_dem), (q_spot, n_spot, t_spot) = steady_rate(dem_counts, start), steady_rate(spot_counts, start)
    return q_dem, q_spot, float(np.hypot(np.sqrt(n_dem) / t_dem, np.sqrt(n_spot) / t_spot))


@pytest.fixture(scope="module")
def drained(tmp_path_factory):
    """{"dem": Packing, "spot": Packing, "spot_from_dem": Packing} of the drained runs (the last
    a spot run from DEM's dilated frame at PACKING_STOP), and both models' recorded discharge
    counts, (times, cumulative count). The spot runs are asked for DEM's rate over t >= START,
    its discharge after the start transient, as compare calibrates it (docs/calibration.md §6.1)."""
    out = tmp_path_factory.mktemp("spot-vs-dem")
    frames = [f"run.snapshot_interval={INTERVAL}", f"run.duration={DURATION}"]
    # the spot model's generated packing (phi = 0.58, overlaps < 0.01 d), settled by DEM
    run(load_scenario("spot-quick", GEOMETRY + ["run.duration=0.01", "run.snapshot_interval=0.01"]),
        out / "gen", progress=False)
    run(load_scenario("dem-quick", GEOMETRY + [f"particles.from={out / 'gen' / 'trajectory.h5'}@0", "orifice.width=0",
                                               "run.duration=2", "run.snapshot_interval=1"]),
        out / "settled", progress=False, threads=1)
    bed = f"particles.from={out / 'settled' / 'trajectory.h5'}@2"
    dem = run(load_scenario("dem-quick", GEOMETRY + [bed, *frames, f"run.reinsert_height={HEIGHT + 2}"]),
              out / "dem", progress=False, threads=1)
    dem_counts = open_source(str(out / "dem")).discharge_counts
    rate = steady_rate(dem_counts)[0]
    spot = run(load_scenario("spot-quick", GEOMETRY + [bed, *frames, f"spot.discharge={rate!r}", "spot.relax=true",
                                                       "spot.b_s=1.5", "spot.radius=2.5"]),
               out / "spot", progress=False)
    spot_counts = open_source(str(out / "spot")).discharge_counts
    dilated = f"particles.from={out / 'dem' / 'trajectory.h5'}@{round(PACKING_STOP / INTERVAL)}"
    run(load_scenario("spot-quick", GEOMETRY + [dilated, f"run.snapshot_interval={INTERVAL}",
                                                f"run.duration={PACKING_STOP}", f"spot.discharge={rate!r}",
                                                "spot.relax=true", "spot.b_s=1.5", "spot.radius=2.5"]),
        out / "spot_from_dem", progress=False)
    packings = {name: Packing(region=REGION, start=START, stop=PACKING_STOP, blocks=4).compute(
        open_source(str(out / name)).trajectory) for name in ("dem", "spot", "spot_from_dem")}
    assert dem["discharged"] == dem_counts[1][-1] and spot["discharged"] == spot_counts[1][-1]
    return packings, dem_counts, spot_counts


def test_both_drain_and_the_spot_packing_stays_valid(drained):
    """Both runs drain, the spot model at DEM's rate, and under 1 % of the spot model's particles
    overlap a neighbour by more than 0.1 d (measured 0.03 %, 0.06 % relaxing every 4th step
    everywhere; the basic model has 34-45 % here).

    The spot run is asked for DEM's rate over t >= START, so over that window the two rates
    (particles per tau) agree within 4 sigma of their difference, Poisson errors of the two
    counts (rate_comparison). That sigma must be at most 14 % of DEM's rate, so that a spot run
    at half DEM's rate (sigma then sqrt(0.75) of it) is beyond 4 sigma: 0.5 / (0.14 sqrt(0.75))
    = 4.1. The 10 tau window gives ~12 % (6 tau gave ~22 %: a half-rate run passed the old
    0.4-1.6 count window). Measured: DEM 13.40 +- 1.16 per tau, spot 12.80, sigma 1.62
    (12.1 %), pull -0.37; a spot run at half the rate from the same bed: 6.30, -5.1 sigma."""
    p, dem_counts, spot_counts = drained
    q_dem, q_spot, sigma = rate_comparison(dem_counts, spot_counts)
    measured = dict(dem=q_dem, spot=q_spot, sigma=sigma, pull=(q_spot - q_dem) / sigma)
    assert sigma <= 0.14 * q_dem, measured
    assert abs(q_spot - q_dem) < 4 * sigma, measured
    assert p["dem"].mean_overlap_fraction < 0.01
    assert p["spot"].mean_overlap_fraction < 0.01, p["spot"].overlap_fraction


def test_g_of_r_peaks_where_dem_has_them(drained):
    """Issue 11 §2's bounds: both peaks of g(r) within 0.05 d of DEM's, heights within 20 %
    (measured: 1.003 / 1.002 d, heights 9.04 / 8.03, 8.35 with no relaxation tolerance; second
    shell 1.95 / 1.94 d, 1.52 / 1.50)."""
    p, _, _ = drained
    dem, spot = p["dem"].g_peaks(), p["spot"].g_peaks()
    for k in (0, 1):
        assert abs(spot[k].position - dem[k].position) < 0.05, (k, dem[k], spot[k])
        assert abs(spot[k].height / dem[k].height - 1.0) < 0.2, (k, dem[k], spot[k])


@pytest.mark.xfail(strict=True, reason="measured shortfall (issue 11 §2): the flowing DEM bed dilates "
                   "(phi 0.643 -> 0.634 here, 6 tau) and the relaxed spot model compacts it (-> 0.649; "
                   "0.654 relaxing every 4th step everywhere)")
def test_packing_fraction_within_one_percent_of_dem(drained):
    """§2 asks the spot model's bulk packing fraction within 1 % of DEM's. DEM's flowing zone
    dilates (Reynolds dilatancy; the chapter: ~5 % from static to flowing) while the spot model
    has no mechanism for it (its free volume leaves with each spot, which climbs in one go) and
    its relaxation, removing overlaps only, slowly compacts a random packing. Strict: passes
    only when the model has what it lacks."""
    p, _, _ = drained
    dem, spot = p["dem"].mean_packing_fraction, p["spot"].mean_packing_fraction
    assert abs(spot / dem - 1.0) < 0.01, (dem, spot)


def test_the_shortfall_is_dems_dilation_which_the_spot_model_lacks(drained):
    """Why the bound above fails (benchmarks/spot_density.py at the chapter's scale): started
    from DEM's own frame at PACKING_STOP, once DEM has dilated, the same spot run sits much nearer DEM's
    packing fraction than the one started from the bed. The gap is DEM's dilation, which the
    spot model never makes, more than anything the spot model does to the packing (measured:
    DEM 0.634; spot from the bed 0.650, +2.6 %; from DEM's frame 0.633, −0.08 %)."""
    p, _, _ = drained
    dem, bed, dilated = (p[k].mean_packing_fraction for k in ("dem", "spot", "spot_from_dem"))
    assert abs(dilated - dem) < 0.5 * abs(bed - dem), (dem, bed, dilated)
