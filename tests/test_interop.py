"""Our outputs open in the tools users have (OVITO, MDAnalysis, ParaView/pyvista: skipped when
absent), dumps carry their time, and a running run can be read (docs/formats.md)."""

import json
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
from siloflow.analysis import Options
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


def assert_same_analysis(want: dict, got: dict, skip=()) -> None:
    """Every number of two analysis.json alike, to what a dump's 12 digits allow: 1e-8 relative
    (1e-9 absolute, for numbers that are 0 up to rounding), 1e-6 for the spot-model fits, whose
    least squares stop at that; strings, counts and keys exactly. ``skip``: paths left out."""
    skip = {"/input", "/units/source", *skip}

    def walk(a, b, where):
        if where in skip:
            return
        if isinstance(a, dict):
            assert a.keys() == b.keys(), where
            for k in a:
                walk(a[k], b[k], f"{where}/{k}")
        elif isinstance(a, list):
            assert len(a) == len(b), where
            for k, (x, y) in enumerate(zip(a, b)):
                walk(x, y, f"{where}[{k}]")
        elif isinstance(a, float) or isinstance(b, float):
            rel = 1e-6 if "_fit" in where else 1e-8
            assert a == pytest.approx(b, rel=rel, abs=1e-9), (where, a, b)
        else:
            assert a == b, (where, a, b)
    walk(want, got, "")


@pytest.fixture(scope="module")
def spot_run(tmp_path_factory):
    # spot.dz off 0.2: drops of 0.2 d multiples fall on the diffusion's bin edges (13.2 d / 20),
    # where the dump's last digit would decide the bin of a sample
    out = tmp_path_factory.mktemp("iop") / "spot"
    assert main(["run", "spot-quick", "--out", str(out), "--quiet", "--no-figures", "--set", "run.duration=5",
                 "--set", "spot.dz=0.2020305"]) == 0
    return out


@pytest.mark.parametrize("which", ["void", "spot"])
def test_an_exported_dump_analyses_like_its_run(which, void_run, spot_run, tmp_path):
    """The sidecar carries the model (the void's diffusion detrends "linear"), the container
    (the default places), the units (mm/s, kg/s) and the recorded discharge: every number of
    analysis.json is the run's, with no option given."""
    run = {"void": void_run, "spot": spot_run}[which]
    dump = tmp_path / "d.lammpstrj"
    assert main(["export", str(run), "--format", "lammps", "--out", str(dump)]) == 0
    h5 = analyze(run, out=tmp_path / "a", figures=False).data
    got = analyze(dump, out=tmp_path / "b", figures=False).data
    # the void packing is a lattice: its nearest neighbours at exactly 1 d, a bin edge of the
    # histogram, on which side of it the 12th digit decides
    assert_same_analysis(h5, got, skip={"/packing/nearest_neighbour/density"})
    assert got["model"] == which and got["geometry"] == h5["geometry"]
    assert got["units"]["d_m"] == 0.003 and got["units"]["density_kg_m3"] == 2500.0
    assert got["discharge"]["source"].startswith("recorded by the run (/observables/discharge)")
    if which == "void":
        assert got["diffusion"]["detrend"] == "linear" and got["diffusion"]["tracks"] > 100
        # 10 per tau of 3 mm spheres of 2500 kg/m^3, tau = sqrt(d/g) = 17.5 ms
        assert got["discharge"]["rate_kg_s"]["value"] == pytest.approx(0.0202105, rel=1e-5)
    else:
        assert got["diffusion"]["detrend"] == "flow" and got["geometry"]["orifice_width"] == 4.0
        assert np.isfinite(got["diffusion"]["b_p"]["value"])      # (and the run's: assert_same_analysis)


def test_a_sidecar_without_the_runs_record_analyses_as_before(void_run, tmp_path):
    """Older sidecars, times only: no model (diffusion detrends "flow"), the container from the
    box and the particles, no physical units, the discharge counted frame to frame."""
    import json

    dump = tmp_path / "d.lammpstrj"
    main(["export", str(void_run), "--format", "lammps", "--out", str(dump)])
    side = json.loads((tmp_path / "d.lammpstrj.siloflow.json").read_text())
    for key in ("geometry", "units", "discharge"):
        del side[key]
    (tmp_path / "d.lammpstrj.siloflow.json").write_text(json.dumps(side))
    h5 = analyze(void_run, out=tmp_path / "a", figures=False).data
    old = analyze(dump, out=tmp_path / "b", figures=False).data
    assert dump.exists() and old["model"] is None and old["diffusion"]["detrend"] == "flow"
    # the run's own diffusion, detrended as the dump's is for want of a model, in its window
    # (the default one follows the fill height, which the box and particles put elsewhere)
    s = old["settings"]
    flow = analyze(void_run, out=tmp_path / "c", figures=False,
                   options=Options(detrend="flow", window=s["window"], window_x=s["window_x"])).data
    assert old["diffusion"]["b_p"]["value"] == pytest.approx(flow["diffusion"]["b_p"]["value"], rel=1e-9)
    assert old["time_range"] == h5["time_range"] and "rate_kg_s" not in old["discharge"]
    assert old["units"]["d_m"] is None and old["geometry"]["fill_height"] != h5["geometry"]["fill_height"]
    # the discharge is counted frame to frame: the same here
    assert old["discharge"]["rate"]["value"] == pytest.approx(h5["discharge"]["rate"]["value"], rel=1e-9)


def test_analysing_an_export_leaves_the_runs_analysis(tmp_path, capsys):
    """A file in a run's folder that is not its trajectory.h5 is analysed into FILE.analysis/
    (a pattern's: NAME.analysis/, NAME up to its wildcard), not over the run's analysis.json."""
    run = tmp_path / "v"
    assert main(["run", "void-quick", "--out", str(run), "--quiet", "--no-figures"]) == 0
    assert main(["analyze", str(run), "--quiet", "--no-figures"]) == 0
    assert main(["export", str(run), "--format", "lammps"]) == 0
    before = {name: (run / name).read_bytes() for name in ("analysis.json", "analysis.npz")}
    capsys.readouterr()
    assert main(["analyze", str(run / "dump.silo.lammpstrj"), "--quiet", "--no-figures"]) == 0
    assert f"wrote {run / 'dump.silo.lammpstrj.analysis' / 'analysis.json'}" in capsys.readouterr().out
    for pattern in ("dump.silo.*", "dump.silo.*"):        # twice: the pattern matches the folder it made
        assert main(["analyze", str(run / pattern), "--quiet", "--no-figures"]) == 0
    assert (run / "dump.silo.analysis" / "analysis.json").is_file()
    assert {name: (run / name).read_bytes() for name in before} == before
    out = json.loads((run / "dump.silo.lammpstrj.analysis" / "analysis.json").read_text())
    assert out["diffusion"]["b_p"]["value"] == pytest.approx(
        json.loads(before["analysis.json"])["diffusion"]["b_p"]["value"], rel=1e-9)
    # the run's own trajectory.h5 is the run's; an explicit --out is used as given
    assert main(["analyze", str(run / "trajectory.h5"), "--quiet", "--no-figures"]) == 0
    assert (run / "analysis.json").read_bytes() != before["analysis.json"]     # its input is named anew
    assert main(["analyze", str(run / "dump.silo.lammpstrj"), "--quiet", "--no-figures", "--out", str(run)]) == 0
    assert json.loads((run / "analysis.json").read_text())["input"] == str(run / "dump.silo.lammpstrj")
    # outside a run, the dump's folder as before
    other = tmp_path / "elsewhere"
    assert main(["export", str(run), "--format", "lammps", "--out", str(other / "d.lammpstrj")]) == 0
    assert main(["analyze", str(other / "d.lammpstrj"), "--quiet", "--no-figures"]) == 0
    assert (other / "analysis.json").is_file()


def test_options_that_differ_from_the_sidecar_win_with_a_warning(void_run, tmp_path, capsys):
    """The README's --timestep 1e-4 on a void run's dump (0.1 tau per step): a discharge 1000x
    the run's, as asked, but said on stderr and in the notes, with both values."""
    dump = tmp_path / "d.lammpstrj"
    main(["export", str(void_run), "--format", "lammps", "--out", str(dump)])
    capsys.readouterr()
    assert main(["analyze", str(dump), "--out", str(tmp_path / "a"), "--quiet", "--no-figures",
                 "--timestep", "1e-4", "--d", "0.004", "--density", "2500"]) == 0
    err = capsys.readouterr().err
    assert ("siloflow: warning: --timestep 0.0001 differs from the times the sidecar d.lammpstrj.siloflow.json "
            "records: step 10 is at t = 1 tau there (0.1 tau per step), 0.001 tau with --timestep") in err
    assert ("siloflow: warning: --d 0.004 m differs from the 0.003 m that the sidecar d.lammpstrj.siloflow.json "
            "records; using --d 0.004") in err
    assert "--density" not in err                            # the same as the sidecar's
    data = json.loads((tmp_path / "a" / "analysis.json").read_text())
    assert sum("differs from" in n for n in data["notes"]) == 2
    assert data["discharge"]["rate"]["value"] == pytest.approx(1e4, rel=1e-9)      # the option won
    assert data["units"]["d_m"] == 0.004 and data["units"]["source"] == "--d"
    # the sidecar's own values (to rounding): no warning
    assert main(["analyze", str(dump), "--out", str(tmp_path / "b"), "--quiet", "--no-figures",
                 "--timestep", "0.1", "--d", "0.003"]) == 0
    assert "warning" not in capsys.readouterr().err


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


def test_physical_h5md_export_of_a_2d_run_leaves_no_zero_in_a_gone_row(tmp_path):
    """A 2D run's (x, z) is padded to (x, 0, z), but a particle that left is NaN in y too."""
    frames = [Frame(step=k, time=float(k), positions=np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]),
                    ids=np.arange(3), species=np.zeros(3, np.int32), box=np.array([[-5, 5], [0, 10.0]]))
              for k in range(2)]
    frames[1].positions[1] = np.nan
    import h5py
    with h5py.File(write_physical_h5md(frames, tmp_path / "t.h5md", d_m=0.002, tau_s=0.01), "r") as f:
        p = f["particles/trajectory/position/value"][()]
    assert list(np.isnan(p[1]).all(-1)) == [False, True, False] and not np.isnan(p[0]).any()
    np.testing.assert_allclose(p[1, 2], [5e6 * 2, 0.0, 6e6 * 2])


def test_siloflow_reads_its_physical_h5md_export_back(void_run, tmp_path, capsys):
    """In d and tau again (/parameters d_m, tau_s); a 2D run's y padding dropped. A physical-units
    H5MD without them is refused, exit 2, saying what to analyse instead."""
    frames = frames_3d()
    back = H5MDTrajectory(write_physical_h5md(frames, tmp_path / "t.h5md", d_m=0.003, tau_s=0.0175))
    assert back.dimension == 3 and len(back) == 4 and list(back.times) == pytest.approx([0, 0.1, 0.2, 0.3])
    for want, got in zip(frames, back):
        np.testing.assert_allclose(got.positions, want.positions, rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(got.velocities, want.velocities, rtol=1e-14, atol=1e-14)
        assert np.isnan(got.positions).any(-1).sum() == np.isnan(want.positions).any(-1).sum()
    np.testing.assert_allclose(back.box, frames[0].box, atol=1e-12)
    # a 2D run through the command line: the run's numbers, units included
    assert main(["export", str(void_run), "--format", "h5md", "--out", str(tmp_path / "v.h5md")]) == 0
    assert H5MDTrajectory(tmp_path / "v.h5md").dimension == 2
    h5 = analyze(void_run, out=tmp_path / "a", figures=False).data
    got = analyze(tmp_path / "v.h5md", out=tmp_path / "b", figures=False).data
    # no /observables in the export (MDAnalysis's reader): its discharge is counted frame to frame
    assert_same_analysis(h5, got, skip={"/packing/nearest_neighbour/density", "/discharge/source"})
    assert got["units"] == {**h5["units"], "source": "trajectory /parameters"} and got["model"] == "void"
    # another code's physical-units H5MD: no d_m to go back to d
    import h5py
    with h5py.File(tmp_path / "v.h5md", "a") as f:
        del f["parameters"].attrs["d_m"]
    capsys.readouterr()
    assert main(["analyze", str(tmp_path / "v.h5md"), "--quiet", "--no-figures", "--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"siloflow: error: {tmp_path / 'v.h5md'}: an H5MD file in physical units") and \
        "analyse the run folder (or its trajectory.h5) instead" in err and err.count("\n") == 1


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


def test_an_exported_dump_keeps_the_times_of_frames_that_share_a_step(tmp_path):
    """An event model's frames share a step where no event falls between two snapshots (a void
    every 2 tau, snapshots every 1). The sidecar's times go frame by frame, not by step: looked
    up by step, every second frame would take the next one's time (10 of 21), and `analyze` of
    the dump would disagree with the run's."""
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
    """A reinserting run's bed rises above its fill height: the dump's box (boundary ff) reaches
    above its highest particle, not to the fill height (which would leave a third of the
    particles outside the box in OVITO)."""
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
