"""Session 20, defects earlier sessions left:

* a void or spot run shorter than twice its start-up transient (``run.loop.transient``: 2 / (w x
  injection rate), w = 1 for voids) says so in summary.json and on stderr; the built-in
  scenarios do not;
* diffusion's lag bins come from the frames' actual spacing (the median of the first intervals),
  not the first interval: a repeated first frame left no time curve, a first interval of 2 among
  1s kept only the even lags;
* the sidecars ``--engine lammps`` writes beside its dumps carry the container, the units and the
  discharge, as a native run's export does, so the dumps analyse like the run directory;
* ``particles.from = "PATH.h5@K"`` with no frame K is reported by validation with the other
  problems (already so: kept as a regression test).
"""

import dataclasses
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from analysis_synthetic import frame
from siloflow.analysis import Diffusion
from siloflow.bridges import lammps_run
from siloflow.cli import main
from siloflow.io.source import open_source
from siloflow.models.base import build_model
from siloflow.models.spot import particles_per_spot, spot_w
from siloflow.run.loop import transient
from siloflow.scenario import load_scenario
from test_analysis_diffusion import WINDOW, falling

QUIET = ["--quiet", "--no-figures"]
SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


# --------------------------------------------------------------------------- 1. the transient


def test_a_spot_or_void_run_shorter_than_its_transient_says_so(tmp_path, capsys):
    out = tmp_path / "spot"
    assert main(["run", "spot-quick", "--set", "run.duration=2", "--out", str(out), *QUIET]) == 0
    err = capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    tr = summary["transient"]
    assert tr["unit"] == "tau" and 6 < tr["value"] < 10     # 2 / (w rate): w = 0.01, ~25 spots per tau
    assert tr["note"].startswith("run.duration = 2 tau is shorter than twice the spot model's start-up transient")
    assert f"siloflow: warning: {tr['note']}" in err and "run for at least" in err
    assert "note" not in summary["discharge_rate"]        # (the target note's reason would be wrong)
    out = tmp_path / "void"
    assert main(["run", "void-quick", "--set", "run.duration=0.3", "--set", "run.snapshot_interval=0.1",
                 "--out", str(out), *QUIET]) == 0
    assert "the void model's start-up transient (~0.2 tau" in capsys.readouterr().err
    # a closed floor drains nothing by design: no note
    assert main(["run", "spot-quick", "--set", "run.duration=2", "--set", "orifice.width=0",
                 "--out", str(tmp_path / "closed"), *QUIET]) == 0
    assert "transient" not in capsys.readouterr().err


def test_the_built_in_scenarios_are_past_their_transient(tmp_path, capsys):
    for name in ("spot-quick", "void-quick"):              # run: seconds
        out = tmp_path / name
        assert main(["run", name, "--out", str(out), *QUIET]) == 0
        assert "transient" not in capsys.readouterr().err
        tr = json.loads((out / "summary.json").read_text())["transient"]
        assert "note" not in tr and tr["value"] > 0
    # the others from their rate with the bulk N_s (a little above the measured one: the
    # estimate errs long); spot-silo-3d's packing alone takes minutes
    for path in sorted(SCENARIOS.glob("*.toml")):
        scn = load_scenario(str(path))
        if scn.model == "void":
            model = SimpleNamespace(clock=SimpleNamespace(rate=scn.void.injection_rate))
        elif scn.model == "spot":
            phi = scn.particles.packing_fraction
            w = spot_w(scn, phi)
            n_s = particles_per_spot(phi, scn.spot.radius, scn.dimension)
            model = SimpleNamespace(w=w, clock=SimpleNamespace(rate=scn.spot.injection_rate or scn.spot.discharge / (n_s * w)))
        else:
            assert transient(scn, None) is None
            continue
        assert scn.run.duration >= 2 * transient(scn, model), path.name
    # the demo's calibrated spot run (docs: w = 0.0173, 35.2 spots per tau, 30 tau)
    demo_spot = SimpleNamespace(model="spot")
    assert 30.0 >= 2 * transient(demo_spot, SimpleNamespace(w=0.0173, clock=SimpleNamespace(rate=35.2)))


def test_the_spot_discharge_lags_by_about_one_over_w_spots():
    """The estimate behind the transient: over 4 seeds of spot-quick the cumulative count's
    line over the second half crosses zero at ~1/(w rate), for w = 0.01 and 0.02 (10 seeds:
    0.87 and 1.00 of it, 0.12 between seeds)."""
    for w in (0.01, 0.02):
        ratios = []
        for seed in range(1, 5):
            scn = load_scenario("spot-quick", [f"spot.w={w}", f"seed={seed}", "run.duration=30"])
            model = build_model(scn, threads=1)
            times = np.arange(0.0, 30.0 + 1e-9, 0.25)
            counts = []
            for t in times:
                model.advance_to(t)
                counts.append(model.discharged)
            late = times >= 15.0
            slope, intercept = np.polyfit(times[late], np.array(counts)[late], 1)
            ratios.append(-intercept / slope * w * model.clock.rate)
        assert 0.6 < np.mean(ratios) < 1.4, (w, ratios)


# --------------------------------------------------------------------------- 2. uneven frames


def _retimed(frames, times):
    return [dataclasses.replace(f, time=float(t)) for f, t in zip(frames, times)]


def test_diffusion_lags_come_from_the_frames_actual_spacing():
    """Unevenly spaced frames (a repeated first frame, dumps that start at another spacing, a
    first interval off the others' grid) give the time curve of the evenly spaced ones; with the
    first interval as the unit they gave no curve, only the even lags, or every 13th."""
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


# --------------------------------------------------------------------------- 3. LAMMPS sidecars


def _fake_dumps(tmp_path, scn, steps, times):
    """The dumps a deck writes (canonical LAMMPS text dumps), without LAMMPS: a few spheres over
    the floor of dem-quick's container."""
    from siloflow.io.lammps_dump import write_dump

    (tmp_path / lammps_run.DUMP_DIR).mkdir()
    pos = np.array([[0.0, 0.0, 0.6], [1.5, 0.0, 0.6], [-1.5, 1.0, 1.6]])
    box = np.array(scn.box)
    for step, t in zip(steps, times):
        write_dump([frame(step, t, pos, box, velocities=np.zeros_like(pos), radius=np.full(3, 0.5))],
                   tmp_path / lammps_run.DUMP_DIR / f"dump.silo.{step}")


def test_the_lammps_engines_sidecars_carry_units_geometry_and_discharge(tmp_path):
    scn = load_scenario("dem-quick", ["orifice.width=3.0", "run.reinsert=true"])
    steps, times, counts = [0, 2500, 5000], np.array([0.0, 0.5, 1.0]), [0, 4, 9]
    _fake_dumps(tmp_path, scn, steps, times)
    lammps_run.write_dump_sidecars(scn, tmp_path, steps, times, counts, fill_height=2.1)
    side = json.loads((tmp_path / "dumps" / "dump.silo.2500.siloflow.json").read_text())
    assert side["units"] == {"d_m": scn.units.d, "density_kg_m3": scn.units.density, "tau_s": scn.tau_seconds}
    assert side["discharge"] == {"steps": [2500], "times": [0.5], "values": [4]}
    assert side["geometry"]["orifice_width"] == 3.0 and side["geometry"]["orifice_shape"] == "circle"
    assert side["geometry"]["fill_height"] == 2.1 and side["steps"] == [2500]      # the bed's top
    # the fields a native run's export has (void-quick: the same keys in 2D)
    native = tmp_path / "void"
    assert main(["run", "void-quick", "--set", "run.duration=2", "--out", str(native), *QUIET]) == 0
    assert main(["export", str(native), "--format", "lammps", "--out", str(tmp_path / "v.lammpstrj")]) == 0
    exported = json.loads((tmp_path / "v.lammpstrj.siloflow.json").read_text())
    # (a void or spot run's start-up transient is not DEM's: a DEM run has none to record)
    assert set(exported) - {"constant_n", "transient"} <= set(side) and "transient" in exported
    assert set(exported["geometry"]) == set(side["geometry"])
    # and the dumps analyse with them: the recorded discharge (three frames of 3 spheres would
    # give none), the units, the orifice
    src = open_source(str(tmp_path / "dumps" / "dump.silo.*"))
    assert src.units.d_m == scn.units.d and src.geometry.orifice_width == 3.0
    np.testing.assert_array_equal(src.discharge_counts[1], counts)
    assert src.geometry.fill_height == 2.1


# --------------------------------------------------------------------------- 4. particles.from @K


def test_a_missing_frame_of_particles_from_is_a_validation_problem(tmp_path, capsys):
    src = tmp_path / "src"
    assert main(["run", "spot-quick", "--set", "dimension=3", "--set", "container.depth=6", "--set",
                 "container.width=12", "--set", "container.fill_height=12", "--set", "run.duration=2",
                 "--out", str(src), *QUIET]) == 0
    capsys.readouterr()
    out = tmp_path / "x"
    spec = f"{src / 'trajectory.h5'}@99999"
    assert main(["run", "spot-silo-3d", "--set", f"particles.from={spec}", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.strip() == f"siloflow: error: spot-silo-3d (built-in): particles.from: {spec}: no such frame (0..2)"
    assert not out.exists()
    assert main(["run", "spot-silo-3d", "--set", f"particles.from={spec}", "--set", "spot.radius=-1",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "2 problems" in err and "spot.radius" in err and "@99999: no such frame (0..2)" in err
    assert "Traceback" not in err and not out.exists()
