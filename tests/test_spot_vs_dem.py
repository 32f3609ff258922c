"""The relaxed spot model against DEM from the same settled bed (issue 11 §2, small version; the
chapter-sized comparison is benchmarks/chapter_comparison.py).

A 16 × 6 d silo with a circular orifice of radius 2.5, ~3,000 spheres: a random packing settled
by DEM with the floor closed, then drained from that same state for 6 tau by DEM and by the
relaxed spot model (the default relaxation, "auto") at DEM's discharge, both with
periodic reinsertion. Measured over t >= 2 tau in the region over the orifice (|x| < 5,
|y| < 2, 3 < z < 20), 10 frames of ~830 centres each.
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
DURATION = 6.0


@pytest.fixture(scope="module")
def drained(tmp_path_factory):
    """{"dem": Packing, "spot": Packing, "spot_from_dem": Packing} of the drained runs (the last
    a spot run from DEM's dilated last frame), and both models' discharge."""
    out = tmp_path_factory.mktemp("spot-vs-dem")
    frames = ["run.snapshot_interval=0.5", f"run.duration={DURATION}"]
    # the spot model's generated packing (phi = 0.58, overlaps < 0.01 d), settled by DEM
    run(load_scenario("spot-quick", GEOMETRY + ["run.duration=0.01", "run.snapshot_interval=0.01"]),
        out / "gen", progress=False)
    run(load_scenario("dem-quick", GEOMETRY + [f"particles.from={out / 'gen' / 'trajectory.h5'}@0", "orifice.width=0",
                                               "run.duration=2", "run.snapshot_interval=1"]),
        out / "settled", progress=False, threads=1)
    bed = f"particles.from={out / 'settled' / 'trajectory.h5'}@2"
    dem = run(load_scenario("dem-quick", GEOMETRY + [bed, *frames, f"run.reinsert_height={HEIGHT + 2}"]),
              out / "dem", progress=False, threads=1)
    rate = dem["discharged"] / DURATION
    spot = run(load_scenario("spot-quick", GEOMETRY + [bed, *frames, f"spot.discharge={rate!r}", "spot.relax=true",
                                                       "spot.b_s=1.5", "spot.radius=2.5"]),
               out / "spot", progress=False)
    run(load_scenario("spot-quick", GEOMETRY + [f"particles.from={out / 'dem' / 'trajectory.h5'}@-1", *frames,
                                                f"spot.discharge={rate!r}", "spot.relax=true", "spot.b_s=1.5",
                                                "spot.radius=2.5"]), out / "spot_from_dem", progress=False)
    packings = {name: Packing(region=REGION, start=2.0, blocks=4).compute(open_source(str(out / name)).trajectory)
                for name in ("dem", "spot", "spot_from_dem")}
    return packings, dem["discharged"], spot["discharged"]


def test_both_drain_and_the_spot_packing_stays_valid(drained):
    """Both runs drain (DEM ~60 particles, the spot model at DEM's rate within its transient's
    spread), and under 1 % of the spot model's particles overlap a neighbour by more than
    0.1 d (measured 0.02 %, 0.06 % relaxing every 4th step everywhere; the basic model has
    34-45 % here)."""
    p, n_dem, n_spot = drained
    assert n_dem > 30 and 0.4 * n_dem < n_spot < 1.6 * n_dem, (n_dem, n_spot)
    assert p["dem"].mean_overlap_fraction < 0.01
    assert p["spot"].mean_overlap_fraction < 0.01, p["spot"].overlap_fraction


def test_g_of_r_peaks_where_dem_has_them(drained):
    """Issue 11 §2's bounds: both peaks of g(r) within 0.05 d of DEM's, heights within 20 %
    (measured: 1.002 / 1.002 d, heights 9.04 / 9.11; second shell 1.95 / 1.95 d, 1.52 / 1.55)."""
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
    from DEM's own last frame, once DEM has dilated, the same spot run sits much nearer DEM's
    packing fraction than the one started from the bed. The gap is DEM's dilation, which the
    spot model never makes, more than anything the spot model does to the packing (measured:
    DEM 0.634; spot from the bed 0.648, +2.2 %; from DEM's last frame 0.629, -0.8 %)."""
    p, _, _ = drained
    dem, bed, dilated = (p[k].mean_packing_fraction for k in ("dem", "spot", "spot_from_dem"))
    assert abs(dilated - dem) < 0.5 * abs(bed - dem), (dem, bed, dilated)
