"""Session 23: ``siloflow analyze`` draws docs/physics.md §2's velocity profile beside a void
run's measured one, as ``siloflow run`` does (``theory.void_profile``: the void density of the
slit's bottom-row sites between mirrored walls, scaled by the measured discharge, averaged over
the slab's rows, no fitted parameter), and bins a void run's profile on the lattice's sites.
Reinsertion keeps the lattice full below a flat top, the theory's condition."""

import dataclasses
import math

import numpy as np
import pytest

import siloflow.plot.analyses as analyses
from siloflow.analysis.suite import Options, measure
from siloflow.cli import main
from siloflow.io.source import open_source


@pytest.fixture(scope="module")
def void_run(tmp_path_factory):
    # one void a frame interval (on average): a particle's displacement over an interval is
    # then the velocity at its site, as the closed form has it
    out = tmp_path_factory.mktemp("s23") / "void"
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
    # lay on them, and the centre read 4.3 and 2.2 standard errors to the right)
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
