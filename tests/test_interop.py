"""Our outputs open in the tools users have (OVITO, MDAnalysis, ParaView/pyvista: skipped when
absent), dumps carry their time, and a running run can be read (docs/formats.md)."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from siloflow.cli import main
from siloflow.io.h5md import H5MDTrajectory, H5MDWriter, write_physical_h5md
from siloflow.io.lammps_dump import LammpsDump, write_dump
from siloflow.io.trajectory import Frame, open_trajectory
from siloflow.report.analyze import analyze


def frames_3d(n=50, count=4, seed=3):
    """DEM-like frames: velocities, particles leaving, one centre already below the floor."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(count):
        pos = rng.uniform([-5, -3, 0.5], [5, 3, 20], (n, 3))
        pos[:k] = np.nan                                # k particles have left by frame k
        pos[-1, 2] = -0.7                               # in the orifice, below the floor
        out.append(Frame(step=1000 * k, time=0.1 * k, positions=pos, ids=np.arange(n) + 1,
                         species=np.zeros(n, np.int32), box=np.array([[-5, 5], [-3, 3], [0, 25.0]]),
                         velocities=rng.normal(size=(n, 3))))
    return out


@pytest.fixture(scope="module")
def void_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("iop") / "void"
    assert main(["run", "void-quick", "--out", str(out), "--quiet", "--no-figures"]) == 0
    return out


def test_void_dump_has_no_velocity_columns_and_its_time_sidecar(void_run, tmp_path):
    assert main(["export", str(void_run), "--format", "lammps", "--out", str(tmp_path / "d.lammpstrj")]) == 0
    text = (tmp_path / "d.lammpstrj").read_text()
    assert "ITEM: ATOMS id type x y z radius\n" in text and "vx" not in text
    assert (tmp_path / "d.lammpstrj.siloflow.json").exists()


def test_an_exported_dump_analyses_like_its_h5md_without_timestep(void_run, tmp_path):
    main(["export", str(void_run), "--format", "lammps", "--out", str(tmp_path / "d.lammpstrj")])
    h5 = analyze(void_run, out=tmp_path / "a", figures=False).data
    dump = analyze(tmp_path / "d.lammpstrj", out=tmp_path / "b", figures=False).data
    assert dump["time_range"] == h5["time_range"]
    # the H5MD records the discharge, the dump's is counted frame to frame: the same here
    assert dump["discharge"]["rate"]["value"] == pytest.approx(h5["discharge"]["rate"]["value"], rel=1e-9)


def test_a_dump_of_unknown_time_is_refused(void_run, tmp_path, capsys):
    main(["export", str(void_run), "--format", "lammps", "--out", str(tmp_path / "d.lammpstrj")])
    os.remove(tmp_path / "d.lammpstrj.siloflow.json")
    assert main(["analyze", str(tmp_path / "d.lammpstrj"), "--no-figures", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "carries no time" in err and "--timestep" in err and "Traceback" not in err
    assert main(["analyze", str(tmp_path / "d.lammpstrj"), "--no-figures", "--quiet", "--timestep", "1"]) == 0


def test_dump_box_holds_centres_in_the_orifice(tmp_path):
    path = write_dump(frames_3d(count=1), tmp_path / "d")
    lines = open(path).read().splitlines()
    zlo = float(lines[7].split()[0])
    assert zlo == pytest.approx(-2.0) and zlo < -0.7
    got = LammpsDump(path)[0]
    assert got.positions[-1, 2] == pytest.approx(-0.7) and got.box[-1, 0] == 0.0   # the run's floor again


@pytest.mark.parametrize("constant_n", [False, True])
def test_a_dump_keeps_one_box_and_lammps_ids(tmp_path, constant_n):
    """MDAnalysis measures positions from the box's corner: a box that moved from frame to
    frame (as centres entered the orifice) moved every particle with it. And LAMMPS ids start at 1."""
    frames = frames_3d()
    frames[0].positions[-1, 2] = 1.0                        # no centre below the floor yet
    path = write_dump(frames, tmp_path / "d", constant_n=constant_n)
    text = open(path).read().split("ITEM: TIMESTEP")[1:]
    boxes = {tuple(block.splitlines()[5:8]) for block in text}
    assert len(boxes) == 1, boxes
    written = sorted(int(line.split()[0]) for line in text[0].splitlines()[9:] if line.strip())
    assert written == sorted(frames[0].ids[frames[0].present] + 1)   # siloflow's ids, plus one
    for want, got in zip(frames, LammpsDump(path)):
        keep = want.present
        np.testing.assert_array_equal(got.ids, want.ids[keep] if not constant_n else want.ids)


def test_constant_n_dump_round_trip(tmp_path):
    frames = frames_3d()
    path = write_dump(frames, tmp_path / "d", constant_n=True)
    dump = LammpsDump(path)
    for want, got in zip(frames, dump):
        assert len(got.ids) == len(want.ids)                      # every particle, every frame
        np.testing.assert_array_equal(np.isnan(got.positions), np.isnan(want.positions))
        np.testing.assert_allclose(got.positions[want.present], want.positions[want.present], atol=1e-9)
        assert got.time == want.time


def test_physical_h5md_export_values(tmp_path):
    frames = frames_3d()
    path = write_physical_h5md(frames, tmp_path / "t.h5md", d_m=0.003, tau_s=0.0175)
    import h5py
    with h5py.File(path, "r") as f:
        p = f["particles/trajectory/position"]
        assert p["value"].attrs["unit"] == "nm" and p["time"].attrs["unit"] == "ps"
        np.testing.assert_allclose(p["value"][2], frames[2].positions * 3e6)
        np.testing.assert_allclose(p["time"][()], [f.time * 1.75e10 for f in frames])
        assert f["particles/trajectory/box/edges/value"].shape == (4, 3)
        units = f["h5md/modules/units"].attrs         # H5MD's units module declares the system
        assert list(units["version"]) == [1, 0] and units["system"] == b"SI"


def test_mdanalysis_opens_the_h5md_export_and_a_constant_n_dump(void_run, tmp_path):
    mda = pytest.importorskip("MDAnalysis", reason="MDAnalysis not installed (pip install MDAnalysis)")
    frames = frames_3d()
    u = mda.Universe(write_physical_h5md(frames, tmp_path / "t.h5md", d_m=0.003, tau_s=0.0175))
    assert len(u.atoms) == 50 and len(u.trajectory) == 4
    u.trajectory[1]
    np.testing.assert_allclose(u.atoms.positions[1:], frames[1].positions[1:] * 3e7, rtol=1e-6)  # Å
    assert u.trajectory.ts.time == pytest.approx(0.1 * 1.75e10)                                  # ps
    # a 2D run, through the command line
    assert main(["export", str(void_run), "--format", "h5md"]) == 0
    u2 = mda.Universe(str(void_run / "trajectory.h5md"))
    assert len(u2.trajectory) == len(open_trajectory(void_run))
    # a dump whose particles drain: constant N, and the extension MDAnalysis knows
    dump = write_dump(frames, tmp_path / "d.lammpsdump", constant_n=True)
    u3 = mda.Universe(dump)
    assert len(u3.atoms) == 50 and sum(1 for _ in u3.trajectory) == 4


def test_ovito_opens_the_dump(tmp_path):
    io = pytest.importorskip("ovito.io", reason="ovito not installed (pip install ovito)")
    frames = frames_3d()
    pipeline = io.import_file(write_dump(frames, tmp_path / "d.lammpstrj"))
    assert pipeline.source.num_frames == 4
    data = pipeline.compute(3)
    assert data.particles.count == int(frames[3].present.sum())
    assert "Velocity" in data.particles and "Radius" in data.particles


def test_a_running_run_can_be_read_and_analysed(tmp_path):
    out = tmp_path / "live"
    cmd = [sys.executable, "-m", "siloflow.cli", "run", "void-quick", "--out", str(out), "--quiet",
           "--no-figures", "--set", "run.duration=100000", "--set", "run.snapshot_interval=0.5"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 60
        frames = 0
        while frames < 4 and time.time() < deadline and proc.poll() is None:
            time.sleep(0.05)
            if (out / "log.txt").exists():
                try:
                    t = H5MDTrajectory(out / "trajectory.h5")
                    frames = len(t)
                    t.close()
                except Exception:                 # not created yet
                    frames = 0
        assert proc.poll() is None, proc.stderr.read().decode()
        assert frames >= 4
        report = analyze(out, out=tmp_path / "a", figures=False)      # while the run writes
        assert report.data["discharge"]["rate"]["value"] > 0
        assert proc.poll() is None
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    # killed while writing: still readable, and readable again once resumed
    assert len(H5MDTrajectory(out / "trajectory.h5")) >= 4


def test_h5md_writer_resumes_a_killed_file(tmp_path):
    """A killed SWMR writer leaves HDF5's "open for writing" flag: reopen() clears it."""
    path = tmp_path / "t.h5"
    code = ("import numpy as np, os\n"
            "from siloflow.io.h5md import H5MDWriter\n"
            f"w = H5MDWriter({str(path)!r}, ids=np.arange(3), species=np.zeros(3), box=[[0, 1], [0, 1]])\n"
            "for k in range(3): w.write(step=k, time=float(k), positions=np.full((3, 2), k * 0.1), discharge=k)\n"
            "os._exit(0)\n")
    subprocess.run([sys.executable, "-c", code], check=True)
    assert len(H5MDTrajectory(path)) == 3
    w = H5MDWriter.reopen(path, 2)
    w.write(step=9, time=9.0, positions=np.zeros((3, 2)), discharge=9)
    w.close()
    t = H5MDTrajectory(path)
    assert list(t.steps) == [0, 1, 9]
