"""The void model against docs/physics.md §2, within statistical error (fixed seeds).

Both tests use reinsertion, which keeps the lattice full below a flat surface, so every void is
a free ±d_x random walk from the orifice: the conditions of the theory. The orifice is one site
wide (a point orifice) and the walls are far from the flowing zone.
"""

import numpy as np
import pytest

from siloflow import theory
from siloflow.analysis import VelocityProfile
from siloflow.run.loop import frames
from siloflow.scenario import load_scenario
from siloflow.models.void import B, DX, H, VoidModel


def point_orifice_silo(width, fill, seed, rate=1.0):
    return VoidModel(load_scenario("void-quick", [
        f"container.width={width}", f"container.fill_height={fill}", "orifice.width=1.0",
        "run.reinsert=true", f"void.injection_rate={rate}", f"seed={seed}"]))


def test_lattice_constants_match_theory():
    assert DX == theory.LATTICE_DX and H == pytest.approx(theory.LATTICE_H, abs=1e-15)
    assert B == pytest.approx(theory.lattice_b(), abs=1e-15)
    assert B == pytest.approx(0.25 / np.sqrt(3.0))


def test_velocity_profile_variance_grows_as_2bz():
    # One void per frame: a particle at row n moves (by -h) exactly when the void passes its
    # site, so the profile at that row is the void density, variance n d_x^2 = 2 b z.
    model = point_orifice_silo(width=120.0, fill=60.0, seed=3)
    rows = np.array([6, 12, 24, 48, 66])
    heights = rows * H
    n_voids = 24_000
    vp = VelocityProfile(heights, thickness=0.5, bin_width=0.5, x_range=(-60.25, 60.25), blocks=12)
    vp.compute(frames(model, np.arange(n_voids + 1)))
    expected = 2.0 * B * heights
    pulls = (vp.variance - expected) / vp.variance_err
    assert np.all(np.abs(pulls) < 4.0), f"variance {vp.variance} vs 2bz {expected} (pulls {pulls})"
    # The block errors are of the size the statistics predict: sqrt(2/N) relative for a variance.
    assert np.all(vp.variance_err / expected < 3.0 * np.sqrt(2.0 / n_voids))
    assert np.all(np.abs(vp.mean_x) < 4.0 * vp.mean_x_err)
    # Mean velocity against the closed form Q h eta (no fitted parameter), where it is large.
    top = vp.v_down[2] > 0.2 * vp.v_down[2].max()
    want = theory.void_velocity(vp.x[top], heights[2], discharge=1.0)
    pull = (vp.v_down[2][top] - want) / vp.v_down_err[2][top]
    assert np.abs(pull).max() < 4.5 and abs(pull.mean()) < 4.0 / np.sqrt(top.sum())


def _tracer_paths(seed, n_voids):
    """Lateral position of each tracer at every row it passes, until it leaves."""
    model = point_orifice_silo(width=80.0, fill=40.0, seed=seed)
    start = model.positions()
    rows0 = np.rint(start[:, 1] / H).astype(int)
    tracers = np.flatnonzero((rows0 >= 30) & (rows0 <= 44) & (np.abs(start[:, 0]) <= 3.0))
    n0 = rows0[tracers]
    x_at = np.full((len(tracers), n0.max() + 1), np.nan)
    x_at[np.arange(len(tracers)), n0] = start[tracers, 0]
    gone = np.zeros(len(tracers), dtype=bool)
    last_z = start[tracers, 1]
    for _ in range(n_voids):
        model.advance_to(model.step + 1)
        p = model.positions()[tracers]
        # A tracer that left comes back at the top (reinsertion): its path ends there.
        gone |= p[:, 1] > last_z + 0.1
        last_z = np.where(gone, last_z, p[:, 1])
        live = ~gone
        x_at[np.flatnonzero(live), np.rint(p[live, 1] / H).astype(int)] = p[live, 0]
        if gone.all():
            break
    return start[tracers, 0], n0, x_at, gone


def test_tracers_follow_a_brownian_bridge():
    """Mean x0 z / z0 and variance 2 b z (1 - z / z0) (exactly, on the lattice, the bridge of
    theory.tracer_variance_lattice); the error bars come from the spread over seeds."""
    per_seed_var, per_seed_mean, ratio_cont = [], [], []
    for seed in range(1, 41):
        x0, n0, x_at, gone = _tracer_paths(seed, n_voids=20_000)
        assert gone.all(), "every tracer should have left through the orifice"
        z0 = n0 * H
        res, scaled, cont = [], [], []
        for k in range(len(x0)):
            n = np.arange(n0[k] // 4, 3 * n0[k] // 4 + 1)
            z = n * H
            dev = x_at[k, n] - theory.tracer_mean(x0[k], z0[k], z)
            res.append(dev)
            scaled.append(dev**2 / theory.tracer_variance_lattice(z, z0[k], x0[k]))
            cont.append(dev**2 / theory.tracer_variance(z, z0[k], B))
        per_seed_mean.append(np.mean(np.concatenate(res)))
        per_seed_var.append(np.mean(np.concatenate(scaled)))
        ratio_cont.append(np.mean(np.concatenate(cont)))
    m, se_m = np.mean(per_seed_mean), np.std(per_seed_mean, ddof=1) / np.sqrt(len(per_seed_mean))
    v, se_v = np.mean(per_seed_var), np.std(per_seed_var, ddof=1) / np.sqrt(len(per_seed_var))
    assert abs(m) < 4 * se_m, f"mean deviation from x0 z/z0: {m} ± {se_m}"
    assert abs(v - 1.0) < 4 * se_v, f"variance / bridge theory = {v} ± {se_v}"
    assert se_v < 0.025, "too few samples to pin the variance"
    # Against the continuum form the lattice walk is wider by n0/(n0-1) ~ 1.03 at these depths,
    # less the (x0/z0)^2 shrinkage: within a few per cent, as the bridge formula says.
    c = np.mean(ratio_cont)
    assert 0.96 < c < 1.08
    assert v == pytest.approx(1.0, abs=4 * se_v)


def test_particles_are_conserved(tmp_path):
    from siloflow.io.h5md import H5MDTrajectory

    scn = load_scenario("void-quick", ["run.duration=40"])
    from siloflow.run.loop import run
    summary = run(scn, tmp_path / "r", progress=False)
    traj = H5MDTrajectory(tmp_path / "r" / "trajectory.h5")
    _, discharge = traj.discharge()
    for i, frame in enumerate(traj):
        assert frame.present.sum() + discharge[i] == summary["particles"]
    assert discharge[-1] == summary["discharged"] > 0
    assert summary["particles_inside"] + summary["discharged"] == summary["particles"]
