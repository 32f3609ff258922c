"""Session 19's new-user audits (fixes; each test names what went wrong before)."""

import pytest

from siloflow.cli import main


@pytest.mark.parametrize("setting,words", [
    ("spot.relax_reach=6", "spot.relax_reach: 6.0 is more than 2 x spot.radius"),
    ("spot.dz=100", "spot.dz: 100.0 is longer than container.fill_height"),
    ("spot.dz=1e-9", "spot.dz: 1e-09 takes"),
    ("spot.radius=100", "spot.radius: 100.0 is larger than the container")])
def test_compare_refuses_spot_settings_before_the_reference_runs(tmp_path, capsys, setting, words):
    """They failed only after the DEM run (17 s for dem-quick, hours for the chapter's silo), with a
    half-written folder --resume could not finish, or a traceback (dz = 100: a ValueError in
    spot_kappa; dz = 1e-9: a 52 GiB allocation)."""
    out = tmp_path / "c"
    assert main(["compare", "dem-quick", "--out", str(out), "--set", setting, "--refine-seeds", "0", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert words in err and "spot run of the comparison" in err and "Traceback" not in err
    assert not out.exists()


def test_the_comparison_table_names_a_reference_that_is_not_dem(tmp_path):
    """--dem took a void run and the table called it "DEM (reference)"."""
    from types import SimpleNamespace

    from siloflow.report import table

    runs = {k: SimpleNamespace(source=SimpleNamespace(geometry=SimpleNamespace(model=m)), dimension=2, path=k,
                               wall_s=1.0) for k, m in (("dem", "void"), ("spot", "spot"), ("void", "void"))}
    table.run_figures, real = (lambda r, wall: {}), table.run_figures
    try:
        labels = [t["label"] for t in table.comparison_table(runs)]
        runs["dem"].source.geometry.model = "dem"
        assert [t["label"] for t in table.comparison_table(runs)][0] == "DEM (reference)"
    finally:
        table.run_figures = real
    assert labels == ["void (reference)", "spot (calibrated)", "void (calibrated)"]


def test_an_exported_dump_keeps_the_times_of_frames_that_share_a_step(tmp_path):
    """An event model's frames share a step where no event falls between two snapshots (a void
    every 2 tau, snapshots every 1): the sidecar's times were looked up by step, so every second
    frame took the next one's time (10 of 21 wrong; `analyze` of the dump then disagreed with
    the run's)."""
    from siloflow.io import open_trajectory

    run = tmp_path / "v"
    assert main(["run", "void-quick", "--set", "void.injection_rate=0.5", "--out", str(run), "--quiet",
                 "--no-figures"]) == 0
    assert main(["export", str(run), "--format", "lammps"]) == 0
    a, b = open_trajectory(run), open_trajectory(run / "dump.silo.lammpstrj")
    steps = [f.step for f in a]
    assert len(set(steps)) < len(steps)                   # the case: steps repeat
    assert [f.time for f in b] == [f.time for f in a] and [f.step for f in b] == steps


def test_a_dumps_box_holds_particles_above_the_fill_height(tmp_path):
    """A reinserting run's bed rises above its fill height; the dump declared a box (boundary ff)
    whose top was the fill height, with a third of the particles above it in OVITO."""
    import numpy as np

    from siloflow.io.lammps_dump import LammpsDump, write_dump
    from siloflow.io.trajectory import Frame

    pos = np.array([[0.0, 5.0], [1.0, 31.5]])
    frame = Frame(step=0, time=0.0, positions=pos, ids=np.arange(2), species=np.zeros(2, np.int32),
                  box=np.array([[-5.0, 5.0], [0.0, 20.0]]))
    path = write_dump([frame], tmp_path / "d.lammpstrj")
    text = (tmp_path / "d.lammpstrj").read_text().splitlines()
    zlo, zhi = map(float, text[text.index("ITEM: BOX BOUNDS ff ff fm") + 3].split())
    assert zhi == 32.0 and zlo == -2.0
    back = LammpsDump(path)[0]                     # the sidecar keeps the container's box
    np.testing.assert_allclose(back.positions, pos)
    np.testing.assert_allclose(back.box, frame.box)


def test_a_dem_start_sunk_into_the_floor_or_a_wall_is_refused_naming_the_atom():
    """A frame of a run through a wider orifice, started with a closed one, held spheres sunk
    0.45 d into the new floor: the run stopped at step 12 as a blow-up, advising dem.dt."""
    import numpy as np

    from siloflow.errors import InputError
    from siloflow.io.start_state import StartState, check_start_state
    from siloflow.scenario import load_scenario

    def check(z, x=0.0, orifice=("orifice.width=0",)):
        pos = np.array([[x, 0.0, z], [2.0, 0.0, 0.5]])
        check_start_state(StartState(pos, None, np.array([7, 8]), "bed"), load_scenario("dem-quick", list(orifice)))

    with pytest.raises(InputError, match=r"atom 7 at z = 0.2 overlaps the floor by 0.3 d, more than dem.max_overlap"):
        check(0.2)
    check(0.45)                                               # within dem.max_overlap
    check(0.2, orifice=("orifice.width=3",))                  # over the hole: falling through it
    with pytest.raises(InputError, match=r"atom 7 at x = 4.8 overlaps the wall at x = \+-5 by 0.3 d"):
        check(3.0, x=4.8)


@pytest.mark.parametrize("name", ["mixing.png", "velocity_profile.png", "analysis_packing.png",
                                  "dump.silo.lammpstrj.siloflow.json"])
def test_export_refuses_a_runs_figures_and_a_sidecar_as_its_out(tmp_path, capsys, name):
    """They were overwritten in silence: a PNG became HDF5, and an overwritten sidecar left the
    other export's dump unreadable."""
    run, other = tmp_path / "v", tmp_path / "w"
    for d in (run, other):
        assert main(["run", "void-quick", "--set", "run.duration=2", "--out", str(d), "--quiet"]) == 0
    (other / "analysis_packing.png").write_bytes(b"png")
    target = other / name
    before = target.read_bytes() if target.exists() else None
    assert main(["export", str(run), "--format", "lammps", "--out", str(target)]) == 2
    assert "give another file name" in capsys.readouterr().err
    assert (target.read_bytes() if target.exists() else None) == before


def test_a_name_too_long_for_the_file_system_is_exit_2(tmp_path, capsys):
    """run and export --out with a 300-character name gave OSError tracebacks."""
    long = "a" * 300
    assert main(["run", "void-quick", "--set", "run.duration=2", "--out", str(tmp_path / long), "--quiet"]) == 2
    assert "File name too long" in capsys.readouterr().err
    run = tmp_path / "v"
    assert main(["run", "void-quick", "--set", "run.duration=2", "--out", str(run), "--quiet", "--no-figures"]) == 0
    assert main(["export", str(run), "--format", "lammps", "--out", str(tmp_path / long)]) == 2
    err = capsys.readouterr().err
    assert "File name too long" in err and "Traceback" not in err


def test_resume_in_a_folder_it_cannot_write_is_refused_first(tmp_path, capsys, monkeypatch):
    """It ran the rest of the run, then failed writing the summary (a traceback)."""
    import os

    run = tmp_path / "v"
    assert main(["run", "void-quick", "--set", "run.duration=2", "--out", str(run), "--quiet", "--no-figures"]) == 0
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if str(p) == str(run) else real(p, mode, **kw))
    assert main(["run", "void-quick", "--set", "run.duration=2", "--out", str(run), "--resume", "--quiet"]) == 2
    assert "--resume: cannot write in" in capsys.readouterr().err


def test_a_dem_duration_between_steps_is_refused(capsys):
    """run.duration = 1.30001 ran to step 6500 and recorded its last frame at t = 1.30001."""
    assert main(["run", "dem-quick", "--set", "run.duration=1.30001", "--out", "unused", "--quiet"]) == 2
    assert "run.duration: 1.30001 is not a whole number of dem.dt = 0.0002 steps" in capsys.readouterr().err


def test_resume_of_a_finished_run_changes_nothing(tmp_path, capsys):
    """It appended '# resumed from checkpoint.npz after frame 21' to the log and recorded a
    resumption that did not happen."""
    import json

    run = tmp_path / "v"
    assert main(["run", "void-quick", "--set", "run.duration=2", "--out", str(run), "--quiet", "--no-figures"]) == 0
    log, summary = (run / "log.txt").read_text(), json.loads((run / "summary.json").read_text())
    assert main(["run", "void-quick", "--set", "run.duration=2", "--out", str(run), "--resume", "--quiet",
                 "--no-figures"]) == 0
    assert "the run is complete" in capsys.readouterr().err
    assert (run / "log.txt").read_text() == log and json.loads((run / "summary.json").read_text()) == summary


def test_an_empty_out_is_refused(capsys):
    """--out "" ran into runs/void-quick, as if --out were not given."""
    assert main(["run", "void-quick", "--out", ""]) == 2
    assert "--out: an empty path" in capsys.readouterr().err


def test_a_runs_scenario_toml_runs_again_from_another_folder(tmp_path, monkeypatch):
    """A scenario file's relative particles.from ('../ref/dq@0') was stored in the run's
    scenario.toml relative to where the run started, so the run could not be run again from it."""
    from siloflow.scenario import load_scenario
    from test_lammps_engine import small_bed

    (tmp_path / "ref").mkdir()
    (tmp_path / "sc").mkdir()
    small_bed(tmp_path / "ref" / "bed.data")
    (tmp_path / "sc" / "from.toml").write_text('model = "dem"\n[particles]\nfrom = "../ref/bed.data"\n'
                                              "[run]\nduration = 0.1\nsnapshot_interval = 0.1\n")
    monkeypatch.chdir(tmp_path)
    assert main(["run", "sc/from.toml", "--out", "rr/a", "--quiet", "--no-figures"]) == 0
    saved = (tmp_path / "rr" / "a" / "scenario.toml").read_text()
    assert f'from = "{tmp_path / "sc" / ".." / "ref" / "bed.data"}"' in saved
    monkeypatch.chdir(tmp_path / "rr")
    assert main(["run", "a/scenario.toml", "--out", "b", "--quiet", "--no-figures"]) == 0
    assert load_scenario("a/scenario.toml").particles.from_.startswith(str(tmp_path))


def test_a_spot_packing_denser_than_random_close_packing_is_refused_and_a_stuck_one_warned(tmp_path, capsys):
    """phi = 0.99 in 2D ran on a packing whose particles overlapped by 0.175 d, in silence."""
    assert main(["run", "spot-quick", "--set", "particles.packing_fraction=0.99", "--out", str(tmp_path / "a")]) == 2
    assert "denser than random close packing in 2D (0.84)" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()
    assert main(["run", "spot-quick", "--set", "dimension=3", "--set", "container.width=8", "--set",
                 "container.depth=5", "--set", "container.fill_height=8", "--set", "orifice.width=3", "--set",
                 "particles.packing_fraction=0.63", "--set", "run.duration=1", "--out", str(tmp_path / "b"),
                 "--quiet", "--no-figures"]) == 0
    assert "the generated packing still overlaps by" in capsys.readouterr().err


def test_a_dem_start_states_count_is_the_one_recorded(tmp_path):
    """particles.count = 5 with a bed of 24 ran the 24 and recorded count = 5."""
    import tomllib

    from test_lammps_engine import small_bed

    bed = small_bed(tmp_path / "bed.data")
    out = tmp_path / "d"
    assert main(["run", "dem-quick", "--set", f'particles.from="{bed}"', "--set", "particles.count=5", "--set",
                 "run.duration=0.1", "--set", "run.snapshot_interval=0.1", "--out", str(out), "--quiet",
                 "--no-figures"]) == 0
    assert tomllib.loads((out / "scenario.toml").read_text())["particles"]["count"] == 24


def test_unreadable_references_and_start_states_say_what_they_are(tmp_path, capsys):
    """An empty trajectory.h5 was read as a LAMMPS dump ("expected 'ITEM: TIMESTEP'"); a
    checkpoint given as a start state gave "'utf-8' codec can't decode byte 0xa6"."""
    import numpy as np

    ref = tmp_path / "ref"
    ref.mkdir()
    (ref / "trajectory.h5").write_bytes(b"")
    assert main(["compare", "dem-quick", "--dem", str(ref), "--out", str(tmp_path / "c"), "--quiet"]) == 2
    assert "trajectory.h5: not an HDF5 file (empty" in capsys.readouterr().err
    np.savez(tmp_path / "checkpoint.npz", a=np.arange(3))
    assert main(["run", "dem-quick", "--set", f'particles.from="{tmp_path / "checkpoint.npz"}"', "--out",
                 str(tmp_path / "r"), "--quiet"]) == 2
    assert "not a text file, so not a LAMMPS data file" in capsys.readouterr().err


def test_the_model_api_checks_its_inputs():
    """VoidModel ran a 3D DEM scenario as a lattice, SpotModel a void one; threads = 10,000
    started 10,000 threads and -1 raised OverflowError; advance_to(nan) and (inf) raised numpy
    and overflow errors; a name for the scenario an AttributeError; one height's profile width a
    raw LinAlgError."""
    from siloflow.errors import InputError
    from siloflow.models.dem import DemModel
    from siloflow.models.spot import SpotModel
    from siloflow.models.void import VoidModel
    from siloflow.report.calibrate import CalibrationError, fit_profile_width
    from siloflow.scenario import load_scenario

    with pytest.raises(InputError, match="a dem scenario, not a void one"):
        VoidModel(load_scenario("dem-quick"))
    with pytest.raises(InputError, match="a void scenario, not a spot one"):
        SpotModel(load_scenario("void-quick"))
    with pytest.raises(InputError, match="a spot scenario, not a dem one"):
        DemModel(load_scenario("spot-quick"))
    for bad in (-1, 10_000, 1.5, True):
        with pytest.raises(ValueError, match="threads must be None or a whole number"):
            SpotModel(load_scenario("spot-quick"), threads=bad)
    with pytest.raises(TypeError, match="scenario must be a Scenario"):
        VoidModel(42)
    m = VoidModel("void-quick")                            # a name is loaded
    for t in (float("nan"), float("inf")):
        with pytest.raises(ValueError, match="t must be a finite time"):
            m.advance_to(t)
    m.advance_to(1.0)
    assert m.step > 0
    with pytest.raises(CalibrationError, match="two different heights"):
        fit_profile_width([5, 5, 5], [1.0, 1.1, 0.9])


def test_a_spot_run_that_misses_its_discharge_says_so(tmp_path, capsys):
    """spot.w = 0.6 drained 1.3 per tau of the 5 asked, in silence (a reinserted bed loosens, and
    large spots drain less than N_s w each)."""
    import json

    base = ["run", "spot-quick", "--set", "run.duration=100", "--set", "run.snapshot_interval=5", "--set",
            "run.reinsert=true", "--quiet", "--no-figures"]
    assert main(base + ["--set", "spot.w=0.6", "--out", str(tmp_path / "a")]) == 0
    assert "% off spot.discharge = 5" in capsys.readouterr().err
    assert "off spot.discharge" in json.loads((tmp_path / "a" / "summary.json").read_text())["discharge_rate"]["note"]
    assert main(base + ["--out", str(tmp_path / "b")]) == 0            # the default w: on target
    assert "off spot.discharge" not in capsys.readouterr().err


def test_a_missing_comparison_figure_says_why():
    """compare.json gave "kept": {"value": null} with no reason (no track dropped far enough)."""
    from siloflow.report.calibrate import Value

    assert Value(float("nan"), why="no track dropped").as_dict()["why"] == "no track dropped"
    assert "why" not in Value(1.0, 0.1, "%", why="unused").as_dict()


def test_a_bed_at_rest_has_no_profile_variance_and_an_unflowed_window_says_why():
    """A bed at rest printed and plotted "var -242 d²" (the noise of a zero flux), and its
    diffusion gave b_p = null with nothing under skipped or beside it."""
    import numpy as np

    from siloflow.analysis import Diffusion, VelocityProfile, compute_all
    from siloflow.io.trajectory import Frame
    from siloflow.plot.analyses import _var_text

    rng = np.random.default_rng(3)
    n, box = 4000, np.array([[-10.0, 10.0], [0.0, 30.0]])
    pos = rng.uniform(box[:, 0], box[:, 1], (n, 2))
    frames = []
    for k in range(12):
        vel = rng.normal(0.0, 1e-3, (n, 2))                  # jiggling, no flow
        frames.append(Frame(k, 0.5 * k, pos + 1e-4 * rng.normal(size=pos.shape), np.arange(n),
                            np.zeros(n, np.int32), box, vel))
    vp, dif = VelocityProfile([5.0, 15.0], thickness=2.0), Diffusion(window=(10.0, 20.0))
    compute_all([vp, dif], frames)
    assert np.all(np.isnan(vp.variance)) and not vp.flowing.any()
    assert _var_text(vp.variance[0]) == "var n/a: no clear flow"
    assert np.isnan(dif.b_p) and dif.b_p_why.startswith("no bin of distance dropped holds")


def test_a_bed_too_soft_for_its_weight_stops_at_the_floor(tmp_path, capsys):
    """kn = 300 let every sphere sink through the closed floor during the pour; only pair
    overlaps were held to dem.max_overlap, so the run 'succeeded' with 1000 of 1000 discharged
    and figures of an empty silo."""
    assert main(["run", "dem-quick", "--set", "dem.kn=300", "--set", "dem.gamma_n=5", "--set", "dem.gamma_t=5",
                 "--set", "particles.count=200", "--threads", "1", "--out", str(tmp_path / "d"), "--quiet",
                 "--no-figures"]) == 1
    err = capsys.readouterr().err
    assert "limit dem.max_overlap = 0.1" in err and "raise dem.kn" in err


def test_a_beverloo_fit_that_cannot_hold_is_refused():
    """Rates that do not grow with the width gave C = 2e-10, k = 0 as a fit."""
    from siloflow.analysis.beverloo import fit_beverloo
    from siloflow.errors import InputError

    with pytest.raises(InputError, match="does not grow with the orifice width"):
        fit_beverloo([2.0, 3.0, 4.0], [5.0, 5.0, 4.9], None, exponent=2.5, rho_b=1.0)


def test_a_bad_value_in_a_varied_list_leaves_the_column_numeric(tmp_path):
    """[2.0, "a", 40.0] made the whole column strings in results.parquet ('2.0', 'a', '40.0')."""
    import pandas as pd

    from siloflow.report.sweep import sweep

    path = tmp_path / "s.toml"
    path.write_text('scenario = "void-quick"\n[set]\n"run.duration" = 2.0\n[vary]\n"orifice.width" = [2.0, "a", 4.0]\n')
    res = sweep(path, tmp_path / "out", workers=1, processes=False, progress=False)
    t = pd.read_parquet(tmp_path / "out" / "results.parquet")
    assert t["orifice.width"].dtype == "float64" and t["orifice.width"].isna().sum() == 1
    assert list(t["status"]) == ["ok", "failed", "ok"] and len(res.failed) == 1


def test_figures_of_runs_named_alike_do_not_overwrite_each_other(tmp_path, capsys):
    """Two runs' trajectory.h5 (or two folders named alike) wrote one set of figures, the second
    over the first; --only fig2-9 with no run wrote nothing, in silence."""
    from siloflow.plot.chapter import run_names

    assert run_names(["a/void/trajectory.h5", "b/void", "c/x.h5", "d/x.h5"]) == ["void", "void_2", "x", "x_2"]
    for d in ("a/void", "b/void"):
        assert main(["run", "void-quick", "--set", "run.duration=2", "--out", str(tmp_path / d), "--quiet",
                     "--no-figures"]) == 0
    out = tmp_path / "figs"
    assert main(["figures", str(tmp_path / "a/void/trajectory.h5"), str(tmp_path / "b/void"), "--out", str(out),
                 "--only", "fig2-6", "--quiet"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["fig2-6_velocity_profiles_void.png",
                                                      "fig2-6_velocity_profiles_void_2.png"]
    assert main(["figures", "--only", "fig2-9", "--out", str(tmp_path / "none")]) == 2
    assert "give at least one run" in capsys.readouterr().err and not (tmp_path / "none").exists()
