"""Trajectory inputs that are wrong, or not trajectories at all: each is refused with one line
naming the file (and the line or frame) and what is wrong, exit 2, no traceback, nothing
written. Non-finite values in dumps and H5MD files, atom ids twice in a frame, frames given
twice, files that are no trajectory, a resume whose trajectory is gone, a run stopped before
its first frame, and where an export of a file goes by default."""

import json
import shutil

import h5py
import numpy as np
import pytest

from siloflow.cli import main
from siloflow.errors import InputError

FRAME = """ITEM: TIMESTEP
{step}
ITEM: NUMBER OF ATOMS
2
ITEM: BOX BOUNDS ff ff ff
-5 5
-5 5
0 10
ITEM: ATOMS id type x y z
1 1 {x} 0.3 {z1}
2 1 1.0 0.2 {z2}
"""


def dump(path, x="0.0", z=(5.0, 4.0), steps=(0, 10)):
    """A valid 2-frame, 2-atom dump; ``x`` is atom 1's x in the second frame (line 21)."""
    path.write_text(FRAME.format(step=steps[0], x="0.0", z1=z[0], z2=z[0] + 1)
                    + FRAME.format(step=steps[1], x=x, z1=z[1], z2=z[1] + 1))
    return path


def refused(capsys, args, out=None):
    """``siloflow ARGS`` exits 2 with one line on stderr and no traceback (and no ``out``
    folder); returns that line without the ``siloflow: error: `` prefix."""
    rc = main(args)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err and err.count("\n") == 1, err
    assert err.startswith("siloflow: error: "), err
    if out is not None:
        assert not out.exists()
    return err[len("siloflow: error: "):].rstrip("\n")


def analyze(path, tmp_path, *extra):
    out = tmp_path / "a"
    return ["analyze", str(path), "--out", str(out), "--quiet", "--no-figures", *extra], out


@pytest.fixture(scope="module")
def void_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "vq"
    assert main(["run", "void-quick", "--out", str(run), "--quiet", "--no-figures"]) == 0
    return run


# ------------------------------------------------------------------ non-finite values


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "NaN"])
def test_a_non_finite_coordinate_in_a_dump_is_refused_with_its_line(tmp_path, capsys, value):
    path = dump(tmp_path / "nan.lammpstrj", x=value)
    args, out = analyze(path, tmp_path, "--timestep", "1")
    assert refused(capsys, args, out) == f"{path}:21: non-finite value {value!r} in column x"


def test_non_finite_values_elsewhere_in_a_dump(tmp_path, capsys):
    from siloflow.io.lammps_dump import LammpsDump

    good = dump(tmp_path / "good.lammpstrj").read_text()
    cases = {"time": (good.replace("ITEM: TIMESTEP\n10", "ITEM: TIME\nnan\nITEM: TIMESTEP\n10", 1), 13,
                      "the time after ITEM: TIME must be a finite number, found 'nan'"),
             "box": (good.replace("0 10\n", "0 inf\n", 1), 8, "box bounds must be finite numbers, found '0 inf'"),
             "velocity": (good.replace("x y z", "x y z vx vy vz").replace("0.3 5.0", "0.3 5.0 0 0 inf")
                          .replace("0.2 6.0", "0.2 6.0 0 0 1").replace("0.3 4.0", "0.3 4.0 0 0 1")
                          .replace("0.2 5.0", "0.2 5.0 0 0 1"), 10, "non-finite value 'inf' in column vz")}
    for name, (text, line, message) in cases.items():
        path = tmp_path / f"{name}.lammpstrj"
        path.write_text(text)
        with pytest.raises(InputError) as info:
            list(LammpsDump(path, timestep=1.0))
        assert str(info.value) == f"{path}:{line}: {message}"
    # a column no analysis reads (a compute's output) may hold anything
    path = tmp_path / "extra.lammpstrj"
    path.write_text(good.replace("x y z", "x y z c_stress").replace("0.3 5.0", "0.3 5.0 nan")
                    .replace("0.2 6.0", "0.2 6.0 1").replace("0.3 4.0", "0.3 4.0 inf").replace("0.2 5.0", "0.2 5.0 1"))
    assert len(list(LammpsDump(path, timestep=1.0))) == 2


def h5md(path, change=None):
    """A 2D, 3-particle, 2-frame trajectory.h5; particle 2 has left in frame 1 (NaN in every
    axis, as the models write it); ``change(positions)`` edits frame 1."""
    from siloflow.io.h5md import H5MDWriter

    pos = np.array([[0.0, 5.0], [1.0, 6.0], [2.0, 7.0]])
    with H5MDWriter(path, ids=np.arange(3), species=np.zeros(3, np.int32), box=[[-5, 5], [0, 10]]) as w:
        w.write(step=0, time=0.0, positions=pos, discharge=0)
        later = pos - [0.0, 1.0]
        later[2] = np.nan
        if change is not None:
            change(later)
        w.write(step=1, time=1.0, positions=later, discharge=1)
    return path


def test_an_h5md_position_that_no_analysis_can_take_is_refused(tmp_path, capsys):
    ok = h5md(tmp_path / "ok.h5")                 # NaN in every axis: a particle that left
    args, out = analyze(ok, tmp_path)
    assert main(args) == 0 and (out / "analysis.json").is_file()
    inf = h5md(tmp_path / "inf.h5", lambda p: p.__setitem__((1, 0), np.inf))
    args, out = analyze(inf, tmp_path / "x")
    assert refused(capsys, args, out) == (f"{inf}: frame 1 (step 1, t = 1): particle id 1 has a non-finite "
                                          "position in x: inf")
    half = h5md(tmp_path / "half.h5", lambda p: p.__setitem__((0, 0), np.nan))
    args, out = analyze(half, tmp_path / "y")
    assert refused(capsys, args, out) == (f"{half}: frame 1 (step 1, t = 1): particle id 0 has a non-finite "
                                          "position in x: NaN in some axes only (a particle that has left is NaN "
                                          "in every axis)")


def test_an_h5md_whose_ids_or_times_do_not_fit_its_positions_is_refused(tmp_path, capsys):
    """An external H5MD file with a species list of another length, or a NaN time: exit 2
    naming the file and the dataset (it was a traceback from the first frame built)."""
    for name, change in (("species", lambda f: (f.__delitem__("particles/all/species"),
                                                f.create_dataset("particles/all/species", data=np.zeros(2, np.int32)))),
                         ("time", lambda f: f["particles/all/position/time"].__setitem__(1, np.nan))):
        path = h5md(tmp_path / f"{name}.h5")
        with h5py.File(path, "r+") as f:
            change(f)
        args, out = analyze(path, tmp_path / name)
        said = refused(capsys, args, out)
        assert said.startswith(f"{path}: /particles/all/") and name in said, said


# ------------------------------------------------------------------ ids and frames given twice


def test_an_atom_id_twice_in_a_frame_is_refused(tmp_path, capsys):
    path = dump(tmp_path / "dup.lammpstrj")
    path.write_text(path.read_text().replace("2 1 1.0 0.2 5.0", "1 1 1.0 0.2 5.0"))   # frame 2, line 22
    args, out = analyze(path, tmp_path, "--timestep", "1")
    assert refused(capsys, args, out) == (f"{path}:22: atom id 1 comes twice in the frame at timestep 10 "
                                          "(also on line 21): each atom once per frame")


def test_a_dump_concatenated_with_itself_is_refused(tmp_path, capsys):
    one = dump(tmp_path / "one.lammpstrj").read_text()
    path = tmp_path / "twice.lammpstrj"
    path.write_text(one + one)
    args, out = analyze(path, tmp_path, "--timestep", "1")
    message = refused(capsys, args, out)
    assert message.startswith(f"{path}:23: timestep 0 comes again (t = 0), as the frame at line 1: "), message
    # and the same frames in two files of a glob
    (tmp_path / "d").mkdir()
    for name in ("dump.0", "dump.1"):
        (tmp_path / "d" / name).write_text(one)
    args, out = analyze(tmp_path / "d" / "dump.*", tmp_path, "--timestep", "1")
    assert refused(capsys, args, out).startswith(f"{tmp_path / 'd' / 'dump.1'}:1: timestep 0 comes again (t = 0), "
                                                 f"as the frame at {tmp_path / 'd' / 'dump.0'}:1: ")


def test_frames_that_share_a_step_at_different_times_are_kept(tmp_path, capsys):
    """An event model's frames share a step where no event falls between two snapshots: the
    sidecar's times tell them apart. With --timestep they fall at one time: refused, saying so."""
    from siloflow.io.lammps_dump import LammpsDump, write_dump
    from siloflow.io.trajectory import Frame

    frames = [Frame(step=s, time=t, positions=np.array([[0.0, 5.0 - t], [1.0, 6.0 - t]]), ids=np.arange(2),
                    species=np.zeros(2, np.int32), box=np.array([[-5.0, 5.0], [0.0, 10.0]]))
              for s, t in ((0, 0.0), (3, 1.0), (3, 2.0), (5, 3.0))]
    path = write_dump(frames, tmp_path / "events.lammpstrj")
    assert list(LammpsDump(path).times) == [0.0, 1.0, 2.0, 3.0]
    with pytest.raises(InputError, match=r":23: the frame at timestep 3 and the one at line 12 share this step, "
                                         r"and with --timestep 0.5 the same time, t = 1.5, though the sidecar gives "
                                         r"them different times: leave --timestep out to use those$"):
        LammpsDump(path, timestep=0.5)


# ------------------------------------------------------------------ files that are not trajectories


def _not_a_trajectory(tmp_path):
    png = tmp_path / "figure.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes(range(256)) * 8)
    npz = tmp_path / "checkpoint.npz"
    np.savez(npz, a=np.arange(1000))
    data = tmp_path / "summary.json"
    data.write_text(json.dumps({"discharge_rate": {"value": 1.0}, "list": list(range(100))}))
    pvd = tmp_path / "frame.pvd"
    pvd.write_text('<?xml version="1.0"?>\n<VTKFile type="Collection" version="1.0">\n</VTKFile>\n')
    noise = tmp_path / "noise.bin"
    noise.write_bytes(np.random.default_rng(1).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    return {png: "a PNG image", npz: "a zip archive", data: "JSON", pvd: "XML", noise: "binary data"}


def test_files_that_are_not_trajectories_say_so_briefly(tmp_path, capsys):
    import h5py

    for path, kind in _not_a_trajectory(tmp_path).items():
        args, out = analyze(path, tmp_path)
        message = refused(capsys, args, out)
        assert message.startswith(f"{path}: not a trajectory (a run directory, an H5MD file or a LAMMPS dump): ") \
            or message.startswith(f"{path}:1: not a trajectory (a run directory, an H5MD file or a LAMMPS dump): "), message
        assert kind in message, message
        quoted = message[message.index(" found " if ":1:" in message else " starting ") + 7:]
        assert len(quoted.split(" (")[0]) <= 50, message         # about 40 characters of it, not a screen
    other = tmp_path / "other.h5"                               # HDF5, but no particles
    with h5py.File(other, "w") as f:
        f["x"] = np.arange(3)
    args, out = analyze(other, tmp_path)
    assert refused(capsys, args, out) == (f"{other}: not a trajectory (a run directory, an H5MD file or a LAMMPS "
                                          "dump): an HDF5 file without /particles/all/position, so not an H5MD trajectory")


def test_a_dump_with_a_bad_first_line_still_names_it(tmp_path):
    """Text that is not a dump keeps the line and what was expected, quoted short."""
    from siloflow.io.lammps_dump import LammpsDump

    path = tmp_path / "notes.txt"
    path.write_text("x" * 500 + "\n" + dump(tmp_path / "d.lammpstrj").read_text())
    with pytest.raises(InputError) as info:
        LammpsDump(path)
    assert str(info.value) == (f"{path}:1: not a trajectory (a run directory, an H5MD file or a LAMMPS dump): "
                               f"expected 'ITEM: TIMESTEP', found '{'x' * 38}'...")


# ------------------------------------------------------------------ runs without their trajectory


def test_resume_of_a_run_whose_trajectory_is_gone(void_run, tmp_path, capsys):
    run = tmp_path / "vq"
    shutil.copytree(void_run, run)
    (run / "trajectory.h5").unlink()
    message = refused(capsys, ["run", "void-quick", "--out", str(run), "--resume", "--quiet", "--no-figures"])
    assert message.startswith(f"{run / 'trajectory.h5'}: missing; the run's trajectory is needed to resume it"), message
    assert "Errno" not in message and "flags" not in message


def stopped_while_pouring(run, void_run, checkpoint=True):
    """What a DEM run stopped (Ctrl-C) while it pours its bed leaves: its scenario.toml and a
    pour checkpoint (no frames yet), or, stopped sooner, the scenario alone."""
    run.mkdir()
    shutil.copy(void_run / "scenario.toml", run / "scenario.toml")
    if checkpoint:
        meta = {"format": 1, "model": "dem", "frames": 0, "step": 25000, "discharged": 0, "wall_time_s": 0.0,
                "pour": {"phase": "pouring", "inserted": 572, "batches": 1, "step": 25000}}
        np.savez(run / "checkpoint.npz", meta=np.array(json.dumps(meta)), x=np.zeros(3))
    return run


def test_a_run_stopped_before_its_first_frame_says_so(void_run, tmp_path, capsys):
    run = stopped_while_pouring(tmp_path / "dem", void_run)
    expected = (f"{run}: the run has no frames yet: it was stopped while pouring its bed (572 particles in), "
                f"before its first snapshot; continue it with: siloflow run {run / 'scenario.toml'} --out {run} --resume")
    for args in (["export", str(run), "--format", "lammps"], ["analyze", str(run), "--quiet", "--no-figures"],
                 ["figures", str(run), "--quiet"], ["analyze", str(run / "trajectory.h5"), "--quiet"]):
        assert refused(capsys, args) == expected
    assert sorted(p.name for p in run.iterdir()) == ["checkpoint.npz", "scenario.toml"]
    bare = stopped_while_pouring(tmp_path / "dem0", void_run, checkpoint=False)
    assert refused(capsys, ["analyze", str(bare), "--quiet"]) == (
        f"{bare}: the run has no frames: it was stopped before its first snapshot, and before any checkpoint "
        f"to continue from; start it again with: siloflow run {bare / 'scenario.toml'} --out {bare} --force")
    (bare / "dumps").mkdir()                      # --engine lammps: trajectory.h5 is made from them at the end
    assert refused(capsys, ["analyze", str(bare), "--quiet"]) == (
        f"{bare}: the LAMMPS run has no trajectory.h5 yet (it is made from the run's dumps when the run ends): "
        f"analyse the dumps, '{bare / 'dumps' / 'dump.silo.*'}', or continue the run with: siloflow run "
        f"{bare / 'scenario.toml'} --engine lammps --out {bare} --resume")


def test_a_finished_run_whose_trajectory_was_deleted_is_named_as_before(void_run, tmp_path, capsys):
    run = tmp_path / "vq"
    shutil.copytree(void_run, run)
    (run / "trajectory.h5").unlink()
    assert refused(capsys, ["analyze", str(run), "--quiet"]) == f"{run / 'trajectory.h5'}: no such file"


# ------------------------------------------------------------------ export of a file: beside it


def test_export_of_a_file_without_out_goes_beside_it(void_run, tmp_path, capsys):
    run = tmp_path / "vq"
    shutil.copytree(void_run, run)
    h5 = run / "trajectory.h5"
    assert main(["export", str(h5), "--format", "lammps"]) == 0
    assert (run / "dump.silo.lammpstrj").is_file() and (run / "dump.silo.lammpstrj.siloflow.json").is_file()
    assert main(["export", str(h5), "--format", "vtk"]) == 0
    assert (run / "vtk" / "frame.pvd").is_file()
    assert main(["export", str(h5), "--format", "h5md"]) == 0
    assert (run / "trajectory.h5md").is_file()
    capsys.readouterr()
    # a dump outside a run: its folder
    other = tmp_path / "elsewhere"
    other.mkdir()
    shutil.copy(run / "dump.silo.lammpstrj", other / "d.lammpstrj")
    shutil.copy(run / "dump.silo.lammpstrj.siloflow.json", other / "d.lammpstrj.siloflow.json")
    assert main(["export", str(other / "d.lammpstrj"), "--format", "vtk"]) == 0
    assert (other / "vtk" / "frame.pvd").is_file()
    assert main(["export", str(other / "d.*"), "--format", "lammps"]) == 0
    assert (other / "dump.silo.lammpstrj").is_file()
    capsys.readouterr()
    # a default that is the very file read, and the refusals of --out, as before
    dump_ = run / "dump.silo.lammpstrj"
    assert refused(capsys, ["export", str(dump_), "--format", "lammps"]) == (
        f"{dump_}: the default output {dump_} is the file this export reads; give --out")
    assert refused(capsys, ["export", str(h5), "--format", "lammps", "--out", str(h5)]) == (
        f"--out {h5}: is the trajectory this export reads; give another file name")
    assert refused(capsys, ["export", str(h5), "--format", "lammps", "--out", str(run / "summary.json")]).endswith(
        "is a file of the run in " + str(run) + "; give another file name")
    assert "sidecar" in refused(capsys, ["export", str(h5), "--format", "lammps", "--out", str(run / "x.siloflow.json")])


def test_an_h5md_export_of_dumps_whose_atoms_come_and_go_is_refused(void_run, tmp_path, capsys):
    """(It gave a traceback: 'LammpsDump' object has no attribute 'scenario_text'.)"""
    d = tmp_path / "d.lammpstrj"
    assert main(["export", str(void_run), "--format", "lammps", "--out", str(d)]) == 0
    capsys.readouterr()
    message = refused(capsys, ["export", str(d), "--format", "h5md"])
    assert message.startswith(f"{d}: the frame at step ") and "the same particles in every frame" in message
    assert not (tmp_path / "trajectory.h5md").exists()
    c = tmp_path / "c.lammpstrj"                   # a constant-N dump exports
    assert main(["export", str(void_run), "--format", "lammps", "--constant-n", "--out", str(c)]) == 0
    assert main(["export", str(c), "--format", "h5md", "--out", str(tmp_path / "c.h5md")]) == 0


def test_readers_are_context_managers_and_say_when_closed(tmp_path):
    """``with open_trajectory(...) as traj``, as MDAnalysis readers; a closed H5MD file says so
    (h5py raised a bare KeyError), and a frame out of range names the index given."""
    from siloflow.io.trajectory import open_trajectory
    run = tmp_path / "void"
    assert main(["run", "void-quick", "--out", str(run), "--quiet", "--no-figures",
                 "--set", "run.duration=2", "--set", "run.snapshot_interval=1"]) == 0
    with open_trajectory(run) as traj:
        assert len(traj[0].positions) > 0
        with pytest.raises(IndexError, match=r"frame -100 out of range \(3 frames"):
            traj[-100]
    with pytest.raises(ValueError, match="the trajectory is closed"):
        traj[0]
    assert main(["export", str(run), "--format", "lammps"]) == 0
    with open_trajectory(str(run / "dump.silo.lammpstrj")) as dump:
        assert len(dump) == 3


def test_open_source_checks_its_units():
    from siloflow.io import open_source
    for kw in (dict(d=-1.0), dict(density=0.0), dict(timestep=float("nan")), dict(d="x")):
        with pytest.raises(InputError, match=f"open_source: {next(iter(kw))} must be a positive finite number"):
            open_source("nowhere", **kw)


def test_a_frame_built_in_code_is_checked_and_a_trajectory_keeps_its_dimension():
    """Frames made in Python (the API's own readers are checked above): arrays of the wrong
    length or a NaN time are named when the Frame is made, not met as numpy errors deep in an
    analysis; a 3D frame after 2D ones is refused by the analyses."""
    from siloflow.analysis import VelocityProfile
    from siloflow.analysis.checks import ParameterError
    from siloflow.io.trajectory import Frame

    box2, box3 = np.array([[-5.0, 5.0], [0.0, 10.0]]), np.array([[-5.0, 5.0], [-1.0, 1.0], [0.0, 10.0]])

    def make(**kw):
        n = len(kw.get("positions", np.zeros((3, 2))))
        args = dict(step=0, time=0.0, positions=np.zeros((3, 2)), ids=np.arange(n), species=np.zeros(n, np.int32),
                    box=box2)
        return Frame(**{**args, **kw})

    make()
    for kw, msg in ((dict(ids=np.arange(2)), r"ids must have shape \(3,\) for 3 particles in 2D \(got \(2,\)\)"),
                    (dict(velocities=np.zeros((3, 3))), r"velocities must have shape \(3, 2\)"),
                    (dict(radius=np.full(4, 0.5)), r"radius must have shape \(3,\)"),
                    (dict(box=box3), r"box must have shape \(2, 2\)"),
                    (dict(time=float("nan")), "time must be a finite number"),
                    (dict(positions=np.zeros((3, 4)), ids=np.arange(3)), r"positions must be \(N, 2\) or \(N, 3\)")):
        with pytest.raises(ValueError, match=msg):
            make(**kw)
    frames = [make(), make(step=1, time=1.0, positions=np.zeros((3, 3)), box=box3)]
    with pytest.raises(ParameterError, match="frame 1 is 3D, the frames before it 2D"):
        VelocityProfile([5.0]).compute(frames)


def test_an_export_of_a_trajectory_with_no_frame_is_refused(tmp_path, capsys):
    """Every format refuses it as analyze does (not "wrote frame.pvd (0 frames)"), writing nothing."""
    from siloflow.io.h5md import H5MDWriter

    run = tmp_path / "zero"
    run.mkdir()
    box = np.array([[-5.0, 5.0], [0.0, 10.0]])
    with H5MDWriter(run / "trajectory.h5", ids=np.arange(1, 3), species=np.zeros(2, np.int32), box=box):
        pass
    for source in (run, run / "trajectory.h5"):
        assert refused(capsys, ["analyze", str(source), "--quiet", "--no-figures"]) == \
            f"{source}: the trajectory has no frame"
        for fmt in ("vtk", "lammps", "h5md"):
            assert refused(capsys, ["export", str(source), "--format", fmt]) == f"{source}: the trajectory has no frame"
            out = tmp_path / f"out-{fmt}"
            assert refused(capsys, ["export", str(source), "--format", fmt, "--out", str(out)], out) == \
                f"{source}: the trajectory has no frame"
    assert sorted(p.name for p in run.iterdir()) == ["trajectory.h5"]
