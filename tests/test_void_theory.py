"""The void model against docs/physics.md §2, within statistical error (fixed seeds).

The profile and tracer tests use reinsertion, which keeps the lattice full below a flat surface,
so every void is a free ±d_x random walk from the orifice: the conditions of the theory. The
orifice is one site wide (a point orifice) and the walls are far from the flowing zone.

``siloflow analyze`` draws §2's velocity profile beside a void run's measured one, as
``siloflow run`` does (``theory.void_profile``: the void density of the slit's bottom-row sites
between mirrored walls, scaled by the measured discharge, averaged over the slab's rows, no
fitted parameter), and bins a void run's profile on the lattice's sites; with reinsertion the
two agree within errors.
"""

import dataclasses
import math

import numpy as np
import pytest

import siloflow.plot.analyses as analyses
from siloflow import theory
from siloflow.analysis import VelocityProfile
from siloflow.analysis.suite import Options, measure
from siloflow.cli import main
from siloflow.io.source import open_source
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
    per_seed_var, per_seed_mean, ratio_cont, ratio_want = [], [], [], []
    for seed in range(1, 41):
        x0, n0, x_at, gone = _tracer_paths(seed, n_voids=20_000)
        assert gone.all(), "every tracer should have left through the orifice"
        z0 = n0 * H
        res, scaled, cont, want = [], [], [], []
        for k in range(len(x0)):
            n = np.arange(n0[k] // 4, 3 * n0[k] // 4 + 1)
            z = n * H
            dev = x_at[k, n] - theory.tracer_mean(x0[k], z0[k], z)
            res.append(dev)
            scaled.append(dev**2 / theory.tracer_variance_lattice(z, z0[k], x0[k]))
            cont.append(dev**2 / theory.tracer_variance(z, z0[k], B))
            want.append(theory.tracer_variance_lattice(z, z0[k], x0[k]) / theory.tracer_variance(z, z0[k], B))
        per_seed_mean.append(np.mean(np.concatenate(res)))
        per_seed_var.append(np.mean(np.concatenate(scaled)))
        ratio_cont.append(np.mean(np.concatenate(cont)))
        ratio_want.append(np.mean(np.concatenate(want)))
    m, se_m = np.mean(per_seed_mean), np.std(per_seed_mean, ddof=1) / np.sqrt(len(per_seed_mean))
    v, se_v = np.mean(per_seed_var), np.std(per_seed_var, ddof=1) / np.sqrt(len(per_seed_var))
    assert abs(m) < 4 * se_m, f"mean deviation from x0 z/z0: {m} ± {se_m}"
    assert abs(v - 1.0) < 4 * se_v, f"variance / bridge theory = {v} ± {se_v}"
    assert se_v < 0.025, "too few samples to pin the variance"
    # Against the continuum form the lattice walk is wider by n0/(n0-1) ~ 1.03 at these depths,
    # less the (x0/z0)^2 shrinkage: by as much as the bridge formula says, sample by sample.
    c, se_c = np.mean(ratio_cont), np.std(ratio_cont, ddof=1) / np.sqrt(len(ratio_cont))
    c_want = np.mean(ratio_want)
    assert abs(c - c_want) < 4 * se_c and abs(c_want - 1.0) > 0.01, (c, se_c, c_want)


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


@pytest.fixture(scope="module")
def void_run(tmp_path_factory):
    # one void a frame interval (on average): a particle's displacement over an interval is
    # then the velocity at its site, as the closed form has it
    out = tmp_path_factory.mktemp("void-profile") / "void"
    assert main(["run", "void-quick", "--out", str(out), "--quiet", "--no-figures",
                 "--set", "run.reinsert=true", "--set", "run.duration=1500", "--set", "run.snapshot_interval=1.0",
                 "--set", "void.injection_rate=1.0", "--set", "container.width=20",
                 "--set", "container.fill_height=30"]) == 0
    return out


def test_the_theory_analyze_draws_is_the_measured_profile(void_run):
    src = open_source(void_run)
    # well above the orifice's three sites, where the walk's continuum limit holds
    res = measure(src, Options(heights=[9.0, 18.0]).resolved(src.geometry, len(src.trajectory)),
                  only=("profile", "discharge"))
    v = analyses.void_theory(src.geometry, res)
    assert v is not None
    prof = res.profile
    # the bins are centred on the lattice's sites (with the box's edges every other row's sites
    # would lie on them, and the centre read 4.3 and 2.2 standard errors to the right)
    assert np.all(np.abs(prof.mean_x) < 3 * prof.mean_x_err), (prof.mean_x, prof.mean_x_err)
    for k, z in enumerate(prof.heights):
        want = v(prof.x, z)
        # where the flow is (the tails' few events have no Gaussian errors)
        top = want > 0.2 * want.max()
        assert top.sum() >= 5, (z, prof.x, want)
        pull = (prof.v_down[k][top] - want[top]) / prof.v_down_err[k][top]
        assert np.abs(pull).max() < 4.0, (z, pull)
        assert abs(pull.mean()) < 3.0 / math.sqrt(top.sum()), (z, pull)
        # and it tells profiles apart: the same curve 1.5x wider (b 2.25x) is far off
        wider = v(prof.x / 1.5, z) / 1.5
        far = (prof.v_down[k][top] - wider[top]) / prof.v_down_err[k][top]
        assert np.abs(far).max() > 6.0, far
    # only a void run has this closed form
    assert analyses.void_theory(dataclasses.replace(src.geometry, model="spot"), res) is None


def test_analyze_passes_the_theory_to_its_figure(void_run, tmp_path, monkeypatch):
    drawn = {}
    real = analyses.velocity_profile_figure

    def spy(profile, path, **kw):
        drawn["theory"] = kw.get("theory")
        return real(profile, path, **kw)

    monkeypatch.setattr(analyses, "velocity_profile_figure", spy)
    assert main(["analyze", str(void_run), "--out", str(tmp_path / "a"), "--quiet"]) == 0
    assert (tmp_path / "a" / "analysis_velocity_profile.png").stat().st_size > 0
    assert drawn["theory"] is not None
    assert np.all(np.isfinite(drawn["theory"](np.linspace(-5, 5, 11), 3.0)))


@pytest.mark.parametrize("width", [40.0, 66.667, 21.3])
def test_the_profiles_mirror_lies_half_a_site_beyond_the_outermost_column(width):
    """The reflected profile is flat where the walls' mirror lies: half a site beyond the
    lattice's outermost column, wherever the container's width puts that column (66.667: the
    column at 32.5, the mirror at 32.75, not 0.5 d in from the wall)."""
    from siloflow import _engine
    lattice = _engine.VoidLattice(width=width, fill_height=10.0, orifice_width=2.0, orifice_shape="slit",
                                  reinsert=False, seed=1)
    mirror = lattice.positions()[:, 0].max() + theory.LATTICE_DX / 2
    v = theory.void_profile(discharge=1.0, orifice_width=2.0, width=width)
    z, eps = 0.3 * width, 1e-4
    slope = (v(mirror + eps, z) - v(mirror - eps, z)) / (2 * eps)
    inside = (v(mirror - 1.0 + eps, z) - v(mirror - 1.0 - eps, z)) / (2 * eps)
    assert abs(slope) < 1e-6 * abs(inside)
