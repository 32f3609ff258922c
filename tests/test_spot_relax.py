"""Spot model with elastic relaxation (docs/physics.md §7): packings stay valid, the block keeps the
spot's mean motion. Each case drains the same packing with and without relaxation, so that
the basic model's density problem (docs/physics.md §3) is the control."""

import numpy as np
import pytest

from siloflow.analysis.packing import particle_overlaps
from siloflow.scenario import load_scenario
from siloflow.models.spot import SpotModel

SILO_3D = ["dimension=3", "container.width=12.0", "container.depth=6.0", "container.fill_height=16.0",
           'orifice.shape="circle"', "orifice.width=6.0", "spot.discharge=10.0", "run.reinsert=true"]


def drained_model(relax, extra, duration):
    m = SpotModel(load_scenario("spot-quick", [f"spot.relax={relax}", *extra]))
    start = m.positions().copy()
    m.advance_to(duration)
    return m, start


def overlaps(positions):
    p = positions[np.isfinite(positions[:, 0])]
    return particle_overlaps(p, np.full(len(p), 0.5))[1]


def column_fraction(m, positions, z0, z1):
    """Packing fraction (centres counted) of the column over the orifice, z0 < z < z1."""
    p = positions[np.isfinite(positions[:, 0])]
    r = 3.0
    sel = (np.abs(p[:, 0]) < r) & (p[:, -1] >= z0) & (p[:, -1] < z1)
    if m.dimension == 3:
        depth = m.box[1, 1] - m.box[1, 0]
        return sel.sum() * np.pi / 6 / (2 * r * depth * (z1 - z0))
    return sel.sum() * np.pi / 4 / (2 * r * (z1 - z0))


@pytest.fixture(scope="module")
def silo_3d():
    """The basic model; relaxation after every step (settling every overlap, as Rycroft et al.:
    relax_tolerance 0) and every 10th; and the default ("auto":
    every 20th, every 2nd near the floor at this w = 0.01; at half the w, every 20th and 4th)."""
    return {"false": drained_model("false", SILO_3D, 30.0),
            "true": drained_model("true", SILO_3D + ["spot.relax_every=1", "spot.relax_tolerance=0"], 30.0),
            "every10": drained_model("true", SILO_3D + ["spot.relax_every=10"], 30.0),
            "auto": drained_model("true", SILO_3D, 30.0),
            "auto_w005": drained_model("true", SILO_3D + ["spot.w=0.005"], 30.0),
            # more packings and spot streams, for the seed-to-seed scatter: two for every 10th
            # step, whose compaction is far beyond it; 29 for "auto", whose column change (its
            # spread 0.01 from one packing to the next) is bounded
            **{f"{name}_seed{seed}": drained_model("true", SILO_3D + extra + [f"seed={seed}"], 30.0)
               for name, extra, seeds in (("every10", ["spot.relax_every=10"], (2, 3)), ("auto", [], range(2, 31)))
               for seed in seeds}}


def test_relaxation_keeps_a_draining_3d_packing_valid(silo_3d):
    """After ~300 particles drained (about a third of the silo, reinserted on top), the basic
    model has most particles overlapping by more than 0.1 d; with relaxation almost none do,
    and the column over the orifice keeps its packing fraction (counting error ~0.01). (With
    the default tolerance, what is left is the overlaps under it: see the "auto" runs below.)"""
    (basic, start), (relaxed, _) = silo_3d["false"], silo_3d["true"]
    assert basic.discharged > 200 and relaxed.discharged > 200
    assert np.mean(overlaps(basic.positions()) > 0.1) > 0.3
    ov = overlaps(relaxed.positions())
    assert np.mean(ov > 0.1) < 0.01 and ov.mean() < 0.01, (np.mean(ov > 0.1), ov.mean())
    before = column_fraction(relaxed, start, 1.0, 10.0)
    assert abs(column_fraction(relaxed, relaxed.positions(), 1.0, 10.0) - before) < 0.04


def test_the_automatic_intervals_relax_more_often_near_the_floor(silo_3d):
    """spot.relax_every = "auto" (the default) relaxes when the block has moved k w dz = 0.04 d
    in the bulk (at most 4 relax_reach / dz = 20 steps) and 0.004 d near the floor, where the
    floor stops the block and what it pushes down piles up beside the orifice. Relaxing every
    10th step everywhere leaves 2.7-4.9 % overlapping by more than 0.1 d (~45 particles), nearly
    all within 5 d of the floor, a mean overlap of 0.030-0.032 d, and compacts the column over
    the orifice by 0.04-0.05 (seeds 1-3); "auto", with half as many relaxations in the bulk,
    leaves 0-0.5 % (0-3 particles), 0.016-0.018 d (the overlaps under the 0.015 d tolerance
    included), and keeps the column (+0.004 ± 0.002 over seeds 1-30; before the reinserted
    particles rolled into pockets, docs/physics.md §3.8, their loose top let it spread: -0.001).
    Each spot still drains about N_s w particles (1.01-1.06 measured)."""
    (every10, start10), (auto, start), (half_w, start_h) = silo_3d["every10"], silo_3d["auto"], silo_3d["auto_w005"]
    assert (every10.relax_every, every10.relax_every_floor) == (10, 10)
    assert (auto.relax_every, auto.relax_every_floor) == (20, 2)
    assert (half_w.relax_every, half_w.relax_every_floor) == (20, 4)
    p = every10.positions()
    ov10, z10 = overlaps(p), p[np.isfinite(p[:, 0])][:, -1]
    # near the floor: 95-100 % of them within 5 d (seeds 1-3), where uniformly ~30 % would be
    assert np.mean(ov10 > 0.1) > 0.015 and np.mean(z10[ov10 > 0.1] < 5.0) > 0.9, np.mean(ov10 > 0.1)
    for m, s0 in ((auto, start), (half_w, start_h)):
        assert m.discharged > 200
        ov = overlaps(m.positions())
        assert np.mean(ov > 0.1) < 0.005 and ov.mean() < 0.6 * ov10.mean(), (np.mean(ov > 0.1), ov.mean())

    # Over three packings and spot streams every 10th step (seeds 1-3: the column's change is
    # 0.042-0.053, each spot drains 0.88-0.89 N_s w) and 30 "auto" (seeds 1-30: mean +0.0041,
    # standard error 0.0019; nine seeds left 0.0027, too wide to bound it), means and their
    # standard errors from the seeds' spread:
    def over_seeds(name):
        runs = [silo_3d[name]] + [v for k, v in silo_3d.items() if k.startswith(f"{name}_seed")]
        dphi = [column_fraction(m, m.positions(), 1.0, 10.0) - column_fraction(m, s0, 1.0, 10.0) for m, s0 in runs]
        drains = [m.discharged / m.engine.spots / (m.n_s * m.w) for m, _ in runs]
        return [(np.mean(v), np.std(v, ddof=1) / np.sqrt(len(v))) for v in (dphi, drains)]

    (d10, d10_se), (r10, _) = over_seeds("every10")
    (d, d_se), (r, r_se) = over_seeds("auto")
    # "auto" keeps the column (within 0.01, one packing's spread, at 3 standard errors of 30
    # packings: 99.7 % one-sided with Student's t), relaxing every 10th step compacts it by far
    # more than the scatter, and each spot drains N_s w within 10 % (the relaxed column
    # dilates a little, so a little more); every 10th, less.
    assert abs(d) + 3 * d_se < 0.01, (d, d_se)
    assert d10 - d > 4 * np.hypot(d10_se, d_se) and d10 - d > 0.02, (d10, d10_se, d, d_se)
    assert abs(r - 1) + 4 * r_se < 0.1 and r10 < r, (r, r_se, r10)
    assert SpotModel(load_scenario("spot-quick", ["spot.relax=true"])).relax_every == 20


def test_relaxation_keeps_the_block_motion(silo_3d):
    """Each spot still drains about N_s w particles (the relaxation's push-back on the block is
    taken back): measured 1.06 N_s w here (1.1-1.2 in a 20 x 8 d silo), where taking back
    nothing drained ~0.7 N_s w (in 2D) and the basic model drains 0.79. The count's own error is ~6 %; the
    bound allows the dilating column to drain a little more than the packing's N_s predicts."""
    m, _ = silo_3d["true"]
    per_spot = m.discharged / m.engine.spots
    assert 0.9 < per_spot / (m.n_s * m.w) < 1.3, (per_spot, m.n_s * m.w)
    assert m.engine.relax_moves > m.engine.particle_moves  # the shell beyond the spot relaxes too
    basic, _ = silo_3d["false"]
    assert basic.engine.relax_moves == 0


def test_relaxation_in_2d_removes_most_overlaps():
    """2D disks pack denser and order near the floor; relaxation still takes the fraction
    overlapping by more than 0.1 d from ~80 % to under 10 % (what is left sits by the floor),
    and the mean overlap (gaps count 0) to a tenth: 0.021-0.028 d against 0.23-0.25 d (seeds
    1-4). (A mean that counted gaps as negative overlaps read lower while reinserted disks lay
    loose on top.)"""
    extra = ["run.reinsert=true"]
    (basic, _), (relaxed, _) = (drained_model(r, extra + ["spot.relax_every=1"], 40.0) for r in ("false", "true"))
    ob, ov = overlaps(basic.positions()), overlaps(relaxed.positions())
    assert np.mean(ob > 0.1) > 0.5
    mean, mean_basic = np.maximum(ov, 0.0).mean(), np.maximum(ob, 0.0).mean()
    assert np.mean(ov > 0.1) < 0.1 and mean < 0.15 * mean_basic, (np.mean(ov > 0.1), mean, mean_basic)


def test_relaxation_without_flow_leaves_a_valid_packing_valid():
    """Spots that move nothing (w ~ 0) but relax: a packing generated with overlaps below
    0.01 d must stay so (a simultaneous update or taking back the whole region's net push
    compacts it instead)."""
    m, _ = drained_model("true", ["spot.w=1e-9", "spot.discharge=1e-6", "spot.relax_every=1"], 40.0)
    assert m.engine.relax_moves > 1_000_000
    assert overlaps(m.positions()).max() < 0.011
