"""Command-line inputs a new user gets wrong, each exit 2 naming the option before any work and
leaving nothing behind: an --out that cannot be made (a file in its place or on its path), an
export option of the other format, a LAMMPS launcher or $SILOFLOW_LMP that does not exist,
analysis places beside the bed, an empty --out or a name too long for the file system, an
export over a run's figures or another export's sidecar. And the collapse check's verdict in
words."""

import pytest

from siloflow.cli import collapse_verdict, main


@pytest.fixture(scope="module")
def void_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("op") / "void"
    assert main(["run", "void-quick", "--out", str(out), "--quiet", "--no-figures",
                 "--set", "run.duration=2", "--set", "run.snapshot_interval=1"]) == 0
    return out


@pytest.mark.parametrize("command", [
    ["run", "void-quick", "--quiet"], ["demo"], ["analyze", "{run}", "--no-figures", "--quiet"],
    ["figures", "{run}", "--quiet"], ["export", "{run}", "--format", "vtk"], ["lammps", "export", "dem-quick", "--set", "orifice.shape='slit'"],
])
@pytest.mark.parametrize("where", ["file", "below_a_file"])
def test_an_out_that_cannot_be_made_is_refused(command, where, void_run, tmp_path, capsys):
    blocker = tmp_path / "afile"
    blocker.write_text("")
    out = blocker if where == "file" else blocker / "sub"
    args = [a.replace("{run}", str(void_run)) for a in command] + ["--out", str(out)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"--out {out}: " in err and "Traceback" not in err, err
    assert ("exists and is not a directory" if where == "file" else f"{blocker} is a file") in err, err
    assert blocker.is_file() and blocker.read_text() == ""


def test_an_h5md_export_into_a_file_path_is_refused(void_run, tmp_path, capsys):
    (tmp_path / "afile").write_text("")
    for out, expect in ((tmp_path / "afile" / "x.h5", f"cannot write it: {tmp_path / 'afile'}: exists and is not a directory"),
                        (tmp_path, "is a directory; give a file name")):
        assert main(["export", str(void_run), "--format", "h5md", "--out", str(out)]) == 2
        assert f"--out {out}: {expect}" in capsys.readouterr().err


@pytest.mark.parametrize("fmt", ["lammps", "h5md"])
@pytest.mark.parametrize("name, expect", [("trajectory.h5", "is the trajectory this export reads"),
                                          ("summary.json", "is a file of the run in"),
                                          ("scenario.toml", "is a file of the run in")])
def test_an_export_over_the_run_it_reads_is_refused(fmt, name, expect, void_run, tmp_path, capsys):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(void_run, run)
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    for source in (run, run / "trajectory.h5"):
        assert main(["export", str(source), "--format", fmt, "--out", str(run / name)]) == 2
        err = capsys.readouterr().err
        assert f"--out {run / name}: {expect}" in err and "Traceback" not in err, err
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before


@pytest.mark.parametrize("fmt, option, other", [("vtk", "--constant-n", "lammps"), ("lammps", "--binary", "vtk"),
                                                ("h5md", "--binary", "vtk")])
def test_an_export_option_of_the_other_format_is_refused(fmt, option, other, void_run, tmp_path, capsys):
    out = tmp_path / "x"
    assert main(["export", str(void_run), "--format", fmt, option, "--out", str(out)]) == 2
    assert f"{option}: applies to --format {other} only (got --format {fmt})" in capsys.readouterr().err
    assert not out.exists()


def test_the_collapse_verdict_says_which_test_passed():
    def check(d, t):
        return {"collapses_on_distance": d, "collapses_on_time": t}
    assert collapse_verdict(check(True, False)) == "distance dropped, not time"
    assert collapse_verdict(check(False, True)) == "time, not distance dropped"
    assert collapse_verdict(check(True, True)) == "both distance and time"
    assert collapse_verdict(check(False, False)) == "neither distance nor time"


def test_a_launcher_that_does_not_exist_leaves_no_run_directory(tmp_path, capsys):
    from siloflow.bridges.lammps import find_lmp
    if find_lmp() is None:
        pytest.skip("no LAMMPS binary")
    out = tmp_path / "el"
    assert main(["run", "dem-quick", "--engine", "lammps", "--launcher", "nosuchmpi -x", "--out", str(out),
                 "--quiet"]) == 2
    assert "--launcher: cannot start nosuchmpi -x" in capsys.readouterr().err
    assert not out.exists()


def test_a_wrong_siloflow_lmp_is_named(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("SILOFLOW_LMP", str(tmp_path / "nonexistent"))
    out = tmp_path / "el"
    assert main(["run", "dem-quick", "--engine", "lammps", "--out", str(out), "--quiet"]) == 2
    assert f"$SILOFLOW_LMP={tmp_path / 'nonexistent'}: no such command" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("option, value, message", [
    ("--regions", "0:1000", "--regions: 0:1000 outside the bed"),
    ("--window", "100:200", "--window: 100:200 misses the bed"),
    ("--window-x", "40:50", "--window-x: 40:50 misses the container"),
])
def test_analyze_places_beside_the_bed_are_refused(option, value, message, void_run, tmp_path, capsys):
    out = tmp_path / "a"
    assert main(["analyze", str(void_run), "--no-figures", "--quiet", "--out", str(out), f"{option}={value}"]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_figures_at_a_time_the_run_does_not_reach_is_refused(void_run, tmp_path, capsys):
    out = tmp_path / "f"
    assert main(["figures", str(void_run), "--time", "1000", "--only", "fig2-9", "--out", str(out), "--quiet"]) == 2
    assert "--time: 1000 is outside" in capsys.readouterr().err and not out.exists()
    assert main(["figures", str(void_run), "--time", "1.2", "--only", "fig2-9", "--out", str(out), "--quiet"]) == 0


def test_compare_refuses_a_one_frame_reference_leaving_nothing(void_run, tmp_path, capsys):
    from siloflow.io.lammps_dump import write_dump
    from siloflow.io.trajectory import open_trajectory
    dump = write_dump([open_trajectory(void_run)[0]], tmp_path / "one")
    out = tmp_path / "c"
    assert main(["compare", "dem-quick", "--dem", str(dump), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "needs at least two" in err and "RuntimeWarning" not in err and not out.exists()


def test_a_bed_that_did_not_settle_is_said(tmp_path, capsys):
    out = tmp_path / "d2"
    assert main(["run", "dem-quick", "--out", str(out), "--quiet", "--no-figures", "--set", "particles.count=2",
                 "--set", "run.duration=0.5", "--set", "dem.settle_max_time=0.5"]) == 0
    err = capsys.readouterr().err
    assert "warning: the poured bed did not settle within dem.settle_max_time = 0.5 tau" in err, err


def test_a_folder_named_like_a_built_in_does_not_hide_it(tmp_path, capsys, monkeypatch):
    # `siloflow run void-quick --out void-quick`, then the same again: the folder is a run, not
    # a scenario file, so the built-in is meant
    monkeypatch.chdir(tmp_path)
    (tmp_path / "void-quick").mkdir()
    (tmp_path / "mine").mkdir()
    assert main(["scenarios", "--show", "void-quick"]) == 0
    assert 'name = "void-quick"' in capsys.readouterr().out
    assert main(["run", "mine", "--out", "x", "--quiet"]) == 2
    assert "mine: is a directory, not a scenario file" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_a_start_state_folder_that_is_not_a_run_is_named_so(void_run, tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    for start, expect in ((tmp_path / "empty", "a directory but not a run directory (no trajectory.h5 in it)"),
                          (f"{void_run}@abc", "@abc: the frame must be a whole number (0..2"),
                          (f"{void_run}@7", "@7: no such frame (0..2)")):
        assert main(["run", "spot-quick", "--out", str(tmp_path / "x"), "--quiet",
                     "--set", f"particles.from={str(start)!r}"]) == 2
        err = capsys.readouterr().err
        assert "particles.from: " in err and expect in err and "Traceback" not in err, err
    assert not (tmp_path / "x").exists()


def test_a_lammps_export_makes_its_folder_and_never_leaves_half_a_dump(void_run, tmp_path, capsys):
    from siloflow.io.lammps_dump import write_dump
    from siloflow.io.trajectory import open_trajectory

    assert main(["export", str(void_run), "--format", "lammps", "--out", str(tmp_path / "new" / "d.dump")]) == 0
    assert (tmp_path / "new" / "d.dump").is_file()
    (tmp_path / "afile").write_text("")
    assert main(["export", str(void_run), "--format", "lammps", "--out", str(tmp_path / "afile" / "d")]) == 2
    assert f"--out {tmp_path / 'afile' / 'd'}: cannot write it: {tmp_path / 'afile'}: exists and is not a directory" \
        in capsys.readouterr().err

    def frames_then_a_failure():
        yield from list(open_trajectory(void_run))[:2]
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_dump(frames_then_a_failure(), tmp_path / "cut.dump")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "new"]


def test_a_vtk_export_stopped_on_the_way_leaves_no_folder_it_made(void_run, tmp_path, monkeypatch):
    from siloflow.io import vtk

    def stopped(frames, folder, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(vtk, "write_vtk", stopped)
    assert main(["export", str(void_run), "--format", "vtk", "--out", str(tmp_path / "new")]) == 130
    assert not (tmp_path / "new").exists()
    (tmp_path / "mine").mkdir()
    assert main(["export", str(void_run), "--format", "vtk", "--out", str(tmp_path / "mine")]) == 130
    assert (tmp_path / "mine").is_dir()


@pytest.mark.parametrize("option, value, message", [
    ("--window-y", "50:60", "--window-y: 50:60 misses the container (y = -4..4)"),
    ("--wall-slice", "100:200", "--wall-slice: 100:200 misses the container"),
    ("--bulk-slice", "-100:-50", "--bulk-slice: -100:-50 misses the container"),
    ("--heights", ",", "argument --heights: expected numbers separated by commas, got ','"),
    ("--heights", "5,,6", "expected numbers separated by commas"),
    ("--regions", ",", "argument --regions: expected X:Z centres"),
])
def test_analyze_slices_beside_a_3d_container_and_empty_lists_are_refused(option, value, message, tmp_path, capsys):
    import numpy as np

    from siloflow.io.h5md import H5MDWriter

    rng = np.random.default_rng(0)
    box = np.array([[-10.0, 10.0], [-4.0, 4.0], [0.0, 30.0]])
    path = tmp_path / "dem.h5"
    with H5MDWriter(path, ids=np.arange(500), species=np.zeros(500, np.int32), box=box, velocities=True) as w:
        for k in range(3):
            w.write(step=k, time=float(k), positions=rng.uniform(box[:, 0], box[:, 1], size=(500, 3)),
                    velocities=rng.normal(size=(500, 3)), discharge=0)
    out = tmp_path / "a"
    assert main(["analyze", str(path), "--no-figures", "--quiet", "--out", str(out), f"{option}={value}"]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("name", ["silo[v2]", "silo*", "what?"])
def test_a_run_folder_named_like_a_pattern_is_itself(name, void_run, tmp_path, capsys):
    """A path that exists is read as written, though it holds glob characters (a run named
    "silo[v2]", or a parent folder such as proj[2024]); a dump pattern inside such a folder
    still globs the dumps."""
    import shutil

    run_dir = tmp_path / name
    shutil.copytree(void_run, run_dir)
    assert main(["analyze", str(run_dir), "--no-figures", "--quiet"]) == 0
    assert (run_dir / "analysis.json").is_file()
    assert main(["export", str(run_dir), "--format", "lammps"]) == 0
    capsys.readouterr()
    dumps = str(run_dir / "dump.*")
    assert main(["analyze", dumps, "--no-figures", "--quiet", "--out", str(tmp_path / "from_dumps")]) == 0
    assert (tmp_path / "from_dumps" / "analysis.json").is_file()
    assert main(["analyze", str(run_dir / "nothing.*"), "--quiet"]) == 2
    assert "no file matches this pattern" in capsys.readouterr().err


def test_a_bed_at_rest_analyses_without_warnings(tmp_path, capsys):
    """Nothing drained (a closed orifice): the figures draw without numpy or matplotlib warnings
    (the mean-field arrows had a zero scale)."""
    import warnings

    out = tmp_path / "closed"
    assert main(["run", "void-quick", "--out", str(out), "--quiet", "--no-figures", "--set", "orifice.width=0",
                 "--set", "run.duration=3"]) == 0
    capsys.readouterr()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert main(["analyze", str(out), "--quiet"]) == 0
    assert (out / "analysis_mean_field.png").is_file()
    printed = capsys.readouterr().out     # what cannot be measured is "n/a", with no unit after it
    assert "neighbours       n/a kept over" in printed and "n/a %" not in printed, printed


def test_test_squares_that_cover_the_same_particles_are_noted(void_run, tmp_path, capsys):
    """On a narrow silo the default C(r) squares (side 16 d) would cover the same particles: they
    are fitted apart, and a note says how; --regions that cover the same particles get a note
    naming them; squares apart get none."""
    out = tmp_path / "narrow"
    assert main(["run", "void-quick", "--out", str(out), "--quiet", "--no-figures", "--set", "container.width=10",
                 "--set", "run.duration=2", "--set", "run.snapshot_interval=1"]) == 0
    capsys.readouterr()
    assert main(["analyze", str(out), "--no-figures", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "note: test squares of 10 d, not 16 d" in printed and "share" not in printed, printed
    assert main(["analyze", str(out), "--no-figures", "--quiet", "--regions=0:10,1:10", "--out", str(tmp_path / "close")]) == 0
    printed = capsys.readouterr().out
    assert "note: the test squares at (0, 10) and (1, 10)" in printed and "share 100 % of what they cover" in printed, printed
    assert main(["analyze", str(out), "--no-figures", "--quiet", "--side", "3", "--regions=-3:10,3:10",
                 "--out", str(tmp_path / "apart")]) == 0
    assert "test squares" not in capsys.readouterr().out


def test_y_ranges_on_a_2d_run_are_noted_as_unused(void_run, tmp_path, capsys):
    """A 2D run has no y: --window-y, --wall-slice and --bulk-slice are noted as not used (with
    several inputs the same options serve a 3D run too), not applied or refused."""
    assert main(["analyze", str(void_run), "--no-figures", "--quiet", "--window-y=-2:2", "--bulk-slice=-1:1",
                 "--out", str(tmp_path / "y")]) == 0
    printed = capsys.readouterr().out
    assert "note: --window-y, --bulk-slice: not used, the run is 2D (x, z) and has no y" in printed, printed
    assert main(["analyze", str(void_run), "--no-figures", "--quiet", "--out", str(tmp_path / "plain")]) == 0
    assert "has no y" not in capsys.readouterr().out


@pytest.mark.parametrize("name", ["mixing.png", "velocity_profile.png", "analysis_packing.png",
                                  "dump.silo.lammpstrj.siloflow.json"])
def test_export_refuses_a_runs_figures_and_a_sidecar_as_its_out(tmp_path, capsys, name):
    """Written over, a PNG would become HDF5, and a sidecar would leave the other export's dump
    unreadable."""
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
    """run and export --out with a 300-character name: exit 2 with the system's words, no OSError
    traceback."""
    long = "a" * 300
    assert main(["run", "void-quick", "--set", "run.duration=2", "--out", str(tmp_path / long), "--quiet"]) == 2
    assert "File name too long" in capsys.readouterr().err
    run = tmp_path / "v"
    assert main(["run", "void-quick", "--set", "run.duration=2", "--out", str(run), "--quiet", "--no-figures"]) == 0
    assert main(["export", str(run), "--format", "lammps", "--out", str(tmp_path / long)]) == 2
    err = capsys.readouterr().err
    assert "File name too long" in err and "Traceback" not in err


def test_an_empty_out_is_refused(capsys):
    """--out "" is refused, not taken as no --out (which would run into runs/void-quick)."""
    assert main(["run", "void-quick", "--out", ""]) == 2
    assert "--out: an empty path" in capsys.readouterr().err


@pytest.mark.skipif(not __import__("os").path.isdir("/proc/self"), reason="needs Linux's /proc")
@pytest.mark.parametrize("fmt, out", [("h5md", "/proc/x.silo-export"), ("lammps", "/proc/x.silo-export"),
                                      ("vtk", "/proc"), ("vtk", "/proc/x.silo-export")])
def test_an_export_into_a_folder_that_takes_no_file_is_refused(fmt, out, void_run, capsys):
    """/proc lets root pass every permission check and still makes no file: refused naming
    --out and why, not h5py's "Unable to synchronously create file" (nor, for VTK's folder of
    files, the first frame's file name)."""
    assert main(["export", str(void_run), "--format", fmt, "--out", out]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"siloflow: error: --out {out}: ") and err.count("\n") == 1, err
    assert ("cannot write" in err or "no permission to write" in err) and "Traceback" not in err and "h5py" not in err, err


@pytest.mark.skipif(not __import__("os").path.isdir("/proc/self"), reason="needs Linux's /proc")
def test_a_run_into_a_folder_that_takes_no_file_names_out_not_the_disk_space(capsys):
    """/proc reports no free space: a run there said its frames would not fit, blaming
    run.snapshot_interval and run.duration; the folder is what is wrong."""
    assert main(["run", "void-quick", "--out", "/proc/x-siloflow-run", "--set", "run.duration=2"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("siloflow: error: --out /proc/x-siloflow-run: cannot create it") and "run." not in err, err
